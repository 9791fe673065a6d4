//! End-to-end exports of random-weight fixture runs, and every bad input the issue lists.

use dynamind_exporter::fixture::{
    random_run, random_weights, run_with_weights, tiny_spec, write_safetensors, write_weights,
};
use dynamind_exporter::golden::{self, Value};
use dynamind_exporter::quant::{ConvForm, ConvWeights, Forms};
use dynamind_exporter::weights::{GOLDEN_FILE, MODEL_FILE, SPEC_FILE};
use dynamind_exporter::{CalibrationSource, ExportError, ExportOptions, check, export};
use dynamind_firmware_config::model::{
    EncoderHead, GraphEntry, GraphRole, Manifest, ModelSpec, Precision, QuantParam, Variant,
};
use sha2::{Digest, Sha256};
use std::path::Path;

fn opts(precision: Precision) -> ExportOptions {
    ExportOptions {
        precision,
        calibration: Some(CalibrationSource::GoldenFrames),
        latency_runs: 3,
        ..ExportOptions::default()
    }
}

fn run_dir(tmp: &Path, spec: &ModelSpec, seed: u64) -> std::path::PathBuf {
    let run = tmp.join("runs").join("tiny");
    random_run(&run, spec, seed).unwrap();
    run
}

/// The quantisation parameters the manifest records for `tensor` of graph `g`.
fn quant<'a>(g: &'a GraphEntry, tensor: &str) -> Option<&'a QuantParam> {
    g.quantisation.iter().find(|q| q.tensor == tensor)
}

/// Load each bundle graph from disk in tract and compare every golden case independently of
/// `export`'s own gate.
fn check_bundle_against_golden(run: &Path, bundle: &Path, bound: f32) -> Manifest {
    let m = Manifest::read(bundle).unwrap();
    let g = golden::load(&run.join(GOLDEN_FILE), &m.spec).unwrap();
    for entry in &m.graphs {
        let bytes = std::fs::read(bundle.join(&entry.file)).unwrap();
        let hex: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(hex, entry.sha256, "{}: manifest SHA-256", entry.file);
        let (ins, outs) = m.spec.expected_io(entry.role);
        assert_eq!(entry.inputs, ins);
        assert_eq!(entry.outputs, outs);
        let plan = check::load(entry.role, &bytes).unwrap();
        let cases = &g.cases[&entry.role];
        assert!(!cases.is_empty());
        for case in cases {
            let got = check::run(&plan, &m.spec, entry.role, case).unwrap();
            for (o, (a, b)) in got.iter().zip(&case.outputs).enumerate() {
                assert_eq!(a.len(), b.len());
                let err = a
                    .iter()
                    .zip(b)
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(
                    err <= bound,
                    "{} output {o}: max abs err {err} > {bound}",
                    entry.file
                );
            }
        }
    }
    m
}

#[test]
fn fp32_bundle_matches_reference_golden_within_1e4() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_spec();
    let run = run_dir(tmp.path(), &spec, 7);
    let out = tmp.path().join("bundles").join("tiny");
    let report = export(&run, &out, &opts(Precision::Fp32)).unwrap();
    assert_eq!(report.graphs.len(), 3);
    for g in &report.graphs {
        for o in &g.parity.outputs {
            assert!(o.max_abs <= 1e-4, "{}: {}", o.name, o.max_abs);
        }
    }
    let m = check_bundle_against_golden(&run, &out, 1e-4);
    assert_eq!(m.precision, Precision::Fp32);
    assert_eq!(m.spec, spec);
    assert_eq!(m.source, "tiny");
    assert!(m.graphs.iter().all(|g| g.quantisation.is_empty()));
    // The transformer graphs: tract's exact Softmax (not the score-capped exp / sum of
    // docs/benchmarks.md item 4, see `sharp_attention_…`), and LayerNorm affines folded into the
    // linears (item 5), except `actor.ln_in`, whose output also feeds the residual stream.
    for (file, betas) in [
        ("reason.onnx", vec![]),
        ("act.onnx", vec!["actor.ln_in.beta"]),
    ] {
        let text = String::from_utf8_lossy(&std::fs::read(out.join(file)).unwrap()).into_owned();
        assert!(text.contains("Softmax") && !text.contains("Clip"), "{file}");
        let found: Vec<&str> = text
            .split(|c: char| !(c.is_ascii_alphanumeric() || c == '.' || c == '_'))
            .filter(|w| w.ends_with(".beta"))
            .collect();
        assert_eq!(found, betas, "{file}");
    }
    // The golden's actions are not all identical: the graphs really depend on their inputs.
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    let acts = &g.cases[&GraphRole::Act];
    assert!(acts.windows(2).any(|w| w[0].outputs != w[1].outputs));
    let table = report.table();
    assert!(
        table.contains("frame") && table.contains("reason") && table.contains("act"),
        "{table}"
    );
    // No temporary directories are left next to the bundle.
    let siblings: Vec<_> = std::fs::read_dir(out.parent().unwrap())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(siblings, vec![std::ffi::OsString::from("tiny")]);
}

