//! The three inference graphs (frame, reason, act) as ONNX, in fp32 or with int8 layers, with
//! fixed shapes and the input/output names of `ModelSpec::expected_io`.
//!
//! Tokens are kept as rank-2 `[N, D]` tensors (batch 1 is dropped inside the graph) so every
//! linear layer is one plain MatMul that tract maps to a single GEMM.

use crate::onnx::{Attr, Builder};
use crate::quant::{self, ConvForm, ConvWeights, Forms, LinearForm};
use crate::weights::Weights;
use dynamind_firmware_config::model::{
    CONV_KERNEL, CONV_PADDING, EncoderHead, GraphRole, ModelSpec, QuantParam, Weighting,
    keypoint_grid,
};

/// A built graph: the ONNX bytes, its parameter count and its quantisation parameters.
pub struct Built {
    /// Serialised ModelProto.
    pub onnx: Vec<u8>,
    /// Number of weight parameters in the file.
    pub parameters: u64,
    /// Quantisation parameters of every quantised tensor.
    pub quantisation: Vec<QuantParam>,
}

/// Per-channel activation maxima of each conv layer, measured on calibration frames (the ranges
/// of `reference::ConvRanges`, each the largest over all frames).
#[derive(Debug, Clone, Default)]
pub struct Calibration {
    /// Per conv layer, one value per channel: the conv's output after its ReLU, or its largest
    /// magnitude where no ReLU follows it directly (FiLM, or a spatial-softmax head's last layer).
    pub conv_max: Vec<Vec<f32>>,
    /// With FiLM, per conv layer and channel, the output after FiLM and the ReLU; empty without
    /// FiLM.
    pub film_max: Vec<Vec<f32>>,
}

impl Calibration {
    /// The largest of each layer's channel maxima in `ranges` (`conv_max` or `film_max`).
    pub fn layer_maxima(ranges: &[Vec<f32>]) -> Vec<f32> {
        ranges
            .iter()
            .map(|l| l.iter().cloned().fold(0.0, f32::max))
            .collect()
    }

    /// Layer `i`'s largest value in `ranges`, at least `1e-6`; one where calibration has no entry.
    fn layer(ranges: &[Vec<f32>], i: usize) -> f32 {
        Self::layer_maxima(ranges)
            .get(i)
            .copied()
            .unwrap_or(1.0)
            .max(1e-6)
    }

    /// Layer `i`'s channel maxima in `ranges`, each at least `1e-6` (a dead channel gets a
    /// tiny scale, not a zero one); ones where calibration has no entry.
    fn channels(ranges: &[Vec<f32>], i: usize, c: usize) -> Vec<f32> {
        match ranges.get(i) {
            Some(l) if l.len() == c => l.iter().map(|m| m.max(1e-6)).collect(),
            _ => vec![1.0; c],
        }
    }
}

/// The u8 image is the first quantised conv input as it is: value v stands for
/// (v − IMAGE_ZERO_POINT)·IMAGE_SCALE = (v − 128)/127.5, half a step off the contract's
/// v/127.5 − 1.
const IMAGE_SCALE: f32 = 1.0 / 127.5;
/// Zero point of the u8 image as a quantised input.
const IMAGE_ZERO_POINT: u8 = 128;
/// The half step the first conv's bias absorbs: contract value − quantised value.
const IMAGE_SHIFT: f32 = 0.5 / 127.5;

/// A u8 map a `ConvInteger` reads: `node` holds input channels `channels` (in order) of the
/// conv's input, value v standing for (v − zero_point)·scale.
struct U8Map {
    node: String,
    scale: f32,
    zero_point: u8,
    channels: Vec<usize>,
}

/// One input channel group's share of a conv in the `ConvInteger` chain ([`G::conv_weights`]).
enum ConvPart {
    /// u8 weights around 128 with per-output-channel scales: a `ConvInteger` on the u8 map.
    U8 { node: String, scales: Vec<f32> },
    /// f32 weights: a `Conv` on the dequantised u8 map.
    F32 { node: String },
}

/// A LayerNorm's γ and β, moved into the linears that read it.
struct Affine {
    gamma: Vec<f32>,
    beta: Vec<f32>,
}

struct G<'a> {
    b: Builder,
    w: &'a Weights,
    spec: &'a ModelSpec,
    forms: Forms,
    q: Vec<QuantParam>,
}

impl<'a> G<'a> {
    fn new(w: &'a Weights, spec: &'a ModelSpec, forms: Forms) -> Self {
        G {
            b: Builder::default(),
            w,
            spec,
            forms,
            q: Vec::new(),
        }
    }

    fn d(&self) -> usize {
        usize::from(self.spec.embed_dim)
    }

    /// Quantise a linear weight `data` ([din, dout], stored as `name.weight_quantized`) to u8 per
    /// output column, record its parameters for the manifest and add it to the graph; returns the
    /// node and the scales.
    fn quantized_weight(
        &mut self,
        name: &str,
        data: &[f32],
        din: usize,
        dout: usize,
    ) -> (String, Vec<f32>) {
        let (wq, scales) = quant::per_column_u8(data, din, dout);
        let wname = format!("{name}.weight_quantized");
        self.q.push(QuantParam {
            tensor: wname.clone(),
            scale: scales.clone(),
            zero_point: vec![i32::from(quant::WEIGHT_ZERO_POINT); dout],
            axis: Some(1),
        });
        (self.b.weight_u8(&wname, &[din, dout], wq), scales)
    }

