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
use dynamind_sim::camera::Camera;
use dynamind_sim::env::Env;
use dynamind_sim::rng::{Rng as SimRng, derive_seed};
use dynamind_sim::tasks::{HELD_OUT_FROM, Task, TaskFamily};
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::files::{load_model, read_spec};
use dynamind_trainer::infer::Stepper;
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
    let spec = read_spec(&run.join("spec.json"))?;
    let dev = Device::flex();
    let model = load_model(&spec, &run.join("model.safetensors"), &dev)?;
    let cfg = dynamind_sim::default_config();
    let seed = 1000u64;
    let fi = TaskFamily::ALL.iter().position(|&f| f == fam).unwrap() as u64;
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let d = usize::from(spec.embed_dim);
    let (mut envs, mut qs) = (Vec::new(), Vec::new());
    for i in 0..n {
        let s = derive_seed(seed, 1000 * fi + i as u64);
        let mut rng = SimRng::new(s);
        let task = Task::sample(fam, &mut rng);
        qs.push(embed_instruction(
            &task.instruction(rng.below(HELD_OUT_FROM)),
            d,
        ));
        envs.push(Env::new(&cfg, &task, s, Camera::new(h, w)));
    }
    let starts: Vec<Vec<f32>> = envs
        .iter()
        .map(|e| e.world().joint_positions().to_vec())
        .collect();
    let mut stepper = Stepper::new(&model, &spec, &qs, &starts, &dev, seed ^ fi);
    let (a, px) = (spec.action_dim(), 3 * h * w);
    let j = a - 1;
    let mut images = vec![0u8; n * px];
    let mut sent: Vec<Vec<f32>> = starts
        .iter()
        .map(|s| s.iter().copied().chain([0.0]).collect())
        .collect();
    let mut left = vec![0usize; n];
    let mut open_left = vec![0usize; n];
    let (mut switches, mut held, mut reopened) = (0usize, 0usize, 0usize);
    let max = envs.iter().map(Env::max_steps).max().unwrap_or(0);
    for _ in 0..max {
        if envs.iter().all(Env::done) {
            break;
        }
        for (i, env) in envs.iter().enumerate() {
            if !env.done() {
                env.observe(&mut images[i * px..(i + 1) * px]);
            }
        }
        let joints: Vec<f32> = envs
            .iter()
            .flat_map(|e| e.world().joint_positions().to_vec())
            .collect();
        let recs = stepper.step(&images, &joints);
        for (i, (env, rec)) in envs.iter_mut().zip(&recs).enumerate() {
            let mut cmd = rec.command.clone();
            let world = env.world();
            if reopen > 0 && world.gripper_shut() && world.carried().is_none() && !env.done() {
                if open_left[i] == 0 {
                    reopened += 1;
                }
                open_left[i] = reopen;
            }
            if open_left[i] > 0 {
                open_left[i] -= 1;
                cmd[j] = 0.0;
                stepper.force_command(i, &cmd, &cmd[..j]);
            }
            let closes = cmd[j] > 0.5;
            if !closes {
                left[i] = 0;
            } else if sent[i][j] < 0.5 {
                left[i] = hold;
                if !env.done() {
                    switches += 1;
                }
            }
            if closes && left[i] > 0 {
                left[i] -= 1;
                cmd[..j].copy_from_slice(&sent[i][..j]);
                stepper.force_command(i, &cmd, &cmd[..j]);
                held += usize::from(!env.done());
            }
            if !env.done() {
                env.step(&cmd).map_err(|e| anyhow::anyhow!("{e}"))?;
            }
            sent[i] = cmd;
        }
    }
    let ok = envs.iter().filter(|e| e.success()).count();
    println!(
        "{} HOLD={hold} REOPEN={reopen}: {ok}/{n} succeeded; {switches} open→close switches, \
         {held} ticks held, {reopened} missed closes re-opened",
        fam.name()
    );
    Ok(())
}
