//! The vertical slice through the real binaries and files, from nothing: sim demonstrations →
//! `dynamind-train fit` (a small spec, a few steps) → `dynamind-export --precision int8` (its
//! parity gates on the fresh golden) → the runtime engine on the trainer's golden episode →
//! `dynamind demo --bundle` driving the sim arm over the virtual CAN bus, whose every sent frame
//! must decode and respect the arm's limits.
//!
//! The binaries are the workspace's own, found beside this test's executable (`cargo test
//! --workspace` builds every package's binaries before it runs a test).

use dynamind_firmware_config::model::{Manifest, Precision};
use dynamind_firmware_config::protocol::Message;
use dynamind_runtime::can::recorder::parse_log;
use dynamind_runtime::engine::Engine;
use dynamind_sim::camera::Camera;
use dynamind_sim::dataset::{Split, record};
use dynamind_sim::tasks::TaskFamily;
use dynamind_trainer::model::tiny_spec;
use dynamind_trainer::train::TrainConfig;
use embedded_can::Frame as _;
use std::path::Path;
use std::process::Command;

fn bin(name: &str) -> Command {
    // target/debug/deps/vertical_slice-HASH → target/debug/NAME
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().and_then(Path::parent).unwrap().join(name);
    assert!(
        path.is_file(),
        "{} not built: run `cargo test --workspace` (or `cargo build --workspace --bins` first)",
        path.display()
    );
    Command::new(path)
}

fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let text =
        String::from_utf8_lossy(&out.stdout).to_string() + &String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{cmd:?} failed:\n{text}");
    text
}

/// The golden episode 0 as the trainer wrote it: instruction, images, actions.
fn golden_episode(path: &Path) -> (String, Vec<Vec<u8>>, Vec<Vec<f32>>) {
    let bytes = std::fs::read(path).unwrap();
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let instruction = meta.metadata().as_ref().unwrap()["ep0.instruction"].clone();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let images = st.tensor("ep0.frame.image").unwrap();
    let t = images.shape()[0];
    let frame_len = images.data().len() / t;
    let images = images
        .data()
        .chunks(frame_len)
        .map(<[u8]>::to_vec)
        .collect();
    let actions = st.tensor("ep0.act.action").unwrap();
    let a = actions.shape()[1];
    let actions = actions
        .data()
        .chunks(4 * a)
        .map(|row| {
            row.chunks(4)
                .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
                .collect()
        })
        .collect();
    (instruction, images, actions)
}

#[test]
fn sim_data_trains_exports_to_int8_and_drives_the_sim_arm_over_can() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, run, bundle) = (
        tmp.path().join("data"),
        tmp.path().join("run"),
        tmp.path().join("bundle"),
    );
    let cfg = dynamind_sim::default_config();

    // 1. Demonstrations from the sim's scripted expert, in the data set format of CONTRACTS §1.
    let mut spec = tiny_spec();
    spec.joints = u8::try_from(cfg.arm.joints.len()).unwrap();
    // The default's action chunks: the act graph predicts k actions and each tick acts on the
    // mean of every chunk's prediction for it, through every stage below.
    spec.action_chunk = dynamind_firmware_config::model::ModelSpec::demo().action_chunk;
    let camera = Camera::new(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    record(
        &data,
        &cfg,
        &[TaskFamily::Reach],
        4,
        7,
        camera,
        Split::Train,
    )
    .unwrap();

    // 2. Train a few steps through the trainer's CLI.
    let mut tc = TrainConfig::new(spec.clone(), 6, 0);
    tc.batch = 2;
    tc.segment_frames = 8;
    let conf = tmp.path().join("train.json");
    std::fs::write(&conf, serde_json::to_string_pretty(&tc).unwrap()).unwrap();
    run_ok(
        bin("dynamind-train")
            .args(["fit", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(&run)
            .args(["--steps", "6", "--seed", "0", "--config"])
            .arg(&conf),
    );

    // 3. Export int8; the exporter refuses (non-zero exit) if a graph misses its parity gate on
    //    the golden the trainer just wrote.
    run_ok(
        bin("dynamind-export")
            .arg("--run")
            .arg(&run)
            .arg("--out")
            .arg(&bundle)
            .args(["--precision", "int8", "--calibration", "golden"])
            .args(["--latency-runs", "0"]),
    );
    let manifest = Manifest::read(&bundle).unwrap();
    assert_eq!(manifest.precision, Precision::Int8);
    assert_eq!(
        manifest.spec, spec,
        "the bundle carries the spec it was trained with"
    );

    // 4. The runtime's engine on the trainer's golden episode, tick by tick: its actions stay
    //    within twice the exporter's per-graph int8 gate (errors compound through the rings).
    let (instruction, images, want) = golden_episode(&run.join("golden.safetensors"));
    let mut engine = Engine::load(&bundle).unwrap();
    engine.reset(&instruction).unwrap();
    let gate = dynamind_exporter::ExportOptions::default().int8_max_abs_error;
    for (t, (img, want)) in images.iter().zip(&want).enumerate() {
        let got = engine.step(img).unwrap();
        let joints = usize::from(spec.joints);
        for (j, (g, w)) in got[..joints].iter().zip(&want[..joints]).enumerate() {
            assert!(
                (g - w).abs() <= 2.0 * gate,
                "tick {t} joint {j}: runtime {g} vs trainer {w}"
            );
        }
    }

    // 5. The demo with this bundle: the runtime drives the sim arm over the virtual CAN bus.
    let dump = tmp.path().join("demo.log");
    let json = tmp.path().join("demo.json");
    run_ok(
        bin("dynamind")
            .args(["demo", "--bundle"])
            .arg(&bundle)
            .args(["--episodes", "1", "--families", "reach", "--candump"])
            .arg(&dump)
            .arg("--json")
            .arg(&json),
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let ticks = report["episodes"][0]["ticks"].as_u64().unwrap();
    assert!(ticks > 0, "{report}");

    // Every frame on the bus decodes with the protocol; every joint command stays inside the
    // joint's limits and moves at most max_step_rad per command.
    let log = parse_log(&std::fs::read_to_string(&dump).unwrap()).unwrap();
    let mut last: Vec<Option<f32>> = vec![None; cfg.arm.joints.len()];
    let mut commands = 0;
    for e in &log {
        let f = &e.frame;
        let msg = Message::decode(&cfg, f.raw_id(), f.is_extended(), f.data())
            .unwrap_or_else(|err| panic!("{}: {err}", e.time_us));
        if let Message::JointCommand { joint, repr } = msg {
            let j = &cfg.arm.joints[usize::from(joint)];
            let rad = j.lsb_to_rad(repr.position_lsb);
            let eps = 2e-5;
            assert!(
                rad >= j.min_position_rad - eps && rad <= j.max_position_rad + eps,
                "joint {joint} command {rad} outside limits"
            );
            if let (Some(prev), true) = (last[usize::from(joint)], repr.enable) {
                assert!(
                    (rad - prev).abs() <= j.max_step_rad + eps,
                    "joint {joint} stepped {} > {}",
                    (rad - prev).abs(),
                    j.max_step_rad
                );
            }
            last[usize::from(joint)] = Some(rad);
            commands += 1;
        }
    }
    let joints = cfg.arm.joints.len() as u64;
    assert!(
        commands as u64 >= ticks * joints / 2,
        "{commands} joint commands for {ticks} ticks of {joints} joints"
    );
}
