//! Parity: `Engine::step` on the golden episodes reproduces the trainer-side reference actions
//! (fp32 within 1e-4; int8 within the exporter's gate), and a tampered bundle is refused.

mod common;

use dynamind_exporter::fixture::tiny_spec;
use dynamind_firmware_config::model::{ModelSpec, Precision, Variant};
use dynamind_runtime::engine::{Engine, EngineError, GoalSource};

fn max_error(engine: &mut Engine, episodes: &[common::Episode]) -> f32 {
    let mut worst = 0.0f32;
    for ep in episodes {
        engine.reset(&ep.instruction).unwrap();
        for (t, (img, want)) in ep.images.iter().zip(&ep.actions).enumerate() {
            let got = engine.step(img).unwrap();
            for (g, w) in got.iter().zip(want) {
                let err = (g - w).abs();
                assert!(err.is_finite(), "tick {t}: {got:?} vs {want:?}");
                worst = worst.max(err);
            }
        }
    }
    worst
}

/// `Engine::load`'s error on the tiny fp32 fixture bundle whose manifest's `spec.{field}` was
/// changed to `value` (the graphs left as exported).
fn refused_with_spec(field: &str, value: serde_json::Value) -> EngineError {
    let fx = common::bundle(&tiny_spec(), 7, Precision::Fp32);
    let path = fx.bundle.join("manifest.json");
    let mut m: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    m["spec"][field] = value;
    std::fs::write(&path, serde_json::to_string_pretty(&m).unwrap()).unwrap();
    Engine::load(&fx.bundle).err().expect("must refuse")
}

#[test]
fn fp32_bundle_matches_golden_actions_within_1e_4() {
    let fx = common::bundle(&tiny_spec(), 7, Precision::Fp32);
    let episodes = common::golden(&fx.run);
    assert!(
        episodes
            .iter()
            .all(|e| e.images.len() > usize::from(fx.spec.window) * 2),
        "golden must close windows"
    );
    let mut engine = Engine::load(&fx.bundle).unwrap();
    let err = max_error(&mut engine, &episodes);
    assert!(err <= 1e-4, "max abs action error {err}");
    // Window timing: the reasoner runs at t = 0 and at each window close, the goal is held between.
    let ep = &episodes[0];
    let c = usize::from(fx.spec.window);
    engine.reset(&ep.instruction).unwrap();
    for (t, img) in ep.images.iter().enumerate() {
        engine.step(img).unwrap();
        let info = *engine.info();
        let closes = (t + 1) % c == 0;
        assert_eq!(info.window_closed, closes, "tick {t}");
        let want = if t == 0 || closes {
            GoalSource::Reasoned
        } else {
            GoalSource::Held
        };
        assert_eq!(info.goal_source, Some(want), "tick {t}");
        assert_eq!(
            info.windows,
            ((t + 1) / c).min(usize::from(fx.spec.max_windows)),
            "tick {t}"
        );
        assert!(
            (0.0..=1.0).contains(&info.score),
            "tick {t}: score {}",
            info.score
        );
    }
}

