//! The verdict on a real-bus session: a candump capture of the controller and the arm talking.
//!
//! The episode run in the vcan guest (`ci/vcan/run.sh`, `dynamind-sim firmware` and `dynamind run`
//! as two processes on vcan0 with `candump -L -r 4194304` capturing) is judged by these checks:
//! every frame in the capture decodes with the protocol, every command respects the configured
//! limits (joint range, step per tick, velocity, gripper range and effort), the controller's
//! heartbeat keeps its period, and no frame of the runtime's own log is missing from the capture.
//!
//! Run on a capture: `VCAN_CAPTURE=candump.log VCAN_RUNTIME_LOG=runtime.log VCAN_CONFIG=arm.toml
//! cargo test -p dynamind-runtime --test vcan_capture -- capture_from_env`. The other tests check the
//! checker itself on hand-made captures, including ones that must fail.

use std::collections::HashMap;
use std::path::Path;

use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::protocol::{
    GripperCommand, GripperCommandRepr, Heartbeat, HeartbeatRepr, JointCommand, JointCommandRepr,
    Message, mm_to_um, n_to_cn,
};
use dynamind_runtime::can::Frame;
use dynamind_runtime::can::recorder::{LogEntry, parse_log};
use embedded_can::Frame as _;

/// Relative tolerance of the median heartbeat gap around `control.heartbeat_period_ms`.
const HEARTBEAT_TOLERANCE: f64 = 0.25;

/// What a capture contained and everything wrong with it.
#[derive(Debug, Default)]
struct Verdict {
    frames: usize,
    commands: usize,
    controller_heartbeats: usize,
    /// Median and largest gap between controller heartbeats (ms).
    heartbeat_gap_ms: (f64, f64),
    problems: Vec<String>,
}

fn check_capture(cfg: &DeviceConfig, capture: &[LogEntry]) -> Verdict {
    let mut v = Verdict {
        frames: capture.len(),
        ..Verdict::default()
    };
    let mut last_target: HashMap<u8, i32> = HashMap::new();
    let mut hb_times = Vec::new();
    for (n, e) in capture.iter().enumerate() {
        let f = &e.frame;
        let at = |what: String| format!("capture frame {} ({f}): {what}", n + 1);
        let msg = match Message::decode(cfg, f.raw_id(), f.is_extended(), f.data()) {
            Ok(m) => m,
            Err(err) => {
                v.problems.push(at(err.to_string()));
                continue;
            }
        };
        match msg {
            Message::JointCommand { joint, repr } => {
                v.commands += 1;
                let j = &cfg.arm.joints[usize::from(joint)];
                // One LSB of slack: the runtime rounds radians to the wire's fixed point.
                let (lo, hi) = (
                    j.rad_to_lsb(j.min_position_rad) - 1,
                    j.rad_to_lsb(j.max_position_rad) + 1,
                );
                if repr.position_lsb < lo || repr.position_lsb > hi {
                    v.problems.push(at(format!(
                        "joint {} target {:.4} rad outside [{}, {}]",
                        j.name,
                        j.lsb_to_rad(repr.position_lsb),
                        j.min_position_rad,
                        j.max_position_rad
                    )));
                }
                if let Some(prev) = last_target.insert(joint, repr.position_lsb) {
                    let step = (i64::from(repr.position_lsb) - i64::from(prev)).abs();
                    if step > i64::from(j.rad_to_lsb(j.max_step_rad)) + 1 {
                        v.problems.push(at(format!(
                            "joint {} step {:.4} rad > max_step_rad {}",
                            j.name,
                            j.lsb_to_rad(step as i32),
                            j.max_step_rad
                        )));
                    }
                }
                let vmax = (f64::from(j.max_velocity_rad_s) * 1000.0).round() as u32 + 1;
                if u32::from(repr.max_velocity_mrad_s) > vmax {
                    v.problems.push(at(format!(
                        "joint {} velocity limit {} mrad/s > max_velocity_rad_s {}",
                        j.name, repr.max_velocity_mrad_s, j.max_velocity_rad_s
                    )));
                }
            }
            Message::GripperCommand(g) => {
                v.commands += 1;
                let gc = &cfg.arm.gripper;
                let (lo, hi) = (mm_to_um(gc.min_opening_mm), mm_to_um(gc.max_opening_mm));
                if g.opening_um < lo || g.opening_um > hi {
                    v.problems.push(at(format!(
                        "gripper opening {} µm outside [{lo}, {hi}]",
                        g.opening_um
                    )));
                }
                if g.effort_cn > n_to_cn(gc.max_effort_n) {
                    v.problems.push(at(format!(
                        "gripper effort {} cN > max_effort_n {}",
                        g.effort_cn, gc.max_effort_n
                    )));
                }
            }
            Message::ControllerHeartbeat(_) => {
                v.controller_heartbeats += 1;
                hb_times.push(e.time_us);
            }
            _ => {}
        }
    }
    let mut gaps: Vec<f64> = hb_times
        .windows(2)
        .map(|w| (w[1] as f64 - w[0] as f64) / 1000.0)
        .collect();
    if gaps.is_empty() {
        v.problems
            .push("fewer than two controller heartbeats in the capture".into());
    } else {
        gaps.sort_by(f64::total_cmp);
        let (median, max) = (gaps[gaps.len() / 2], gaps[gaps.len() - 1]);
        v.heartbeat_gap_ms = (median, max);
        let period = f64::from(cfg.control.heartbeat_period_ms);
        if (median - period).abs() > HEARTBEAT_TOLERANCE * period {
            v.problems.push(format!(
                "controller heartbeat median gap {median:.1} ms, configured {period} ms ± {:.0} %",
                HEARTBEAT_TOLERANCE * 100.0
            ));
        }
        if max > f64::from(cfg.control.heartbeat_timeout_ms) {
            v.problems.push(format!(
                "controller heartbeat gap {max:.1} ms > heartbeat_timeout_ms {} (the arm would hold)",
                cfg.control.heartbeat_timeout_ms
            ));
        }
    }
    v
}

