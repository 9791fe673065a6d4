//! `dynamind-export`: a run directory → a checked fp32 or int8 ONNX bundle.

use anyhow::Context;
use clap::{Parser, ValueEnum};
use dynamind_exporter::{CalibrationSource, ExportOptions, export};
use dynamind_firmware_config::model::Precision;
use std::path::PathBuf;
use std::process::ExitCode;

/// Numeric precision of the bundle.
#[derive(Debug, Clone, Copy, ValueEnum)]
enum PrecisionArg {
    /// Float32 throughout; refuses above 1e-4 max abs error vs golden.
    Fp32,
    /// Int8 convs and matmuls in tract's integer kernels; needs --calibration.
    Int8,
}

/// Export trained DynaMind weights to a checked ONNX bundle for the runtime.
#[derive(Debug, Parser)]
#[command(version)]
struct Args {
    /// Run directory written by dynamind-train (model.safetensors, spec.json, golden.safetensors).
    #[arg(long)]
    run: PathBuf,
    /// Bundle directory to write (replaced atomically if it holds an older bundle).
    #[arg(long)]
    out: PathBuf,
    /// fp32 or int8.
    #[arg(long, value_enum, default_value = "fp32")]
    precision: PrecisionArg,
    /// Demonstration data set whose frames calibrate the int8 activation scales (`golden` = the
    /// golden file's frames, for measurements without a data set).
    #[arg(long)]
    calibration: Option<PathBuf>,
    /// Refuse an int8 bundle whose max abs error on any output exceeds this.
    #[arg(long, default_value_t = 0.25)]
    int8_max_abs_error: f32,
    /// Refuse an int8 bundle whose gripper decisions agree with golden less often than this.
    #[arg(long, default_value_t = 0.9)]
    int8_min_gripper_agreement: f32,
    /// Runs per graph for the median latency in the closing table (0 = skip).
    #[arg(long, default_value_t = 200)]
    latency_runs: usize,
}

fn run() -> anyhow::Result<ExitCode> {
    let args = Args::parse();
    if args.int8_max_abs_error.is_nan() || args.int8_max_abs_error <= 0.0 {
        anyhow::bail!(
            "--int8-max-abs-error must be positive, got {}",
            args.int8_max_abs_error
        );
    }
    if !(0.0..=1.0).contains(&args.int8_min_gripper_agreement) {
        anyhow::bail!(
            "--int8-min-gripper-agreement must be in 0..=1, got {}",
            args.int8_min_gripper_agreement
        );
    }
    let opts = ExportOptions {
        precision: match args.precision {
            PrecisionArg::Fp32 => Precision::Fp32,
            PrecisionArg::Int8 => Precision::Int8,
        },
        calibration: args.calibration.clone().map(|p| {
            if p.as_os_str() == "golden" {
                CalibrationSource::GoldenFrames
            } else {
                CalibrationSource::Dataset(p)
            }
        }),
        int8_max_abs_error: args.int8_max_abs_error,
        int8_min_gripper_agreement: args.int8_min_gripper_agreement,
        latency_runs: args.latency_runs,
        progress: true,
        forms: None,
    };
    let report = export(&args.run, &args.out, &opts)
        .with_context(|| format!("exporting {} to {}", args.run.display(), args.out.display()))?;
    print!("{}", report.table());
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
