//! tract latency of each bundle graph, fp32 vs int8, on a random-weight demo-sized model
//! (`cargo bench -p dynamind-exporter --bench graphs`). Random weights time the same as trained
//! ones: tract's kernels do not depend on the values.

use criterion::{Criterion, criterion_group, criterion_main};
use dynamind_exporter::fixture::{demo_spec, random_run};
use dynamind_exporter::{CalibrationSource, ExportOptions, check, export, golden};
use dynamind_firmware_config::model::{Manifest, Precision};
use tract_onnx::prelude::*;

fn graphs(c: &mut Criterion) {
    let tmp = tempfile::tempdir().expect("temp dir");
    let run = tmp.path().join("run");
    let spec = demo_spec();
    random_run(&run, &spec, 1).expect("fixture run");
    let g = golden::load(&run.join("golden.safetensors"), &spec).expect("golden");
    for precision in [Precision::Fp32, Precision::Int8] {
        let out = tmp.path().join(format!("{precision:?}"));
        let opts = ExportOptions {
            precision,
            calibration: Some(CalibrationSource::GoldenFrames),
            latency_runs: 0,
            ..ExportOptions::default()
        };
        export(&run, &out, &opts).expect("export");
        let m = Manifest::read(&out).expect("manifest");
        for entry in &m.graphs {
            let bytes = std::fs::read(out.join(&entry.file)).expect("graph file");
            let plan = check::load(entry.role, &bytes).expect("tract load");
            let inputs =
                check::inputs(&spec, entry.role, &g.cases[&entry.role][0]).expect("inputs");
            let mut state = TypedSimpleState::new(&plan).expect("state");
            let name = format!("{}/{precision:?}", check::role_name(entry.role));
            c.bench_function(&name, |b| {
                b.iter(|| state.run(inputs.clone()).expect("run"))
            });
        }
    }
}

criterion_group!(benches, graphs);
criterion_main!(benches);
