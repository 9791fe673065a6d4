//! The committed demo bundles against the trainer's own golden file (burn's forward, copied from
//! runs/demo into runtime/bundles/ when the bundles were made):
//! the engine's actions on the golden episodes match within 1e-4 (fp32) and, int8, within twice
//! the exporter's per-graph gate with each gripper switch at most a tick from the golden's. Both
//! bundles and runs/demo are committed; a missing one is a failure, not a skip (regenerate with
//! scripts/make-demo-bundle.sh).

mod common;

use dynamind_exporter::check::EndToEnd;
use dynamind_firmware_config::model::Precision;
use dynamind_runtime::engine::Engine;
use std::path::{Path, PathBuf};

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// `engine`'s actions on one episode's `images`, tick-major, from a reset with `instruction`, its
/// own commands fed back through its rings.
fn episode_actions<'a>(
    engine: &mut Engine,
    instruction: &str,
    images: impl IntoIterator<Item = &'a [u8]>,
) -> Vec<f32> {
    engine.reset(instruction).unwrap();
    let mut out = Vec::new();
    for img in images {
        out.extend_from_slice(engine.step(img).unwrap());
    }
    out
}

/// The engine's actions on the golden episodes (its own outputs fed back through its rings)
/// against the trainer's, tick by tick.
fn end_to_end(bundle: &Path) -> (Precision, EndToEnd) {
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
    let mut e2e = EndToEnd::default();
    for ep in &episodes {
        let ticks = ep.images.len().min(ep.actions.len());
        let got = episode_actions(
            &mut engine,
            &ep.instruction,
            ep.images[..ticks].iter().map(Vec::as_slice),
        );
        e2e.add_episode(&ep.actions[..ticks].concat(), &got, a);
    }
    println!("{}: {e2e}", bundle.display());
    (engine.precision(), e2e)
}

#[test]
fn fp32_demo_bundle_matches_the_trainers_golden_within_1e_4() {
    let (p, e2e) = end_to_end(&repo().join("runtime/bundles/demo-fp32"));
    assert_eq!(p, Precision::Fp32);
    // Every output at every tick, switches included: fp32 has no timing slack.
    for (err, what) in [
        (e2e.joint_max_abs.0, "joint"),
        (e2e.logit_max_abs.0, "gripper logit"),
    ] {
        assert!(
            err <= 1e-4,
            "max abs {what} error {err} vs runtime/bundles/golden.safetensors"
        );
    }
}

/// The exporter gates each int8 graph on the golden *inputs* (max abs error ≤ 0.25 per output,
/// gripper agreement ≥ 0.9). Run as an engine, each tick's int8 embeddings, dynamics and goal feed
/// the next ticks, so the error compounds through the rings. Bounds (`check::EndToEnd`): no NaN
/// or infinite output, joint targets and the gripper logit within twice the per-graph gate,
/// agreement within the exporter's gate, and every gripper switch of the golden made, none added,
/// each at most `MAX_GRIPPER_SWITCH_SHIFT_TICKS` (1) from the golden's. The logit's value bound
/// holds on the ticks with no switch within a tick; at a switch the logit swings its whole range in
/// a tick, so a switch one tick off was a logit error of ≈ 6 under the old every-tick bound (the
/// 64-frame model of session 25, a tick early: 5.84) while the arm's commands differed at that
/// tick only. Since session 27 that value is compared with both logits clamped to
/// ±`GRIPPER_LOGIT_MARGIN` (4): beyond it the decision is sure, and there every int8 bundle's
/// error was at random (0.39–0.74 at a window close with the logit at 12–14).
/// Measured with every-tick logit bound: 0.372 with the first runs/demo model, 0.166 with the
/// second, 0.439 with the first FiLM model (e49; the gripper logit, joints 0.125 rad) and 0.581
/// with e53 before the exporter gave FiLM's conv outputs per-channel scales and spread its
/// calibration frames; with them e53 measured 0.368 (the gripper logit; joints 0.068 rad). The
/// frozen-encoder recipe measured 7.04 with the keypoint head's fc in u8 (its gripper logit
/// crossed 0 a tick early near a grasp: 0.6 off before it flipped) and 0.277 with that fc in f32
/// (the gripper logit; joints 0.037 rad), gripper agreement 100 %.
/// Closed-loop success (dynamind demo vs dynamind-train eval) is the real criterion.
#[test]
fn int8_demo_bundle_stays_close_to_the_trainers_golden_end_to_end() {
    let (p, e2e) = end_to_end(&repo().join("runtime/bundles/demo-int8"));
    assert_eq!(p, Precision::Int8);
    let failures = e2e.int8_failures(&dynamind_exporter::ExportOptions::default());
    assert!(failures.is_empty(), "{failures:#?}\n{e2e}");
    assert!(
        e2e.switches > 0,
        "the golden episodes exercise the gripper: {e2e}"
    );
}

