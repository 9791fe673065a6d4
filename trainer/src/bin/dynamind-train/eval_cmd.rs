//! `dynamind-train eval` and `dynamind-train dagger`.

use anyhow::Context;
use burn::tensor::Device;
use clap::Args;
use dynamind_sim::dataset::{Detours, Relabel};
use dynamind_sim::tasks::TaskFamily;
use dynamind_trainer::eval::{EvalPlan, EvalReport, evaluate, markdown, record_dagger};
use dynamind_trainer::files::{load_run, write_json};
use std::path::PathBuf;

/// Flags of `eval`.
#[derive(Args, Debug)]
pub struct EvalArgs {
    /// Run directory written by `fit` (model.safetensors + spec.json).
    #[arg(long)]
    run: PathBuf,
    /// Episodes per task family.
    #[arg(long, default_value_t = 100)]
    episodes: usize,
    /// Base seed of the episode layouts.
    #[arg(long, default_value_t = 1000)]
    seed: u64,
    /// Families to evaluate, comma-separated (reach, pick_place_bin, pick_place_zone, push,
    /// composite); default all.
    #[arg(long, value_delimiter = ',')]
    families: Vec<String>,
    /// Use the held-out instruction phrasings.
    #[arg(long)]
    held_out: bool,
    /// Output file stem inside the run directory (`STEM.json`, `STEM.md`).
    #[arg(long, default_value = "eval")]
    name: String,
}

/// Flags of `dagger`.
#[derive(Args, Debug)]
pub struct DaggerArgs {
    /// Run directory written by `fit`: the policy that drives the first ticks.
    #[arg(long)]
    run: PathBuf,
    /// Output data set directory (created if missing).
    #[arg(long)]
    out: PathBuf,
    /// Number of episodes.
    #[arg(long)]
    episodes: usize,
    /// Base seed, as `dynamind-sim record --seed` (same seed: same tasks and worlds).
    #[arg(long)]
    seed: u64,
    /// Families to cycle through, comma-separated; default all.
    #[arg(long, value_delimiter = ',')]
    families: Vec<String>,
    /// Share of the episodes (0 to 1) the policy starts before the expert takes over; the
    /// others are plain expert demonstrations.
    #[arg(long, default_value_t = 0.5)]
    lead_prob: f32,
    /// Policy ticks before the take-over, `MIN,MAX` (drawn uniformly per episode) [default:
    /// 3,12]; not with --relabel.
    #[arg(long, value_delimiter = ',')]
    lead_ticks: Vec<usize>,
    /// Classic DAgger: the policy drives each led episode to its end (no take-over) and the
    /// expert labels every tick from the state the policy drove into (the data set's
    /// `relabelled` episodes and their `expert_actions`); `fit` imitates the labels and feeds
    /// what was sent as history.
    #[arg(long)]
    relabel: bool,
    /// With --relabel: per tick, the probability that the expert's label is sent instead of the
    /// policy's command (DAgger's β). 0: the policy alone drives.
    #[arg(long, requires = "relabel")]
    expert_prob: Option<f32>,
    /// With --relabel: end a rollout (unsolved) once the expert's label has held the joints
    /// still this many ticks in a row, those ticks kept (the expert's own demonstrations hold at
    /// most 4 in a row). Default: never, each rollout runs to success or the step budget.
    #[arg(long, requires = "relabel", value_parser = clap::value_parser!(u64).range(1..))]
    stop_after_holds: Option<u64>,
    /// With --relabel: where the expert would hold still until its gripper is open, label an
    /// open and a step on toward its goal instead.
    #[arg(long, requires = "relabel")]
    move_while_opening: bool,
    /// With --relabel: label a close wherever the block is within 2 cm of the gripper and a
    /// release wherever the carried block is 3 cm or more inside its destination, where the
    /// expert closes only at its own aim point and releases only at its own drop spot.
    #[arg(long, requires = "relabel")]
    lenient_events: bool,
}

/// The families named by `--families` (all when empty).
fn parse_families(names: &[String]) -> anyhow::Result<Vec<TaskFamily>> {
    if names.is_empty() {
        return Ok(TaskFamily::ALL.to_vec());
    }
    names
        .iter()
        .map(|f| {
            f.parse()
                .with_context(|| format!("--families: unknown family {f:?}"))
        })
        .collect()
}

/// Run `dagger`.
pub fn dagger(a: DaggerArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    anyhow::ensure!(
        !a.relabel || a.lead_ticks.is_empty(),
        "--lead-ticks: a relabelled episode has no take-over (the policy drives it to the end)"
    );
    let ticks = if a.lead_ticks.is_empty() {
        &[3, 12][..]
    } else {
        &a.lead_ticks
    };
    let leads = Detours::from_flags(a.lead_prob, ticks)
        .map_err(|e| anyhow::anyhow!("--lead-prob/--lead-ticks: {e}"))?;
    let relabel = a.relabel.then(|| Relabel {
        stop_after_holds: a.stop_after_holds.map_or(0, |k| k as usize),
        move_while_opening: a.move_while_opening,
        lenient_events: a.lenient_events,
        ..Relabel::new(a.expert_prob.unwrap_or(0.0))
    });
    let families = parse_families(&a.families)?;
    let device = Device::flex();
    let (spec, model) = load_run(&a.run, &device)?;
    let t0 = std::time::Instant::now();
    let index = record_dagger(
        &model, &spec, &a.out, &families, a.episodes, a.seed, leads, relabel, &device,
    )
    .map_err(|e| anyhow::anyhow!("{}: {e}", a.out.display()))?;
    let led = index
        .episodes
        .iter()
        .filter(|e| e.detour_ticks > 0 || e.relabelled)
        .count();
    let steps: usize = index.episodes.iter().map(|e| e.steps).sum();
    println!(
        "recorded {} episodes ({led} started by the policy, {} successful, {steps} steps) into {} in {:.0} s",
        index.episodes.len(),
        index.episodes.iter().filter(|e| e.success).count(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

/// Run `eval`.
pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    let device = Device::flex();
    let (spec, model) = load_run(&a.run, &device)?;
    let families = parse_families(&a.families)?;
    let t0 = std::time::Instant::now();
    let plan = EvalPlan {
        families,
        episodes: a.episodes,
        seed: a.seed,
        held_out: a.held_out,
    };
    let results = evaluate(&model, &spec, &plan, &device, |f, t, max| {
        if t % 10 == 0 {
            eprint!("\r{f}: tick {t}/{max}      ");
        }
    })
    .map_err(|e| anyhow::anyhow!("{}: {e}", a.run.display()))?;
    eprintln!();
    let report = EvalReport {
        run: a.run.display().to_string(),
        seed: a.seed,
        episodes_per_family: a.episodes,
        held_out_phrasings: a.held_out,
        families: results,
    };
    write_json(&a.run.join(format!("{}.json", a.name)), &report)?;
    let md = markdown(&report);
    std::fs::write(a.run.join(format!("{}.md", a.name)), &md)
        .context("writing the Markdown report")?;
    print!("{md}");
    eprintln!("eval took {:.0} s", t0.elapsed().as_secs_f64());
    Ok(())
}
