//! A controller ↔ arm session on the real bus: `dynamind run` (int8 bundle) and
//! `dynamind-sim firmware` as two processes on vcan0, candump capturing.
//!
//! Runs in the `ci/vcan/run.sh` guest with both programs on PATH:
//!
//! ```text
//! cargo build -p dynamind-runtime -p dynamind-sim
//! ci/vcan/run.sh --arch x86_64 --tests "-p dynamind-runtime --test vcan_session" \
//!     --bin target/debug/dynamind --bin target/debug/dynamind-sim
//! ```
//!
//! The bundle is a random-weight tiny model exported to int8 by the exporter (the policy is not
//! trained, so this judges the bus, not task success); camera frames are rendered by the sim's
//! camera. Verdict from candump's capture: every frame decodes, every command respects the
//! configured limits, the heartbeat keeps its period, the runtime's own candump log is contained
//! in the capture; an operator e-stop sent with cansend latches within one tick.

#[path = "vcan_capture.rs"]
#[allow(dead_code)]
mod capture;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::thread::sleep;
use std::time::Duration;

use dynamind_exporter::{CalibrationSource, ExportOptions, export, fixture};
use dynamind_firmware_config::model::Precision;
use dynamind_runtime::can::recorder::parse_log;

fn on_path(prog: &str) -> bool {
    Command::new(prog)
        .arg("--help")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

fn in_guest() -> bool {
    let ok = std::env::var_os("VCAN_IFACE").is_some()
        && Path::new("/sys/class/net/vcan0").exists()
        && on_path("dynamind")
        && on_path("dynamind-sim");
    if !ok {
        eprintln!("SKIP: needs the ci/vcan/run.sh guest with dynamind and dynamind-sim (--bin)");
    }
    ok
}

/// Bundle, frames and config for one session, in a temp dir.
struct Setup {
    _dir: tempfile::TempDir,
    config: PathBuf,
    frames: PathBuf,
}

fn setup() -> Setup {
    let dir = tempfile::tempdir().unwrap();
    let spec = fixture::tiny_spec();
    let run = dir.path().join("run");
    let bundle = dir.path().join("bundle-int8");
    fixture::random_run(&run, &spec, 7).unwrap();
    let opts = ExportOptions {
        precision: Precision::Int8,
        calibration: Some(CalibrationSource::GoldenFrames),
        latency_runs: 0,
        ..ExportOptions::default()
    };
    export(&run, &bundle, &opts).expect("int8 export");
    // Camera frames of a real sim scene at the model's size.
    let cfg = capture::config();
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let task = dynamind_sim::tasks::Task::from_id("pick_place_bin/red").unwrap();
    let world = dynamind_sim::world::World::new(&cfg, &task, 0);
    let cam = dynamind_sim::camera::Camera::new(h, w);
    let mut chw = vec![0u8; cam.frame_len()];
    cam.render(&world, &mut chw);
    let mut rgb = vec![0u8; h * w * 3];
    for c in 0..3 {
        for p in 0..h * w {
            rgb[p * 3 + c] = chw[c * h * w + p];
        }
    }
    for i in 0..4 {
        let f = std::fs::File::create(frames.join(format!("f{i:03}.png"))).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), w as u32, h as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.write_header().unwrap().write_image_data(&rgb).unwrap();
    }
    let text = include_str!("../../firmware-config/examples/arm.toml");
    let text = text
        .lines()
        .map(|l| {
            if l.starts_with("bundle = ") {
                format!("bundle = {:?}", bundle.to_str().unwrap())
            } else {
                l.to_string()
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let config = dir.path().join("arm.toml");
    std::fs::write(&config, text).unwrap();
    Setup {
        _dir: dir,
        config,
        frames,
    }
}

fn spawn_candump() -> Child {
    let c = Command::new("candump")
        .args(["-L", "-r", "4194304", "vcan0"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("candump");
    sleep(Duration::from_millis(300));
    c
}

fn stop(child: &mut Child) {
    let _ = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status();
}

/// One session of `ticks`; `during` runs while both programs are up. Returns candump's capture
/// text and the runtime's own candump log text.
fn session(s: &Setup, ticks: u64, during: impl FnOnce()) -> (String, String) {
    let log = s._dir.path().join("runtime.log");
    let mut dump = spawn_candump();
    let mut fw = Command::new("dynamind-sim")
        .args(["firmware", "--iface", "vcan0", "--config"])
        .arg(&s.config)
        .args(["--duration-s", "120"])
        .spawn()
        .expect("dynamind-sim firmware");
    sleep(Duration::from_millis(500));
    let mut rt = Command::new("dynamind")
        .arg("run")
        .arg("--config")
        .arg(&s.config)
        .arg("--frames")
        .arg(&s.frames)
        .args(["--ticks", &ticks.to_string(), "--candump"])
        .arg(&log)
        .spawn()
        .expect("dynamind run");
    during();
    let st = rt.wait().unwrap();
    stop(&mut fw);
    let fw_st = fw.wait().unwrap();
    sleep(Duration::from_millis(200));
    stop(&mut dump);
    let mut text = String::new();
    std::io::Read::read_to_string(dump.stdout.as_mut().unwrap(), &mut text).unwrap();
    let _ = dump.wait();
    assert!(st.success(), "dynamind run failed: {st}");
    assert!(fw_st.success(), "dynamind-sim firmware failed: {fw_st}");
    let rt_log = std::fs::read_to_string(&log).expect("runtime's candump log");
    (text, rt_log)
}

#[test]
fn runtime_and_firmware_processes_drive_the_bus_within_limits() {
    if !in_guest() {
        return;
    }
    let s = setup();
    let cfg = capture::config();
    let (cap_text, rt_text) = session(&s, 80, || {});
    let cap = parse_log(&cap_text).expect("capture parses");
    let rt = parse_log(&rt_text).expect("runtime log parses");
    let v = capture::check_capture(&cfg, &cap);
    let missing = capture::missing_from_capture(&rt, &cap);
    println!(
        "VCAN-SESSION frames={} commands={} controller_heartbeats={} heartbeat_gap_ms median={:.1} max={:.1} runtime_log={} missing={}",
        v.frames,
        v.commands,
        v.controller_heartbeats,
        v.heartbeat_gap_ms.0,
        v.heartbeat_gap_ms.1,
        rt.len(),
        missing.len()
    );
    assert!(v.commands > 0, "the runtime sent no commands");
    assert!(v.problems.is_empty(), "{:#?}", v.problems);
    assert!(missing.is_empty(), "{missing:#?}");
}

#[test]
fn cansend_estop_mid_session_latches_within_one_tick() {
    if !in_guest() {
        return;
    }
    let s = setup();
    let cfg = capture::config();
    let hb_id = cfg.can.controller_heartbeat_id;
    let (cap_text, _) = session(&s, 120, || {
        // Only once the runtime is on the bus (its first heartbeat), plus a second of running.
        use socketcan::{EmbeddedFrame, Socket};
        let peer = socketcan::CanSocket::open("vcan0").unwrap();
        let t0 = std::time::Instant::now();
        loop {
            assert!(
                t0.elapsed() < Duration::from_secs(60),
                "the runtime never sent a heartbeat"
            );
            if let Ok(f) = peer.read_frame_timeout(Duration::from_millis(200))
                && let socketcan::Id::Standard(id) = f.id()
                && u32::from(id.as_raw()) == hb_id
            {
                break;
            }
        }
        sleep(Duration::from_millis(1000));
        let st = Command::new("cansend")
            .args(["vcan0", &format!("{:03X}#0103", cfg.can.estop_id)])
            .status()
            .unwrap();
        assert!(st.success());
    });
    let cap = parse_log(&cap_text).expect("capture parses");
    let problems = capture::check_estop_latch(&cfg, &cap);
    assert!(problems.is_empty(), "{problems:#?}");
}