/// Attention as sharp as a trained policy's: several scores of a row far above the 80 the
/// clipped `exp / Σexp` form capped them at (that form, 2026-12-16 to 2026-12-22, gave a policy
/// trained at lr 0.002 4.2e-2 reason error in fp32 against the reference's 3e-7). With q and k
/// scaled 12× the scores are 144× the fixture's; the softmax must still be the reference's.
#[test]
fn sharp_attention_far_above_any_score_cap_matches_the_reference() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_spec();
    let mut w = random_weights(&spec, 7);
    for (name, t) in w.tensors.iter_mut() {
        if name.contains(".self_attn.q.") || name.contains(".self_attn.k.") {
            t.data.iter_mut().for_each(|v| *v *= 12.0);
        }
    }
    let run = tmp.path().join("runs").join("sharp");
    run_with_weights(&run, &spec, &w, 7).unwrap();
    let out = tmp.path().join("b32");
    let report = export(&run, &out, &opts(Precision::Fp32)).unwrap();
    for g in &report.graphs {
        for o in &g.parity.outputs {
            assert!(o.max_abs <= 1e-4, "{:?} {}: {}", g.role, o.name, o.max_abs);
        }
    }
    check_bundle_against_golden(&run, &out, 1e-4);
}

#[test]
fn int8_bundle_passes_its_gate_uses_integer_ops_and_is_3x_smaller() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_spec();
    let run = run_dir(tmp.path(), &spec, 11);
    let fp32 = export(&run, &tmp.path().join("b32"), &opts(Precision::Fp32)).unwrap();
    let out = tmp.path().join("b8");
    let int8 = export(&run, &out, &opts(Precision::Int8)).unwrap();
    let m = check_bundle_against_golden(&run, &out, 0.25);
    assert_eq!(m.precision, Precision::Int8);
    for entry in &m.graphs {
        assert!(
            !entry.quantisation.is_empty(),
            "{}: no quantisation parameters",
            entry.file
        );
        let bytes = std::fs::read(out.join(&entry.file)).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        assert!(
            text.contains("MatMulInteger"),
            "{}: no integer matmul",
            entry.file
        );
    }
    let frame = std::fs::read(out.join("frame.onnx")).unwrap();
    assert!(String::from_utf8_lossy(&frame).contains("ConvInteger"));
    let ratio = fp32.total_bytes() as f64 / int8.total_bytes() as f64;
    // The tiny spec keeps proportionally more f32 (LayerNorms, biases, position tables); the
    // demo-sized spec is checked for the full 3x in `int8_demo_sized_bundle_is_3x_smaller`.
    assert!(ratio >= 2.5, "int8 bundle only {ratio:.2}x smaller");
    let act = int8
        .graphs
        .iter()
        .find(|g| g.role == GraphRole::Act)
        .unwrap();
    assert!(act.parity.gripper_agreement.unwrap() >= 0.9);
}

#[test]
fn spatial_softmax_head_exports_both_precisions_within_their_bounds() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        encoder_head: EncoderHead::SpatialSoftmax,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 5);
    let b32 = tmp.path().join("b32");
    export(&run, &b32, &opts(Precision::Fp32)).unwrap();
    let m = check_bundle_against_golden(&run, &b32, 1e-4);
    assert_eq!(m.spec.encoder_head, EncoderHead::SpatialSoftmax);
    let frame =
        String::from_utf8_lossy(&std::fs::read(b32.join("frame.onnx")).unwrap()).into_owned();
    assert!(frame.contains("Softmax") && frame.contains("keypoint_grid"));
    let b8 = tmp.path().join("b8");
    export(&run, &b8, &opts(Precision::Int8)).unwrap();
    let m = check_bundle_against_golden(&run, &b8, 0.25);
    // The last conv has no ReLU: the keypoint head reads its dequantised f32 sums, so it has no
    // u8 output, and the layers before it do (zero point 0: after the ReLU).
    let frame = m
        .graphs
        .iter()
        .find(|g| g.role == GraphRole::Frame)
        .unwrap();
    let zp = |t: &str| quant(frame, t).map(|q| q.zero_point.clone());
    let last = spec.conv_channels.len() - 1;
    assert_eq!(zp(&format!("encoder.convs.{last}.output")), None);
    for i in 0..last {
        assert_eq!(
            zp(&format!("encoder.convs.{i}.output")),
            Some(vec![0]),
            "conv {i}"
        );
    }
    // Every conv's weights carry their u8 rounding residual (`Forms::INT8`): the layers before
    // the last as two ConvIntegers each, the keypoint conv as an f32 Conv on weights made from
    // its two u8 tensors.
    for i in 0..=last {
        for t in ["weight_quantized", "weight_residual"] {
            let t = format!("encoder.convs.{i}.{t}");
            assert!(quant(frame, &t).is_some(), "{t}");
        }
    }
    let text = String::from_utf8_lossy(&std::fs::read(b8.join(&frame.file)).unwrap()).into_owned();
    assert_eq!(text.matches("ConvInteger").count(), 2 * last);
    // "Conv" counts op types (node and tensor names are lower case): the ConvIntegers and one.
    assert_eq!(text.matches("Conv").count(), 2 * last + 1);
    // The fc on the keypoint coordinates stays f32 (`Forms::INT8.keypoint_fc`: u8 weights there
    // moved the demo model's gripper logit across 0); the scorer next to it is stored in u8.
    let quantised = |t: &str| quant(frame, t).is_some();
    assert!(quantised("scorer.fc1.weight_quantized"));
    assert!(!quantised("encoder.fc.weight_quantized"));
}

