//! A plain-Rust forward pass of the CONTRACTS.md §2 math, written independently of the ONNX
//! builders: it computes the goldens of [`crate::fixture`] runs and is the second opinion the
//! graph tests compare against. Slow and simple on purpose (f64 accumulation, no tricks).

use crate::weights::{Weights, has_reasoner};
use dynamind_firmware_config::model::{
    CONV_KERNEL, CONV_PADDING, EncoderHead, ModelSpec, Weighting, keypoint_grid,
};

/// LayerNorm epsilon (CONTRACTS.md §2).
pub const LN_EPS: f32 = 1e-5;

/// Activation ranges of one frame's conv stack, one value per channel of each layer (for int8
/// calibration).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct ConvRanges {
    /// Each conv's own output: its largest value after the ReLU; without a ReLU after it (FiLM
    /// comes first, or a spatial-softmax head's last layer) its largest magnitude.
    pub conv: Vec<Vec<f32>>,
    /// With FiLM: the largest value after FiLM and the ReLU (the largest magnitude for a
    /// spatial-softmax head's last layer); empty without FiLM.
    pub film: Vec<Vec<f32>>,
}

/// The reference model: a spec plus checked weights.
pub struct Reference<'a> {
    spec: &'a ModelSpec,
    w: &'a Weights,
}

/// `x [n, din] · W [din, dout] + b`.
fn linear(x: &[f32], n: usize, w: &[f32], b: &[f32]) -> Vec<f32> {
    let dout = b.len();
    let din = w.len() / dout;
    debug_assert_eq!(x.len(), n * din);
    let mut y = vec![0f32; n * dout];
    for r in 0..n {
        for o in 0..dout {
            let mut acc = f64::from(b[o]);
            for i in 0..din {
                acc += f64::from(x[r * din + i]) * f64::from(w[i * dout + o]);
            }
            y[r * dout + o] = acc as f32;
        }
    }
    y
}

fn layer_norm(x: &[f32], d: usize, gamma: &[f32], beta: &[f32]) -> Vec<f32> {
    let mut y = vec![0f32; x.len()];
    for (row, out) in x.chunks_exact(d).zip(y.chunks_exact_mut(d)) {
        let mean = row.iter().map(|&v| f64::from(v)).sum::<f64>() / d as f64;
        let var = row
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / d as f64;
        let inv = 1.0 / (var + f64::from(LN_EPS)).sqrt();
        for i in 0..d {
            out[i] = ((f64::from(row[i]) - mean) * inv) as f32 * gamma[i] + beta[i];
        }
    }
    y
}

fn add_in_place(x: &mut [f32], y: &[f32]) {
    for (a, b) in x.iter_mut().zip(y) {
        *a += b;
    }
}

/// The spatial-softmax head (firmware-config `EncoderHead::SpatialSoftmax`): logits `[c, h, w]`
/// → `[x_0, y_0, …, x_{c−1}, y_{c−1}, m_0, …, m_{c−1}]`.
fn spatial_softmax(logits: &[f32], c: usize, h: usize, w: usize) -> Vec<f32> {
    let mut xy = Vec::with_capacity(2 * c);
    let mut peaks = Vec::with_capacity(c);
    for plane in logits.chunks_exact(h * w) {
        let m = plane.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let (mut z, mut sx, mut sy) = (0f64, 0f64, 0f64);
        for (&v, [gx, gy]) in plane.iter().zip(keypoint_grid(h, w)) {
            let e = (f64::from(v) - f64::from(m)).exp();
            z += e;
            sx += e * f64::from(gx);
            sy += e * f64::from(gy);
        }
        xy.push((sx / z) as f32);
        xy.push((sy / z) as f32);
        peaks.push(m);
    }
    xy.extend(peaks);
    xy
}

impl<'a> Reference<'a> {
    /// A reference over checked weights.
    pub fn new(spec: &'a ModelSpec, w: &'a Weights) -> Self {
        Reference { spec, w }
    }

    fn lin(&self, x: &[f32], n: usize, name: &str) -> Vec<f32> {
        linear(
            x,
            n,
            &self.w.get(&format!("{name}.weight")).data,
            &self.w.get(&format!("{name}.bias")).data,
        )
    }

    fn ln(&self, x: &[f32], name: &str) -> Vec<f32> {
        let d = usize::from(self.spec.embed_dim);
        layer_norm(
            x,
            d,
            &self.w.get(&format!("{name}.gamma")).data,
            &self.w.get(&format!("{name}.beta")).data,
        )
    }

