//! Closed-loop evaluation in the sim: every episode runs the same step-by-step inference the
//! runtime does ([`crate::infer::Stepper`]), the action goes to [`dynamind_sim::env::Env`], and
//! success and subtask counts are tallied per task family.

use crate::data::embed_instruction;
use crate::infer::Stepper;
use crate::model::DynaMind;
use burn::tensor::Device;
use dynamind_firmware_config::model::ModelSpec;
use dynamind_sim::camera::Camera;
use dynamind_sim::dataset::{
    Detours, Index, Relabel, Split, Writer, episode_plan, record_led_episode,
    record_relabelled_episode,
};
use dynamind_sim::env::Env;
use dynamind_sim::rng::{Rng as SimRng, derive_seed};
use dynamind_sim::tasks::{HELD_OUT_FROM, PHRASINGS, Task, TaskFamily};
use serde::{Deserialize, Serialize};

/// Results of one task family.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FamilyResult {
    /// Family name.
    pub family: String,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes whose task was accomplished.
    pub successes: usize,
    /// `successes / episodes`.
    pub success_rate: f32,
    /// Subtasks completed over all episodes.
    pub subtasks_done: usize,
    /// Subtasks asked for over all episodes.
    pub subtasks_total: usize,
    /// Mean ticks per episode.
    pub mean_steps: f32,
}

/// A whole evaluation (written as `eval.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    /// Run directory evaluated.
    pub run: String,
    /// Base seed.
    pub seed: u64,
    /// Episodes per family.
    pub episodes_per_family: usize,
    /// Whether instructions used the held-out phrasings.
    pub held_out_phrasings: bool,
    /// Per-family results.
    pub families: Vec<FamilyResult>,
}

/// Which episodes an evaluation runs.
#[derive(Debug, Clone)]
pub struct EvalPlan {
    /// Task families.
    pub families: Vec<TaskFamily>,
    /// Episodes per family.
    pub episodes: usize,
    /// Base seed.
    pub seed: u64,
    /// Use the held-out phrasings.
    pub held_out: bool,
}

/// One episode of an evaluation: what [`eval_episode`] lays out.
#[derive(Debug)]
pub struct EvalEpisode {
    /// The episode seed (`derive_seed(seed, 1000·f + i)`).
    pub seed: u64,
    /// The task.
    pub task: Task,
    /// Its instruction, in the phrasing drawn for the episode.
    pub instruction: String,
    /// The world, at its start.
    pub env: Env,
}

/// Episode `i` of family `fam` in an evaluation with base seed `seed`: laid out from
/// `derive_seed(seed, 1000·f + i)` (`f` the family's place in [`TaskFamily::ALL`]), with a
/// training phrasing or, with `held_out`, a held-out one. [`evaluate`] and the diagnostics that
/// replay its worlds lay them out here, so they run the same ones.
pub fn eval_episode(
    cfg: &dynamind_firmware_config::DeviceConfig,
    fam: TaskFamily,
    i: usize,
    seed: u64,
    held_out: bool,
    camera: Camera,
) -> EvalEpisode {
    let fi = TaskFamily::ALL.iter().position(|&f| f == fam).unwrap_or(0) as u64;
    let s = derive_seed(seed, 1000 * fi + i as u64);
    let mut rng = SimRng::new(s);
    let task = Task::sample(fam, &mut rng);
    let p = if held_out {
        HELD_OUT_FROM + rng.below(PHRASINGS - HELD_OUT_FROM)
    } else {
        rng.below(HELD_OUT_FROM)
    };
    EvalEpisode {
        seed: s,
        instruction: task.instruction(p),
        env: Env::new(cfg, &task, s, camera),
        task,
    }
}