    /// Conv layer `i`'s weight (`[co, c_in, k, k]`) in `form`, recorded for the manifest and
    /// added to the graph, one set of parts per group of input channels (`groups`, see
    /// [`quant::activation_groups`]; the u8 rows' scales span all of them): u8 per output channel
    /// as `encoder.convs.{i}.weight_quantized`, its u8 rounding residual (the two residual forms)
    /// as `encoder.convs.{i}.weight_residual`, f32 ([`ConvWeights::Float`]) as
    /// `encoder.convs.{i}.weight`; with several groups each name gets `.{g}` for group `g`'s
    /// input channels. Returns the parts per group and the f32 bias; layer 0's bias absorbs the
    /// half-step shift of the u8 image (value v stands for (v − 128)/127.5, the contract's
    /// v/127.5 − 1 shifted by half a step; exact away from the zero padding).
    fn conv_weights(
        &mut self,
        i: usize,
        co: usize,
        groups: &[Vec<usize>],
        form: ConvWeights,
    ) -> (Vec<Vec<ConvPart>>, Vec<f32>) {
        let wt = &self.w.get(&format!("encoder.convs.{i}.weight")).data;
        let bs = &self.w.get(&format!("encoder.convs.{i}.bias")).data;
        let kk = CONV_KERNEL * CONV_KERNEL;
        let c_in: usize = groups.iter().map(Vec::len).sum();
        let per = c_in * kk;
        let bias: Vec<f32> = (0..co)
            .map(|o| match i {
                0 => bs[o] + IMAGE_SHIFT * wt[o * per..(o + 1) * per].iter().sum::<f32>(),
                _ => bs[o],
            })
            .collect();
        let (wq, scales) = quant::per_row_u8(wt, co, per);
        let residual = matches!(
            form,
            ConvWeights::U8Residual | ConvWeights::U8ResidualWeightOnly
        )
        .then(|| quant::per_row_u8_residual(wt, per, &wq, &scales));
        // The rows of `all` (`[co, c_in·k·k]`) restricted to the input channels of one group.
        fn rows<T: Copy>(all: &[T], per: usize, channels: &[usize]) -> Vec<T> {
            let kk = CONV_KERNEL * CONV_KERNEL;
            let mut part = Vec::with_capacity(all.len() / per * channels.len() * kk);
            for row in all.chunks_exact(per) {
                for &c in channels {
                    part.extend_from_slice(&row[c * kk..][..kk]);
                }
            }
            part
        }
        let mut out = Vec::with_capacity(groups.len());
        for (n, channels) in groups.iter().enumerate() {
            let name = |stem: &str| match groups.len() {
                1 => format!("encoder.convs.{i}.{stem}"),
                _ => format!("encoder.convs.{i}.{stem}.{n}"),
            };
            let dims = [co, channels.len(), CONV_KERNEL, CONV_KERNEL];
            if form == ConvWeights::Float {
                let node = self
                    .b
                    .weight_f32(&name("weight"), &dims, &rows(wt, per, channels));
                out.push(vec![ConvPart::F32 { node }]);
                continue;
            }
            // (node, per-output-channel scales) of the u8 weights and of their residual.
            let mut u8s = Vec::with_capacity(2);
            let u8_parts = std::iter::once(("weight_quantized", &wq, &scales))
                .chain(residual.iter().map(|(q, s)| ("weight_residual", q, s)));
            for (k, (stem, q, s)) in u8_parts.enumerate() {
                let wname = name(stem);
                self.q.push(QuantParam {
                    tensor: wname.clone(),
                    scale: s.clone(),
                    zero_point: vec![i32::from(quant::WEIGHT_ZERO_POINT); co],
                    axis: Some(0),
                });
                let node = match k {
                    0 => self.b.weight_u8(&wname, &dims, rows(q, per, channels)),
                    // A second stored form of weights already counted.
                    _ => self
                        .b
                        .weight_u8_extra(&wname, &dims, rows(q, per, channels)),
                };
                u8s.push((node, s.clone()));
            }
            out.push(match form {
                ConvWeights::U8ResidualWeightOnly => {
                    // Both tensors back to f32 and added: constants, folded at load.
                    let mut node = self.dequantized_weight(&u8s[0].0, &u8s[0].1, 0);
                    for (r, rs) in &u8s[1..] {
                        let rf = self.dequantized_weight(r, rs, 0);
                        node = self.b.op("Add", &[&node, &rf], vec![]);
                    }
                    vec![ConvPart::F32 { node }]
                }
                _ => u8s
                    .into_iter()
                    .map(|(node, scales)| ConvPart::U8 { node, scales })
                    .collect(),
            });
        }
        (out, bias)
    }

    /// `DequantizeLinear` of the u8 weight `node` (zero point [`quant::WEIGHT_ZERO_POINT`]) with
    /// one scale per index of its `axis`: a constant in f32, which tract folds at load.
    fn dequantized_weight(&mut self, node: &str, scales: &[f32], axis: i64) -> String {
        let n = scales.len();
        let s = self.b.const_f32("w_scale", &[n], scales);
        let z = self
            .b
            .const_u8("w_zp", &[n], &vec![quant::WEIGHT_ZERO_POINT; n]);
        self.b.op(
            "DequantizeLinear",
            &[node, &s, &z],
            vec![("axis", Attr::Int(axis))],
        )
    }

