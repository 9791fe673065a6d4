//! Trained models from the real trainer: the committed tiny run (`tests/data/tiny-trained`,
//! always) and the demo run (`runs/demo`, once the trainer commits it). Both precisions through
//! their gates, each bundle graph re-run in tract against the trainer's golden, and the plain-Rust
//! reference against that golden (two independent implementations of CONTRACTS.md §2 agreeing).

use dynamind_exporter::golden::{self, Value};
use dynamind_exporter::reference::Reference;
use dynamind_exporter::weights::{GOLDEN_FILE, load_spec, load_weights};
use dynamind_exporter::{CalibrationSource, ExportOptions, check, export};
use dynamind_firmware_config::model::{GraphRole, Manifest, Precision};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

fn demo_run() -> Option<PathBuf> {
    let run = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../runs/demo");
    if run.join(GOLDEN_FILE).is_file() {
        Some(run)
    } else {
        eprintln!("SKIPPED: {} has no golden.safetensors yet", run.display());
        None
    }
}

fn f32s(v: &Value) -> &[f32] {
    match v {
        Value::F32(v) => v,
        Value::U8(_) => panic!("expected f32"),
    }
}

fn max_err(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

fn reference_matches_golden(run: &Path, take: usize) {
    let spec = load_spec(run).unwrap();
    let w = load_weights(run, &spec).unwrap();
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    let r = Reference::new(&spec, &w);
    for case in g.cases[&GraphRole::Frame].iter().take(take) {
        let Value::U8(img) = &case.inputs[0] else {
            panic!("image must be u8")
        };
        let q = case.inputs.get(1).map_or(&[][..], f32s);
        let (e, s) = r.frame(img, q);
        assert!(
            max_err(&e, &case.outputs[0]) <= 1e-4,
            "embedding {}",
            max_err(&e, &case.outputs[0])
        );
        assert!((s - case.outputs[1][0]).abs() <= 1e-4);
    }
    if let Some(cases) = g.cases.get(&GraphRole::Reason) {
        for case in cases.iter().take(take) {
            let y = r.reason(
                f32s(&case.inputs[0]),
                f32s(&case.inputs[1]),
                f32s(&case.inputs[2]),
            );
            assert!(
                max_err(&y, &case.outputs[0]) <= 1e-4,
                "next_dynamics {}",
                max_err(&y, &case.outputs[0])
            );
        }
    }
    for case in g.cases[&GraphRole::Act].iter().take(take) {
        let i = &case.inputs;
        let y = r.act(f32s(&i[0]), f32s(&i[1]), f32s(&i[2]), f32s(&i[3]));
        assert!(
            max_err(&y, &case.outputs[0]) <= 1e-4,
            "action {}",
            max_err(&y, &case.outputs[0])
        );
    }
}

/// Re-load each written graph from disk and run every golden case; returns the worst error.
fn bundle_error(run: &Path, bundle: &Path) -> f32 {
    let m = Manifest::read(bundle).unwrap();
    let g = golden::load(&run.join(GOLDEN_FILE), &m.spec).unwrap();
    let mut worst = 0f32;
    for entry in &m.graphs {
        let plan = check::load(
            entry.role,
            &std::fs::read(bundle.join(&entry.file)).unwrap(),
        )
        .unwrap();
        for case in &g.cases[&entry.role] {
            let got = check::run(&plan, &m.spec, entry.role, case).unwrap();
            for (a, b) in got.iter().zip(&case.outputs) {
                worst = worst.max(max_err(a, b));
            }
        }
    }
    worst
}

fn exports_both_ways(run: &Path, calibration: CalibrationSource, min_ratio: f64) {
    let tmp = tempfile::tempdir().unwrap();
    let o = |precision| ExportOptions {
        precision,
        calibration: Some(calibration.clone()),
        latency_runs: 0,
        ..ExportOptions::default()
    };
    let b32 = tmp.path().join("b32");
    let fp32 = export(run, &b32, &o(Precision::Fp32)).unwrap();
    let e32 = bundle_error(run, &b32);
    assert!(e32 <= 1e-4, "fp32 bundle max abs err {e32}");
    let b8 = tmp.path().join("b8");
    let int8 = export(run, &b8, &o(Precision::Int8)).unwrap();
    let e8 = bundle_error(run, &b8);
    assert!(
        e8 <= ExportOptions::default().int8_max_abs_error,
        "int8 bundle max abs err {e8}"
    );
    assert!(
        e8 > e32,
        "int8 should differ from fp32 (is it really quantised?)"
    );
    let ratio = fp32.total_bytes() as f64 / int8.total_bytes() as f64;
    assert!(ratio >= min_ratio, "int8 only {ratio:.2}x smaller");
    let act = int8
        .graphs
        .iter()
        .find(|g| g.role == GraphRole::Act)
        .unwrap();
    assert!(act.parity.gripper_agreement.unwrap() >= 0.9);
    eprintln!("fp32:\n{}int8:\n{}", fp32.table(), int8.table());
}

#[test]
fn reference_reproduces_the_trainers_tiny_golden() {
    reference_matches_golden(&data("tiny-trained"), usize::MAX);
}

#[test]
fn tiny_trained_model_exports_fp32_and_int8_through_their_gates() {
    // The tiny spec keeps proportionally more f32 (LayerNorms, biases, tables): 2.7x, not 3x.
    exports_both_ways(
        &data("tiny-trained"),
        CalibrationSource::Dataset(data("tiny-data")),
        2.5,
    );
}

#[test]
fn reference_reproduces_the_trainers_spatial_softmax_golden() {
    reference_matches_golden(&data("tiny-trained-keypoints"), usize::MAX);
}

#[test]
fn tiny_spatial_softmax_model_exports_fp32_and_int8_through_their_gates() {
    // The keypoint head's encoder fc is 48×32 instead of 1024×32: the f32 remainder weighs more.
    exports_both_ways(
        &data("tiny-trained-keypoints"),
        CalibrationSource::Dataset(data("tiny-data")),
        1.9,
    );
}

#[test]
fn reference_reproduces_the_trainers_film_golden() {
    let run = data("tiny-trained-film");
    reference_matches_golden(&run, usize::MAX);
    // The parity means something only if the trained FiLM moves the embedding: another
    // instruction on the same frame must give another embedding than the golden's.
    let spec = load_spec(&run).unwrap();
    assert!(spec.encoder_film);
    let w = load_weights(&run, &spec).unwrap();
    let g = golden::load(&run.join(GOLDEN_FILE), &spec).unwrap();
    let case = &g.cases[&GraphRole::Frame][0];
    let Value::U8(img) = &case.inputs[0] else {
        panic!("image must be u8")
    };
    let mut other = vec![0f32; usize::from(spec.embed_dim)];
    dynamind_firmware_config::instruction::encode("push the yellow block to the left", &mut other);
    assert_ne!(f32s(&case.inputs[1]), &other[..]);
    let (e, _) = Reference::new(&spec, &w).frame(img, &other);
    let moved = max_err(&e, &case.outputs[0]);
    assert!(moved > 1e-3, "FiLM moved the embedding by only {moved}");
}

#[test]
fn tiny_film_model_exports_fp32_and_int8_through_their_gates() {
    // 2.04× measured (2.17× before the keypoint head's fc went f32, `Forms::INT8`): at D = 32
    // the f32 biases, LayerNorms, scales and that fc are a larger share than in the demo-sized
    // model (3.29×, held to 3 below); FiLM's γ/β are stored in u8 like the other weights.
    exports_both_ways(
        &data("tiny-trained-film"),
        CalibrationSource::Dataset(data("tiny-data")),
        2.0,
    );
}

#[test]
fn reference_reproduces_the_trainers_demo_golden() {
    let Some(run) = demo_run() else { return };
    reference_matches_golden(&run, 4);
}

#[test]
fn trained_demo_exports_fp32_and_int8_through_their_gates() {
    let Some(run) = demo_run() else { return };
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../data");
    let cal = if data.join("index.json").is_file() {
        CalibrationSource::Dataset(data)
    } else {
        CalibrationSource::GoldenFrames
    };
    exports_both_ways(&run, cal, 3.0);
}
