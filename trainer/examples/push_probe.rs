//! Where a trained run's pushes fail: roll it out on `eval`'s push worlds (seed 1000, training
//! phrasings) and, beside it, the scripted expert on the same worlds, and follow the named block.
//!
//! Per episode it prints the tip's closest approach to the expert's stand-off point (behind the
//! block, opposite the goal) before the block first moves, where the tip is relative to the
//! block → goal line when the block first moves (`expert::push_offset`: along, across), how many
//! times the gripper shut, and at the end how far the block went, in which direction against the
//! block → goal line (cosine), and how far it is from the goal zone's edge. The summary splits
//! those by succeeded and failed episodes.
//!
//! `cargo run --release -p dynamind-trainer --example push_probe -- RUN [EPISODES]`

use burn::tensor::Device;
use dynamind_sim::env::Env;
use dynamind_sim::expert::{Expert, on_push_line, push_offset};
use dynamind_sim::rng::derive_seed;
use dynamind_sim::tasks::{SubtaskKind, TaskFamily};
use dynamind_sim::world::{PUSH_STANDOFF_M, World, dist, unit};
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::eval::{EvalEpisode, camera_for, eval_episode};
use dynamind_trainer::files::load_run;
use dynamind_trainer::infer::Stepper;
use std::path::PathBuf;

/// The block has "moved" once it is this far from where it started (m).
const MOVED_M: f32 = 0.01;

/// What one push episode did.
#[derive(Debug, Clone, Copy, Default)]
struct Trace {
    success: bool,
    /// The tip's closest distance to the stand-off point before the block first moved (m).
    min_to_standoff: f32,
    /// The tick and `(along, across)` at which the block first moved.
    first_move: Option<(usize, f32, f32)>,
    /// Closes of a gripper carrying nothing.
    closes: usize,
    /// Block displacement length (m), its cosine with the initial block → goal direction, and
    /// the block's final distance past the goal zone's edge (m, negative inside).
    travel: f32,
    cos: f32,
    past_edge: f32,
    /// The block's start distance past the goal zone's edge (m).
    start_edge: f32,
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let run = PathBuf::from(&args[0]);
    let n: usize = args.get(1).map_or(Ok(100), |s| s.parse())?;
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let cfg = dynamind_sim::default_config();
    let px = 3 * 64 * 64;
    let mut policy = Vec::new();
    let mut expert = Vec::new();
    for i in 0..n {
        let EvalEpisode {
            seed: s,
            task,
            instruction,
            mut env,
        } = eval_episode(&cfg, TaskFamily::Push, i, 1000, false, camera_for(&spec));
        let SubtaskKind::Push(zone) = task.subtasks[0].kind else {
            anyhow::bail!("episode {i}: not a push: {instruction}");
        };
        // The expert on the same world: a fresh env from the same episode.
        let mut ex_env =
            eval_episode(&cfg, TaskFamily::Push, i, 1000, false, camera_for(&spec)).env;
        let mut ex = Expert::new(&task, derive_seed(s, 3));
        let e = follow(&mut ex_env, zone, |env| Ok(ex.act(env.world())))?;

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
        let mut img = vec![0u8; px];
        let p = follow(&mut env, zone, |env| {
            env.observe(&mut img);
            Ok(st
                .step(&img, env.world().joint_positions())
                .remove(0)
                .command)
        })?;
        println!(
            "episode {i:3} policy {} | expert {} | {instruction}",
            line(&p),
            line(&e)
        );
        policy.push(p);
        expert.push(e);
    }
    summary("policy", &policy);
    summary("expert", &expert);
    Ok(())
}