#[test]
fn film_encoder_exports_both_precisions_and_its_frame_graph_reads_the_instruction() {
    for head in [EncoderHead::Flatten, EncoderHead::SpatialSoftmax] {
        let tmp = tempfile::tempdir().unwrap();
        let spec = ModelSpec {
            encoder_film: true,
            encoder_head: head,
            ..tiny_spec()
        };
        let run = run_dir(tmp.path(), &spec, 12);
        let b32 = tmp.path().join("b32");
        export(&run, &b32, &opts(Precision::Fp32)).unwrap();
        let m = check_bundle_against_golden(&run, &b32, 1e-4);
        let names: Vec<&str> = m.graphs[0].inputs.iter().map(|t| t.name.as_str()).collect();
        assert_eq!(names, ["image", "instruction"], "{head:?}");
        // The instruction changes the embedding, so the parity above covers FiLM: the golden's
        // frame with the other episode's q gives another embedding, and the graph follows it.
        let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
        let cases = &g.cases[&GraphRole::Frame];
        let (first, last) = (&cases[0], &cases[cases.len() - 1]);
        assert_ne!(
            first.inputs[1], last.inputs[1],
            "two episodes, two instructions"
        );
        let mut swapped = first.clone();
        swapped.inputs[1] = last.inputs[1].clone();
        let plan = check::load(
            GraphRole::Frame,
            &std::fs::read(b32.join("frame.onnx")).unwrap(),
        )
        .unwrap();
        let got = check::run(&plan, &spec, GraphRole::Frame, &swapped).unwrap();
        let moved = got[0]
            .iter()
            .zip(&first.outputs[0])
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            moved > 1e-3,
            "{head:?}: q moved the embedding by only {moved}"
        );
        let w = dynamind_exporter::weights::load_weights(&run, &spec).unwrap();
        let Value::U8(img) = &swapped.inputs[0] else {
            panic!("u8 image")
        };
        let Value::F32(q) = &swapped.inputs[1] else {
            panic!("f32 q")
        };
        let (want, _) = dynamind_exporter::reference::Reference::new(&spec, &w).frame(img, q);
        let err = got[0]
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            err <= 1e-4,
            "{head:?}: graph vs reference with the swapped q: {err}"
        );
        let b8 = tmp.path().join("b8");
        export(&run, &b8, &opts(Precision::Int8)).unwrap();
        let m = check_bundle_against_golden(&run, &b8, 0.25);
        let zp = |name: &str| quant(&m.graphs[0], name).map(|q| q.zero_point[0]);
        // No u8 step between a conv and its FiLM (the ConvInteger sums go to FiLM in f32); u8
        // with zero point 0 after FiLM and the ReLU, one scale per layer.
        for i in 0..spec.conv_channels.len() {
            assert_eq!(
                zp(&format!("encoder.convs.{i}.output")),
                None,
                "{head:?} conv {i}"
            );
        }
        assert_eq!(
            zp("encoder.films.0.output"),
            Some(0),
            "u8 after FiLM and ReLU"
        );
        let frame = std::fs::read(b8.join("frame.onnx")).unwrap();
        let frame = String::from_utf8_lossy(&frame);
        assert!(frame.contains("ConvInteger") && !frame.contains("QLinearConv"));
        let last = spec.conv_channels.len() - 1;
        let after_last = zp(&format!("encoder.films.{last}.output"));
        match head {
            EncoderHead::Flatten => assert_eq!(after_last, Some(0)),
            // Keypoints read the last layer's FiLM output in f32.
            EncoderHead::SpatialSoftmax => assert_eq!(after_last, None),
        }
    }
}

/// Scale conv layer 0's output channel `k` of a FiLM run by `s` (its weights, bias and FiLM β)
/// and layer 1's weights on that input channel by `1/s`: the model computes the same (ReLU and
/// FiLM's `x·(1+γ)` are homogeneous), but channel `k`'s activations are `s` times the others'.
fn make_outlier_channel(run: &Path, spec: &ModelSpec, k: usize, s: f32) {
    let c0 = usize::from(spec.conv_channels[0]);
    edit_weights(run, |t| {
        for (name, _, shape, data) in t.iter_mut() {
            let mut v: Vec<f32> = data
                .chunks_exact(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect();
            match name.as_str() {
                "encoder.convs.0.weight" => {
                    let per = v.len() / c0;
                    v[k * per..(k + 1) * per].iter_mut().for_each(|w| *w *= s);
                }
                "encoder.convs.0.bias" | "encoder.films.0.bias" => {
                    let at = if name.contains("films") { c0 + k } else { k };
                    v[at] *= s;
                }
                "encoder.films.0.weight" => {
                    let cols = shape[1];
                    v.iter_mut()
                        .skip(c0 + k)
                        .step_by(cols)
                        .for_each(|w| *w *= s);
                }
                "encoder.convs.1.weight" => {
                    let (co, ci, kk) = (shape[0], shape[1], shape[2] * shape[3]);
                    for o in 0..co {
                        let at = (o * ci + k) * kk;
                        v[at..at + kk].iter_mut().for_each(|w| *w /= s);
                    }
                }
                _ => continue,
            }
            *data = v.iter().flat_map(|x| x.to_le_bytes()).collect();
        }
    });
}

#[test]
fn an_outlier_channel_gets_its_own_u8_scale_and_conv_and_the_error_stays_where_it_was() {
    // One channel of the first FiLM output 8× the others': under one shared u8 scale the other
    // channels would keep an eighth of their steps. The exporter splits the map into two
    // channel groups (`quant::activation_groups`), each with its scale and a ConvInteger of its
    // own, so the int8 error stays near the unscaled model's (measured: embedding error 0.0061
    // without the outlier; with it 0.0102 split, 0.0150 under one shared scale).
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        encoder_film: true,
        encoder_head: EncoderHead::SpatialSoftmax,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 12);
    let frame_error = |run: &Path, out: &str| {
        let r = export(run, &tmp.path().join(out), &opts(Precision::Int8)).unwrap();
        let m = Manifest::read(&tmp.path().join(out)).unwrap();
        let frame = r
            .graphs
            .iter()
            .find(|g| g.role == GraphRole::Frame)
            .unwrap();
        let err = frame.parity.outputs[0].max_abs;
        (err, m)
    };
    let (plain_err, plain) = frame_error(&run, "plain");
    let film0 = quant(&plain.graphs[0], "encoder.films.0.output").unwrap();
    assert_eq!(film0.scale.len(), 1, "even channels: one scale");
    make_outlier_channel(&run, &spec, 3, 8.0);
    let b32 = tmp.path().join("b32");
    export(&run, &b32, &opts(Precision::Fp32)).unwrap();
    check_bundle_against_golden(&run, &b32, 1e-4);
    let (split_err, m) = frame_error(&run, "split");
    check_bundle_against_golden(&run, &tmp.path().join("split"), 0.25);
    let film0 = quant(&m.graphs[0], "encoder.films.0.output").unwrap();
    assert_eq!(film0.axis, Some(1));
    assert_eq!(film0.scale.len(), usize::from(spec.conv_channels[0]));
    let top = film0.scale[3];
    assert!(
        film0
            .scale
            .iter()
            .enumerate()
            .all(|(c, &v)| c == 3 || v < top / 2.0),
        "channel 3 alone in the high group: {:?}",
        film0.scale
    );
    for g in 0..2 {
        let name = format!("encoder.convs.1.weight_quantized.{g}");
        assert!(quant(&m.graphs[0], &name).is_some(), "{name}");
    }
    let frame = std::fs::read(tmp.path().join("split/frame.onnx")).unwrap();
    assert!(String::from_utf8_lossy(&frame).contains("Gather"));
    assert!(
        split_err < 2.0 * plain_err,
        "embedding error {split_err} with the outlier vs {plain_err} without"
    );
}

