//! Controller ↔ arm sessions on the real bus: `dynamind run` (the demo int8 bundle) and
//! `dynamind-sim firmware` as two processes on vcan0, `candump -L -D -r 4194304` capturing.
//!
//! Runs in the aarch64 `ci/vcan/run.sh` guest, set up by `ci/vcan/session.sh` (which also runs the
//! in-process demo on the same seeds for the comparison):
//!
//! ```text
//! ci/vcan/session.sh        # cross build (dev profile), host demo, guest run, verdict
//! ```
//!
//! The firmware steps its world in lockstep with the controller's command sets (one 50 ms step
//! each, as `dynamind demo` does) and publishes the sim camera's view after every step on a Unix
//! socket; the runtime reads it (`--sim-camera`) and ticks on each frame (`--pace camera`), so an
//! episode is the same function of the seed as in the demo however slow the emulated CPU is.
//! The guest config slows only the clock-bound limits ([`guest_config`]); everything per tick is
//! the demo's.
//!
//! Verdicts, all from the guest's own output:
//! * episodes: success within 5 points of the in-process demo on the same seeds; every frame of
//!   each capture decodes and every command respects the configured limits; the controller
//!   heartbeat keeps its period; no frame of the runtime's own log is missing from the capture;
//! * fault cases: an e-stop sent with cansend latches within one tick (and a reset resumes); the
//!   firmware stops hearing heartbeats (runtime frozen with SIGSTOP) → it holds, and runs again
//!   after; `ip link set vcan0 down` mid-episode → the runtime reports it and holds, then recovers.

#[path = "vcan_capture.rs"]
#[allow(dead_code)]
mod capture;

use std::io::Read as _;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::thread::sleep;
use std::time::{Duration, Instant};

use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::protocol::{FaultCode, Message, NodeState, Source};
use dynamind_runtime::can::recorder::{LogEntry, parse_log};
use dynamind_sim::env::DemoEpisode;
use dynamind_sim::tasks::TaskFamily;
use embedded_can::Frame as _;

/// Where `ci/vcan/session.sh` puts the bundle and the in-process demo's results (`--data`).
const DATA: &str = "/data/episodes";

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
        && Path::new(DATA).join("demo-int8/manifest.json").exists()
        && on_path("dynamind")
        && on_path("dynamind-sim");
    if !ok {
        eprintln!(
            "SKIP: needs the ci/vcan/session.sh guest (vcan0, dynamind and dynamind-sim, {DATA})"
        );
    }
    ok
}

