//! The committed demo bundles against the trainer's own golden file (burn's forward, copied from
//! runs/demo into runtime/bundles/ when the bundles were made):
//! the engine's actions on the golden episodes match within 1e-4 (fp32) and within the exporter's
//! int8 gate (int8). Both bundles and runs/demo are committed; a missing one is a failure, not a
//! skip (regenerate with scripts/make-demo-bundle.sh).

mod common;

use dynamind_firmware_config::model::Precision;
use dynamind_runtime::engine::Engine;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn max_error(bundle: &Path) -> (Precision, f32, f32) {
    assert!(
        bundle.join("manifest.json").exists(),
        "{} missing: run scripts/make-demo-bundle.sh",
        bundle.display()
    );
    // The trainer's golden for the model these bundles were exported from (copied beside them by
    // scripts/make-demo-bundle.sh), so a newer runs/demo cannot make this compare mismatched files.
    let episodes = common::golden_file(&repo().join("runtime/bundles/golden.safetensors"));
    let mut engine = Engine::load(bundle).unwrap();
    let a = engine.action_dim();
    let (mut worst, mut grip_agree, mut n) = (0.0f32, 0usize, 0usize);
    for ep in &episodes {
        engine.reset(&ep.instruction).unwrap();
        for (img, want) in ep.images.iter().zip(&ep.actions) {
            let got = engine.step(img).unwrap();
            for (g, w) in got.iter().zip(want) {
                worst = worst.max((g - w).abs());
            }

            grip_agree += usize::from((got[a - 1] > 0.0) == (want[a - 1] > 0.0));
            n += 1;
        }
    }
    (engine.precision(), worst, grip_agree as f32 / n as f32)
}

#[test]
fn fp32_demo_bundle_matches_the_trainers_golden_within_1e_4() {
    let (p, err, _) = max_error(&repo().join("runtime/bundles/demo-fp32"));
    assert_eq!(p, Precision::Fp32);
    assert!(
        err <= 1e-4,
        "max abs action error {err} vs runs/demo/golden.safetensors"
    );
}

/// The exporter gates each int8 graph on the golden *inputs* (max abs error ≤ 0.25 per output,
/// gripper agreement ≥ 0.9). Run as an engine, each tick's int8 embeddings, dynamics and goal feed
/// the next ticks, so the error compounds through the rings. The bound is on every action output,
/// joint targets (rad) and the gripper logit alike; measured: 0.372 with the first runs/demo model,
/// 0.166 with the second, 0.439 with the first FiLM model (e49; the gripper logit, joints 0.125
/// rad) and 0.581 with e53 before the exporter gave FiLM's conv outputs per-channel scales and
/// spread its calibration frames; with them e53 measured 0.368 (the gripper logit; joints 0.068
/// rad). The current model (the frozen-encoder recipe) measured 7.04 with the keypoint head's fc
/// in u8 (its gripper logit crossed 0 a tick early near a grasp: 0.6 off before it flipped) and
/// measures 0.277 with that fc in f32 (the gripper logit; joints 0.037 rad), gripper agreement
/// 100 %.
/// This test holds the gripper to the exporter's gate and the end-to-end error to twice the
/// per-graph gate; closed-loop success (dynamind demo vs dynamind-train eval) is the real criterion.
#[test]
fn int8_demo_bundle_stays_close_to_the_trainers_golden_end_to_end() {
    let (p, err, grip) = max_error(&repo().join("runtime/bundles/demo-int8"));
    assert_eq!(p, Precision::Int8);
    let opts = dynamind_exporter::ExportOptions::default();
    println!(
        "int8 demo bundle vs trainer golden (engine, end to end): max abs action error {err}, gripper agreement {grip}"
    );
    assert!(
        grip >= opts.int8_min_gripper_agreement,
        "gripper agreement {grip}"
    );
    assert!(
        err <= 2.0 * opts.int8_max_abs_error,
        "max abs action error {err}"
    );
}

/// The bundle built into the binary is the committed demo-int8, byte for byte in effect: the same
/// spec and the same actions, tick by tick (12 ticks: three window closes at C = 4 — enough to
/// tell two bundles apart, and cheap under the aarch64 emulator).
#[test]
fn built_in_demo_bundle_is_the_committed_demo_int8() {
    let episodes = common::golden_file(&repo().join("runtime/bundles/golden.safetensors"));
    let mut disk = Engine::load(&repo().join("runtime/bundles/demo-int8")).unwrap();
    let mut built_in = Engine::load_embedded().unwrap();
    assert_eq!(built_in.spec(), disk.spec());
    assert_eq!(built_in.precision(), Precision::Int8);
    let ep = &episodes[0];
    disk.reset(&ep.instruction).unwrap();
    built_in.reset(&ep.instruction).unwrap();
    for img in ep.images.iter().take(12) {
        let want = disk.step(img).unwrap().to_vec();
        assert_eq!(built_in.step(img).unwrap(), want.as_slice());
    }
}

/// `dynamind demo` with no `--bundle` needs no file beside the binary: copied into an empty
/// directory and run from there, it still drives the sim arm (what a user does on the edge box).
#[test]
fn a_copied_binary_runs_the_demo_on_its_built_in_bundle() {
    let dir = tempfile::tempdir().unwrap();
    let bin = dir.path().join("dynamind");
    std::fs::copy(env!("CARGO_BIN_EXE_dynamind"), &bin).unwrap();
    let stdout = common::stdout_ok(
        common::target_exe(&bin)
            .args(["demo", "--episodes", "1", "--families", "reach"])
            .current_dir(dir.path()),
    );
    assert!(stdout.contains("built-in demo-int8"), "{stdout}");
    assert!(stdout.contains("reach"), "{stdout}");
}