/// Drive `env` to the end with `command(env)` and trace the push toward `zone`.
fn follow(
    env: &mut Env,
    zone: dynamind_sim::tasks::Zone,
    mut command: impl FnMut(&Env) -> anyhow::Result<Vec<f32>>,
) -> anyhow::Result<Trace> {
    let w = env.world();
    let bi = w.target_block(0).unwrap_or(0);
    let b0 = w.blocks()[bi].pos;
    let goal = w.zone(zone).center;
    let dir0 = unit([goal[0] - b0[0], goal[1] - b0[1]]);
    let mut t = Trace {
        min_to_standoff: f32::MAX,
        start_edge: w.zone(zone).past_edge(b0),
        ..Trace::default()
    };
    let mut shut = w.gripper_shut();
    while !env.done() {
        let w: &World = env.world();
        let b = w.blocks()[bi].pos;
        let ee = w.end_effector();
        let moved = dist(b, b0) > MOVED_M;
        if t.first_move.is_none() {
            if moved {
                let (along, across) = push_offset(b, goal, ee);
                t.first_move = Some((env.steps(), along, across));
            } else {
                let d = unit([goal[0] - b[0], goal[1] - b[1]]);
                let pre = [b[0] - d[0] * PUSH_STANDOFF_M, b[1] - d[1] * PUSH_STANDOFF_M];
                t.min_to_standoff = t.min_to_standoff.min(dist(ee, pre));
            }
        }
        let now = w.gripper_shut() && w.carried().is_none();
        t.closes += usize::from(now && !shut);
        shut = now;
        let c = command(env)?;
        env.step(&c)?;
    }
    let w = env.world();
    let b = w.blocks()[bi].pos;
    let disp = [b[0] - b0[0], b[1] - b0[1]];
    t.travel = dist(b, b0);
    t.cos = if t.travel > 1e-6 {
        (disp[0] * dir0[0] + disp[1] * dir0[1]) / t.travel
    } else {
        0.0
    };
    t.past_edge = w.zone(zone).past_edge(b);
    t.success = env.success();
    Ok(t)
}

fn line(t: &Trace) -> String {
    let mv = t.first_move.map_or("never moved".into(), |(k, a, c)| {
        format!(
            "moved at {k:3} (along {a:+.3}, across {c:+.3}{})",
            if on_push_line(a, c) { "" } else { ", off line" }
        )
    });
    format!(
        "{} standoff {:.3} {mv} closes {} travel {:.3} cos {:+.2} edge {:+.3}",
        if t.success { "ok  " } else { "FAIL" },
        t.min_to_standoff,
        t.closes,
        t.travel,
        t.cos,
        t.past_edge
    )
}

fn summary(who: &str, ts: &[Trace]) {
    for (ok, name) in [(true, "succeeded"), (false, "failed")] {
        let g: Vec<&Trace> = ts.iter().filter(|t| t.success == ok).collect();
        if g.is_empty() {
            continue;
        }
        let med = |mut v: Vec<f32>| {
            v.sort_by(f32::total_cmp);
            v.get(v.len() / 2).copied().unwrap_or(f32::NAN)
        };
        let moved: Vec<&&Trace> = g.iter().filter(|t| t.first_move.is_some()).collect();
        let on_line = moved
            .iter()
            .filter(|t| t.first_move.is_some_and(|(_, a, c)| on_push_line(a, c)))
            .count();
        println!(
            "{who} {name}: {} episodes; tip within 3 cm of the stand-off point before the block moved: {}; \
             median closest {:.3} m; block moved {} (on the push line when it did: {on_line}), first at tick {:.0} (median), \
             |across| {:.3} m (median); closes {:.1} (mean); travel {:.3} m against a start {:.3} m past the edge (medians); \
             direction cosine {:+.2} (median); ends {:+.3} m past the zone's edge (median)",
            g.len(),
            g.iter().filter(|t| t.min_to_standoff < 0.03).count(),
            med(g.iter().map(|t| t.min_to_standoff).collect()),
            moved.len(),
            med(moved
                .iter()
                .map(|t| t.first_move.unwrap().0 as f32)
                .collect()),
            med(moved
                .iter()
                .map(|t| t.first_move.unwrap().2.abs())
                .collect()),
            g.iter().map(|t| t.closes as f32).sum::<f32>() / g.len() as f32,
            med(g.iter().map(|t| t.travel).collect()),
            med(g.iter().map(|t| t.start_edge).collect()),
            med(moved.iter().map(|t| t.cos).collect()),
            med(g.iter().map(|t| t.past_edge).collect()),
        );
    }
}