#[test]
fn the_qlinearconv_form_kept_for_measurement_still_scales_each_channel_before_film() {
    // `ConvForm::QLinear` (the int8 convs before session 17) stays selectable for the export_forms
    // example; it must still pass the gate, and give each conv output its own scale per channel
    // (FiLM re-scales each one), signed around 128 since FiLM comes before the ReLU.
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        encoder_film: true,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 12);
    let b8 = tmp.path().join("b8");
    let o = ExportOptions {
        forms: Some(Forms {
            conv: ConvForm::QLinear,
            ..Forms::INT8
        }),
        ..opts(Precision::Int8)
    };
    export(&run, &b8, &o).unwrap();
    let m = check_bundle_against_golden(&run, &b8, 0.25);
    let frame =
        String::from_utf8_lossy(&std::fs::read(b8.join("frame.onnx")).unwrap()).into_owned();
    assert!(frame.contains("QLinearConv") && !frame.contains("ConvInteger"));
    for (i, &c) in spec.conv_channels.iter().enumerate() {
        let conv = quant(&m.graphs[0], &format!("encoder.convs.{i}.output")).unwrap();
        assert_eq!(conv.axis, Some(1), "conv {i}");
        assert_eq!(conv.zero_point[0], 128, "conv {i}");
        assert_eq!(conv.scale.len(), usize::from(c), "conv {i}");
        assert!(
            conv.scale.iter().any(|s| *s != conv.scale[0]),
            "conv {i}: {:?}",
            conv.scale
        );
    }
}

#[test]
fn the_residual_conv_weights_compute_what_f32_weights_do_and_u8_weights_do_not() {
    // The same run exported with every conv's weights in each `ConvWeights` form, all on the
    // same u8 activation maps: the two residual forms (two u8 tensors, about 15 bits) must give
    // the f32-weight graph's frame outputs far more closely than u8 weights alone do; the integer
    // one with twice the ConvIntegers, the weight-only one with f32 Convs and none.
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        encoder_head: EncoderHead::SpatialSoftmax,
        encoder_film: true,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 13);
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    let layers = spec.conv_channels.len();
    let mut outputs = Vec::new();
    for (name, w) in [
        ("u8", ConvWeights::U8),
        ("residual", ConvWeights::U8Residual),
        ("weight_only", ConvWeights::U8ResidualWeightOnly),
        ("float", ConvWeights::Float),
    ] {
        let out = tmp.path().join(name);
        let o = ExportOptions {
            forms: Some(Forms {
                conv_weights: w,
                keypoint_conv: w,
                ..Forms::INT8
            }),
            ..opts(Precision::Int8)
        };
        export(&run, &out, &o).unwrap();
        let m = check_bundle_against_golden(&run, &out, 0.25);
        let frame = m.graph(GraphRole::Frame).unwrap();
        let bytes = std::fs::read(out.join(&frame.file)).unwrap();
        let text = String::from_utf8_lossy(&bytes);
        let convs = text.matches("ConvInteger").count();
        let residuals = (0..layers)
            .filter(|i| quant(frame, &format!("encoder.convs.{i}.weight_residual")).is_some())
            .count();
        let (want_convs, want_residuals) = match w {
            ConvWeights::U8 => (layers, 0),
            ConvWeights::U8Residual => (2 * layers, layers),
            ConvWeights::U8ResidualWeightOnly => (0, layers),
            ConvWeights::Float => (0, 0),
        };
        assert_eq!(convs, want_convs, "{name}: ConvInteger nodes");
        assert_eq!(residuals, want_residuals, "{name}: residual tensors");
        let plan = check::load(GraphRole::Frame, &bytes).unwrap();
        let got: Vec<f32> = g.cases[&GraphRole::Frame]
            .iter()
            .flat_map(|c| {
                check::run(&plan, &spec, GraphRole::Frame, c)
                    .unwrap()
                    .concat()
            })
            .collect();
        outputs.push((name, got));
    }
    let off = |a: &[f32], b: &[f32]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max)
    };
    let float = &outputs[3].1;
    let u8_off = off(&outputs[0].1, float);
    assert!(u8_off > 1e-4, "u8 weights change nothing here: {u8_off}");
    // Not 0: a weight change of 1e-5 still moves an activation across a u8 rounding step now
    // and then (measured here: both residual forms 3.6e-4 from f32 weights, u8 3.2e-3).
    for (name, v) in &outputs[1..3] {
        let d = off(v, float);
        assert!(
            d * 5.0 < u8_off,
            "{name}: {d} from f32 weights, u8 {u8_off}"
        );
    }
    // The integer and the weight-only residual form are one set of weights (9e-6 apart here).
    let both = off(&outputs[1].1, &outputs[2].1);
    assert!(
        both * 100.0 < u8_off,
        "residual forms {both} apart, u8 {u8_off}"
    );
}

