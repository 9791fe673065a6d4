//! Shared set-up of the DynaMind Edge benches: a random-weight demo-sized bundle, exported in
//! fp32 and int8 exactly as `dynamind-export` writes them (the parity gates run too), so
//! `cargo bench` needs no trained model. `dynamind bench` (runtime/src/bench.rs) is the
//! tick-level latency report; these are the per-part criterion benches.
#![deny(unsafe_code)]
#![warn(missing_docs)]

use anyhow::Context as _;
use dynamind_exporter::fixture::{demo_spec, random_run};
use dynamind_exporter::{CalibrationSource, ExportOptions, export};
use dynamind_firmware_config::model::Precision;
use std::path::{Path, PathBuf};

/// The two bundles of one random run.
#[derive(Debug, Clone)]
pub struct Bundles {
    /// The fp32 bundle directory.
    pub fp32: PathBuf,
    /// The int8 bundle directory.
    pub int8: PathBuf,
}

/// Writes a random demo-spec run (seed 1) into `dir/run` and exports it to `dir/fp32` and
/// `dir/int8` (int8 calibrated on the golden frames).
pub fn demo_bundles(dir: &Path) -> anyhow::Result<Bundles> {
    let run = dir.join("run");
    random_run(&run, &demo_spec(), 1).context("writing the random run")?;
    let fp32 = dir.join("fp32");
    let int8 = dir.join("int8");
    let opts = ExportOptions {
        latency_runs: 0,
        ..ExportOptions::default()
    };
    export(&run, &fp32, &opts).context("exporting fp32")?;
    let opts = ExportOptions {
        precision: Precision::Int8,
        calibration: Some(CalibrationSource::GoldenFrames),
        ..opts
    };
    export(&run, &int8, &opts).context("exporting int8")?;
    Ok(Bundles { fp32, int8 })
}
