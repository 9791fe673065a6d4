//! Hot-path benches outside the model: the engine's ring buffers, the camera frame ring, CAN
//! frame encode/decode with the device protocol, and the sim's render + step.
//!
//! `cargo bench -p dynamind-benches --bench hotpath -- --warm-up-time 1 --measurement-time 3`

use criterion::{Criterion, criterion_group, criterion_main};
use dynamind_firmware_config::protocol::{JointCommandRepr, MAX_PAYLOAD, Message};
use dynamind_runtime::engine::Ring;
use dynamind_runtime::frames::FrameRing;
use dynamind_sim::camera::Camera;
use dynamind_sim::env::Env;
use dynamind_sim::expert::Expert;
use dynamind_sim::rng::Rng;
use dynamind_sim::tasks::{Task, TaskFamily};
use std::hint::black_box;

/// Demo sizes: D = 128, L = 8, K = 16, A = 4, 64×64 images.
const D: usize = 128;
const L: usize = 8;
const K: usize = 16;

fn rings(c: &mut Criterion) {
    let mut g = c.benchmark_group("ring");
    let mut frames = Ring::new(L, D);
    for _ in 0..L {
        frames.push().fill(0.5);
    }
    let mut out = vec![0.0f32; L * D];
    let mut mask = vec![0.0f32; L];
    g.bench_function("push_row_d128", |b| {
        b.iter(|| black_box(frames.push()).fill(1.0))
    });
    g.bench_function("copy_left_aligned_l8_d128", |b| {
        b.iter(|| frames.copy_left_aligned(black_box(&mut out), Some(&mut mask)))
    });
    let mut dynamics = Ring::new(K, D);
    for _ in 0..K {
        dynamics.push().fill(0.25);
    }
    let mut out = vec![0.0f32; K * D];
    g.bench_function("copy_left_aligned_k16_d128", |b| {
        b.iter(|| dynamics.copy_left_aligned(black_box(&mut out), None))
    });
    let mut ring = FrameRing::new(3 * 64 * 64);
    let (mut writer, mut reader) = ring.split();
    let mut stamp = 0u64;
    g.bench_function("frame_ring_write_then_latest_64x64", |b| {
        b.iter(|| {
            stamp += 1;
            writer
                .write::<()>(stamp, |buf| {
                    buf[0] = stamp as u8;
                    Ok(())
                })
                .expect("write");
            black_box(reader.latest().map(|f| f.stamp_us))
        })
    });
    g.finish();
}

fn can(c: &mut Criterion) {
    let cfg = dynamind_sim::default_config();
    let mut g = c.benchmark_group("can");
    let msg = Message::JointCommand {
        joint: 1,
        repr: JointCommandRepr {
            position_lsb: -12345,
            max_velocity_mrad_s: 800,
            sequence: 7,
            enable: true,
        },
    };
    let mut buf = [0u8; MAX_PAYLOAD];
    g.bench_function("encode_joint_command", |b| {
        b.iter(|| black_box(black_box(&msg).encode(&cfg, &mut buf)))
    });
    let (id, len) = msg.encode(&cfg, &mut buf).expect("encodes");
    let ext = cfg.extended_ids();
    g.bench_function("decode_joint_command", |b| {
        b.iter(|| black_box(Message::decode(&cfg, black_box(id), ext, &buf[..len])))
    });
    g.finish();
}

fn sim(c: &mut Criterion) {
    let cfg = dynamind_sim::default_config();
    let camera = Camera::new(64, 64);
    let task = Task::sample(TaskFamily::ALL[0], &mut Rng::new(3));
    let mut g = c.benchmark_group("sim");
    let mut env = Env::new(&cfg, &task, 3, camera);
    let mut expert = Expert::new(&task, 3);
    let mut img = vec![0u8; camera.frame_len()];
    let mut action = vec![0.0f32; dynamind_sim::action_dim(&cfg)];
    g.bench_function("render_64x64_and_step", |b| {
        b.iter(|| {
            if env.done() || env.steps() >= env.max_steps() {
                env = Env::new(&cfg, &task, 3, camera);
                expert = Expert::new(&task, 3);
            }
            env.observe(&mut img);
            expert.act_into(env.world(), &mut action);
            black_box(env.step(&action).is_ok())
        })
    });
    g.finish();
}

criterion_group!(benches, rings, can, sim);
criterion_main!(benches);
