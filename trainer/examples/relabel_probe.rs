//! Where does the expert's label disagree with a policy that is pushing? Record `EPISODES`
//! relabelled push rollouts of `RUN` (as `dynamind-train dagger --relabel --seed SEED` lays them
//! out) and, on every tick where the policy's gripper is shut on nothing behind a block that moved
//! since the tick before (it is pushing), report the label's gripper and the tip's offset from the
//! contact point along and across the block → goal line (the expert's push keeps to 2.5 cm across
//! and at most 8 cm behind).
//!
//! `cargo run --release -p dynamind-trainer --example relabel_probe -- RUN EPISODES SEED`

use burn::tensor::Device;
use dynamind_sim::dataset::{Relabel, Split, episode_plan, record_relabelled_episode};
use dynamind_sim::expert::{on_push_line, push_offset};
use dynamind_sim::tasks::{SubtaskKind, TaskFamily};
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::eval::camera_for;
use dynamind_trainer::files::load_run;
use dynamind_trainer::infer::Stepper;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() == 3, "usage: RUN EPISODES SEED");
    let run = PathBuf::from(&args[0]);
    let n: usize = args[1].parse()?;
    let seed: u64 = args[2].parse()?;
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let cfg = dynamind_sim::default_config();
    let camera = camera_for(&spec);
    let (mut pushing, mut agree) = (0usize, 0usize);
    let mut off: Vec<(f32, f32)> = Vec::new();
    for i in 0..n {
        let (task, phrasing, ep_seed) = episode_plan(&[TaskFamily::Push], i, seed, Split::Train);
        let SubtaskKind::Push(z) = task.subtasks[0].kind else {
            unreachable!("a push task")
        };
        let q = [embed_instruction(
            &task.instruction(phrasing),
            usize::from(spec.embed_dim),
        )];
        let mut st: Option<Stepper> = None;
        let mut last_block: Option<[f32; 2]> = None;
        let mut ticks = Vec::new();
        let ep = record_relabelled_episode(
            &cfg,
            &task,
            phrasing,
            ep_seed,
            camera,
            Relabel::new(0.0),
            &mut |w, img, out| {
                let s = st.get_or_insert_with(|| {
                    Stepper::new(
                        &model,
                        &spec,
                        &q,
                        &[w.joint_positions().to_vec()],
                        &dev,
                        ep_seed,
                    )
                });
                out.copy_from_slice(&s.step(img, w.joint_positions())[0].command);
                let bi = w.target_block(0).unwrap_or(0);
                let block = w.blocks()[bi].pos;
                let moved = last_block.is_some_and(|b| {
                    ((b[0] - block[0]).powi(2) + (b[1] - block[1]).powi(2)).sqrt() > 1e-4
                });
                last_block = Some(block);
                let (along, lat) = push_offset(block, w.zone(z).center, w.end_effector());
                ticks.push((w.gripper_shut() && moved, along, lat));
            },
        );
        let labels = ep.expert_actions.expect("relabelled");
        for (t, &(push, along, lat)) in ticks.iter().enumerate() {
            if push && ep.actions[t * 4 + 3] == 1.0 {
                pushing += 1;
                if labels[t * 4 + 3] == 1.0 {
                    agree += 1;
                } else {
                    off.push((along, lat.abs()));
                }
            }
        }
    }
    println!("pushing ticks {pushing}, labelled close {agree}");
    let mut lats: Vec<f32> = off.iter().map(|o| o.1).collect();
    let mut alongs: Vec<f32> = off.iter().map(|o| o.0).collect();
    lats.sort_by(f32::total_cmp);
    alongs.sort_by(f32::total_cmp);
    let q = |v: &[f32], p: f32| v.get(((v.len() as f32 - 1.0) * p) as usize).copied();
    println!(
        "labelled open: |across| quartiles {:?} {:?} {:?}, along quartiles {:?} {:?} {:?}",
        q(&lats, 0.25),
        q(&lats, 0.5),
        q(&lats, 0.75),
        q(&alongs, 0.25),
        q(&alongs, 0.5),
        q(&alongs, 0.75)
    );
    let inside = off.iter().filter(|o| on_push_line(o.0, o.1)).count();
    println!("labelled open inside the expert's corridor: {inside}");
    Ok(())
}