/// Run `envs` closed loop side by side, episode `i` with instruction embedding `qs[i]`, each
/// from its arm's measured start position, until every one is done; `progress(tick, max)` after
/// each tick. `seed` drives the random weightings. `adjust(i, env, command)` may change episode
/// `i`'s command (`[A]`, gripper 1.0 / 0.0) before it is sent and returns whether it did; the
/// policy's history then holds what was sent, as the runtime's does (the evaluation passes
/// `|_, _, _| false`; diagnostics such as `--example hold_on_close` intervene).
#[allow(clippy::too_many_arguments)]
pub fn run_episodes(
    model: &DynaMind,
    spec: &ModelSpec,
    envs: &mut [Env],
    qs: &[Vec<f32>],
    device: &Device,
    seed: u64,
    mut progress: impl FnMut(usize, usize),
    mut adjust: impl FnMut(usize, &Env, &mut [f32]) -> bool,
) -> Result<(), String> {
    let px = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
    let starts: Vec<Vec<f32>> = envs
        .iter()
        .map(|e| e.world().joint_positions().to_vec())
        .collect();
    let mut stepper = Stepper::new(model, spec, qs, &starts, device, seed);
    let mut images = vec![0u8; envs.len() * px];
    let mut joints = Vec::with_capacity(envs.len() * (spec.action_dim() - 1));
    let max = envs.iter().map(Env::max_steps).max().unwrap_or(0);
    for tick in 0..max {
        if envs.iter().all(Env::done) {
            break;
        }
        for (i, env) in envs.iter().enumerate() {
            // Finished episodes keep their last image; their rows are computed and ignored.
            if !env.done() {
                env.observe(&mut images[i * px..(i + 1) * px]);
            }
        }
        joints.clear();
        for env in envs.iter() {
            joints.extend_from_slice(env.world().joint_positions());
        }
        let mut recs = stepper.step(&images, &joints);
        for (i, (env, rec)) in envs.iter_mut().zip(&mut recs).enumerate() {
            let command = &mut rec.command;
            if adjust(i, env, command) {
                stepper.force_command(i, command, &command[..command.len() - 1]);
            }
            if !env.done() {
                env.step(command).map_err(|e| e.to_string())?;
            }
        }
        progress(tick, max);
    }
    Ok(())
}

/// The sim camera that renders the frames `spec`'s model sees (its image size).
pub fn camera_for(spec: &ModelSpec) -> Camera {
    Camera::new(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    )
}

/// The sim's arm, if `spec`'s model acts on as many joints as it has.
fn sim_arm_for(spec: &ModelSpec) -> Result<dynamind_firmware_config::DeviceConfig, String> {
    let cfg = dynamind_sim::default_config();
    if dynamind_sim::action_dim(&cfg) != spec.action_dim() {
        return Err(format!(
            "the model acts on {} joints but the sim arm has {}",
            spec.joints,
            cfg.arm.joints.len()
        ));
    }
    Ok(cfg)
}

/// Run the plan's closed-loop episodes. Episode `i` of family `f` is laid out from
/// `derive_seed(seed, 1000·f + i)`, so two models are compared on identical worlds.
pub fn evaluate(
    model: &DynaMind,
    spec: &ModelSpec,
    plan: &EvalPlan,
    device: &Device,
    mut progress: impl FnMut(&str, usize, usize),
) -> Result<Vec<FamilyResult>, String> {
    let (episodes, seed, held_out) = (plan.episodes, plan.seed, plan.held_out);
    let cfg = sim_arm_for(spec)?;
    let camera = camera_for(spec);
    let d = usize::from(spec.embed_dim);
    let mut out = Vec::new();
    for &fam in &plan.families {
        let fi = TaskFamily::ALL.iter().position(|&f| f == fam).unwrap_or(0) as u64;
        let mut envs = Vec::with_capacity(episodes);
        let mut qs = Vec::with_capacity(episodes);
        let mut subtasks_total = 0;
        for i in 0..episodes {
            let ep = eval_episode(&cfg, fam, i, seed, held_out, camera);
            qs.push(embed_instruction(&ep.instruction, d));
            subtasks_total += ep.task.subtasks.len();
            envs.push(ep.env);
        }
        run_episodes(
            model,
            spec,
            &mut envs,
            &qs,
            device,
            seed ^ fi,
            |tick, max| progress(fam.name(), tick, max),
            |_, _, _| false,
        )?;
        let successes = envs.iter().filter(|e| e.success()).count();
        out.push(FamilyResult {
            family: fam.name().to_string(),
            episodes,
            successes,
            success_rate: successes as f32 / episodes.max(1) as f32,
            subtasks_done: envs.iter().map(Env::subtasks_done).sum(),
            subtasks_total,
            mean_steps: envs.iter().map(Env::steps).sum::<usize>() as f32 / episodes.max(1) as f32,
        });
    }
    Ok(out)
}