/// Expert episodes for [`int8_demo_bundle_follows_the_fp32_bundle_on_expert_episodes`]: the four
/// single-stage families of the demo model, training phrasings, from the closed-loop evaluation's
/// seed (the model was trained on seed 5's). Fewer on aarch64, where the tests run emulated.
const EXPERT_EPISODES: usize = if cfg!(target_arch = "aarch64") {
    8
} else {
    100
};

/// `(reference, bundle)` actions of the `reference` and `bundle` engines on the sim expert's
/// recorded frames, each engine's own commands fed back: the same comparison as the golden's,
/// with the fp32 bundle (within 1e-4 of the trainer's golden, above) in the trainer's place.
fn against_reference(reference: &Path, bundle: &Path, episodes: usize) -> EndToEnd {
    use dynamind_sim::dataset::{self, Split};
    use dynamind_sim::tasks::TaskFamily;
    let (mut r, mut b) = (
        Engine::load(reference).unwrap(),
        Engine::load(bundle).unwrap(),
    );
    assert_eq!(r.spec(), b.spec());
    let spec = b.spec().clone();
    let camera = dynamind_sim::camera::Camera::new(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let cfg = dynamind_sim::default_config();
    let families = [
        TaskFamily::Reach,
        TaskFamily::PickPlaceBin,
        TaskFamily::PickPlaceZone,
        TaskFamily::Push,
    ];
    let (a, image_len) = (b.action_dim(), b.image_len());
    let mut e2e = EndToEnd::default();
    for i in 0..episodes {
        let (task, phrasing, seed) = dataset::episode_plan(&families, i, 1000, Split::Train);
        let ep = dataset::record_episode(&cfg, &task, phrasing, seed, camera, 0);
        let images = || ep.frames.chunks_exact(image_len);
        let want = episode_actions(&mut r, &ep.info.instruction, images());
        let got = episode_actions(&mut b, &ep.info.instruction, images());
        e2e.add_episode(&want, &got, a);
    }
    e2e
}

/// The golden's two episodes have one gripper switch; on many episodes an int8 bundle can
/// flicker where the fp32 model itself is on the edge (u8 conv weights did on 5–11 of 400
/// recorded demonstrations, and moved a push's grasp two ticks). Held here against the fp32 bundle
/// on the sim expert's episodes to [`EndToEnd::int8_failures_against_reference`]: the int8 bounds
/// above, except that an episode with a switch more or fewer passes when every tick deciding
/// differently has the fp32 logit within `check::UNDECIDED_LOGIT` (0.5) of 0.
#[test]
fn int8_demo_bundle_follows_the_fp32_bundle_on_expert_episodes() {
    let e2e = against_reference(
        &repo().join("runtime/bundles/demo-fp32"),
        &repo().join("runtime/bundles/demo-int8"),
        EXPERT_EPISODES,
    );
    println!("int8 against fp32 on {EXPERT_EPISODES} expert episodes: {e2e}");
    let failures =
        e2e.int8_failures_against_reference(&dynamind_exporter::ExportOptions::default());
    assert!(failures.is_empty(), "{failures:#?}\n{e2e}");
    assert!(
        e2e.switches >= EXPERT_EPISODES / 2,
        "the episodes exercise the gripper: {e2e}"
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