    /// Quantise the ReLU output `x` (`[1, c, h, w]`, channel maxima `maxima`) to u8 with zero
    /// point 0, one map per channel group (`groups`, from [`quant::activation_groups`]) with
    /// the scale of its largest maximum; a single group is the whole map (no Gather). The
    /// manifest gets `tensor` with one scale, or per channel (axis 1) its group's.
    fn quantize_relu_groups(
        &mut self,
        x: &str,
        tensor: String,
        maxima: &[f32],
        groups: Vec<Vec<usize>>,
    ) -> Vec<U8Map> {
        let scales: Vec<f32> = groups
            .iter()
            .map(|g| g.iter().map(|&c| maxima[c]).fold(1e-6, f32::max) / 255.0)
            .collect();
        let single = groups.len() == 1;
        let (scale, axis) = if single {
            (scales.clone(), None)
        } else {
            let mut per_channel = vec![0f32; maxima.len()];
            for (channels, &s) in groups.iter().zip(&scales) {
                channels.iter().for_each(|&c| per_channel[c] = s);
            }
            (per_channel, Some(1))
        };
        self.q.push(QuantParam {
            tensor,
            zero_point: vec![0; scale.len()],
            scale,
            axis,
        });
        groups
            .into_iter()
            .zip(scales)
            .map(|(channels, scale)| {
                let part = if single {
                    x.to_string()
                } else {
                    let idx: Vec<i64> = channels.iter().map(|&c| c as i64).collect();
                    let idx = self.b.const_i64("channels", &idx);
                    self.b
                        .op("Gather", &[x, &idx], vec![("axis", Attr::Int(1))])
                };
                U8Map {
                    node: self.quantize_u8(&part, scale),
                    scale,
                    zero_point: 0,
                    channels,
                }
            })
            .collect()
    }

    /// `x` (f32, ≥ 0: after a ReLU) to u8 with zero point 0 and `scale`, recorded as `tensor`
    /// for the manifest: the input of the next integer conv.
    fn quantize_relu_u8(&mut self, x: &str, tensor: String, scale: f32) -> String {
        self.q.push(QuantParam {
            tensor,
            scale: vec![scale],
            zero_point: vec![0],
            axis: None,
        });
        self.quantize_u8(x, scale)
    }

    /// `QuantizeLinear` of `x` to u8 with zero point 0 and `scale`.
    fn quantize_u8(&mut self, x: &str, scale: f32) -> String {
        let s = self.b.const_f32("a_scale", &[], &[scale]);
        let z = self.b.const_u8("a_zp", &[], &[0]);
        self.b.op("QuantizeLinear", &[x, &s, &z], vec![])
    }

    /// `x [n, din] · W + b` in the given form.
    fn linear(&mut self, x: &str, name: &str, form: LinearForm) -> String {
        self.linear_after(x, name, form, None)
    }

    /// [`G::linear`] on the output of a [`G::layer_norm_folded`]: its affine moves into the
    /// weights, `(x̂·γ + β)·W + b = x̂·(diag(γ)·W) + (β·W + b)` (exact up to rounding).
    fn linear_after(
        &mut self,
        x: &str,
        name: &str,
        form: LinearForm,
        affine: Option<&Affine>,
    ) -> String {
        let wt = self.w.get(&format!("{name}.weight"));
        let bs = self.w.get(&format!("{name}.bias"));
        let (din, dout) = (wt.shape[0], wt.shape[1]);
        let (mut wdata, mut bdata) = (wt.data.clone(), bs.data.clone());
        if let Some(a) = affine {
            for (r, row) in wdata.chunks_exact_mut(dout).enumerate() {
                for (o, v) in row.iter_mut().enumerate() {
                    bdata[o] += a.beta[r] * *v;
                    *v *= a.gamma[r];
                }
            }
        }
        self.matmul_add(x, name, &wdata, din, dout, &bdata, form)
    }

    /// `x [n, din] · W + b` in the given form, for weights `w [din, dout]` and bias `b [dout]`
    /// stored under `name` (`name.weight` in f32, `name.weight_quantized` in u8, `name.bias`).
    #[allow(clippy::too_many_arguments)]
    fn matmul_add(
        &mut self,
        x: &str,
        name: &str,
        wdata: &[f32],
        din: usize,
        dout: usize,
        bdata: &[f32],
        form: LinearForm,
    ) -> String {
        let bias = self.b.weight_f32(&format!("{name}.bias"), &[dout], bdata);
        match form {
            LinearForm::Float => {
                let w = self
                    .b
                    .weight_f32(&format!("{name}.weight"), &[din, dout], wdata);
                let y = self.b.op("MatMul", &[x, &w], vec![]);
                self.b.op("Add", &[&y, &bias], vec![])
            }
            LinearForm::WeightOnly => {
                let (w, scales) = self.quantized_weight(name, wdata, din, dout);
                let wf = self.dequantized_weight(&w, &scales, 1);
                let y = self.b.op("MatMul", &[x, &wf], vec![]);
                self.b.op("Add", &[&y, &bias], vec![])
            }
            LinearForm::DynamicInt8 => {
                // Activations: DynamicQuantizeLinear (u8, per-tensor, per run). Weights: u8 with a
                // common zero point 128 and per-column scales, so MatMulInteger sees u8×u8 with
                // scalar zero points (tract's integer einsum) and the per-column scale is a plain
                // f32 multiply afterwards.
                let (w, scales) = self.quantized_weight(name, wdata, din, dout);
                let wzp = self.b.const_u8("w_zp", &[], &[quant::WEIGHT_ZERO_POINT]);
                let dq = self.b.op_multi("DynamicQuantizeLinear", &[x], 3);
                let acc = self
                    .b
                    .op("MatMulInteger", &[&dq[0], &w, &dq[2], &wzp], vec![]);
                let accf = self.b.op("Cast", &[&acc], vec![("to", Attr::Int(1))]);
                let y = self.b.op("Mul", &[&accf, &dq[1]], vec![]);
                let s = self.b.const_f32("w_scale", &[dout], &scales);
                let y = self.b.op("Mul", &[&y, &s], vec![]);
                self.b.op("Add", &[&y, &bias], vec![])
            }
        }
    }