#[test]
fn a_horizon_bundle_steps_from_the_arm_and_matches_golden() {
    // action_horizon 4: the act graph aims 4 ticks ahead and each tick's command moves a quarter
    // of the way from the last one; the command (not the raw output) is fed back into the ring,
    // so the raw outputs only match the golden if the feedback is right.
    let spec = ModelSpec {
        action_horizon: 4,
        ..tiny_spec()
    };
    let fx = common::bundle(&spec, 11, Precision::Fp32);
    let mut engine = Engine::load(&fx.bundle).unwrap();
    for ep in &common::golden(&fx.run) {
        engine.reset(&ep.instruction).unwrap();
        let e = engine.step(&ep.images[0]).unwrap_err();
        assert!(
            matches!(e, EngineError::NoLastCommand { horizon: 4 }),
            "the first tick needs the arm's position, not a guess: {e}"
        );
        let mut last = ep.start_joints.clone().expect("golden has start_joints");
        for (t, (img, want)) in ep.images.iter().zip(&ep.actions).enumerate() {
            let cmd = engine.step_from(img, &last).unwrap().to_vec();
            let raw = &engine.info().action[..want.len()];
            for (g, w) in raw.iter().zip(want) {
                assert!(
                    (g - w).abs() <= 1e-4,
                    "tick {t}: raw {raw:?} vs golden {want:?}"
                );
            }
            for (j, l) in last.iter().enumerate() {
                let step = l + (raw[j] - l) / 4.0;
                assert!((cmd[j] - step).abs() < 1e-6, "tick {t} joint {j}");
            }
            let j = last.len();
            last.copy_from_slice(&cmd[..j]);
        }
    }
    let e = engine
        .step_from(&[0u8; 3 * 32 * 32], &[f32::NAN, 0.0, 0.0])
        .unwrap_err();
    assert!(matches!(e, EngineError::LastCommand { .. }), "{e}");
}