#[test]
fn int8_demo_sized_bundle_is_3x_smaller() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = dynamind_exporter::fixture::demo_spec();
    let run = run_dir(tmp.path(), &spec, 21);
    let o = |p| ExportOptions {
        latency_runs: 0,
        ..opts(p)
    };
    let fp32 = export(&run, &tmp.path().join("b32"), &o(Precision::Fp32)).unwrap();
    let int8 = export(&run, &tmp.path().join("b8"), &o(Precision::Int8)).unwrap();
    let ratio = fp32.total_bytes() as f64 / int8.total_bytes() as f64;
    assert!(ratio >= 3.0, "int8 bundle only {ratio:.2}x smaller");
}

#[test]
fn int8_gate_refuses_above_its_bound_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 3);
    let out = tmp.path().join("b8");
    let o = ExportOptions {
        int8_max_abs_error: 1e-6,
        ..opts(Precision::Int8)
    };
    let e = export(&run, &out, &o).unwrap_err();
    assert!(matches!(e, ExportError::Parity { .. }), "{e}");
    assert!(e.to_string().contains("int8"), "{e}");
    assert!(!out.exists());
}

#[test]
fn int8_without_calibration_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 3);
    let o = ExportOptions {
        calibration: None,
        ..opts(Precision::Int8)
    };
    let e = export(&run, &tmp.path().join("b"), &o).unwrap_err();
    assert!(e.to_string().contains("--calibration"), "{e}");
}

#[test]
fn baseline_variants_export_without_a_reason_graph() {
    for variant in [Variant::Bc, Variant::LanguageGoal] {
        let tmp = tempfile::tempdir().unwrap();
        let spec = ModelSpec {
            variant,
            ..tiny_spec()
        };
        let run = run_dir(tmp.path(), &spec, 5);
        let out = tmp.path().join("b");
        export(&run, &out, &opts(Precision::Fp32)).unwrap();
        let m = check_bundle_against_golden(&run, &out, 1e-4);
        assert!(m.graph(GraphRole::Reason).is_none());
        assert!(m.graph(GraphRole::Act).is_some());
    }
}

#[test]
fn a_chunked_act_graph_outputs_every_action_of_the_chunk_in_both_precisions() {
    // action_chunk 3: the act graph's one output is `action_chunk` [1, 3·A], every value
    // checked against the reference's, in fp32 and int8, and the golden's `act.action` is the
    // tick's ensemble of those chunks, not their first action.
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        action_chunk: 3,
        ..tiny_spec()
    };
    let a = spec.action_dim();
    let run = run_dir(tmp.path(), &spec, 17);
    for (precision, bound) in [(Precision::Fp32, 1e-4), (Precision::Int8, 0.25)] {
        let out = tmp.path().join(format!("{precision:?}"));
        let report = export(&run, &out, &opts(precision)).unwrap();
        let act = report
            .graphs
            .iter()
            .find(|g| g.role == GraphRole::Act)
            .unwrap();
        assert_eq!(act.parity.outputs[0].name, "action_chunk");
        let m = check_bundle_against_golden(&run, &out, bound);
        let entry = m.graph(GraphRole::Act).unwrap();
        assert_eq!(entry.outputs[0].shape, vec![1, 3 * a], "{precision:?}");
    }
    let st_bytes = std::fs::read(run.join(GOLDEN_FILE)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&st_bytes).unwrap();
    let f = |n: &str| dynamind_exporter::weights::f32_values(st.tensor(n).unwrap().data());
    let (chunks, means) = (f("ep0.act.action_chunk"), f("ep0.act.action"));
    let t = means.len() / a;
    assert_eq!(chunks.len(), t * 3 * a);
    // Tick 2 by hand: action 0 of its chunk, 1 of tick 1's and 2 of tick 0's.
    for v in 0..a {
        let want = (chunks[2 * 3 * a + v] + chunks[3 * a + a + v] + chunks[2 * a + v]) / 3.0;
        assert!((means[2 * a + v] - want).abs() < 1e-6, "value {v}");
    }
    assert!(
        (1..t).any(|i| (means[i * a] - chunks[i * 3 * a]).abs() > 1e-3),
        "the mean is not the newest chunk's first action"
    );
}