    /// The spatial-softmax head over the last conv's f32 logits `[1, C, h, w]` → `[1, 3C]`
    /// (firmware-config `EncoderHead::SpatialSoftmax`: keypoints `x_c, y_c` interleaved, then the
    /// per-channel peaks).
    fn keypoints(&mut self, logits: &str) -> String {
        let c = self.spec.last_conv_channels();
        let (h, w) = self.spec.conv_output_hw();
        let planes = self.b.reshape(logits, &[c as i64, (h * w) as i64]);
        let p = self
            .b
            .op("Softmax", &[&planes], vec![("axis", Attr::Int(-1))]);
        let grid: Vec<f32> = keypoint_grid(h, w).flatten().collect();
        let grid = self.b.const_f32("keypoint_grid", &[h * w, 2], &grid);
        let xy = self.b.op("MatMul", &[&p, &grid], vec![]);
        let xy = self.b.reshape(&xy, &[1, 2 * c as i64]);
        let peaks = self.b.op(
            "ReduceMax",
            &[&planes],
            vec![("axes", Attr::Ints(vec![1])), ("keepdims", Attr::Int(0))],
        );
        let peaks = self.b.reshape(&peaks, &[1, c as i64]);
        self.b
            .op("Concat", &[&xy, &peaks], vec![("axis", Attr::Int(1))])
    }

    /// FiLM of conv layer `i` on its f32 output `x [1, c, h, w]`: `x·(1 + γ) + β` per channel,
    /// `[γ, β] = q·W + b` (CONTRACTS §2 `encoder.films.{i}`). `W` is stored as its γ and β
    /// halves, and the 1 is folded into γ's bias, so the graph needs no slicing.
    fn film(&mut self, x: &str, q: &str, i: usize, c: usize) -> String {
        let d = self.d();
        let name = format!("encoder.films.{i}");
        let (wt, bs) = (
            &self.w.get(&format!("{name}.weight")).data,
            &self.w.get(&format!("{name}.bias")).data,
        );
        let half = |from: usize| -> Vec<f32> {
            wt.chunks_exact(2 * c)
                .flat_map(|row| row[from..from + c].iter().copied())
                .collect()
        };
        let (w_gamma, w_beta) = (half(0), half(c));
        let b_gamma: Vec<f32> = bs[..c].iter().map(|b| b + 1.0).collect();
        let b_beta = bs[c..].to_vec();
        let c_i = c as i64;
        let form = self.forms.film;
        let mut affine = |part: &str, wv: &[f32], bv: &[f32]| {
            let y = self.matmul_add(q, &format!("{name}.{part}"), wv, d, c, bv, form);
            self.b.reshape(&y, &[1, c_i, 1, 1])
        };
        let gamma = affine("gamma", &w_gamma, &b_gamma);
        let beta = affine("beta", &w_beta, &b_beta);
        let y = self.b.op("Mul", &[x, &gamma], vec![]);
        self.b.op("Add", &[&y, &beta], vec![])
    }

    fn layer_norm(&mut self, x: &str, name: &str) -> String {
        let d = self.d();
        let g = self.b.weight_f32(
            &format!("{name}.gamma"),
            &[d],
            &self.w.get(&format!("{name}.gamma")).data,
        );
        let be = self.b.weight_f32(
            &format!("{name}.beta"),
            &[d],
            &self.w.get(&format!("{name}.beta")).data,
        );
        self.b.op(
            "LayerNormalization",
            &[x, &g, &be],
            vec![
                ("axis", Attr::Int(-1)),
                ("epsilon", Attr::Float(crate::reference::LN_EPS)),
            ],
        )
    }

    /// A LayerNorm whose output feeds only linears: emitted with γ = 1 and no β (tract then runs
    /// the statistics alone, without a separate per-element affine pass: 15–18 % of the reason
    /// and act graphs, docs/benchmarks.md); its affine goes into each linear through
    /// [`G::linear_after`].
    fn layer_norm_folded(&mut self, x: &str, name: &str) -> (String, Affine) {
        let d = self.d();
        let ones = self.b.const_f32("ln_ones", &[d], &vec![1.0; d]);
        let y = self.b.op(
            "LayerNormalization",
            &[x, &ones],
            vec![
                ("axis", Attr::Int(-1)),
                ("epsilon", Attr::Float(crate::reference::LN_EPS)),
            ],
        );
        let affine = Affine {
            gamma: self.w.get(&format!("{name}.gamma")).data.clone(),
            beta: self.w.get(&format!("{name}.beta")).data.clone(),
        };
        (y, affine)
    }