/// Record a data set of `episodes` episodes laid out as `dynamind-sim record --seed seed` lays
/// them out (same tasks, phrasings and worlds), in which a share of the episodes (`leads`, drawn
/// per episode as the sim draws detours) starts with `model` driving the arm closed loop for
/// `leads.min_ticks..=max_ticks` ticks before the scripted expert takes over from where the
/// policy left the arm: DAgger with the expert as the labeller, in the data set's detour format
/// (the policy's ticks are `detour_ticks`, history for the trainer, never imitated).
///
/// With `relabel = Some(r)` a led episode is instead the policy's whole rollout, every tick
/// labelled by the expert from the state the policy drove into (`relabelled`, `expert_actions`;
/// [`record_relabelled_episode`]), the label sent instead of the policy's command with
/// probability `r.expert_prob` per tick; `leads`' tick range is then unused.
#[allow(clippy::too_many_arguments)]
pub fn record_dagger(
    model: &DynaMind,
    spec: &ModelSpec,
    dir: &std::path::Path,
    families: &[TaskFamily],
    episodes: usize,
    seed: u64,
    leads: Detours,
    relabel: Option<Relabel>,
    device: &Device,
) -> Result<Index, String> {
    let cfg = sim_arm_for(spec)?;
    leads.validate()?;
    if let Some(r) = relabel {
        r.validate()?;
    }
    let camera = camera_for(spec);
    let d = usize::from(spec.embed_dim);
    let mut writer =
        Writer::create(dir, cfg.arm.joints.len(), camera).map_err(|e| e.to_string())?;
    for i in 0..episodes {
        let (task, phrasing, ep_seed) = episode_plan(families, i, seed, Split::Train);
        let ticks = leads.ticks(ep_seed);
        let q = [embed_instruction(&task.instruction(phrasing), d)];
        let mut stepper: Option<Stepper> = None;
        let mut drive = |w: &dynamind_sim::world::World, img: &[u8], out: &mut [f32]| {
            let st = stepper.get_or_insert_with(|| {
                let start = [w.joint_positions().to_vec()];
                Stepper::new(model, spec, &q, &start, device, ep_seed)
            });
            out.copy_from_slice(&st.step(img, w.joint_positions())[0].command);
        };
        let ep = match relabel {
            Some(r) if ticks > 0 => {
                record_relabelled_episode(&cfg, &task, phrasing, ep_seed, camera, r, &mut drive)
            }
            _ => record_led_episode(
                &cfg,
                &task,
                phrasing,
                ep_seed,
                camera,
                ticks,
                &mut |w, img, out| {
                    drive(w, img, out);
                    true
                },
            ),
        };
        if let Some(t) = ep.actions.iter().position(|v| !v.is_finite()) {
            return Err(format!(
                "episode {i} ({}): the policy sent a non-finite command at tick {}",
                task.id(),
                t / spec.action_dim()
            ));
        }
        writer.write(ep).map_err(|e| e.to_string())?;
    }
    writer.finish().map_err(|e| e.to_string())
}