#[test]
fn equal_weighting_scores_every_frame_one() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        weighting: dynamind_firmware_config::model::Weighting::Equal,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 12);
    let out = tmp.path().join("b");
    export(&run, &out, &opts(Precision::Fp32)).unwrap();
    check_bundle_against_golden(&run, &out, 1e-4);
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    assert!(
        g.cases[&GraphRole::Frame]
            .iter()
            .all(|c| c.outputs[1] == vec![1.0])
    );
}

#[test]
fn a_golden_that_disagrees_with_the_weights_fails_the_fp32_gate() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_spec();
    let run = run_dir(tmp.path(), &spec, 9);
    // Same layout, different weights: the goldens no longer match.
    write_weights(&run.join(MODEL_FILE), &random_weights(&spec, 10)).unwrap();
    let out = tmp.path().join("b");
    let e = export(&run, &out, &opts(Precision::Fp32)).unwrap_err();
    assert!(
        matches!(e, ExportError::Parity { graph: "frame", .. }),
        "{e}"
    );
    assert!(e.to_string().contains("1.0e-4"), "{e}");
    assert!(!out.exists(), "a refused export must not leave a bundle");
}

/// Rewrite model.safetensors with `edit` applied to the (name, shape, data) list.
fn edit_weights(
    run: &Path,
    edit: impl FnOnce(&mut Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)>),
) {
    let bytes = std::fs::read(run.join(MODEL_FILE)).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut t: Vec<_> = st
        .tensors()
        .into_iter()
        .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
        .collect();
    edit(&mut t);
    write_safetensors(&run.join(MODEL_FILE), &t, None).unwrap();
}

fn bad(edit: impl FnOnce(&Path)) -> ExportError {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 1);
    edit(&run);
    let out = tmp.path().join("b");
    let e = export(&run, &out, &opts(Precision::Fp32)).unwrap_err();
    assert!(!out.exists());
    e
}

#[test]
fn missing_tensor_is_named() {
    let e = bad(|run| edit_weights(run, |t| t.retain(|x| x.0 != "actor.head.bias")));
    let s = e.to_string();
    assert!(matches!(e, ExportError::MissingTensor { .. }), "{s}");
    assert!(
        s.contains("actor.head.bias") && s.contains(MODEL_FILE),
        "{s}"
    );
}

#[test]
fn extra_tensor_is_named() {
    let e = bad(|run| {
        edit_weights(run, |t| {
            t.push((
                "actor.extra.weight".into(),
                safetensors::Dtype::F32,
                vec![1],
                vec![0; 4],
            ))
        })
    });
    assert!(matches!(e, ExportError::ExtraTensor { .. }), "{e}");
    assert!(e.to_string().contains("actor.extra.weight"), "{e}");
}

#[test]
fn wrong_shape_is_named() {
    let e = bad(|run| {
        edit_weights(run, |t| {
            let x = t.iter_mut().find(|x| x.0 == "scorer.fc2.weight").unwrap();
            x.2 = vec![1, 16];
        })
    });
    assert!(matches!(e, ExportError::Shape { .. }), "{e}");
    assert!(
        e.to_string().contains("scorer.fc2.weight") && e.to_string().contains("[16, 1]"),
        "{e}"
    );
}

#[test]
fn wrong_dtype_is_named() {
    let e = bad(|run| {
        edit_weights(run, |t| {
            let x = t.iter_mut().find(|x| x.0 == "actor.timestep").unwrap();
            x.1 = safetensors::Dtype::I32;
        })
    });
    assert!(matches!(e, ExportError::Dtype { .. }), "{e}");
    assert!(
        e.to_string().contains("actor.timestep") && e.to_string().contains("I32"),
        "{e}"
    );
}

#[test]
fn nan_and_inf_weights_are_named() {
    for v in [f32::NAN, f32::INFINITY] {
        let e = bad(|run| {
            edit_weights(run, |t| {
                let x = t
                    .iter_mut()
                    .find(|x| x.0 == "encoder.convs.1.bias")
                    .unwrap();
                x.3[4..8].copy_from_slice(&v.to_le_bytes());
            })
        });
        assert!(matches!(e, ExportError::NonFinite { index: 1, .. }), "{e}");
        assert!(e.to_string().contains("encoder.convs.1.bias"), "{e}");
    }
}

#[test]
fn spec_that_disagrees_with_the_weights_is_refused() {
    let e = bad(|run| {
        let spec = ModelSpec {
            scorer_hidden: 24,
            ..tiny_spec()
        };
        std::fs::write(run.join(SPEC_FILE), serde_json::to_string(&spec).unwrap()).unwrap();
    });
    assert!(matches!(e, ExportError::Shape { .. }), "{e}");
    assert!(
        e.to_string().contains("scorer.fc1.weight")
            && e.to_string().contains("spec implies [32, 24]"),
        "{e}"
    );
}

#[test]
fn specs_the_runtime_cannot_run_are_refused_by_name() {
    let write = |spec: ModelSpec| {
        move |run: &Path| {
            std::fs::write(run.join(SPEC_FILE), serde_json::to_string(&spec).unwrap()).unwrap()
        }
    };
    let e = bad(write(ModelSpec {
        weighting: dynamind_firmware_config::model::Weighting::RandomFrame,
        ..tiny_spec()
    }));
    assert!(matches!(e, ExportError::Spec { .. }), "{e}");
    assert!(e.to_string().contains("weighting"), "{e}");
    let e = bad(write(ModelSpec {
        proprio: dynamind_firmware_config::model::Proprio::Input,
        ..tiny_spec()
    }));
    assert!(matches!(e, ExportError::Spec { .. }), "{e}");
    assert!(
        e.to_string().contains(SPEC_FILE) && e.to_string().contains("proprio"),
        "{e}"
    );
}

