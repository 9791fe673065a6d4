//! Shared helpers for the runtime's integration tests: bundles exported from random-weight runs
//! (the exporter's fixture) and golden-file reading.
#![allow(dead_code)]

use dynamind_exporter::{ExportOptions, export, fixture};
use dynamind_firmware_config::model::{ModelSpec, Precision};
use safetensors::SafeTensors;
use std::path::{Path, PathBuf};

/// The `dynamind` binary as a command. Under cross-target emulation (`ci/aarch64-tests.sh`) the
/// host kernel cannot exec an aarch64 binary by itself (no binfmt_misc on these machines), so the
/// script names the emulator in `DYNAMIND_TEST_RUNNER`; natively it is unset.
pub fn dynamind() -> std::process::Command {
    target_exe(Path::new(env!("CARGO_BIN_EXE_dynamind")))
}

/// A command running `exe`, a binary built for the test's target (through the emulator named
/// in `DYNAMIND_TEST_RUNNER` when there is one, as [`dynamind`]).
pub fn target_exe(exe: &Path) -> std::process::Command {
    match std::env::var_os("DYNAMIND_TEST_RUNNER") {
        Some(runner) if !runner.is_empty() => {
            let mut cmd = std::process::Command::new(runner);
            cmd.arg(exe);
            cmd
        }
        _ => std::process::Command::new(exe),
    }
}

/// Runs `cmd`, asserts it exited 0 (showing its output if not) and returns its stdout.
pub fn stdout_ok(cmd: &mut std::process::Command) -> String {
    let out = cmd.output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success(),
        "{cmd:?}: {stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    stdout
}

/// A run dir + exported bundle in a temp dir.
pub struct Fixture {
    pub _dir: tempfile::TempDir,
    pub run: PathBuf,
    pub bundle: PathBuf,
    pub spec: ModelSpec,
}

/// Exports a random-weight run of `spec` at `precision`.
pub fn bundle(spec: &ModelSpec, seed: u64, precision: Precision) -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let run = dir.path().join("run");
    let bundle = dir.path().join("bundle");
    fixture::random_run(&run, spec, seed).unwrap();
    let mut opts = ExportOptions {
        precision,
        latency_runs: 0,
        ..ExportOptions::default()
    };
    if precision == Precision::Int8 {
        opts.calibration = Some(dynamind_exporter::CalibrationSource::GoldenFrames);
    }
    export(&run, &bundle, &opts).unwrap();
    Fixture {
        _dir: dir,
        run,
        bundle,
        spec: spec.clone(),
    }
}

/// One golden episode: images `[T][3·H·W]`, instruction, expected actions `[T][A]`, and the
/// measured joint positions the commands start from (absent in golden files older than the
/// field; those all have `action_horizon` 1).
pub struct Episode {
    pub instruction: String,
    pub start_joints: Option<Vec<f32>>,
    pub images: Vec<Vec<u8>>,
    pub actions: Vec<Vec<f32>>,
}

/// Reads every episode of `run/golden.safetensors`.
pub fn golden(run: &Path) -> Vec<Episode> {
    golden_file(&run.join("golden.safetensors"))
}

/// Reads every episode of a golden file.
pub fn golden_file(path: &Path) -> Vec<Episode> {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let (_, meta) = SafeTensors::read_metadata(&bytes).unwrap();
    let meta = meta.metadata().clone().unwrap_or_default();
    let st = SafeTensors::deserialize(&bytes).unwrap();
    let episodes: usize = meta["episodes"].parse().unwrap();
    (0..episodes)
        .map(|e| {
            let img = st.tensor(&format!("ep{e}.frame.image")).unwrap();
            let t = img.shape()[0];
            let per = img.data().len() / t;
            let images = img.data().chunks(per).map(<[u8]>::to_vec).collect();
            let act = st.tensor(&format!("ep{e}.act.action")).unwrap();
            let a = act.shape()[1];
            let f32s = |data: &[u8]| -> Vec<f32> {
                data.chunks(4)
                    .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
                    .collect()
            };
            let vals = f32s(act.data());
            Episode {
                instruction: meta[&format!("ep{e}.instruction")].clone(),
                start_joints: st
                    .tensor(&format!("ep{e}.start_joints"))
                    .ok()
                    .map(|t| f32s(t.data())),
                images,
                actions: vals.chunks(a).map(<[f32]>::to_vec).collect(),
            }
        })
        .collect()
}