/// The Markdown table of a report.
pub fn markdown(r: &EvalReport) -> String {
    let mut s = format!(
        "# Closed-loop evaluation of `{}`\n\n{} episodes per family, seed {}, {} phrasings.\n\n\
         | family | success | subtasks done | mean ticks |\n|---|---|---|---|\n",
        r.run,
        r.episodes_per_family,
        r.seed,
        if r.held_out_phrasings {
            "held-out"
        } else {
            "training"
        }
    );
    for f in &r.families {
        s += &format!(
            "| {} | {}/{} ({:.0} %) | {}/{} | {:.1} |\n",
            f.family,
            f.successes,
            f.episodes,
            100.0 * f.success_rate,
            f.subtasks_done,
            f.subtasks_total,
            f.mean_steps
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::infer::to_command;
    use crate::model::{default_spec, tiny_spec};

    #[test]
    fn closed_loop_runs_and_counts() {
        let _serial = crate::serial_test();
        // A small untrained model on the sim's 3-joint arm: the loop must run to the step budget
        // and report consistent counts (an untrained policy essentially never succeeds).
        let mut spec = tiny_spec();
        spec.joints = 3;
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 1);
        let plan = EvalPlan {
            families: vec![TaskFamily::Reach],
            episodes: 2,
            seed: 5,
            held_out: false,
        };
        let mut ticks = 0;
        let r = evaluate(&model, &spec, &plan, &dev, |_, _, _| ticks += 1).unwrap();
        assert_eq!(r.len(), 1);
        assert_eq!(
            (r[0].family.as_str(), r[0].episodes, r[0].subtasks_total),
            ("reach", 2, 2)
        );
        assert!(r[0].successes <= 2 && r[0].subtasks_done <= 2);
        assert!(ticks > 0 && r[0].mean_steps > 0.0);
        let md = markdown(&EvalReport {
            run: "x".into(),
            seed: 5,
            episodes_per_family: 2,
            held_out_phrasings: false,
            families: r,
        });
        assert!(md.contains("| reach |"), "{md}");
        // A model for another arm is refused, not run.
        let mut two = default_spec();
        two.joints = 2;
        let m2 = DynaMind::new(&two, &dev, 1);
        assert!(
            evaluate(&m2, &two, &plan, &dev, |_, _, _| {})
                .unwrap_err()
                .contains("joints")
        );
    }

    #[test]
    fn dagger_episodes_start_with_the_policy_then_the_expert_finishes() {
        let _serial = crate::serial_test();
        let mut spec = tiny_spec();
        spec.joints = 3;
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 3);
        let dir = tempfile::tempdir().unwrap();
        let fams = [TaskFamily::Reach, TaskFamily::PickPlaceBin];
        let leads = Detours {
            prob: 1.0,
            min_ticks: 4,
            max_ticks: 4,
        };
        let index =
            record_dagger(&model, &spec, dir.path(), &fams, 4, 9, leads, None, &dev).unwrap();
        let ds = dynamind_sim::dataset::Dataset::open(dir.path()).unwrap();
        for (i, info) in index.episodes.iter().enumerate() {
            assert_eq!(info.detour_ticks, 4, "{info:?}");
            assert!(
                info.success,
                "the expert finishes what the policy started: {info:?}"
            );
            // The first 4 actions are the policy's closed-loop commands on that very world.
            assert_policy_sent(&model, &spec, &fams, i, &ds.load(i).unwrap(), 4);
        }
        let mut two = default_spec();
        two.joints = 2;
        let m2 = DynaMind::new(&two, &dev, 1);
        let e = record_dagger(&m2, &two, dir.path(), &fams, 1, 9, leads, None, &dev).unwrap_err();
        assert!(e.contains("joints"), "{e}");
    }

    /// Episode `i` of a 32×32 DAgger set of `fams` with seed 9: its first `ticks` frames and
    /// actions are what `model` saw and sent driving that episode's world closed loop.
    fn assert_policy_sent(
        model: &DynaMind,
        spec: &ModelSpec,
        fams: &[TaskFamily],
        i: usize,
        ep: &dynamind_sim::dataset::Episode,
        ticks: usize,
    ) {
        let dev = Device::flex();
        let cfg = dynamind_sim::default_config();
        let (task, phrasing, s) = episode_plan(fams, i, 9, Split::Train);
        let mut env = Env::new(&cfg, &task, derive_seed(s, 2), Camera::new(32, 32));
        let q = [embed_instruction(&task.instruction(phrasing), 16)];
        let start = [env.world().joint_positions().to_vec()];
        let mut st = Stepper::new(model, spec, &q, &start, &dev, s);
        let mut img = vec![0u8; 3 * 32 * 32];
        for t in 0..ticks {
            env.observe(&mut img);
            assert_eq!(ep.frame(t), &img[..], "episode {i} tick {t}");
            let cmd = st.step(&img, env.world().joint_positions())[0]
                .command
                .clone();
            assert_eq!(ep.action(t), &cmd[..], "episode {i} tick {t}");
            env.step(&cmd).unwrap();
        }
    }

    #[test]
    fn relabelled_dagger_episodes_are_the_policys_rollouts_with_the_experts_labels() {
        let _serial = crate::serial_test();
        let mut spec = tiny_spec();
        spec.joints = 3;
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 3);
        let fams = [TaskFamily::Reach, TaskFamily::PickPlaceBin];
        let all = Detours {
            prob: 1.0,
            min_ticks: 1,
            max_ticks: 1,
        };
        let dir = tempfile::tempdir().unwrap();
        let record = |n: usize, beta: f32| {
            record_dagger(
                &model,
                &spec,
                dir.path(),
                &fams,
                n,
                9,
                all,
                Some(Relabel::new(beta)),
                &dev,
            )
        };
        let index = record(2, 0.0).unwrap();
        let ds = dynamind_sim::dataset::Dataset::open(dir.path()).unwrap();
        for (i, info) in index.episodes.iter().enumerate() {
            assert!(info.relabelled && info.detour_ticks == 0, "{info:?}");
            // Every action sent is the policy's closed-loop command on that very world, to the
            // step budget (untrained, it never succeeds); the labels are the expert's.
            let (task, _, _) = episode_plan(&fams, i, 9, Split::Train);
            assert_eq!(info.steps, dynamind_sim::env::max_steps(&task));
            let ep = ds.load(i).unwrap();
            assert_policy_sent(&model, &spec, &fams, i, &ep, ep.steps());
            assert_ne!(ep.expert_actions.as_ref(), Some(&ep.actions));
        }
        // β = 1: the expert's labels are what is sent, and the expert succeeds.
        let index = record(2, 1.0).unwrap();
        let ds = dynamind_sim::dataset::Dataset::open(dir.path()).unwrap();
        for (i, info) in index.episodes.iter().enumerate() {
            let ep = ds.load(i).unwrap();
            assert!(info.relabelled && info.success, "{info:?}");
            assert_eq!(ep.expert_actions.as_ref(), Some(&ep.actions));
        }
        let e = record(1, 1.5).unwrap_err();
        assert!(e.contains("1.5"), "{e}");
    }

    #[test]
    fn the_expert_solves_the_eval_worlds_through_to_command() {
        let _serial = crate::serial_test();
        // Sanity of the evaluation itself: on exactly the worlds `evaluate` lays out (same seeds,
        // same step budget) the scripted expert, its actions passed through `to_command` as a
        // policy's are, succeeds — so a policy's failures are the policy's, not the harness's.
        let cfg = dynamind_sim::default_config();
        let camera = Camera::new(64, 64);
        for fam in [
            TaskFamily::Reach,
            TaskFamily::PickPlaceBin,
            TaskFamily::PickPlaceZone,
            TaskFamily::Push,
            TaskFamily::Composite,
        ] {
            let mut ok = 0;
            for i in 0..20 {
                let EvalEpisode {
                    seed,
                    task,
                    mut env,
                    ..
                } = eval_episode(&cfg, fam, i, 1000, false, camera);
                let mut x = dynamind_sim::expert::Expert::new(&task, seed);
                while !env.done() {
                    let a = x.act(env.world());
                    env.step(&to_command(&a)).unwrap();
                }
                ok += usize::from(env.success());
            }
            assert!(ok >= 19, "{fam}: expert {ok}/20");
        }
    }
}