    /// One pre-norm block over `x [n, D]` with one memory token `mem [1, D]`.
    fn block(&mut self, x: &str, n: usize, prefix: &str, mem: &str) -> String {
        let d = self.d();
        let h = usize::from(self.spec.heads);
        let dh = d / h;
        let (n_i, h_i, dh_i, d_i) = (n as i64, h as i64, dh as i64, d as i64);
        let af = self.forms.attention;
        let (y, ln1) = self.layer_norm_folded(x, &format!("{prefix}.ln1"));
        let q = self.linear_after(&y, &format!("{prefix}.self_attn.q"), af, Some(&ln1));
        let k = self.linear_after(&y, &format!("{prefix}.self_attn.k"), af, Some(&ln1));
        let v = self.linear_after(&y, &format!("{prefix}.self_attn.v"), af, Some(&ln1));
        let q = self.b.reshape(&q, &[n_i, h_i, dh_i]);
        let q = self.b.op(
            "Transpose",
            &[&q],
            vec![("perm", Attr::Ints(vec![1, 0, 2]))],
        );
        let k = self.b.reshape(&k, &[n_i, h_i, dh_i]);
        let k = self.b.op(
            "Transpose",
            &[&k],
            vec![("perm", Attr::Ints(vec![1, 2, 0]))],
        );
        let v = self.b.reshape(&v, &[n_i, h_i, dh_i]);
        let v = self.b.op(
            "Transpose",
            &[&v],
            vec![("perm", Attr::Ints(vec![1, 0, 2]))],
        );
        // Scores stay in float: tract 0.23.10 folds DQ→Softmax→Q into a wrong lookup table.
        let s = self.b.op("MatMul", &[&q, &k], vec![]);
        let scale = self
            .b
            .const_f32("attn_scale", &[], &[1.0 / (dh as f32).sqrt()]);
        let s = self.b.op("Mul", &[&s, &scale], vec![]);
        let mut causal = vec![0f32; n * n];
        for i in 0..n {
            for j in i + 1..n {
                causal[i * n + j] = -1e9;
            }
        }
        let m = self.b.const_f32("causal", &[n, n], &causal);
        let s = self.b.op("Add", &[&s, &m], vec![]);
        // tract's own Softmax (row max subtracted). The cheaper `exp(clip(s, ±80)) / Σ` without
        // the row max (docs/benchmarks.md item 4) was wrong wherever a row held two scores above
        // 80, as a policy trained at lr 0.002 does.
        let p = self.b.op("Softmax", &[&s], vec![("axis", Attr::Int(-1))]);
        let c = self.b.op("MatMul", &[&p, &v], vec![]);
        let c = self.b.op(
            "Transpose",
            &[&c],
            vec![("perm", Attr::Ints(vec![1, 0, 2]))],
        );
        let c = self.b.reshape(&c, &[n_i, d_i]);
        let o = self.linear(&c, &format!("{prefix}.self_attn.o"), af);
        let x = self.b.op("Add", &[x, &o], vec![]);
        // Cross-attention to one memory token: its softmax is exactly 1, so the block adds the
        // memory's value projection to every token (q/k/LN2 cancel; see reference.rs).
        let mv = self.linear(mem, &format!("{prefix}.cross_attn.v"), af);
        let mo = self.linear(&mv, &format!("{prefix}.cross_attn.o"), af);
        let x = self.b.op("Add", &[&x, &mo], vec![]);
        let ff = self.forms.feed_forward;
        let (y, ln3) = self.layer_norm_folded(&x, &format!("{prefix}.ln3"));
        let f = self.linear_after(&y, &format!("{prefix}.ff1"), ff, Some(&ln3));
        let f = self.b.op("Relu", &[&f], vec![]);
        let f = self.linear(&f, &format!("{prefix}.ff2"), ff);
        self.b.op("Add", &[&x, &f], vec![])
    }

    fn finish(self, role: GraphRole) -> Built {
        let parameters = self.b.parameters;
        Built {
            onnx: self.b.finish(&format!("{role:?}").to_lowercase()),
            parameters,
            quantisation: self.q,
        }
    }
}