    /// One pre-norm block over `x [n, D]` with a single memory token `mem [D]`.
    fn block(&self, x: &mut [f32], n: usize, prefix: &str, mem: &[f32]) {
        let d = usize::from(self.spec.embed_dim);
        let h = usize::from(self.spec.heads);
        let dh = d / h;
        // Causal self-attention.
        let y = self.ln(x, &format!("{prefix}.ln1"));
        let q = self.lin(&y, n, &format!("{prefix}.self_attn.q"));
        let k = self.lin(&y, n, &format!("{prefix}.self_attn.k"));
        let v = self.lin(&y, n, &format!("{prefix}.self_attn.v"));
        let mut ctx = vec![0f32; n * d];
        let scale = 1.0 / (dh as f64).sqrt();
        for head in 0..h {
            for i in 0..n {
                let mut s = vec![0f64; i + 1];
                for (j, sj) in s.iter_mut().enumerate() {
                    let mut acc = 0f64;
                    for c in 0..dh {
                        acc += f64::from(q[i * d + head * dh + c])
                            * f64::from(k[j * d + head * dh + c]);
                    }
                    *sj = acc * scale;
                }
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|v| (v - m).exp()).sum();
                for c in 0..dh {
                    let mut acc = 0f64;
                    for (j, sj) in s.iter().enumerate() {
                        acc += (sj - m).exp() / z * f64::from(v[j * d + head * dh + c]);
                    }
                    ctx[i * d + head * dh + c] = acc as f32;
                }
            }
        }
        let o = self.lin(&ctx, n, &format!("{prefix}.self_attn.o"));
        add_in_place(x, &o);
        // Cross-attention to one memory token: the softmax over one key is exactly 1, so every
        // query receives that token's value projection (LN2 and the q/k projections cancel).
        let mv = self.lin(mem, 1, &format!("{prefix}.cross_attn.v"));
        let mo = self.lin(&mv, 1, &format!("{prefix}.cross_attn.o"));
        for row in x.chunks_exact_mut(d) {
            add_in_place(row, &mo);
        }
        // Feed-forward.
        let y = self.ln(x, &format!("{prefix}.ln3"));
        let mut f = self.lin(&y, n, &format!("{prefix}.ff1"));
        f.iter_mut().for_each(|v| *v = v.max(0.0));
        let f2 = self.lin(&f, n, &format!("{prefix}.ff2"));
        add_in_place(x, &f2);
    }

    /// frame: u8 image `[3, H, W]` and the instruction embedding `q` `[D]` (read only with
    /// `spec.encoder_film`) → (embedding `[D]`, score).
    pub fn frame(&self, image: &[u8], instruction: &[f32]) -> (Vec<f32>, f32) {
        let (e, s, _) = self.frame_trace(image, instruction);
        (e, s)
    }

    /// [`Reference::frame`] plus each conv layer's activation ranges, for calibration.
    pub fn frame_trace(&self, image: &[u8], instruction: &[f32]) -> (Vec<f32>, f32, ConvRanges) {
        let mut ranges = ConvRanges::default();
        let (mut h, mut w) = (
            usize::from(self.spec.image_height),
            usize::from(self.spec.image_width),
        );
        let mut c = 3usize;
        let mut x: Vec<f32> = image.iter().map(|&p| f32::from(p) / 127.5 - 1.0).collect();
        assert_eq!(x.len(), c * h * w, "image size");
        let kk = CONV_KERNEL;
        let pad = CONV_PADDING as isize;
        let layers = self.spec.conv_channels.len();
        let keypoints = self.spec.encoder_head == EncoderHead::SpatialSoftmax;
        // Per channel: the largest magnitude, or the largest value (after a ReLU).
        let abs_max = |y: &[f32], plane: usize| -> Vec<f32> {
            y.chunks_exact(plane)
                .map(|p| p.iter().fold(0.0, |m: f32, v| m.max(v.abs())))
                .collect()
        };
        let max = |y: &[f32], plane: usize| -> Vec<f32> {
            y.chunks_exact(plane)
                .map(|p| p.iter().cloned().fold(0.0, f32::max))
                .collect()
        };
        for (i, (&co, &s)) in self
            .spec
            .conv_channels
            .iter()
            .zip(&self.spec.conv_strides)
            .enumerate()
        {
            let co = usize::from(co);
            let s = usize::from(s);
            let ho = (h + 2 * CONV_PADDING - kk) / s + 1;
            let wo = (w + 2 * CONV_PADDING - kk) / s + 1;
            let wt = &self.w.get(&format!("encoder.convs.{i}.weight")).data;
            let bs = &self.w.get(&format!("encoder.convs.{i}.bias")).data;
            let mut y = vec![0f32; co * ho * wo];
            for o in 0..co {
                for oy in 0..ho {
                    for ox in 0..wo {
                        let mut acc = f64::from(bs[o]);
                        for ci in 0..c {
                            for ky in 0..kk {
                                let iy = (oy * s + ky) as isize - pad;
                                if iy < 0 || iy >= h as isize {
                                    continue;
                                }
                                for kx in 0..kk {
                                    let ix = (ox * s + kx) as isize - pad;
                                    if ix < 0 || ix >= w as isize {
                                        continue;
                                    }
                                    let xv = x[(ci * h + iy as usize) * w + ix as usize];
                                    let wv = wt[((o * c + ci) * kk + ky) * kk + kx];
                                    acc += f64::from(xv) * f64::from(wv);
                                }
                            }
                        }
                        y[(o * ho + oy) * wo + ox] = acc as f32;
                    }
                }
            }
            let relu = !(keypoints && i + 1 == layers);
            if self.spec.encoder_film {
                // The conv output itself is signed here; FiLM, then the ReLU.
                ranges.conv.push(abs_max(&y, ho * wo));
                let gb = self.lin(instruction, 1, &format!("encoder.films.{i}"));
                for (o, plane) in y.chunks_exact_mut(ho * wo).enumerate() {
                    let (g, b) = (1.0 + gb[o], gb[co + o]);
                    plane.iter_mut().for_each(|v| *v = *v * g + b);
                }
            }
            if relu {
                y.iter_mut().for_each(|v| *v = v.max(0.0));
            }
            let m = if relu {
                max(&y, ho * wo)
            } else {
                abs_max(&y, ho * wo)
            };
            if self.spec.encoder_film {
                ranges.film.push(m);
            } else {
                ranges.conv.push(m);
            }
            x = y;
            c = co;
            h = ho;
            w = wo;
        }
        if keypoints {
            x = spatial_softmax(&x, c, h, w);
        }
        let e = self.lin(&x, 1, "encoder.fc");
        let score = if self.spec.weighting == Weighting::Equal {
            1.0
        } else {
            let mut hdn = self.lin(&e, 1, "scorer.fc1");
            hdn.iter_mut().for_each(|v| *v = v.max(0.0));
            let logit = self.lin(&hdn, 1, "scorer.fc2")[0];
            1.0 / (1.0 + (-logit).exp())
        };
        (e, score, ranges)
    }

    /// reason: instruction `[D]`, dynamics `[K, D]`, mask `[K]` → next dynamics `[D]`, the
    /// prediction at the last valid token.
    pub fn reason(&self, instruction: &[f32], dynamics: &[f32], mask: &[f32]) -> Vec<f32> {
        assert!(
            has_reasoner(self.spec),
            "reason on a variant without a reasoner"
        );
        let d = usize::from(self.spec.embed_dim);
        let k = usize::from(self.spec.max_windows);
        let q = self.lin(instruction, 1, "reasoner.instr_proj");
        let mut x = q.clone();
        x.extend_from_slice(&dynamics[..k * d]);
        add_in_place(&mut x, &self.w.get("reasoner.pos").data);
        for b in 0..usize::from(self.spec.layers) {
            self.block(&mut x, k + 1, &format!("reasoner.blocks.{b}"), &q);
        }
        let n_h = mask.iter().filter(|&&m| m > 0.5).count();
        let y = self.ln(&x[n_h * d..(n_h + 1) * d], "reasoner.ln_f");
        self.lin(&y, 1, "reasoner.head")
    }

    /// act: goal `[D]`, frames `[L, D]`, actions `[L, A]`, mask `[L]` → action `[A]` at the newest
    /// valid frame token.
    pub fn act(&self, goal: &[f32], frames: &[f32], actions: &[f32], mask: &[f32]) -> Vec<f32> {
        let d = usize::from(self.spec.embed_dim);
        let l = usize::from(self.spec.context);
        let g = self.lin(goal, 1, "actor.goal_proj");
        let mut f = self.lin(frames, l, "actor.frame_proj");
        let mut u = self.lin(actions, l, "actor.action_proj");
        let ts = &self.w.get("actor.timestep").data;
        add_in_place(&mut f, ts);
        add_in_place(&mut u, ts);
        let mut s = g.clone();
        for i in 0..l {
            s.extend_from_slice(&f[i * d..(i + 1) * d]);
            s.extend_from_slice(&u[i * d..(i + 1) * d]);
        }
        let mut s = self.ln(&s, "actor.ln_in");
        for b in 0..usize::from(self.spec.layers) {
            self.block(&mut s, 2 * l + 1, &format!("actor.blocks.{b}"), &g);
        }
        let n_f = mask.iter().filter(|&&m| m > 0.5).count().max(1);
        let pos = 2 * (n_f - 1) + 1;
        let y = self.ln(&s[pos * d..(pos + 1) * d], "actor.ln_f");
        self.lin(&y, 1, "actor.head")
    }
}

#[cfg(test)]
mod tests {
    use super::spatial_softmax;

    #[test]
    fn spatial_softmax_matches_a_hand_computed_case() {
        // Channel 0, 1×2 logits [0, ln 3]: weights 1/4, 3/4 on the pixel centres x = −½, +½
        // (y = 0 on a one-row grid) → x = −⅛ + ⅜ = ¼, peak ln 3.
        // Channel 1, [5, 5]: even split → x = 0, peak 5.
        let l3 = 3f32.ln();
        let got = spatial_softmax(&[0.0, l3, 5.0, 5.0], 2, 1, 2);
        let want = [0.25, 0.0, 0.0, 0.0, l3, 5.0];
        for (g, w) in got.iter().zip(want) {
            assert!((g - w).abs() < 1e-6, "{got:?} vs {want:?}");
        }
        // 2×2, all mass on the bottom-right pixel: (x, y) = (½, ½), the pixel's centre.
        let got = spatial_softmax(&[-50.0, -50.0, -50.0, 50.0], 1, 2, 2);
        assert!(
            (got[0] - 0.5).abs() < 1e-6 && (got[1] - 0.5).abs() < 1e-6,
            "{got:?}"
        );
        assert_eq!(got[2], 50.0);
    }
}