#[test]
fn a_chunked_bundle_acts_on_the_mean_of_every_chunk_and_matches_golden() {
    // action_chunk 3: the act graph predicts 3 actions per tick and each tick acts on the mean of
    // the predictions made for it (the golden's `act.action`), which is what is sent and fed back.
    let spec = ModelSpec {
        action_chunk: 3,
        ..tiny_spec()
    };
    let fx = common::bundle(&spec, 19, Precision::Fp32);
    let episodes = common::golden(&fx.run);
    let mut engine = Engine::load(&fx.bundle).unwrap();
    assert!(max_error(&mut engine, &episodes) <= 1e-4);
    // The mean is not the newest chunk's first action, so acting on that alone would fail above.
    let bytes = std::fs::read(fx.run.join("golden.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let chunks =
        dynamind_exporter::weights::f32_values(st.tensor("ep0.act.action_chunk").unwrap().data());
    let a = spec.action_dim();
    let first_of_newest = |t: usize| chunks[t * 3 * a];
    let ep = &episodes[0];
    assert!(
        (1..ep.actions.len()).any(|t| (ep.actions[t][0] - first_of_newest(t)).abs() > 1e-3),
        "the golden mean equals the newest chunk's first action on every tick"
    );
    // A spec that claims chunks its act graph does not output is refused at load, by name.
    let msg = refused_with_spec("action_chunk", serde_json::json!(3)).to_string();
    assert!(
        msg.contains("act.outputs") && msg.contains("action_chunk"),
        "{msg}"
    );
}

#[test]
fn reset_between_episodes_gives_identical_actions() {
    let fx = common::bundle(&tiny_spec(), 8, Precision::Fp32);
    let ep = &common::golden(&fx.run)[0];
    let mut engine = Engine::load(&fx.bundle).unwrap();
    let run = |engine: &mut Engine| {
        engine.reset(&ep.instruction).unwrap();
        ep.images
            .iter()
            .map(|i| engine.step(i).unwrap().to_vec())
            .collect::<Vec<_>>()
    };
    let first = run(&mut engine);
    assert_eq!(first, run(&mut engine), "state leaked across reset");
}

#[test]
fn bc_and_language_goal_variants_match_too() {
    for variant in [Variant::Bc, Variant::LanguageGoal] {
        let mut spec = tiny_spec();
        spec.variant = variant;
        let fx = common::bundle(&spec, 9, Precision::Fp32);
        let mut engine = Engine::load(&fx.bundle).unwrap();
        let err = max_error(&mut engine, &common::golden(&fx.run));
        assert!(err <= 1e-4, "{variant:?}: max abs action error {err}");
    }
}

#[test]
fn int8_bundle_is_within_the_exporter_gate() {
    let fx = common::bundle(&tiny_spec(), 7, Precision::Int8);
    let mut engine = Engine::load(&fx.bundle).unwrap();
    assert_eq!(engine.precision(), Precision::Int8);
    let err = max_error(&mut engine, &common::golden(&fx.run));
    let gate = dynamind_exporter::ExportOptions::default().int8_max_abs_error;
    assert!(err <= gate, "int8 max abs action error {err} > gate {gate}");
}

#[test]
fn tampered_graph_file_is_refused_naming_the_file() {
    let fx = common::bundle(&tiny_spec(), 7, Precision::Fp32);
    let path = fx.bundle.join("act.onnx");
    let mut bytes = std::fs::read(&path).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 0xFF;
    std::fs::write(&path, bytes).unwrap();
    let e = Engine::load(&fx.bundle).err().expect("must refuse");
    let msg = e.to_string();
    assert!(matches!(e, EngineError::Bundle { .. }), "{msg}");
    assert!(msg.contains("act.onnx") && msg.contains("SHA-256"), "{msg}");
}

#[test]
fn a_manifest_spec_the_runtime_cannot_run_is_refused_by_field() {
    for (field, value) in [
        ("weighting", serde_json::json!("random_frame")),
        ("proprio", serde_json::json!("residual")),
    ] {
        let e = refused_with_spec(field, value);
        let msg = e.to_string();
        assert!(matches!(e, EngineError::Bundle { .. }), "{msg}");
        assert!(msg.contains(&format!("spec.{field}")), "{field}: {msg}");
    }
}

#[test]
fn a_film_bundle_feeds_each_episodes_instruction_to_the_frame_graph() {
    // The two golden episodes have different instructions, and a FiLM encoder's embedding
    // depends on it: the actions match only if `reset` hands each episode's q to the frame graph.
    let spec = ModelSpec {
        encoder_film: true,
        ..tiny_spec()
    };
    for (precision, bound) in [
        (Precision::Fp32, 1e-4),
        (
            Precision::Int8,
            dynamind_exporter::ExportOptions::default().int8_max_abs_error,
        ),
    ] {
        let fx = common::bundle(&spec, 13, precision);
        let mut engine = Engine::load(&fx.bundle).unwrap();
        let episodes = common::golden(&fx.run);
        assert_ne!(episodes[0].instruction, episodes[1].instruction);
        let err = max_error(&mut engine, &episodes);
        assert!(err <= bound, "{precision:?}: max abs action error {err}");
        if precision == Precision::Fp32 {
            // The same frames under the other episode's instruction act differently.
            let ep = &episodes[0];
            engine.reset(&episodes[1].instruction).unwrap();
            let moved = ep
                .images
                .iter()
                .zip(&ep.actions)
                .map(|(img, want)| {
                    let got = engine.step(img).unwrap();
                    got.iter()
                        .zip(want)
                        .map(|(g, w)| (g - w).abs())
                        .fold(0f32, f32::max)
                })
                .fold(0f32, f32::max);
            assert!(
                moved > 1e-3,
                "the instruction moved the actions by only {moved}"
            );
        }
    }
    // A manifest that claims FiLM for a frame graph without the instruction input is refused.
    let msg = refused_with_spec("encoder_film", serde_json::json!(true)).to_string();
    assert!(
        msg.contains("frame.inputs") && msg.contains("instruction"),
        "{msg}"
    );
}

#[test]
fn missing_bundle_and_wrong_image_size_are_clear_errors() {
    let e = Engine::load(std::path::Path::new("/nonexistent/bundle"))
        .err()
        .unwrap();
    assert!(e.to_string().contains("manifest.json"), "{e}");
    let fx = common::bundle(&tiny_spec(), 7, Precision::Fp32);
    let mut engine = Engine::load(&fx.bundle).unwrap();
    let e = engine.step(&[0u8; 10]).unwrap_err();
    assert!(e.to_string().contains("10 bytes"), "{e}");
}