/// The example arm with only the clock-bound limits relaxed for an emulated CPU (engine tick
/// p50 62 ms alone, 45–190 ms with the firmware and candump beside it, max 750 ms, measured in
/// this guest): 1 Hz so the deadline budget can be 950 ms (a discarded late action would make the
/// episode differ from the demo's, which runs deadlines on simulated time) and the camera-paced
/// loop waits up to 1 s for a frame; feedback timeout 2 s (must exceed the period). Heartbeat
/// period and timeout, joint limits and max step per tick are the demo's.
fn guest_config(dir: &Path) -> (PathBuf, DeviceConfig) {
    let text = include_str!("../../firmware-config/examples/arm.toml");
    let bundle = Path::new(DATA).join("demo-int8");
    let text: String = text
        .lines()
        .map(|l| {
            let key = l.split('=').next().unwrap_or("").trim();
            match key {
                "bundle" => format!("bundle = {:?}", bundle.to_str().unwrap()),
                "rate_hz" => "rate_hz = 1".into(),
                "deadline_budget_us" => "deadline_budget_us = 950000".into(),
                "feedback_timeout_ms" => "feedback_timeout_ms = 2000".into(),
                _ => l.to_string(),
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    let path = dir.join("guest-arm.toml");
    std::fs::write(&path, &text).unwrap();
    let cfg = dynamind_firmware_config::load::from_toml_str(&text, &path).unwrap();
    cfg.validate().unwrap();
    (path, cfg)
}

fn signal(child: &Child, sig: &str) {
    let _ = Command::new("kill")
        .args([sig, &child.id().to_string()])
        .status();
}

fn read_all(child: &mut Child) -> String {
    let mut text = String::new();
    if let Some(out) = child.stdout.as_mut() {
        let _ = out.read_to_string(&mut text);
    }
    text
}

/// What one session left behind.
struct Session {
    capture: Vec<LogEntry>,
    runtime_log: Vec<LogEntry>,
    runtime_out: String,
    firmware_out: String,
    wall_s: f64,
}

/// One session: candump, then the firmware on demo episode `episode` (`SEED:FAMILY:INDEX`), then
/// the runtime following `instruction`; `during` runs while both are up (it gets the runtime's
/// process) and the session ends when the runtime exits (the episode's camera stream ended, or
/// `during` stopped it).
fn session(
    dir: &Path,
    config: &Path,
    episode: &str,
    instruction: &str,
    during: impl FnOnce(&Child),
) -> Session {
    let t0 = Instant::now();
    let sock = dir.join("camera.sock");
    let log = dir.join("runtime.log");
    let cap_path = dir.join("capture.log");
    // To a file, not a pipe: a full pipe would stall candump while the session runs.
    let mut dump = Command::new("candump")
        .args(["-L", "-D", "-r", "4194304", "vcan0"])
        .stdout(std::fs::File::create(&cap_path).unwrap())
        .spawn()
        .expect("candump");
    sleep(Duration::from_millis(100));
    // candump is listening once its socket shows in the kernel's receive list.
    let listening = Instant::now();
    while listening.elapsed() < Duration::from_secs(5)
        && !std::fs::read_to_string("/proc/net/can/rcvlist_all")
            .unwrap_or_default()
            .contains("vcan0")
    {
        sleep(Duration::from_millis(20));
    }
    let mut fw = Command::new("dynamind-sim")
        .args(["firmware", "--iface", "vcan0", "--config"])
        .arg(config)
        .arg("--camera-socket")
        .arg(&sock)
        .args(["--lockstep-step-ms", "50", "--demo-episode", episode])
        .args(["--duration-s", "600"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("dynamind-sim firmware");
    let mut rt = Command::new("dynamind")
        .arg("run")
        .arg("--config")
        .arg(config)
        .arg("--sim-camera")
        .arg(&sock)
        .args([
            "--pace",
            "camera",
            "--instruction",
            instruction,
            "--candump",
        ])
        .arg(&log)
        .stdout(Stdio::piped())
        .spawn()
        .expect("dynamind run");
    during(&rt);
    let runtime_out = read_all(&mut rt);
    let st = rt.wait().unwrap();
    signal(&fw, "-INT");
    let firmware_out = read_all(&mut fw);
    let fw_st = fw.wait().unwrap();
    sleep(Duration::from_millis(200));
    signal(&dump, "-INT");
    let _ = dump.wait();
    let text = std::fs::read_to_string(&cap_path).expect("candump's capture");
    print!("{runtime_out}{firmware_out}");
    assert!(st.success(), "dynamind run failed: {st}");
    assert!(fw_st.success(), "dynamind-sim firmware failed: {fw_st}");
    let rt_text = std::fs::read_to_string(&log).expect("runtime's candump log");
    Session {
        capture: parse_log(&text).expect("candump capture parses"),
        runtime_log: parse_log(&rt_text).expect("runtime log parses"),
        runtime_out,
        firmware_out,
        wall_s: t0.elapsed().as_secs_f64(),
    }
}

/// `key N` from the runtime's final stats line (e.g. `"no-frame"` → the count).
fn stat(out: &str, key: &str) -> u64 {
    let line = out
        .lines()
        .find(|l| l.starts_with("ticks "))
        .unwrap_or_else(|| panic!("no stats line in the runtime's output:\n{out}"));
    let at = line
        .find(&format!("{key} "))
        .unwrap_or_else(|| panic!("no {key:?} in {line}"));
    line[at + key.len() + 1..]
        .split(|c: char| !c.is_ascii_digit())
        .next()
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("{key:?} is not followed by a number in {line}"))
}

/// The frames of `capture` the controller sent: commands, its heartbeats, its faults.
fn controller_frames(cfg: &DeviceConfig, capture: &[LogEntry]) -> Vec<LogEntry> {
    capture
        .iter()
        .filter(|e| {
            let f = &e.frame;
            matches!(
                Message::decode(cfg, f.raw_id(), f.is_extended(), f.data()),
                Ok(Message::JointCommand { .. }
                    | Message::GripperCommand(_)
                    | Message::ControllerHeartbeat(_))
            ) || matches!(
                Message::decode(cfg, f.raw_id(), f.is_extended(), f.data()),
                Ok(Message::Fault(fr)) if fr.source == Source::Controller
            )
        })
        .cloned()
        .collect()
}

/// Prints a result line past libtest's output capture (a passing test's `println!` is swallowed),
/// so the guest's serial log carries every measurement.
fn report(line: &str) {
    use std::io::Write as _;
    let mut out = std::io::stdout().lock();
    let _ = writeln!(out, "{line}");
    let _ = out.flush();
}

/// Writes `text` to the guest's /out (it comes back to the host) when there is one.
fn keep(name: &str, text: &str) {
    if Path::new("/out").is_dir() {
        let _ = std::fs::write(Path::new("/out").join(name), text);
    }
}

#[test]
fn seeded_demo_episodes_over_the_bus_match_the_in_process_demo() {
    if !in_guest() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (config, cfg) = guest_config(dir.path());
    // What the host's in-process demo ran: `SEED FAMILY EPISODES` and its results.
    let args = std::fs::read_to_string(Path::new(DATA).join("demo-args")).unwrap();
    let [seed, family, n] = args.split_whitespace().collect::<Vec<_>>()[..] else {
        panic!("demo-args: expected `SEED FAMILY EPISODES`, got {args:?}");
    };
    let (seed, n): (u64, usize) = (seed.parse().unwrap(), n.parse().unwrap());
    let family: TaskFamily = family.parse().unwrap();
    let expected: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(Path::new(DATA).join("expected.json")).unwrap(),
    )
    .unwrap();
    let want = expected["episodes"].as_array().unwrap();
    assert_eq!(want.len(), n, "the demo ran {} episodes", want.len());
    assert!(n >= 10, "at least 10 episodes");
    let mut summary = String::new();
    let (mut ok_bus, mut ok_demo, mut same) = (0, 0, 0);
    let (mut frames, mut logged, mut missing_total, mut controller_sent) = (0, 0, 0, 0);
    let t0 = Instant::now();
    for (i, w) in want.iter().enumerate() {
        let ep = DemoEpisode::new(seed, family, i);
        assert_eq!(
            w["seed"].as_u64(),
            Some(ep.world_seed),
            "episode {i}: the demo's layout differs from DemoEpisode"
        );
        let s = session(
            dir.path(),
            &config,
            &format!("{seed}:{}:{i}", family.name()),
            &ep.instruction(),
            |_| {},
        );
        let line = s
            .firmware_out
            .lines()
            .find(|l| l.starts_with("EPISODE "))
            .unwrap_or_else(|| panic!("episode {i}: the firmware reported no outcome"));
        let success = line.contains("success=true");
        let ticks: usize = line
            .split_whitespace()
            .find_map(|kv| kv.strip_prefix("ticks="))
            .and_then(|t| t.parse().ok())
            .unwrap();
        let (demo_success, demo_ticks) = (
            w["success"].as_bool().unwrap(),
            w["ticks"].as_u64().unwrap() as usize,
        );
        ok_bus += usize::from(success);
        ok_demo += usize::from(demo_success);
        same += usize::from(success == demo_success && ticks == demo_ticks);
        let v = capture::check_capture(&cfg, &s.capture);
        let missing = capture::missing_from_capture(&s.runtime_log, &s.capture);
        // And the other way: every frame the controller put on the bus (commands, heartbeats from
        // the heartbeat thread, its faults) is in its own log.
        let unlogged =
            capture::missing_from_capture(&controller_frames(&cfg, &s.capture), &s.runtime_log);
        frames += s.capture.len();
        logged += s.runtime_log.len();
        missing_total += missing.len();
        let rec = format!(
            "VCAN-EPISODE {i} task={} success={success} ticks={ticks} demo_success={demo_success} demo_ticks={demo_ticks} \
             wall_s={:.1} tick_us_p50={} p99={} max={} late={} no_frame={} stale={} frames={} runtime_log={} missing={} commands={} heartbeat_gap_ms median={:.1} max={:.1} problems={}\n",
            ep.task.id(),
            s.wall_s,
            stat(&s.runtime_out, "tick µs p50"),
            stat(&s.runtime_out, "p99"),
            stat(&s.runtime_out, "max"),
            stat(&s.runtime_out, "late"),
            stat(&s.runtime_out, "no-frame"),
            stat(&s.runtime_out, "stale frames"),
            s.capture.len(),
            s.runtime_log.len(),
            missing.len(),
            v.commands,
            v.heartbeat_gap_ms.0,
            v.heartbeat_gap_ms.1,
            v.problems.len()
        );
        report(rec.trim_end());
        summary.push_str(&rec);
        assert!(v.commands > 0, "episode {i}: no commands");
        assert!(v.problems.is_empty(), "episode {i}: {:#?}", v.problems);
        assert!(missing.is_empty(), "episode {i}: {missing:#?}");
        assert!(
            unlogged.is_empty(),
            "episode {i}: sent but not logged: {unlogged:#?}"
        );
        controller_sent += controller_frames(&cfg, &s.capture).len();
    }
    let (rate_bus, rate_demo) = (
        100.0 * ok_bus as f64 / n as f64,
        100.0 * ok_demo as f64 / n as f64,
    );
    let total = format!(
        "VCAN-EPISODES n={n} success_bus={rate_bus:.0}% success_demo={rate_demo:.0}% identical_outcomes={same}/{n} \
         frames_captured={frames} runtime_logged={logged} missing={missing_total} controller_frames_on_bus={controller_sent} unlogged=0 wall_s={:.1}\n",
        t0.elapsed().as_secs_f64()
    );
    report(total.trim_end());
    summary.push_str(&total);
    keep("episodes.txt", &summary);
    assert!(
        (rate_bus - rate_demo).abs() <= 5.0,
        "success over the bus {rate_bus:.0} % vs the in-process demo {rate_demo:.0} %"
    );
}

/// A long episode for the fault cases (a composite task: 240 ticks or more), its instruction.
fn fault_episode() -> (String, String) {
    let ep = DemoEpisode::new(7, TaskFamily::Composite, 0);
    (
        format!("7:{}:0", TaskFamily::Composite.name()),
        ep.instruction(),
    )
}

/// Waits until the runtime's commands are on the bus (its policy is in control).
fn wait_for_commands(cfg: &DeviceConfig) {
    use socketcan::{EmbeddedFrame, Socket};
    let peer = socketcan::CanSocket::open("vcan0").unwrap();
    let t0 = Instant::now();
    let gripper = cfg.arm.gripper.command_id;
    loop {
        assert!(
            t0.elapsed() < Duration::from_secs(60),
            "the runtime never sent a command"
        );
        if let Ok(f) = peer.read_frame_timeout(Duration::from_millis(200))
            && let socketcan::Id::Standard(id) = f.id()
            && u32::from(id.as_raw()) == gripper
        {
            return;
        }
    }
}

#[test]
fn cansend_estop_latches_within_one_tick_and_a_reset_resumes() {
    if !in_guest() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (config, cfg) = guest_config(dir.path());
    let (episode, instruction) = fault_episode();
    let estop = |cmd: &str| {
        let st = Command::new("cansend")
            .args(["vcan0", &format!("{:03X}#{cmd}03", cfg.can.estop_id)])
            .status()
            .unwrap();
        assert!(st.success());
    };
    let s = session(dir.path(), &config, &episode, &instruction, |rt| {
        wait_for_commands(&cfg);
        sleep(Duration::from_millis(1000));
        estop("01"); // stop, source operator
        sleep(Duration::from_millis(1500));
        estop("02"); // reset
        sleep(Duration::from_millis(2000));
        signal(rt, "-INT");
    });
    keep("estop.log", &render(&s.capture));
    let problems = capture::check_estop_latch(&cfg, &s.capture);
    assert!(problems.is_empty(), "{problems:#?}");
    assert_eq!(stat(&s.runtime_out, "e-stops"), 1, "{}", s.runtime_out);
    // After the reset the policy drives again: heartbeats say Running and joint targets move.
    let msgs = capture::decoded(&cfg, &s.capture);
    let t_reset = msgs
        .iter()
        .find_map(|(t, m)| {
            matches!(m, Message::EStop(r) if r.command == dynamind_firmware_config::protocol::EStopCommand::Reset)
                .then_some(*t)
        })
        .expect("the reset frame in the capture");
    // Within one tick of the loop: the loop reads the bus again before every enabled frame, so
    // until the reset at most the one frame being written as the e-stop landed follows it enabled
    // (CI on the emulated aarch64 box once saw a whole command, 4 frames in 0.4–1.0 ms, when the
    // loop looked only before the first).
    let t_stop = msgs
        .iter()
        .find_map(|(t, m)| {
            matches!(m, Message::EStop(r) if r.command == dynamind_firmware_config::protocol::EStopCommand::Stop)
                .then_some(*t)
        })
        .expect("the e-stop frame in the capture");
    let enabled_after: Vec<u64> = msgs
        .iter()
        .filter_map(|(t, m)| {
            let enable = match m {
                Message::JointCommand { repr, .. } => repr.enable,
                Message::GripperCommand(g) => g.enable,
                _ => return None,
            };
            (*t > t_stop && *t < t_reset && enable).then(|| *t - t_stop)
        })
        .collect();
    assert!(
        enabled_after.len() <= 1,
        "enabled commands {enabled_after:?} µs after the e-stop"
    );
    let first_estopped_ms = msgs
        .iter()
        .find_map(|(t, m)| {
            (*t > t_stop
                && matches!(m, Message::ControllerHeartbeat(h) if h.state == NodeState::EStopped))
            .then(|| (*t - t_stop) as f64 / 1000.0)
        })
        .expect("no EStopped heartbeat");
    let running_after = msgs.iter().any(|(t, m)| {
        *t > t_reset
            && matches!(m, Message::ControllerHeartbeat(h) if h.state == NodeState::Running)
    });
    assert!(running_after, "the runtime never ran again after the reset");
    let targets_after: std::collections::HashSet<i32> = msgs
        .iter()
        .filter_map(|(t, m)| match m {
            Message::JointCommand { joint: 0, repr } if *t > t_reset && repr.enable => {
                Some(repr.position_lsb)
            }
            _ => None,
        })
        .collect();
    assert!(
        targets_after.len() > 1,
        "joint 0 never moved after the reset"
    );
    let missing = capture::missing_from_capture(&s.runtime_log, &s.capture);
    assert!(missing.is_empty(), "{missing:#?}");
    report(&format!(
        "VCAN-FAULT estop frames={} latched=yes first_estopped_heartbeat_ms={first_estopped_ms:.1} enabled_commands_after={} resumed=yes wall_s={:.1}",
        s.capture.len(),
        enabled_after.len(),
        s.wall_s
    ));
}

#[test]
fn a_frozen_runtime_makes_the_firmware_hold_and_both_recover() {
    if !in_guest() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (config, cfg) = guest_config(dir.path());
    let (episode, instruction) = fault_episode();
    let s = session(dir.path(), &config, &episode, &instruction, |rt| {
        wait_for_commands(&cfg);
        sleep(Duration::from_millis(1000));
        // The whole runtime stops (loop and heartbeat thread): the arm must hold on its own.
        signal(rt, "-STOP");
        sleep(Duration::from_millis(1500));
        signal(rt, "-CONT");
        sleep(Duration::from_millis(2500));
        signal(rt, "-INT");
    });
    keep("heartbeat-loss.log", &render(&s.capture));
    let (gaps, problems) = capture::check_heartbeat_loss_hold(&cfg, &s.capture);
    assert_eq!(gaps, 1, "exactly the provoked heartbeat gap");
    assert!(problems.is_empty(), "{problems:#?}");
    let msgs = capture::decoded(&cfg, &s.capture);
    let lost = msgs.iter().find_map(|(t, m)| match m {
        Message::Fault(f) if f.source == Source::Arm && f.code == FaultCode::HeartbeatLost => {
            Some(*t)
        }
        _ => None,
    });
    let t_lost = lost.expect("the firmware reported no HeartbeatLost fault");
    let arm_running_after = msgs.iter().any(|(t, m)| {
        *t > t_lost && matches!(m, Message::ArmHeartbeat(h) if h.state == NodeState::Running)
    });
    assert!(
        arm_running_after,
        "the arm never ran again after the heartbeats resumed"
    );
    let missing = capture::missing_from_capture(&s.runtime_log, &s.capture);
    assert!(missing.is_empty(), "{missing:#?}");
    report(&format!(
        "VCAN-FAULT heartbeat-loss frames={} gaps={gaps} arm_held=yes recovered=yes loop_stalls_reported={} wall_s={:.1}",
        s.capture.len(),
        stat(&s.runtime_out, "loop stalls"),
        s.wall_s
    ));
}

#[test]
fn link_down_mid_episode_holds_reports_and_recovers() {
    if !in_guest() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let (config, cfg) = guest_config(dir.path());
    let (episode, instruction) = fault_episode();
    let ip = |state: &str| {
        let st = Command::new("ip")
            .args(["link", "set", "vcan0", state])
            .status()
            .unwrap();
        assert!(st.success(), "ip link set vcan0 {state}");
    };
    let (mut t_down_wall, mut t_up_wall) = (None, None);
    let s = session(dir.path(), &config, &episode, &instruction, |rt| {
        wait_for_commands(&cfg);
        sleep(Duration::from_millis(1000));
        t_down_wall = Some(dynamind_runtime::can::recorder::wall_clock_us());
        ip("down");
        sleep(Duration::from_millis(1500));
        ip("up");
        t_up_wall = Some(dynamind_runtime::can::recorder::wall_clock_us());
        sleep(Duration::from_millis(3000));
        signal(rt, "-INT");
    });
    keep("link-down.log", &render(&s.capture));
    let (t_down, t_up) = (t_down_wall.unwrap(), t_up_wall.unwrap());
    assert!(
        stat(&s.runtime_out, "bus-down ticks") > 0,
        "the runtime never held for the downed bus:\n{}",
        s.runtime_out
    );
    assert!(stat(&s.runtime_out, "send errors") > 0);
    let msgs = capture::decoded(&cfg, &s.capture);
    // Reported once the bus carries frames again: the controller's InterfaceDown warning.
    let down_report = msgs.iter().find_map(|(t, m)| match m {
        Message::Fault(f)
            if f.source == Source::Controller && f.code == FaultCode::InterfaceDown =>
        {
            Some((*t, f.detail))
        }
        _ => None,
    });
    let (t_report, held_ticks) = down_report.expect("no InterfaceDown report from the runtime");
    assert!(t_report >= t_up, "reported before the link was up?");
    assert!(held_ticks > 0, "the report says it held for 0 ticks");
    // Recovered: the policy drives again (heartbeats Running, joint 0 targets change) after it.
    let running = msgs.iter().any(|(t, m)| {
        *t > t_report
            && matches!(m, Message::ControllerHeartbeat(h) if h.state == NodeState::Running)
    });
    assert!(
        running,
        "the runtime never ran again after the link came back"
    );
    let targets: std::collections::HashSet<i32> = msgs
        .iter()
        .filter_map(|(t, m)| match m {
            Message::JointCommand { joint: 0, repr } if *t > t_report && repr.enable => {
                Some(repr.position_lsb)
            }
            _ => None,
        })
        .collect();
    assert!(
        targets.len() > 1,
        "joint 0 never moved after the link came back"
    );
    // Nothing the runtime logged is missing, except what the kernel accepted and then dropped with
    // the link (the queue is flushed when it goes down): frames logged just before `down`.
    let log_in_window: Vec<LogEntry> = s
        .runtime_log
        .iter()
        .filter(|e| e.time_us + 200_000 >= t_down && e.time_us <= t_up)
        .cloned()
        .collect();
    let outside: Vec<LogEntry> = s
        .runtime_log
        .iter()
        .filter(|e| !(e.time_us + 200_000 >= t_down && e.time_us <= t_up))
        .cloned()
        .collect();
    let missing = capture::missing_from_capture(&outside, &s.capture);
    assert!(missing.is_empty(), "{missing:#?}");
    let lost_with_link = capture::missing_from_capture(&log_in_window, &s.capture).len();
    // Every command (the ones before and after the gap) respects the limits, step per tick included.
    let v = capture::check_capture(&cfg, &s.capture);
    let real: Vec<_> = v
        .problems
        .iter()
        .filter(|p| !p.contains("heartbeat_timeout_ms"))
        .collect();
    assert!(real.is_empty(), "{real:#?}");
    report(&format!(
        "VCAN-FAULT link-down frames={} bus_down_ticks={} reported_held_ticks={held_ticks} recovered=yes lost_with_the_link={lost_with_link} wall_s={:.1}",
        s.capture.len(),
        stat(&s.runtime_out, "bus-down ticks"),
        s.wall_s
    ));
}

fn render(capture: &[LogEntry]) -> String {
    capture.iter().map(|e| format!("{e}\n")).collect()
}