#[test]
fn unreadable_spec_is_named_with_its_line() {
    let e = bad(|run| {
        std::fs::write(
            run.join(SPEC_FILE),
            "{\n  \"variant\": \"dynamind\",\n  \"oops\": 1\n}",
        )
        .unwrap()
    });
    assert!(matches!(e, ExportError::Spec { .. }), "{e}");
    assert!(
        e.to_string().contains(SPEC_FILE) && e.to_string().contains("line"),
        "{e}"
    );
}

#[test]
fn truncated_and_non_safetensors_files_are_named() {
    let e = bad(|run| {
        let bytes = std::fs::read(run.join(MODEL_FILE)).unwrap();
        std::fs::write(run.join(MODEL_FILE), &bytes[..bytes.len() / 2]).unwrap();
    });
    assert!(matches!(e, ExportError::Safetensors { .. }), "{e}");
    assert!(e.to_string().contains(MODEL_FILE), "{e}");
    let e =
        bad(|run| std::fs::write(run.join(MODEL_FILE), b"this is not a safetensors file").unwrap());
    assert!(matches!(e, ExportError::Safetensors { .. }), "{e}");
    let e = bad(|run| {
        let bytes = std::fs::read(run.join(GOLDEN_FILE)).unwrap();
        std::fs::write(run.join(GOLDEN_FILE), &bytes[..100]).unwrap();
    });
    assert!(e.to_string().contains(GOLDEN_FILE), "{e}");
}

#[test]
fn missing_golden_entries_are_named() {
    let e = bad(|run| {
        let bytes = std::fs::read(run.join(GOLDEN_FILE)).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
        let t: Vec<_> = st
            .tensors()
            .into_iter()
            .filter(|(n, _)| n != "ep1.act.mask")
            .map(|(n, v)| (n, v.dtype(), v.shape().to_vec(), v.data().to_vec()))
            .collect();
        write_safetensors(&run.join(GOLDEN_FILE), &t, meta.metadata().clone()).unwrap();
    });
    assert!(matches!(e, ExportError::Golden { .. }), "{e}");
    assert!(e.to_string().contains("ep1.act.mask"), "{e}");
}

#[test]
fn unwritable_output_is_named_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 2);
    // A regular file where the bundle's parent directory should be (root ignores permissions).
    let blocker = tmp.path().join("not-a-dir");
    std::fs::write(&blocker, b"x").unwrap();
    let out = blocker.join("bundle");
    let e = export(
        &run,
        &out,
        &ExportOptions {
            latency_runs: 0,
            ..opts(Precision::Fp32)
        },
    )
    .unwrap_err();
    assert!(matches!(e, ExportError::Io { .. }), "{e}");
    assert!(e.to_string().contains("not-a-dir"), "{e}");
    // A non-bundle directory is not replaced.
    let other = tmp.path().join("other");
    std::fs::create_dir(&other).unwrap();
    std::fs::write(other.join("keep.txt"), b"mine").unwrap();
    let e = export(
        &run,
        &other,
        &ExportOptions {
            latency_runs: 0,
            ..opts(Precision::Fp32)
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("not a bundle"), "{e}");
    assert_eq!(std::fs::read(other.join("keep.txt")).unwrap(), b"mine");
}

#[test]
fn re_export_replaces_an_older_bundle_in_place() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 4);
    let out = tmp.path().join("b");
    let o = ExportOptions {
        latency_runs: 0,
        ..opts(Precision::Fp32)
    };
    export(&run, &out, &o).unwrap();
    std::fs::write(out.join("stale.onnx"), b"old").unwrap();
    export(&run, &out, &o).unwrap();
    assert!(!out.join("stale.onnx").exists());
    Manifest::read(&out).unwrap();
}

#[test]
fn fixture_golden_frames_are_u8_images_of_the_spec_size() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = tiny_spec();
    let run = run_dir(tmp.path(), &spec, 6);
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    assert_eq!(g.episodes, 2);
    match &g.cases[&GraphRole::Frame][0].inputs[0] {
        Value::U8(v) => assert_eq!(v.len(), 3 * 32 * 32),
        Value::F32(_) => panic!("image must be u8"),
    }
    // Reason runs at t = 0 and whenever a window of C = 2 frames closes (12 ticks → 1 + 6).
    assert_eq!(g.cases[&GraphRole::Reason].len(), 2 * 7);
}

/// A minimal data set (CONTRACTS.md §1) holding only what calibration reads.
fn write_dataset(dir: &Path, h: usize, w: usize, t: usize) {
    write_dataset_with(dir, h, w, t, None)
}

/// [`write_dataset`] with the episode's `instruction` metadata.
fn write_dataset_with(dir: &Path, h: usize, w: usize, t: usize, instruction: Option<&str>) {
    write_episodes(dir, (h, w, t), 1, instruction, |_, i| (i * 37 % 251) as u8);
}

