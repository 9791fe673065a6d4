//! How much does moving while the gripper closes cost? Run a trained run closed loop on the eval
//! worlds of one family (those of `dynamind-train eval --seed 1000`, training phrasings) and, for
//! `HOLD` ticks after each open → close switch of the policy's gripper command, send the joint
//! command of the tick before instead of the policy's (fed back into its history, as the runtime
//! would feed back what it sent). The expert holds still until the block is held; `HOLD = 0`
//! is the plain policy and gives `eval`'s numbers.
//!
//! With `REOPEN > 0`, a gripper that has shut on nothing (the sim's own state: no block held) is
//! commanded open instead of the policy's close for `REOPEN` ticks, so the policy can try again —
//! an upper bound on what retrying a missed grasp is worth, since the demonstrations never show a
//! miss. Pick-and-place only: a push shuts the gripper on nothing on purpose.
//!
//! `cargo run --release -p dynamind-trainer --example hold_on_close -- RUN FAMILY EPISODES HOLD
//! [REOPEN]`

use burn::tensor::Device;
use dynamind_sim::env::Env;
use dynamind_sim::tasks::TaskFamily;
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::eval::{camera_for, eval_episode, run_episodes};
use dynamind_trainer::files::load_run;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        (4..=5).contains(&args.len()),
        "usage: RUN FAMILY EPISODES HOLD [REOPEN]"
    );
    let run = PathBuf::from(&args[0]);
    let fam: TaskFamily = args[1].parse()?;
    let n: usize = args[2].parse()?;
    let hold: usize = args[3].parse()?;
    let reopen: usize = args.get(4).map_or(Ok(0), |s| s.parse())?;
    anyhow::ensure!(
        reopen == 0 || fam != TaskFamily::Push,
        "REOPEN is for pick-and-place: push shuts the gripper on nothing on purpose"
    );
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let cfg = dynamind_sim::default_config();
    // `eval --seed 1000`'s worlds and its seed for the random weightings.
    let seed = 1000u64;
    let fi = TaskFamily::ALL.iter().position(|&f| f == fam).unwrap_or(0) as u64;
    let camera = camera_for(&spec);
    let (mut envs, mut qs) = (Vec::new(), Vec::new());
    for i in 0..n {
        let ep = eval_episode(&cfg, fam, i, seed, false, camera);
        qs.push(embed_instruction(
            &ep.instruction,
            usize::from(spec.embed_dim),
        ));
        envs.push(ep.env);
    }
    let j = spec.action_dim() - 1;
    // Per episode: the command sent last tick, ticks left to hold, ticks left to keep open.
    let mut sent: Vec<Vec<f32>> = envs
        .iter()
        .map(|e| {
            e.world()
                .joint_positions()
                .iter()
                .copied()
                .chain([0.0])
                .collect()
        })
        .collect();
    let (mut left, mut open_left) = (vec![0usize; n], vec![0usize; n]);
    let (mut switches, mut held, mut reopened) = (0usize, 0usize, 0usize);
    let adjust = |i: usize, env: &Env, cmd: &mut [f32]| {
        let live = !env.done();
        let world = env.world();
        let mut changed = false;
        if reopen > 0 && live && world.gripper_shut() && world.carried().is_none() {
            if open_left[i] == 0 {
                reopened += 1;
            }
            open_left[i] = reopen;
        }
        if open_left[i] > 0 {
            open_left[i] -= 1;
            cmd[j] = 0.0;
            changed = true;
        }
        let closes = cmd[j] > 0.5;
        if !closes {
            left[i] = 0;
        } else if sent[i][j] < 0.5 {
            left[i] = hold;
            switches += usize::from(live);
        }
        if closes && left[i] > 0 {
            left[i] -= 1;
            cmd[..j].copy_from_slice(&sent[i][..j]);
            held += usize::from(live);
            changed = true;
        }
        sent[i].copy_from_slice(cmd);
        changed
    };
    run_episodes(
        &model,
        &spec,
        &mut envs,
        &qs,
        &dev,
        seed ^ fi,
        |_, _| {},
        adjust,
    )
    .map_err(anyhow::Error::msg)?;
    let ok = envs.iter().filter(|e| e.success()).count();
    println!(
        "{} HOLD={hold} REOPEN={reopen}: {ok}/{n} succeeded; {switches} open→close switches, \
         {held} ticks held, {reopened} missed closes re-opened",
        fam.name()
    );
    Ok(())
}
