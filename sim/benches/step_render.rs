//! Rendering + stepping throughput at 64×64 on one core: one iteration is one control tick of a
//! recorded-style episode (expert action, world step, camera render). The target is
//! ≥ 2,000 frames/s, i.e. ≤ 500 µs per iteration.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use dynamind_sim::camera::Camera;
use dynamind_sim::expert::Expert;
use dynamind_sim::tasks::Task;
use dynamind_sim::world::World;
use std::hint::black_box;

fn bench(c: &mut Criterion) {
    let cfg = dynamind_sim::default_config();
    let task = Task::from_id("pick_place_bin/red+push/blue/left").unwrap();
    let fresh = World::new(&cfg, &task, 1);
    let mut g = c.benchmark_group("sim");
    g.throughput(Throughput::Elements(1));
    for (h, w) in [(64, 64), (128, 128)] {
        let cam = Camera::new(h, w);
        let mut frame = vec![0u8; cam.frame_len()];
        let mut world = fresh.clone();
        let mut expert = Expert::new(&task, 1);
        let mut action = vec![0.0f32; 4];
        g.bench_function(format!("step_render_{h}x{w}"), |b| {
            b.iter(|| {
                if world.success() {
                    world = fresh.clone();
                    expert = Expert::new(&task, 1);
                }
                expert.act_into(&world, &mut action);
                world.set_joint_targets(&action[..3]);
                world.set_gripper_closed(dynamind_sim::gripper_closes(action[3]));
                world.step(0.05);
                cam.render(&world, &mut frame);
                black_box(&frame);
            })
        });
        g.bench_function(format!("render_{h}x{w}"), |b| {
            b.iter(|| {
                cam.render(black_box(&world), &mut frame);
                black_box(&frame);
            })
        });
    }
    g.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