/// Build the frame graph: u8 image → embedding, score.
pub fn frame(spec: &ModelSpec, w: &Weights, forms: Forms, cal: &Calibration) -> Built {
    let mut g = G::new(w, spec, forms);
    let (inputs, outputs) = spec.expected_io(GraphRole::Frame);
    let image = g.b.input(&inputs[0]);
    let instruction = spec.encoder_film.then(|| g.b.input(&inputs[1]));
    let mut c_in = 3usize;
    // (layer, output channels, stride) of each conv.
    let layers = || {
        spec.conv_channels
            .iter()
            .map(|&c| usize::from(c))
            .zip(spec.conv_strides.iter().copied())
            .enumerate()
    };
    let conv_attrs = |stride: u8| {
        vec![
            ("kernel_shape", Attr::Ints(vec![CONV_KERNEL as i64; 2])),
            ("pads", Attr::Ints(vec![CONV_PADDING as i64; 4])),
            ("strides", Attr::Ints(vec![i64::from(stride); 2])),
        ]
    };
    let flat = spec.conv_flat_dim() as i64;
    let keypoints = spec.encoder_head == EncoderHead::SpatialSoftmax;
    let last = spec.conv_channels.len() - 1;
    let x_flat: String;
    // `fc_input_scale` carries the u8 conv output's scale when the conv stack ends quantised.
    let mut fc_input_scale: Option<f32> = None;
    match forms.conv {
        ConvForm::Float => {
            let x = g.b.op("Cast", &[&image], vec![("to", Attr::Int(1))]);
            let s = g.b.const_f32("pix_scale", &[], &[127.5]);
            let one = g.b.const_f32("one", &[], &[1.0]);
            let x = g.b.op("Div", &[&x, &s], vec![]);
            let mut x = g.b.op("Sub", &[&x, &one], vec![]);
            for (i, (co, st)) in layers() {
                let wt = &w.get(&format!("encoder.convs.{i}.weight")).data;
                let wn =
                    g.b.weight_f32(&format!("encoder.convs.{i}.weight"), &[co, c_in, 4, 4], wt);
                let bn = g.b.weight_f32(
                    &format!("encoder.convs.{i}.bias"),
                    &[co],
                    &w.get(&format!("encoder.convs.{i}.bias")).data,
                );
                let mut y = g.b.op("Conv", &[&x, &wn, &bn], conv_attrs(st));
                if let Some(q) = &instruction {
                    y = g.film(&y, q, i, co);
                }
                x = if keypoints && i == last {
                    y
                } else {
                    g.b.op("Relu", &[&y], vec![])
                };
                c_in = co;
            }
            x_flat = if keypoints {
                g.keypoints(&x)
            } else {
                g.b.reshape(&x, &[1, flat])
            };
        }
        ConvForm::QLinear => {
            // The u8 image is already the quantised input (`IMAGE_SCALE`, `IMAGE_ZERO_POINT`).
            let mut x = image.clone();
            let mut kp_logits: Option<String> = None;
            let mut x_scale = IMAGE_SCALE;
            let mut x_zp = IMAGE_ZERO_POINT;
            for (i, (co, st)) in layers() {
                let (mut parts, bias) =
                    g.conv_weights(i, co, &[(0..c_in).collect()], ConvWeights::U8);
                let Some(ConvPart::U8 {
                    node: wn,
                    scales: w_scales,
                }) = parts[0].pop()
                else {
                    unreachable!("ConvWeights::U8 gives one u8 part")
                };
                let wn = &wn;
                // Output zero point 0 on u8: the saturation at 0 is the ReLU. Where no ReLU
                // follows the conv directly (FiLM comes first, or a keypoint head's last layer):
                // symmetric around 128 instead.
                let signed = instruction.is_some() || (keypoints && i == last);
                let y_zp = if signed { 128u8 } else { 0u8 };
                let levels = if signed { 127.0 } else { 255.0 };
                // Before FiLM each channel gets its own output scale: FiLM's γ scales each
                // channel again, so under one shared scale a channel with a small range keeps
                // only a few of its steps. QLinearConv takes one y_scale, so the channel scales
                // divide the weight scales it is given and its y_scale is 1; the DequantizeLinear
                // before FiLM multiplies them back. Without FiLM, one scale per layer.
                let per_channel = instruction.is_some();
                let (y_scales, op_w_scales, op_y_scale): (Vec<f32>, Vec<f32>, f32) = if per_channel
                {
                    let ys: Vec<f32> = Calibration::channels(&cal.conv_max, i, co)
                        .iter()
                        .map(|m| m / levels)
                        .collect();
                    let ws = w_scales.iter().zip(&ys).map(|(w, y)| w / y).collect();
                    (ys, ws, 1.0)
                } else {
                    let y = Calibration::layer(&cal.conv_max, i) / levels;
                    (vec![y], w_scales.clone(), y)
                };
                let bias_q: Vec<i32> = (0..co)
                    .map(|o| (bias[o] / (x_scale * w_scales[o])).round() as i32)
                    .collect();
                g.q.push(QuantParam {
                    tensor: format!("encoder.convs.{i}.output"),
                    zero_point: vec![i32::from(y_zp); y_scales.len()],
                    axis: per_channel.then_some(1),
                    scale: y_scales.clone(),
                });
                g.b.parameters += co as u64; // the bias, stored as i32
                let bn =
                    g.b.const_i32(&format!("encoder.convs.{i}.bias_quantized"), &[co], &bias_q);
                let xs = g.b.const_f32("x_scale", &[], &[x_scale]);
                let xz = g.b.const_u8("x_zp", &[], &[x_zp]);
                let ws = g.b.const_f32("w_scale", &[co], &op_w_scales);
                let wz = g.b.const_u8("w_zp", &[], &[quant::WEIGHT_ZERO_POINT]);
                let ys = g.b.const_f32("y_scale", &[], &[op_y_scale]);
                let yz = g.b.const_u8("y_zp", &[], &[y_zp]);
                x = g.b.op(
                    "QLinearConv",
                    &[&x, &xs, &xz, wn, &ws, &wz, &ys, &yz, &bn],
                    conv_attrs(st),
                );
                x_scale = op_y_scale;
                x_zp = y_zp;
                c_in = co;
                if let Some(q) = &instruction {
                    // FiLM in f32 between the int8 convs (its γ, β depend on the input q), then
                    // the ReLU and back to u8 with zero point 0 for the next QLinearConv.
                    let xs = g.b.const_f32("x_scale", &[], &[1.0]);
                    let xz = g.b.const_u8("x_zp", &[], &[x_zp]);
                    let xf = g.b.op("DequantizeLinear", &[&x, &xs, &xz], vec![]);
                    let cs = g.b.const_f32("channel_scale", &[1, co, 1, 1], &y_scales);
                    let xf = g.b.op("Mul", &[&xf, &cs], vec![]);
                    let xf = g.film(&xf, q, i, co);
                    if keypoints && i == last {
                        kp_logits = Some(xf);
                    } else {
                        let xf = g.b.op("Relu", &[&xf], vec![]);
                        let f_scale = Calibration::layer(&cal.film_max, i) / 255.0;
                        x = g.quantize_relu_u8(&xf, format!("encoder.films.{i}.output"), f_scale);
                        x_scale = f_scale;
                        x_zp = 0;
                    }
                }
            }
            if keypoints {
                let logits = match kp_logits {
                    Some(l) => l,
                    None => {
                        let xs = g.b.const_f32("x_scale", &[], &[x_scale]);
                        let xz = g.b.const_u8("x_zp", &[], &[x_zp]);
                        g.b.op("DequantizeLinear", &[&x, &xs, &xz], vec![])
                    }
                };
                x_flat = g.keypoints(&logits);
            } else {
                let xr = g.b.reshape(&x, &[1, flat]);
                if forms.encoder_fc == LinearForm::DynamicInt8 {
                    x_flat = xr;
                    fc_input_scale = Some(x_scale);
                } else {
                    let xs = g.b.const_f32("x_scale", &[], &[x_scale]);
                    let xz = g.b.const_u8("x_zp", &[], &[0]);
                    x_flat = g.b.op("DequantizeLinear", &[&xr, &xs, &xz], vec![]);
                }
            }
        }
        ConvForm::Integer => {
            // Each ConvInteger's exact i32 sums are dequantised in f32 (per output channel:
            // input scale × weight scale, plus the bias), so FiLM and the ReLU see the conv's
            // output without a u8 step in between; after the ReLU the map goes back to u8 (zero
            // point 0, calibrated scales) for the next conv: one scale per layer, or where one
            // outlier channel would starve the rest, one per channel group
            // (`quant::activation_groups`), each group read by a ConvInteger of its own whose
            // dequantised sums are added.
            let mut x = vec![U8Map {
                node: image.clone(),
                scale: IMAGE_SCALE,
                zero_point: IMAGE_ZERO_POINT,
                channels: (0..c_in).collect(),
            }];
            let mut xf = String::new();
            for (i, (co, st)) in layers() {
                let groups: Vec<Vec<usize>> = x.iter().map(|m| m.channels.clone()).collect();
                let form = match keypoints && i == last {
                    true => forms.keypoint_conv,
                    false => forms.conv_weights,
                };
                let (parts, bias) = g.conv_weights(i, co, &groups, form);
                let bn =
                    g.b.weight_f32(&format!("encoder.convs.{i}.bias"), &[1, co, 1, 1], &bias);
                let mut sum: Option<String> = None;
                for (m, parts) in x.iter().zip(&parts) {
                    let xz = g.b.const_u8("x_zp", &[], &[m.zero_point]);
                    for p in parts {
                        let part = match p {
                            ConvPart::U8 { node, scales } => {
                                let wz = g.b.const_u8("w_zp", &[], &[quant::WEIGHT_ZERO_POINT]);
                                let acc = g.b.op(
                                    "ConvInteger",
                                    &[&m.node, node, &xz, &wz],
                                    conv_attrs(st),
                                );
                                let accf = g.b.op("Cast", &[&acc], vec![("to", Attr::Int(1))]);
                                let s: Vec<f32> = scales.iter().map(|w| w * m.scale).collect();
                                let sn = g.b.const_f32("scale", &[1, co, 1, 1], &s);
                                g.b.op("Mul", &[&accf, &sn], vec![])
                            }
                            ConvPart::F32 { node } => {
                                let xs = g.b.const_f32("x_scale", &[], &[m.scale]);
                                let xf = g.b.op("DequantizeLinear", &[&m.node, &xs, &xz], vec![]);
                                g.b.op("Conv", &[&xf, node], conv_attrs(st))
                            }
                        };
                        sum = Some(match sum {
                            None => part,
                            Some(s) => g.b.op("Add", &[&s, &part], vec![]),
                        });
                    }
                }
                let sum = sum.expect("a conv has at least one input channel group");
                let mut y = g.b.op("Add", &[&sum, &bn], vec![]);
                if let Some(q) = &instruction {
                    y = g.film(&y, q, i, co);
                }
                if keypoints && i == last {
                    xf = y;
                    break;
                }
                xf = g.b.op("Relu", &[&y], vec![]);
                // Named as in the QLinearConv chain: the u8 map the next conv reads.
                let (ranges, tensor) = if instruction.is_some() {
                    (&cal.film_max, format!("encoder.films.{i}.output"))
                } else {
                    (&cal.conv_max, format!("encoder.convs.{i}.output"))
                };
                let maxima = Calibration::channels(ranges, i, co);
                // The last map of a flatten head feeds the fc's MatMulInteger: one scale there.
                let groups = if i == last {
                    vec![(0..co).collect()]
                } else {
                    quant::activation_groups(&maxima)
                };
                x = g.quantize_relu_groups(&xf, tensor, &maxima, groups);
            }
            if keypoints {
                x_flat = g.keypoints(&xf);
            } else if forms.encoder_fc == LinearForm::DynamicInt8 {
                x_flat = g.b.reshape(&x[0].node, &[1, flat]);
                fc_input_scale = Some(x[0].scale);
            } else {
                x_flat = g.b.reshape(&xf, &[1, flat]);
            }
        }
    }
    let emb_name = outputs[0].name.clone();
    let e = match fc_input_scale {
        // Static int8: the conv stack already produced u8 with a known scale (zero point 0).
        Some(a_scale) => {
            let fc = w.get("encoder.fc.weight");
            let (wn, scales) = g.quantized_weight("encoder.fc", &fc.data, fc.shape[0], fc.shape[1]);
            let dout = scales.len();
            let bias =
                g.b.weight_f32("encoder.fc.bias", &[dout], &w.get("encoder.fc.bias").data);
            let az = g.b.const_u8("a_zp", &[], &[0]);
            let wz = g.b.const_u8("w_zp", &[], &[quant::WEIGHT_ZERO_POINT]);
            let acc = g.b.op("MatMulInteger", &[&x_flat, &wn, &az, &wz], vec![]);
            let accf = g.b.op("Cast", &[&acc], vec![("to", Attr::Int(1))]);
            let s: Vec<f32> = scales.iter().map(|s| s * a_scale).collect();
            let sn = g.b.const_f32("scale", &[dout], &s);
            let y = g.b.op("Mul", &[&accf, &sn], vec![]);
            g.b.op("Add", &[&y, &bias], vec![])
        }
        None => {
            let form = if keypoints {
                forms.keypoint_fc
            } else {
                forms.encoder_fc
            };
            g.linear(&x_flat, "encoder.fc", form)
        }
    };
    g.b.op_to("Identity", &[&e], &emb_name, vec![]);
    if spec.weighting == Weighting::Equal {
        // Equal weighting: every frame weighs 1 (the scorer's weights are not used).
        let one = g.b.const_f32("one", &[1, 1], &[1.0]);
        g.b.op_to("Identity", &[&one], &outputs[1].name, vec![]);
    } else {
        let h = g.linear(&e, "scorer.fc1", forms.scorer);
        let h = g.b.op("Relu", &[&h], vec![]);
        let s = g.linear(&h, "scorer.fc2", forms.scorer);
        g.b.op_to("Sigmoid", &[&s], &outputs[1].name, vec![]);
    }
    g.b.output(&outputs[0]);
    g.b.output(&outputs[1]);
    g.finish(GraphRole::Frame)
}