/// Frames of the runtime's own log that candump did not capture (as multisets: a frame logged
/// twice must be captured twice).
fn missing_from_capture(runtime_log: &[LogEntry], capture: &[LogEntry]) -> Vec<String> {
    // Keyed by the candump text of the frame (id, flags and data).
    let mut seen: HashMap<String, usize> = HashMap::new();
    for e in capture {
        *seen.entry(e.frame.to_string()).or_default() += 1;
    }
    let mut missing = Vec::new();
    for (n, e) in runtime_log.iter().enumerate() {
        match seen.get_mut(&e.frame.to_string()) {
            Some(c) if *c > 0 => *c -= 1,
            _ => missing.push(format!(
                "runtime log line {}: {} not in candump's capture",
                n + 1,
                e.frame
            )),
        }
    }
    missing
}

// ----- the checker on hand-made captures ---------------------------------------------------

fn config() -> DeviceConfig {
    let text = include_str!("../../firmware-config/examples/arm.toml");
    dynamind_firmware_config::load::from_toml_str(text, Path::new("arm.toml")).unwrap()
}

fn entry(time_us: u64, id: u32, data: &[u8]) -> LogEntry {
    LogEntry {
        time_us,
        iface: "vcan0".into(),
        frame: Frame::from_raw(id, false, data).unwrap(),
    }
}

fn joint_cmd(cfg: &DeviceConfig, t: u64, joint: usize, rad: f32, seq: u8) -> LogEntry {
    let j = &cfg.arm.joints[joint];
    let repr = JointCommandRepr {
        position_lsb: j.rad_to_lsb(rad),
        max_velocity_mrad_s: 0,
        sequence: seq,
        enable: true,
    };
    let mut buf = [0u8; 8];
    repr.emit(&mut JointCommand::new_unchecked(&mut buf[..]));
    entry(t, j.command_id, &buf)
}

fn heartbeat(cfg: &DeviceConfig, t: u64, seq: u8) -> LogEntry {
    let mut buf = [0u8; 2];
    let repr = HeartbeatRepr {
        sequence: seq,
        state: dynamind_firmware_config::protocol::NodeState::Running,
    };
    repr.emit(&mut Heartbeat::new_unchecked(&mut buf[..]));
    entry(t, cfg.can.controller_heartbeat_id, &buf)
}

/// A clean session: 20 ticks at the configured rate, small steps, heartbeats on time.
fn good_session(cfg: &DeviceConfig) -> Vec<LogEntry> {
    let period_us = u64::from(cfg.control.period_us());
    let hb_us = u64::from(cfg.control.heartbeat_period_ms) * 1000;
    let mut log = Vec::new();
    for tick in 0..20u64 {
        let t = 1_700_000_000_000_000 + tick * period_us;
        for j in 0..cfg.arm.joints.len() {
            log.push(joint_cmd(cfg, t, j, 0.05 * tick as f32, tick as u8));
        }
        let mut buf = [0u8; 8];
        GripperCommandRepr {
            opening_um: mm_to_um(40.0),
            effort_cn: n_to_cn(20.0),
            sequence: tick as u8,
            enable: true,
        }
        .emit(&mut GripperCommand::new_unchecked(&mut buf[..]));
        log.push(entry(t, cfg.arm.gripper.command_id, &buf));
        if (tick * period_us) % hb_us == 0 {
            log.push(heartbeat(cfg, t, tick as u8));
        }
    }
    log
}

