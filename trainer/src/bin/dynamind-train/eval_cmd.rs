//! `dynamind-train eval`.

use anyhow::Context;
use burn::tensor::Device;
use clap::Args;
use dynamind_sim::tasks::TaskFamily;
use dynamind_trainer::eval::{EvalPlan, EvalReport, evaluate, markdown};
use dynamind_trainer::files::{MODEL_FILE, SPEC_FILE, load_model, read_spec, write_json};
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

/// Run `eval`.
pub fn eval(a: EvalArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.episodes > 0, "--episodes must be positive");
    let spec = read_spec(&a.run.join(SPEC_FILE))?;
    let device = Device::flex();
    let model = load_model(&spec, &a.run.join(MODEL_FILE), &device)?;
    let families: Vec<TaskFamily> = if a.families.is_empty() {
        TaskFamily::ALL.to_vec()
    } else {
        a.families
            .iter()
            .map(|f| {
                f.parse()
                    .with_context(|| format!("--families: unknown family {f:?}"))
            })
            .collect::<anyhow::Result<_>>()?
    };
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