/// Build the reason graph: instruction, dynamics, mask → next dynamics at the last valid token.
pub fn reason(spec: &ModelSpec, w: &Weights, forms: Forms) -> Built {
    let mut g = G::new(w, spec, forms);
    let (inputs, outputs) = spec.expected_io(GraphRole::Reason);
    let d = g.d();
    let k = usize::from(spec.max_windows);
    let instr = g.b.input(&inputs[0]);
    let dynamics = g.b.input(&inputs[1]);
    let mask = g.b.input(&inputs[2]);
    let pf = forms.projections;
    let q = g.linear(&instr, "reasoner.instr_proj", pf);
    let hs = g.b.reshape(&dynamics, &[k as i64, d as i64]);
    let x = g.b.op("Concat", &[&q, &hs], vec![("axis", Attr::Int(0))]);
    let pos =
        g.b.weight_f32("reasoner.pos", &[k + 1, d], &w.get("reasoner.pos").data);
    let mut x = g.b.op("Add", &[&x, &pos], vec![]);
    for b in 0..usize::from(spec.layers) {
        x = g.block(&x, k + 1, &format!("reasoner.blocks.{b}"), &q);
    }
    // One-hot of the last valid token from the left-aligned mask: [1, m] − [m, 0].
    let one = g.b.const_f32("one", &[1, 1], &[1.0]);
    let zero = g.b.const_f32("zero", &[1, 1], &[0.0]);
    let a =
        g.b.op("Concat", &[&one, &mask], vec![("axis", Attr::Int(1))]);
    let bb =
        g.b.op("Concat", &[&mask, &zero], vec![("axis", Attr::Int(1))]);
    let sel = g.b.op("Sub", &[&a, &bb], vec![]);
    let last = g.b.op("MatMul", &[&sel, &x], vec![]);
    let (y, ln_f) = g.layer_norm_folded(&last, "reasoner.ln_f");
    let y = g.linear_after(&y, "reasoner.head", pf, Some(&ln_f));
    g.b.op_to("Identity", &[&y], &outputs[0].name, vec![]);
    g.b.output(&outputs[0]);
    g.finish(GraphRole::Reason)
}

