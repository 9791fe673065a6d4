//! Training and inference cost of the default spec: one optimiser step on B × T frames and one
//! step-by-step inference tick (frame + reason + act) for one episode.

use criterion::{Criterion, criterion_group, criterion_main};
use dynamind_trainer::data::{embed_instruction, synthetic_episodes};
use dynamind_trainer::infer::Stepper;
use dynamind_trainer::model::{DynaMind, default_spec};
use dynamind_trainer::train::{TrainConfig, Trainer};

fn bench(c: &mut Criterion) {
    let spec = default_spec();
    let eps = synthetic_episodes(&spec, 8, 40, 1);
    let mut cfg = TrainConfig::new(spec.clone(), 1_000_000, 0);
    cfg.batch = 8;
    cfg.segment_frames = 32;
    let mut tr = Trainer::new(cfg, &eps);
    let mut g = c.benchmark_group("default_spec");
    g.sample_size(10);
    g.bench_function("train_step_b8_t32_256_frames", |b| b.iter(|| tr.step(&eps)));
    let dev = burn::tensor::Device::flex();
    let model = DynaMind::new(&spec, &dev, 0);
    let q = embed_instruction(&eps[0].instruction, 128);
    let px = 3 * 64 * 64;
    let starts = [eps[0].start_joints().to_vec()];
    let mut st = Stepper::new(&model, &spec, std::slice::from_ref(&q), &starts, &dev, 0);
    let mut t = 0;
    g.bench_function("inference_tick_batch1", |b| {
        b.iter(|| {
            t = (t + 1) % 40;
            st.step(
                &eps[0].frames[t * px..(t + 1) * px],
                &eps[0].joints[t * 3..(t + 1) * 3],
            )
        })
    });
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