#[test]
fn a_clean_session_passes() {
    let cfg = config();
    let v = check_capture(&cfg, &good_session(&cfg));
    assert!(v.problems.is_empty(), "{:#?}", v.problems);
    assert_eq!(v.commands, 20 * (cfg.arm.joints.len() + 1));
    assert!(v.controller_heartbeats >= 10);
    assert!((v.heartbeat_gap_ms.0 - f64::from(cfg.control.heartbeat_period_ms)).abs() < 1.0);
}

#[test]
fn a_step_over_max_step_rad_is_caught() {
    let cfg = config();
    let mut log = good_session(&cfg);
    let j = &cfg.arm.joints[1];
    // Joint 1's last command jumps by twice its max step.
    let last = log
        .iter()
        .rposition(|e| e.frame.raw_id() == j.command_id)
        .unwrap();
    log[last] = joint_cmd(
        &cfg,
        log[last].time_us,
        1,
        0.05 * 18.0 + 2.0 * j.max_step_rad,
        19,
    );
    let v = check_capture(&cfg, &log);
    assert_eq!(v.problems.len(), 1, "{:#?}", v.problems);
    assert!(
        v.problems[0].contains("step") && v.problems[0].contains(j.name.as_str()),
        "{}",
        v.problems[0]
    );
}

#[test]
fn out_of_range_target_undecodable_frame_and_late_heartbeat_are_caught() {
    let cfg = config();
    let mut log = good_session(&cfg);
    let j0 = &cfg.arm.joints[0];
    log.insert(
        0,
        joint_cmd(&cfg, log[0].time_us, 0, j0.max_position_rad + 0.01, 0),
    );
    log.push(entry(log.last().unwrap().time_us, 0x555, &[1])); // not a protocol id
    log.push(entry(
        log.last().unwrap().time_us,
        j0.command_id,
        &[1, 2, 3],
    )); // short payload
    // A 400 ms silence before one more heartbeat: over heartbeat_timeout_ms (250).
    let t = log.last().unwrap().time_us + 400_000;
    log.push(heartbeat(&cfg, t, 99));
    let v = check_capture(&cfg, &log);
    let all = v.problems.join("\n");
    assert!(all.contains("outside"), "{all}");
    assert!(all.contains("0x555"), "{all}");
    assert!(all.contains("heartbeat_timeout_ms"), "{all}");
    assert!(v.problems.len() >= 4, "{all}");
}

#[test]
fn a_frame_missing_from_candump_is_reported_once_per_copy() {
    let cfg = config();
    let capture = good_session(&cfg);
    let mut runtime_log = capture.clone();
    assert!(missing_from_capture(&runtime_log, &capture).is_empty());
    // The runtime logged one heartbeat twice, but the bus carried it once.
    runtime_log.push(
        runtime_log
            .iter()
            .find(|e| e.frame.raw_id() == 0x700)
            .unwrap()
            .clone(),
    );
    let missing = missing_from_capture(&runtime_log, &capture);
    assert_eq!(missing.len(), 1, "{missing:?}");
    assert!(missing[0].contains("700#"), "{}", missing[0]);
}

#[test]
fn capture_from_env() {
    let (Some(cap), Some(cfg_path)) = (
        std::env::var_os("VCAN_CAPTURE"),
        std::env::var_os("VCAN_CONFIG"),
    ) else {
        eprintln!(
            "SKIP: set VCAN_CAPTURE=candump.log and VCAN_CONFIG=arm.toml (optional VCAN_RUNTIME_LOG)"
        );
        return;
    };
    let cfg = dynamind_firmware_config::load::load(Path::new(&cfg_path)).expect("VCAN_CONFIG");
    let read = |p: &std::ffi::OsStr| {
        let text =
            std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.to_string_lossy()));
        parse_log(&text).unwrap_or_else(|e| panic!("{}: {e}", p.to_string_lossy()))
    };
    let capture = read(&cap);
    let v = check_capture(&cfg, &capture);
    let mut problems = v.problems.clone();
    if let Some(rl) = std::env::var_os("VCAN_RUNTIME_LOG") {
        problems.extend(missing_from_capture(&read(&rl), &capture));
    }
    println!(
        "VCAN-CAPTURE frames={} commands={} controller_heartbeats={} heartbeat_gap_ms_median={:.1} max={:.1} problems={}",
        v.frames,
        v.commands,
        v.controller_heartbeats,
        v.heartbeat_gap_ms.0,
        v.heartbeat_gap_ms.1,
        problems.len()
    );
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}