/// Build the act graph: goal, frames, actions, mask → action at the newest frame token.
pub fn act(spec: &ModelSpec, w: &Weights, forms: Forms) -> Built {
    let mut g = G::new(w, spec, forms);
    let (inputs, outputs) = spec.expected_io(GraphRole::Act);
    let d = g.d();
    let l = usize::from(spec.context);
    let a = spec.action_dim();
    let (l_i, d_i) = (l as i64, d as i64);
    let goal = g.b.input(&inputs[0]);
    let frames = g.b.input(&inputs[1]);
    let actions = g.b.input(&inputs[2]);
    let mask = g.b.input(&inputs[3]);
    let gp = g.linear(&goal, "actor.goal_proj", forms.actor_proj);
    let fr = g.b.reshape(&frames, &[l_i, d_i]);
    let ac = g.b.reshape(&actions, &[l_i, a as i64]);
    let ts =
        g.b.weight_f32("actor.timestep", &[l, d], &w.get("actor.timestep").data);
    let f = g.linear(&fr, "actor.frame_proj", forms.actor_proj);
    let f = g.b.op("Add", &[&f, &ts], vec![]);
    let u = g.linear(&ac, "actor.action_proj", forms.action_io);
    let u = g.b.op("Add", &[&u, &ts], vec![]);
    let f3 = g.b.reshape(&f, &[l_i, 1, d_i]);
    let u3 = g.b.reshape(&u, &[l_i, 1, d_i]);
    let fu = g.b.op("Concat", &[&f3, &u3], vec![("axis", Attr::Int(1))]);
    let fu = g.b.reshape(&fu, &[2 * l_i, d_i]);
    let s = g.b.op("Concat", &[&gp, &fu], vec![("axis", Attr::Int(0))]);
    let mut s = g.layer_norm(&s, "actor.ln_in");
    for b in 0..usize::from(spec.layers) {
        s = g.block(&s, 2 * l + 1, &format!("actor.blocks.{b}"), &gp);
    }
    // One-hot of the newest valid slot, [m_0..m_{L-1}] − [m_1..m_{L-1}, 0], scattered onto the
    // frame tokens (position 2i+1) by a constant [L, 2L+1] matrix.
    let mut shift = vec![0f32; l * l];
    for i in 1..l {
        shift[i * l + (i - 1)] = 1.0;
    }
    let sh = g.b.const_f32("shift", &[l, l], &shift);
    let next = g.b.op("MatMul", &[&mask, &sh], vec![]);
    let sel = g.b.op("Sub", &[&mask, &next], vec![]);
    let mut scatter = vec![0f32; l * (2 * l + 1)];
    for i in 0..l {
        scatter[i * (2 * l + 1) + 2 * i + 1] = 1.0;
    }
    let sc = g.b.const_f32("scatter", &[l, 2 * l + 1], &scatter);
    let sel = g.b.op("MatMul", &[&sel, &sc], vec![]);
    let tok = g.b.op("MatMul", &[&sel, &s], vec![]);
    let (y, ln_f) = g.layer_norm_folded(&tok, "actor.ln_f");
    let y = g.linear_after(&y, "actor.head", forms.action_io, Some(&ln_f));
    g.b.op_to("Identity", &[&y], &outputs[0].name, vec![]);
    g.b.output(&outputs[0]);
    g.finish(GraphRole::Act)
}
