//! Model benches: each graph (frame, reason, act) in fp32 and int8 through tract exactly as the
//! engine loads it (fixed input facts, `into_optimized`, one reused `SimpleState`), and the
//! engine tick with and without a fusion window closing.
//!
//! `cargo bench -p dynamind-benches --bench model -- --warm-up-time 1 --measurement-time 3`

use criterion::{Criterion, criterion_group, criterion_main};
use dynamind_benches::{Bundles, demo_bundles};
use dynamind_firmware_config::model::{DType, GraphRole, Manifest};
use dynamind_runtime::bench::record_frames;
use dynamind_runtime::engine::Engine;
use std::hint::black_box;
use std::path::Path;
use std::sync::OnceLock;
use std::time::{Duration, Instant};
use tract_onnx::prelude::*;

/// One export for every bench in this binary (the parity gates make it take a few seconds).
fn bundles() -> &'static Bundles {
    static B: OnceLock<(tempfile::TempDir, Bundles)> = OnceLock::new();
    &B.get_or_init(|| {
        let dir = tempfile::tempdir().expect("temp dir");
        let b = demo_bundles(dir.path()).expect("exporting the demo bundles");
        (dir, b)
    })
    .1
}

/// A graph loaded as the engine loads it, with inputs that look like a steady-state tick.
fn load_graph(bundle: &Path, role: GraphRole) -> (TypedSimpleState, TVec<TValue>) {
    let manifest = Manifest::read(bundle).expect("manifest");
    let entry = manifest.graph(role).expect("graph in manifest");
    let mut model = tract_onnx::onnx()
        .model_for_path(bundle.join(&entry.file))
        .expect("onnx");
    let spec = &manifest.spec;
    let frames = record_frames(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
        1,
        1,
    )
    .frames;
    let mut inputs = TVec::new();
    for (i, info) in entry.inputs.iter().enumerate() {
        let shape = info.shape.clone();
        let t = match info.dtype {
            DType::U8 => Tensor::from_shape(&shape, &frames[0]).expect("image"),
            DType::I8 => Tensor::zero::<i8>(&shape).expect("i8"),
            // Masks all valid, features a smooth non-zero pattern (zeros would flatter nothing,
            // but a full context is the steady state).
            DType::F32 => {
                let n: usize = shape.iter().product();
                let v: Vec<f32> = if info.name.contains("mask") {
                    vec![1.0; n]
                } else {
                    (0..n).map(|k| ((k % 97) as f32 / 97.0) - 0.5).collect()
                };
                Tensor::from_shape(&shape, &v).expect("f32")
            }
        };
        let dt = t.datum_type();
        model = model
            .with_input_fact(i, InferenceFact::dt_shape(dt, shape.iter().copied()))
            .expect("fact");
        inputs.push(t.into_tvalue());
    }
    let plan = model
        .into_optimized()
        .expect("optimise")
        .into_runnable()
        .expect("plan");
    (TypedSimpleState::new(&plan).expect("state"), inputs)
}

fn graphs(c: &mut Criterion) {
    let b = bundles();
    let mut g = c.benchmark_group("graph");
    for (prec, dir) in [("fp32", &b.fp32), ("int8", &b.int8)] {
        for (name, role) in [
            ("frame", GraphRole::Frame),
            ("reason", GraphRole::Reason),
            ("act", GraphRole::Act),
        ] {
            let (mut state, inputs) = load_graph(dir, role);
            g.bench_function(format!("{name}/{prec}"), |bch| {
                bch.iter(|| black_box(state.run(inputs.clone()).expect("run")))
            });
        }
    }
    g.finish();
}

/// Times only the ticks whose `window_closed` equals `closed` (the others run untimed).
fn ticks_where(engine: &mut Engine, frames: &[Vec<u8>], closed: bool, iters: u64) -> Duration {
    let mut total = Duration::ZERO;
    let mut done = 0;
    let mut t = 0usize;
    while done < iters {
        let t0 = Instant::now();
        black_box(engine.step(&frames[t % frames.len()]).expect("step"));
        let dt = t0.elapsed();
        t += 1;
        if engine.info().window_closed == closed {
            total += dt;
            done += 1;
        }
    }
    total
}

fn engine_tick(c: &mut Criterion) {
    let b = bundles();
    let mut g = c.benchmark_group("tick");
    for (prec, dir) in [("fp32", &b.fp32), ("int8", &b.int8)] {
        let mut engine = Engine::load(dir).expect("engine");
        let spec = engine.spec().clone();
        let rec = record_frames(
            usize::from(spec.image_height),
            usize::from(spec.image_width),
            64,
            7,
        );
        let frames = rec.frames;
        engine.reset(&rec.instruction).expect("reset");
        engine
            .step_from(&frames[0], &rec.start_joints)
            .expect("first tick");
        // Past the point where every ring is full.
        for f in frames
            .iter()
            .cycle()
            .skip(1)
            .take(usize::from(spec.window) * usize::from(spec.max_windows) + 8)
        {
            engine.step(f).expect("warm-up");
        }
        g.bench_function(format!("window_closes/{prec}"), |bch| {
            bch.iter_custom(|iters| ticks_where(&mut engine, &frames, true, iters))
        });
        g.bench_function(format!("no_window/{prec}"), |bch| {
            bch.iter_custom(|iters| ticks_where(&mut engine, &frames, false, iters))
        });
    }
    g.finish();
}

criterion_group!(benches, graphs, engine_tick);
criterion_main!(benches);
