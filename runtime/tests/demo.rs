//! The demo loop end to end on a random-weight bundle (the trained bundle's success is measured
//! by `dynamind demo` itself): engine → safety → virtual bus → sim firmware → world → camera.

mod common;

use dynamind_exporter::fixture::tiny_spec;
use dynamind_firmware_config::model::Precision;
use dynamind_runtime::can::recorder::parse_log;
use dynamind_runtime::demo::{self, DemoOptions};
use dynamind_runtime::engine::Engine;
use dynamind_sim::tasks::TaskFamily;

#[test]
fn demo_loop_drives_the_sim_firmware_and_records_both_directions() {
    let fx = common::bundle(&tiny_spec(), 11, Precision::Fp32);
    let cfg = dynamind_sim::default_config();
    let mut engine = Engine::load(&fx.bundle).unwrap();
    let opts = DemoOptions {
        episodes_per_task: 1,
        seed: 5,
        families: vec![TaskFamily::Reach, TaskFamily::Push],
    };
    let mut candump = Vec::new();
    let mut trace = Vec::new();
    let mut seen = 0;
    let report = demo::run(
        &cfg,
        &mut engine,
        &opts,
        Some(&mut candump),
        Some(&mut trace),
        |_| seen += 1,
    )
    .unwrap();
    assert_eq!(seen, 2);
    assert_eq!(report.episodes.len(), 2);
    let ticks: usize = report.episodes.iter().map(|e| e.ticks).sum();
    assert!(ticks > 20, "{ticks}");
    assert_eq!(
        report.firmware_refused, 0,
        "the firmware accepted every command (heartbeat first)"
    );
    assert_eq!(report.engine_us.len(), ticks, "the engine ran every tick");
    // Runtime → arm: 3 joints + gripper + heartbeat per tick; arm → runtime: 4 feedback per tick.
    assert!(
        report.frames_sent >= 5 * ticks as u64,
        "{}",
        report.frames_sent
    );
    assert!(
        report.frames_received >= 4 * ticks as u64,
        "{}",
        report.frames_received
    );
    let log = parse_log(std::str::from_utf8(&candump).unwrap()).unwrap();
    assert_eq!(
        log.len() as u64,
        report.frames_sent + report.frames_received
    );
    assert!(
        log.windows(2).all(|w| w[0].time_us <= w[1].time_us),
        "timestamps ordered"
    );
    let trace = String::from_utf8(trace).unwrap();
    assert_eq!(trace.lines().count(), ticks);
    let first: serde_json::Value = serde_json::from_str(trace.lines().next().unwrap()).unwrap();
    assert_eq!(first["goal_source"], "reasoned");
    assert!(first["command_rad"].as_array().unwrap().len() == 3);
    assert_eq!(
        first["action"].as_array().unwrap().len(),
        4,
        "raw action: 3 joints + gripper logit"
    );
    // Same seed, same episodes: the demo is deterministic.
    let again = demo::run(&cfg, &mut engine, &opts, None, None, |_| {}).unwrap();
    assert_eq!(again.episodes, report.episodes);
}

#[test]
fn demo_without_a_bundle_names_it_and_the_command_that_makes_it() {
    let out = common::dynamind()
        .args(["demo", "--bundle", "/nonexistent/demo-int8"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("/nonexistent/demo-int8") && err.contains("scripts/make-demo-bundle.sh"),
        "{err}"
    );
}

#[test]
fn check_and_run_report_config_errors_with_file_and_field() {
    let dir = tempfile::tempdir().unwrap();
    let text = include_str!("../../firmware-config/examples/arm.toml")
        .replace("rate_hz = 20", "rate_hz = 0");
    let path = dir.path().join("edge.toml");
    std::fs::write(&path, text).unwrap();
    for cmd in ["check", "run"] {
        let out = common::dynamind()
            .args([cmd, "--config"])
            .arg(&path)
            .output()
            .unwrap();
        assert!(!out.status.success(), "{cmd}");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            err.contains("edge.toml") && err.contains("rate_hz"),
            "{cmd}: {err}"
        );
    }
}

#[test]
fn check_prints_the_frames_it_would_send() {
    let fx = common::bundle(&tiny_spec(), 12, Precision::Fp32);
    let dir = tempfile::tempdir().unwrap();
    let text = include_str!("../../firmware-config/examples/arm.toml").replace(
        "../../runtime/bundles/demo-int8",
        fx.bundle.to_str().unwrap(),
    );
    let path = dir.path().join("edge.toml");
    std::fs::write(&path, text).unwrap();
    let stdout = common::stdout_ok(common::dynamind().args(["check", "--config"]).arg(&path));
    // Heartbeat, 3 joint commands and the gripper, then hold + disable + shutdown fault + heartbeat.
    assert!(stdout.contains("vcan0 700#"), "{stdout}");
    assert_eq!(stdout.matches("vcan0 101#").count(), 3, "{stdout}");
    assert!(
        stdout.contains("JointCommand") && stdout.contains("Shutdown"),
        "{stdout}"
    );
}

#[test]
fn replay_decodes_a_log_and_flags_undecodable_frames() {
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("bus.log");
    std::fs::write(
        &log,
        "(1700000000.000000) vcan0 700#0002\n(1700000000.050000) vcan0 181#0102\n",
    )
    .unwrap();
    let cfg = dir.path().join("arm.toml");
    std::fs::write(
        &cfg,
        include_str!("../../firmware-config/examples/arm.toml"),
    )
    .unwrap();
    let out = common::dynamind()
        .arg("replay")
        .arg(&log)
        .arg("--config")
        .arg(&cfg)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{stdout}");
    assert!(
        stdout.contains("ControllerHeartbeat")
            && stdout.contains("2 frames")
            && stdout.contains("1 that do not decode"),
        "{stdout}"
    );
    std::fs::write(&log, "(1700000000.000000) vcan0 700#0002\nnot a line\n").unwrap();
    let out = common::dynamind().arg("replay").arg(&log).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success() && err.contains("line 2"), "{err}");
}

#[test]
fn demo_episode_layout_matches_the_trainers_eval() {
    // runs/demo/eval.json is what `dynamind-train eval` wrote; the demo must run the same tasks for
    // the same seed, or "demo success vs trainer eval" compares different worlds.
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../runs/demo/eval.json");
    let eval: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    assert_eq!(eval["held_out_phrasings"], false);
    let seed = eval["seed"].as_u64().unwrap();
    let n = eval["episodes_per_family"].as_u64().unwrap() as usize;
    for fam in eval["families"].as_array().unwrap() {
        let family: TaskFamily = fam["family"].as_str().unwrap().parse().unwrap();
        let opts = DemoOptions {
            episodes_per_task: n,
            seed,
            families: vec![family],
        };
        let total: usize = demo::episodes(&opts)
            .iter()
            .map(|e| e.1.subtasks.len())
            .sum();
        assert_eq!(
            total as u64,
            fam["subtasks_total"].as_u64().unwrap(),
            "{family:?}"
        );
    }
}
