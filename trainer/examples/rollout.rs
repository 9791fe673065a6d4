//! Diagnose closed-loop behaviour: roll a trained run out on a few eval worlds of one family and
//! print, per tick, the policy's joint commands and gripper logit, the measured joints, and the
//! end-effector distance to the target block.
//!
//! With `EVERY = 0` nothing is printed per tick; instead, a shadow expert resumed from the
//! policy's last command says each tick what the demonstrator would command from there, and the
//! summary gives, per tick range and for succeeded / failed episodes, the mean length of the
//! policy's and the expert's joint step, their cosine, and the share of ticks the policy all but
//! stands still (step < 0.005 rad) where the expert would move. The last line counts how far
//! the episodes got: within `REACH_RADIUS_M` of the first subtask's block, carrying it, success;
//! for pick-and-place, where the block was first let go relative to its destination region
//! (inside, outside by how far and in which direction, or never) and at which tick, against the
//! expert's own demonstration of the same world; and for pick-and-place, per succeeded / failed
//! episodes, how far the block was at the policy's first close and whether that close grasped it.
//!
//! `cargo run --release -p dynamind-trainer --example rollout -- RUN FAMILY [EPISODES] [EVERY]`

use burn::tensor::Device;
use dynamind_firmware_config::model::gripper_closes;
use dynamind_sim::camera::Camera;
use dynamind_sim::env::Env;
use dynamind_sim::expert::Expert;
use dynamind_sim::rng::derive_seed;
use dynamind_sim::tasks::{SubtaskKind, Task, TaskFamily, Zone};
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::eval::{EvalEpisode, camera_for, eval_episode};
use dynamind_trainer::files::load_run;
use dynamind_trainer::infer::Stepper;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let run = PathBuf::from(&args[0]);
    let fam: TaskFamily = args[1].parse()?;
    let n: usize = args.get(2).map_or(Ok(2), |s| s.parse())?;
    let every: usize = args.get(3).map_or(Ok(5), |s| s.parse())?;
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let cfg = dynamind_sim::default_config();
    let px = 3 * 64 * 64;
    // [succeeded?][tick range] → (ticks, |policy step|, |expert step|, cosine, stalls)
    const RANGES: [usize; 5] = [0, 5, 10, 20, 40];
    let mut acc = [[(0usize, 0f64, 0f64, 0f64, 0usize, 0usize); RANGES.len()]; 2];
    // Episodes that came within reach of the first subtask's block, carried it, succeeded.
    let (mut got_near, mut got_carried, mut got_success) = (0usize, 0usize, 0usize);
    // Of the carried episodes: first let go inside / outside the destination, never let go; the
    // outside ones' mean miss (m past the region's edge) and mean offset from its centre.
    let (mut inside, mut outside, mut held) = (0usize, 0usize, 0usize);
    let (mut miss_sum, mut off_sum) = (0f32, [0f32; 2]);
    let (mut release_ticks, mut expert_release_ticks) = (Vec::new(), Vec::new());
    // Of the never-let-go ones: where the end effector is when the episode ends (over the
    // destination, over another region, elsewhere), its mean distance past the destination's
    // edge, and the mean gripper output over the last ticks (> 0 closes).
    let mut held_over = [0usize; 3];
    let (mut held_miss_sum, mut held_grip_sum) = (0f32, 0f32);
    // Pick-and-place, [failed, succeeded]: per episode whose gripper output ever closed before
    // the first subtask was done, the end effector's distance to the block at that first close
    // and whether the block was carried within `FIRST_CLOSE_TICKS` of it.
    const FIRST_CLOSE_TICKS: usize = 3;
    let mut first_closes: [Vec<(f32, bool)>; 2] = [Vec::new(), Vec::new()];
    for i in 0..n {
        // `eval --seed 1000`'s worlds, training phrasings.
        let EvalEpisode {
            seed: s,
            task,
            instruction,
            mut env,
        } = eval_episode(&cfg, fam, i, 1000, false, camera_for(&spec));
        let q = embed_instruction(&instruction, usize::from(spec.embed_dim));
        let start = env.world().joint_positions().to_vec();
        let mut st = Stepper::new(
            &model,
            &spec,
            std::slice::from_ref(&q),
            std::slice::from_ref(&start),
            &dev,
            0,
        );
        let mut shadow = Expert::new(&task, derive_seed(s, 3));
        let mut last = start.clone();
        let mut ticks = Vec::new();
        let mut img = vec![0u8; px];
        let mut e0: Vec<f32> = Vec::new();
        // Closest approach to the target block and to any other block: tells "went to the wrong
        // block" (instruction grounding) from "went to no block" (localisation, control).
        let (mut min_target, mut min_other) = (f32::MAX, f32::MAX);
        let (mut near, mut carried) = (false, false);
        let mut released: Option<(usize, [f32; 2])> = None;
        let mut grips: Vec<f32> = Vec::new();
        let mut first_close: Option<(usize, f32)> = None;
        let mut grasped_by_first_close = false;
        let destination = |w: &dynamind_sim::world::World| match task.subtasks[0].kind {
            SubtaskKind::PickPlaceBin => Some(w.bin()),
            SubtaskKind::PickPlaceZone(z) => Some(w.zone(z)),
            _ => None,
        };
        println!("== episode {i}: {instruction}");
        while !env.done() {
            env.observe(&mut img);
            let rec = st.step(&img, env.world().joint_positions()).remove(0);
            if e0.is_empty() {
                e0 = rec.embedding.clone();
            }
            grips.push(rec.action[3]);
            let dot = |u: &[f32], v: &[f32]| u.iter().zip(v).map(|(x, y)| x * y).sum::<f32>();
            let nrm = |v: &[f32]| dot(v, v).sqrt();
            let cos0 = dot(&e0, &rec.embedding) / (nrm(&e0) * nrm(&rec.embedding));
            let w = env.world();
            let bi = w.target_block(w.subtasks_done()).unwrap_or(0);
            let b = w.blocks()[bi].pos;
            let ee = w.end_effector();
            let dist = ((ee[0] - b[0]).powi(2) + (ee[1] - b[1]).powi(2)).sqrt();
            min_target = min_target.min(dist);
            if w.subtasks_done() == 0 {
                near |= dist < dynamind_sim::world::REACH_RADIUS_M;
                carried |= w.carried() == Some(bi);
                if first_close.is_none() && !carried && gripper_closes(rec.action[3]) {
                    first_close = Some((env.steps(), dist));
                }
                if let Some((t0, _)) = first_close {
                    grasped_by_first_close |=
                        w.carried() == Some(bi) && env.steps() <= t0 + FIRST_CLOSE_TICKS;
                }
            }
            note_release(w, carried, &mut released, env.steps());
            for (j, o) in w.blocks().iter().enumerate() {
                if j != bi {
                    let d = ((ee[0] - o.pos[0]).powi(2) + (ee[1] - o.pos[1]).powi(2)).sqrt();
                    min_other = min_other.min(d);
                }
            }
            shadow.resume_from(&last);
            let expert = shadow.act(w);
            let j = last.len();
            let ps: Vec<f32> = (0..j).map(|k| rec.command[k] - last[k]).collect();
            let es: Vec<f32> = (0..j).map(|k| expert[k] - last[k]).collect();
            let (pn, en) = (nrm(&ps), nrm(&es));
            let cos = dot(&ps, &es) / (pn * en).max(1e-9);
            ticks.push((env.steps(), pn, en, cos));
            last.copy_from_slice(&rec.command[..j]);
            if every > 0 && env.steps().is_multiple_of(every) {
                println!(
                    "t {:3} act [{}] grip {:+.2} q [{}] ee-block {:.3} m carried {:?} w {:.2} cos(e_t,e_0) {:.3}",
                    env.steps(),
                    rec.command[..3]
                        .iter()
                        .map(|v| format!("{v:+.3}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    rec.action[3],
                    w.joint_positions()
                        .iter()
                        .map(|v| format!("{v:+.3}"))
                        .collect::<Vec<_>>()
                        .join(" "),
                    dist,
                    w.carried(),
                    rec.score,
                    cos0,
                );
            }
            env.step(&rec.command)?;
        }
        // The tick that let go may be the one that ended the episode (success).
        note_release(env.world(), carried, &mut released, env.steps());
        let ok = usize::from(env.success());
        got_near += usize::from(near);
        got_carried += usize::from(carried);
        got_success += ok;
        let dest = destination(env.world());
        if let (Some((_, d)), Some(_)) = (first_close, dest) {
            first_closes[ok].push((d, grasped_by_first_close));
        }
        if let (true, Some(region)) = (carried, dest) {
            match released {
                None => {
                    held += 1;
                    let w = env.world();
                    let ee = w.end_effector();
                    let p = [ee[0], ee[1]];
                    let mut others = Zone::ALL
                        .iter()
                        .map(|&z| w.zone(z))
                        .chain([w.bin()])
                        .filter(|r| *r != region);
                    let over = if region.contains(p) {
                        0
                    } else if others.any(|r| r.contains(p)) {
                        1
                    } else {
                        2
                    };
                    held_over[over] += 1;
                    let miss = region.past_edge(p);
                    held_miss_sum += miss;
                    let tail = &grips[grips.len().saturating_sub(10)..];
                    let grip = tail.iter().sum::<f32>() / tail.len().max(1) as f32;
                    held_grip_sum += grip;
                    println!(
                        "never let go: ends {miss:+.3} m from the destination's edge, {}, gripper {grip:+.2} over the last ticks",
                        ["over it", "over another region", "over no region"][over]
                    );
                }
                Some((tick, pos)) => {
                    release_ticks.push(tick);
                    if let Some(t) = expert_release_tick(&cfg, &task, s) {
                        expert_release_ticks.push(t);
                    }
                    let off = [pos[0] - region.center[0], pos[1] - region.center[1]];
                    let miss = region.past_edge(pos);
                    if region.contains(pos) {
                        inside += 1;
                    } else {
                        outside += 1;
                        miss_sum += miss;
                        off_sum = [off_sum[0] + off[0], off_sum[1] + off[1]];
                    }
                    println!("let go at tick {tick}: {miss:+.3} m from the destination's edge");
                }
            }
        }
        for (t, pn, en, cos) in ticks {
            let r = RANGES.iter().rposition(|&r0| t >= r0).unwrap();
            let a = &mut acc[ok][r];
            a.0 += 1;
            a.1 += f64::from(pn);
            a.2 += f64::from(en);
            if en > 1e-4 {
                a.3 += f64::from(cos);
                a.5 += 1;
            }
            a.4 += usize::from(pn < 0.005 && en > 0.005);
        }
        println!(
            "success {} after {} ticks; closest approach: target block {min_target:.3} m, other blocks {min_other:.3} m",
            env.success(),
            env.steps()
        );
    }
    for (ok, name) in [(1, "succeeded"), (0, "failed")] {
        println!(
            "== {name} episodes: ticks from | n | |policy step| | |expert step| | cos | stalled"
        );
        for (r, a) in acc[ok].iter().enumerate() {
            if a.0 > 0 {
                let n = a.0 as f64;
                println!(
                    "   {:3}+ | {:5} | {:.4} | {:.4} | {:+.3} | {:.0} %",
                    RANGES[r],
                    a.0,
                    a.1 / n,
                    a.2 / n,
                    a.3 / a.5.max(1) as f64,
                    100.0 * a.4 as f64 / n
                );
            }
        }
    }
    println!(
        "phases: {n} episodes; within {} m of the first block {got_near}, carried it {got_carried}, succeeded {got_success}",
        dynamind_sim::world::REACH_RADIUS_M
    );
    for (ok, name) in [(1, "succeeded"), (0, "failed")] {
        let c = &mut first_closes[ok];
        if c.is_empty() {
            continue;
        }
        c.sort_by(|a, b| a.0.total_cmp(&b.0));
        let r = dynamind_sim::world::GRASP_RADIUS_M;
        println!(
            "grasping, {name}: {} closed the gripper; at the first close the block is {:.3} m away (median), \
             beyond the {r} m grasp radius in {}; carried within {FIRST_CLOSE_TICKS} ticks of it in {}",
            c.len(),
            c[c.len() / 2].0,
            c.iter().filter(|x| x.0 > r).count(),
            c.iter().filter(|x| x.1).count(),
        );
    }
    if got_carried > 0 && inside + outside + held > 0 {
        let o = outside.max(1) as f32;
        let mean = |v: &[usize]| v.iter().sum::<usize>() as f32 / v.len().max(1) as f32;
        println!(
            "placing: of {} carried, let go inside {inside}, outside {outside} (mean {:.3} m past the edge, \
             mean offset from the centre [{:+.3}, {:+.3}] m), never {held}; first let go at tick {:.1} \
             on average (the expert on the same worlds: {:.1})",
            inside + outside + held,
            miss_sum / o,
            off_sum[0] / o,
            off_sum[1] / o,
            mean(&release_ticks),
            mean(&expert_release_ticks),
        );
    }
    if held > 0 {
        let h = held as f32;
        println!(
            "held: of {held} never let go, the episode ends over the destination {}, over another region {}, \
             over none {}; mean {:+.3} m from the destination's edge, gripper output {:+.2} over the last 10 ticks",
            held_over[0],
            held_over[1],
            held_over[2],
            held_miss_sum / h,
            held_grip_sum / h,
        );
    }
    Ok(())
}

/// Record the first tick (and the block's position) at which the first subtask's block, once
/// carried, is no longer held.
fn note_release(
    w: &dynamind_sim::world::World,
    carried: bool,
    released: &mut Option<(usize, [f32; 2])>,
    tick: usize,
) {
    let bi = w.target_block(0).unwrap_or(0);
    if carried && released.is_none() && w.carried() != Some(bi) {
        *released = Some((tick, w.blocks()[bi].pos));
    }
}

/// The tick at which the scripted expert first lets go of the block it carried, on world `seed`.
fn expert_release_tick(
    cfg: &dynamind_firmware_config::DeviceConfig,
    task: &Task,
    seed: u64,
) -> Option<usize> {
    let mut env = Env::new(cfg, task, seed, Camera::new(64, 64));
    let mut expert = Expert::new(task, derive_seed(seed, 3));
    let mut carried = false;
    while !env.done() {
        let cmd = expert.act(env.world());
        env.step(&cmd).ok()?;
        let now = env.world().carried().is_some();
        if carried && !now {
            return Some(env.steps());
        }
        carried |= now;
    }
    None
}
