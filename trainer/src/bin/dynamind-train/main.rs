//! `dynamind-train`: train a DynaMind policy on sim demonstrations (`fit`) and evaluate it closed
//! loop in the sim (`eval`), record DAgger data with it (`dagger`), and rewrite a run's golden
//! file (`golden`).

mod eval_cmd;
mod fit;

use clap::{Parser, Subcommand};
use std::process::ExitCode;

/// Train and evaluate DynaMind policies.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

// Parsed once per process; boxing the larger variant would buy nothing.
#[allow(clippy::large_enum_variant)]
#[derive(Subcommand, Debug)]
enum Cmd {
    /// Train a model on a demonstration data set and write a run directory.
    Fit(fit::FitArgs),
    /// Run closed-loop episodes in the sim with a trained run and report success per family.
    Eval(eval_cmd::EvalArgs),
    /// Record a data set in which the trained policy starts some episodes and the scripted
    /// expert takes over (DAgger: the expert labels the states the policy drives the arm into).
    Dagger(eval_cmd::DaggerArgs),
    /// Rewrite a run's golden file (step-by-step inference on two demonstrations, CONTRACTS §3)
    /// from its saved weights.
    Golden(fit::GoldenArgs),
}

fn run() -> anyhow::Result<ExitCode> {
    match Cli::parse().cmd {
        Cmd::Fit(a) => fit::fit(a)?,
        Cmd::Eval(a) => eval_cmd::eval(a)?,
        Cmd::Dagger(a) => eval_cmd::dagger(a)?,
        Cmd::Golden(a) => fit::golden(a)?,
    }
    Ok(ExitCode::SUCCESS)
}

fn main() -> ExitCode {
    match run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