/// A data set of `episodes` episodes of `t` frames each; `pixel(frame, i)` gives byte `i` of a
/// frame (`frame` counts from 0 within its episode).
fn write_episodes(
    dir: &Path,
    (h, w, t): (usize, usize, usize),
    episodes: usize,
    instruction: Option<&str>,
    pixel: impl Fn(usize, usize) -> u8,
) {
    std::fs::create_dir_all(dir).unwrap();
    let file = |e: usize| format!("ep_{e:05}.safetensors");
    let list: Vec<_> = (0..episodes)
        .map(|e| serde_json::json!({ "file": file(e), "steps": t }))
        .collect();
    let index = serde_json::json!({
        "format": 1, "image_height": h, "image_width": w, "joints": 3, "action_dim": 4,
        "episodes": list
    });
    std::fs::write(dir.join("index.json"), index.to_string()).unwrap();
    let per = 3 * h * w;
    let frames: Vec<u8> = (0..t * per).map(|i| pixel(i / per, i)).collect();
    for e in 0..episodes {
        write_safetensors(
            &dir.join(file(e)),
            &[(
                "frames".into(),
                safetensors::Dtype::U8,
                vec![t, 3, h, w],
                frames.clone(),
            )],
            instruction.map(|i| [("instruction".to_string(), i.to_string())].into()),
        )
        .unwrap();
    }
}

/// Calibration on a data set of many episodes takes frames from all along each one: here every
/// episode starts on a flat grey frame (only the biases reach the convs) and moves on to a
/// textured scene, and the calibrated range must be the texture's. Sampling only each episode's
/// first frame (as the exporter once did beyond 64 episodes) calibrates the grey: the int8 graph
/// then saturates on the golden frames and fails its gate, as it does here on a grey-only set.
#[test]
fn int8_calibration_sees_frames_from_the_whole_of_each_episode() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 8);
    let export_on = |name: &str, pixel: &dyn Fn(usize, usize) -> u8| {
        let data = tmp.path().join(name);
        write_episodes(&data, (32, 32, 6), 80, None, pixel);
        let o = ExportOptions {
            calibration: Some(CalibrationSource::Dataset(data)),
            ..opts(Precision::Int8)
        };
        export(&run, &tmp.path().join(format!("b8-{name}")), &o)
    };
    export_on("moving", &|f, i| {
        if f == 0 { 128 } else { (i * 37 % 251) as u8 }
    })
    .unwrap();
    let e = export_on("grey", &|_, _| 128).unwrap_err();
    assert!(
        matches!(e, ExportError::Parity { graph, .. } if graph == "frame"),
        "{e}"
    );
}

#[test]
fn a_film_model_calibrates_with_each_episodes_instruction() {
    let tmp = tempfile::tempdir().unwrap();
    let spec = ModelSpec {
        encoder_film: true,
        ..tiny_spec()
    };
    let run = run_dir(tmp.path(), &spec, 8);
    let o = |dir: &Path| ExportOptions {
        calibration: Some(CalibrationSource::Dataset(dir.to_path_buf())),
        ..opts(Precision::Int8)
    };
    let plain = tmp.path().join("plain");
    write_dataset(&plain, 32, 32, 5);
    let e = export(&run, &tmp.path().join("b8x"), &o(&plain)).unwrap_err();
    assert!(matches!(e, ExportError::Calibration { .. }), "{e}");
    assert!(
        e.to_string().contains("ep_00000.safetensors") && e.to_string().contains("`instruction`"),
        "{e}"
    );
    let scale = |instruction: &str| {
        let data = tmp.path().join(instruction.replace(' ', "_"));
        write_dataset_with(&data, 32, 32, 5, Some(instruction));
        let r = export(&run, &tmp.path().join("b8"), &o(&data)).unwrap();
        quant(&r.manifest.graphs[0], "encoder.films.0.output")
            .unwrap()
            .scale[0]
    };
    // Same frames, another instruction: FiLM moves the activations, so the calibrated scale.
    let (a, b) = (scale("touch the red block"), scale("push the blue block"));
    assert!(a > 0.0 && b > 0.0 && a != b, "{a} vs {b}");
}

#[test]
fn int8_calibrates_on_a_data_set_and_refuses_one_of_the_wrong_image_size() {
    let tmp = tempfile::tempdir().unwrap();
    let run = run_dir(tmp.path(), &tiny_spec(), 8);
    let data = tmp.path().join("data");
    write_dataset(&data, 32, 32, 5);
    let o = ExportOptions {
        calibration: Some(CalibrationSource::Dataset(data)),
        ..opts(Precision::Int8)
    };
    let r = export(&run, &tmp.path().join("b8"), &o).unwrap();
    let conv_out = quant(&r.manifest.graphs[0], "encoder.convs.0.output").unwrap();
    assert!(conv_out.scale[0] > 0.0 && conv_out.scale[0].is_finite());
    let wrong = tmp.path().join("wrong");
    write_dataset(&wrong, 64, 64, 2);
    let o = ExportOptions {
        calibration: Some(CalibrationSource::Dataset(wrong)),
        ..opts(Precision::Int8)
    };
    let e = export(&run, &tmp.path().join("b8x"), &o).unwrap_err();
    assert!(matches!(e, ExportError::Calibration { .. }), "{e}");
    assert!(
        e.to_string().contains("ep_00000.safetensors") && e.to_string().contains("[T, 3, 32, 32]"),
        "{e}"
    );
    let e = export(
        &run,
        &tmp.path().join("b8y"),
        &ExportOptions {
            calibration: Some(CalibrationSource::Dataset(tmp.path().join("absent"))),
            ..opts(Precision::Int8)
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("absent/index.json"), "{e}");
}
