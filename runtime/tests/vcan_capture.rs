//! The verdict on a real-bus session: a candump capture of the controller and the arm talking.
//!
//! The episode run in the vcan guest (`ci/vcan/run.sh`, `dynamind-sim firmware` and `dynamind run`
//! as two processes on vcan0 with `candump -L -r 4194304` capturing) is judged by these checks:
//! every frame in the capture decodes with the protocol, every command respects the configured
//! limits (joint range, step per tick, velocity, gripper range and effort), the controller's
//! heartbeat keeps its period, and no frame of the runtime's own log is missing from the capture.
//!
//! Run on a capture: `VCAN_CAPTURE=candump.log VCAN_RUNTIME_LOG=runtime.log VCAN_CONFIG=arm.toml
//! cargo test -p dynamind-runtime --test vcan_capture -- capture_from_env`; add `VCAN_EXPECT_ESTOP=1`
//! (an operator e-stop must latch within one tick) or `VCAN_EXPECT_HEARTBEAT_LOSS=1` (the arm must
//! hold while the controller is silent) for the fault-case runs. The other tests check the checker
//! itself on hand-made captures, including ones that must fail.

use std::collections::HashMap;
use std::path::Path;

use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::protocol::{
    EStop, EStopCommand, EStopRepr, GripperCommand, GripperCommandRepr, Heartbeat, HeartbeatRepr,
    JointCommand, JointCommandRepr, Message, NodeState, Source, mm_to_um, n_to_cn,
};
use dynamind_runtime::can::Frame;
use dynamind_runtime::can::recorder::{LogEntry, parse_log};
use embedded_can::Frame as _;

/// Relative tolerance of the median heartbeat gap around `control.heartbeat_period_ms`.
const HEARTBEAT_TOLERANCE: f64 = 0.25;

/// What a capture contained and everything wrong with it.
#[derive(Debug, Default)]
pub(crate) struct Verdict {
    pub(crate) frames: usize,
    pub(crate) commands: usize,
    pub(crate) controller_heartbeats: usize,
    /// Median and largest gap between controller heartbeats (ms).
    pub(crate) heartbeat_gap_ms: (f64, f64),
    pub(crate) problems: Vec<String>,
}

pub(crate) fn check_capture(cfg: &DeviceConfig, capture: &[LogEntry]) -> Verdict {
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
pub(crate) fn missing_from_capture(runtime_log: &[LogEntry], capture: &[LogEntry]) -> Vec<String> {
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

/// The frames of `capture` that decode with `cfg`'s protocol, with their times (others skipped:
/// the checks that need every frame to decode report those themselves).
pub(crate) fn decoded(cfg: &DeviceConfig, capture: &[LogEntry]) -> Vec<(u64, Message)> {
    capture
        .iter()
        .filter_map(|e| {
            let f = &e.frame;
            Message::decode(cfg, f.raw_id(), f.is_extended(), f.data())
                .ok()
                .map(|m| (e.time_us, m))
        })
        .collect()
}

/// Fault case "e-stop frame sent with cansend": within one control period of the first operator
/// stop, the controller's heartbeats say EStopped and no joint target moves again, until a reset.
/// Returns the problems found (empty = latched in time).
pub(crate) fn check_estop_latch(cfg: &DeviceConfig, capture: &[LogEntry]) -> Vec<String> {
    let decoded = decoded(cfg, capture);
    let Some(t_stop) = decoded.iter().find_map(|(t, m)| match m {
        Message::EStop(r) if r.command == EStopCommand::Stop && r.source == Source::Operator => {
            Some(*t)
        }
        _ => None,
    }) else {
        return vec!["no operator e-stop frame in the capture".into()];
    };
    let latched_by = t_stop + u64::from(cfg.control.period_us());
    let t_reset = decoded
        .iter()
        .find_map(|(t, m)| {
            matches!(m, Message::EStop(r) if r.command == EStopCommand::Reset && *t > t_stop)
                .then_some(*t)
        })
        .unwrap_or(u64::MAX);
    let mut problems = Vec::new();
    // The targets in force when the latch is due: none may change afterwards.
    let mut held: HashMap<u8, i32> = HashMap::new();
    for (_, m) in decoded.iter().filter(|(t, _)| *t < latched_by) {
        if let Message::JointCommand { joint, repr } = m {
            held.insert(*joint, repr.position_lsb);
        }
    }
    let mut heartbeats = 0;
    for (t, m) in decoded
        .iter()
        .filter(|(t, _)| *t >= latched_by && *t < t_reset)
    {
        let late_ms = (*t - t_stop) as f64 / 1000.0;
        match m {
            Message::ControllerHeartbeat(h) => {
                heartbeats += 1;
                if h.state != NodeState::EStopped {
                    problems.push(format!(
                        "{late_ms:.1} ms after the e-stop the controller reports {:?}",
                        h.state
                    ));
                }
            }
            Message::JointCommand { joint, repr } => {
                if let Some(prev) = held.insert(*joint, repr.position_lsb)
                    && prev != repr.position_lsb
                {
                    problems.push(format!(
                        "{late_ms:.1} ms after the e-stop joint {joint} still moves"
                    ));
                }
            }
            _ => {}
        }
    }
    if heartbeats == 0 {
        problems.push("no controller heartbeat after the e-stop: latch not observable".into());
    }
    problems
}

/// Fault case "the firmware stops hearing heartbeats": in every controller-heartbeat gap longer
/// than `heartbeat_timeout_ms`, the arm's heartbeats from timeout + two heartbeat periods on say
/// Holding (or a stronger stop). Returns (gaps found, problems).
pub(crate) fn check_heartbeat_loss_hold(
    cfg: &DeviceConfig,
    capture: &[LogEntry],
) -> (usize, Vec<String>) {
    let hb = |e: &LogEntry| {
        let f = &e.frame;
        match Message::decode(cfg, f.raw_id(), f.is_extended(), f.data()) {
            Ok(Message::ControllerHeartbeat(h)) => Some((true, e.time_us, h.state)),
            Ok(Message::ArmHeartbeat(h)) => Some((false, e.time_us, h.state)),
            _ => None,
        }
    };
    let beats: Vec<(bool, u64, NodeState)> = capture.iter().filter_map(hb).collect();
    let ctrl: Vec<u64> = beats.iter().filter(|b| b.0).map(|b| b.1).collect();
    let timeout_us = u64::from(cfg.control.heartbeat_timeout_ms) * 1000;
    let slack_us = 2 * u64::from(cfg.control.heartbeat_period_ms) * 1000;
    let mut gaps = 0;
    let mut problems = Vec::new();
    for w in ctrl.windows(2) {
        if w[1] - w[0] <= timeout_us {
            continue;
        }
        gaps += 1;
        let from = w[0] + timeout_us + slack_us;
        let arm: Vec<&(bool, u64, NodeState)> = beats
            .iter()
            .filter(|b| !b.0 && b.1 >= from && b.1 < w[1])
            .collect();
        if arm.is_empty() {
            problems.push(format!(
                "heartbeat gap at {} µs: no arm heartbeat to show it holds",
                w[0]
            ));
        }
        for b in arm {
            if !matches!(
                b.2,
                NodeState::Holding | NodeState::EStopped | NodeState::Fault
            ) {
                problems.push(format!(
                    "{:.1} ms without controller heartbeat the arm reports {:?}, not Holding",
                    (b.1 - w[0]) as f64 / 1000.0,
                    b.2
                ));
            }
        }
    }
    (gaps, problems)
}

// ----- the checker on hand-made captures ---------------------------------------------------

pub(crate) fn config() -> DeviceConfig {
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
    heartbeat_of(cfg.can.controller_heartbeat_id, t, seq, NodeState::Running)
}

fn heartbeat_of(id: u32, t: u64, seq: u8, state: NodeState) -> LogEntry {
    let mut buf = [0u8; 2];
    HeartbeatRepr {
        sequence: seq,
        state,
    }
    .emit(&mut Heartbeat::new_unchecked(&mut buf[..]));
    entry(t, id, &buf)
}

fn estop(cfg: &DeviceConfig, t: u64, command: EStopCommand) -> LogEntry {
    let mut buf = [0u8; 2];
    EStopRepr {
        command,
        source: Source::Operator,
    }
    .emit(&mut EStop::new_unchecked(&mut buf[..]));
    entry(t, cfg.can.estop_id, &buf)
}

/// Ticks of joint commands and controller heartbeats; `state(tick)` picks heartbeat state and
/// `target(tick)` the joint target.
fn ticks(
    cfg: &DeviceConfig,
    n: u64,
    target: impl Fn(u64) -> f32,
    state: impl Fn(u64) -> NodeState,
) -> Vec<LogEntry> {
    let period_us = u64::from(cfg.control.period_us());
    let mut log = Vec::new();
    for tick in 0..n {
        let t = 1_700_000_000_000_000 + tick * period_us;
        log.push(joint_cmd(cfg, t, 0, target(tick), tick as u8));
        log.push(heartbeat_of(
            cfg.can.controller_heartbeat_id,
            t,
            tick as u8,
            state(tick),
        ));
    }
    log
}

#[test]
fn estop_latched_within_one_tick_passes_and_a_late_latch_fails() {
    let cfg = config();
    let period_us = u64::from(cfg.control.period_us());
    let t0 = 1_700_000_000_000_000;
    // E-stop just after tick 5: from tick 6 on the runtime reports EStopped and holds 0.25 rad.
    let mut good = ticks(
        &cfg,
        15,
        |k| 0.05 * k.min(5) as f32,
        |k| {
            if k >= 6 {
                NodeState::EStopped
            } else {
                NodeState::Running
            }
        },
    );
    let at = good
        .iter()
        .position(|e| e.time_us > t0 + 5 * period_us)
        .unwrap();
    good.insert(at, estop(&cfg, t0 + 5 * period_us + 10, EStopCommand::Stop));
    assert_eq!(check_estop_latch(&cfg, &good), Vec::<String>::new());
    // Latching two ticks late: ticks 6 and 7 still run and move.
    let mut late = ticks(
        &cfg,
        15,
        |k| 0.05 * k.min(7) as f32,
        |k| {
            if k >= 8 {
                NodeState::EStopped
            } else {
                NodeState::Running
            }
        },
    );
    late.insert(at, estop(&cfg, t0 + 5 * period_us + 10, EStopCommand::Stop));
    let p = check_estop_latch(&cfg, &late);
    assert!(
        p.iter().any(|m| m.contains("Running")) && p.iter().any(|m| m.contains("still moves")),
        "{p:?}"
    );
    // No e-stop at all is reported, not passed.
    assert_eq!(
        check_estop_latch(&cfg, &ticks(&cfg, 3, |_| 0.0, |_| NodeState::Running)).len(),
        1
    );
}

#[test]
fn arm_must_hold_during_a_heartbeat_loss() {
    let cfg = config();
    let hb_us = u64::from(cfg.control.heartbeat_period_ms) * 1000;
    let t0 = 1_700_000_000_000_000u64;
    let arm_id = cfg.can.arm_heartbeat_id;
    let ctrl_id = cfg.can.controller_heartbeat_id;
    // Controller heartbeats for 0..10 and 30..40 (a 1 s gap); the arm beats every period.
    let session = |holds: bool| {
        let mut log = Vec::new();
        for k in 0..40u64 {
            let t = t0 + k * hb_us;
            if !(10..30).contains(&k) {
                log.push(heartbeat_of(ctrl_id, t, k as u8, NodeState::Running));
            }
            let lost_ms = (k.saturating_sub(9) * hb_us) / 1000;
            let state = if holds
                && (10..30).contains(&k)
                && lost_ms > u64::from(cfg.control.heartbeat_timeout_ms)
            {
                NodeState::Holding
            } else {
                NodeState::Running
            };
            log.push(heartbeat_of(arm_id, t + 1, k as u8, state));
        }
        log
    };
    let (gaps, problems) = check_heartbeat_loss_hold(&cfg, &session(true));
    assert_eq!((gaps, problems.len()), (1, 0), "{problems:?}");
    let (gaps, problems) = check_heartbeat_loss_hold(&cfg, &session(false));
    assert_eq!(gaps, 1);
    assert!(
        !problems.is_empty() && problems[0].contains("not Holding"),
        "{problems:?}"
    );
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
    if std::env::var_os("VCAN_EXPECT_ESTOP").is_some() {
        problems.extend(check_estop_latch(&cfg, &capture));
    }
    if std::env::var_os("VCAN_EXPECT_HEARTBEAT_LOSS").is_some() {
        // The loss was provoked: a long gap is the point, the arm holding through it is the check.
        problems.retain(|p| !p.contains("heartbeat_timeout_ms"));
        let (gaps, hold) = check_heartbeat_loss_hold(&cfg, &capture);
        if gaps == 0 {
            problems
                .push("VCAN_EXPECT_HEARTBEAT_LOSS set but no heartbeat gap in the capture".into());
        }
        problems.extend(hold);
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

// ----- the sim firmware on the real bus (vcan guest only) ------------------------------------

/// True inside the `ci/vcan/run.sh` guest with `dynamind-sim` on PATH (`--bin target/.../dynamind-sim`).
fn guest_with_firmware() -> bool {
    let ok = std::env::var_os("VCAN_IFACE").is_some()
        && Path::new("/sys/class/net/vcan0").exists()
        && std::process::Command::new("dynamind-sim")
            .arg("--help")
            .stdout(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
    if !ok {
        eprintln!("SKIP: needs the ci/vcan/run.sh guest with dynamind-sim (--bin) on vcan0");
    }
    ok
}

/// The firmware stand-in as its own process on vcan0, the SocketCAN backend as the controller,
/// candump as the witness: it must hold when the controller's heartbeats stop, and latch an
/// operator e-stop sent with cansend within one control tick.
#[test]
fn sim_firmware_on_the_real_bus_holds_on_heartbeat_loss_and_latches_estop() {
    use dynamind_runtime::can::Bus;
    use dynamind_runtime::can::socketcan::SocketCanBus;
    use std::process::{Command, Stdio};
    use std::thread::sleep;
    use std::time::{Duration, Instant};

    if !guest_with_firmware() {
        return;
    }
    let cfg = config();
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = dir.path().join("arm.toml");
    std::fs::write(
        &cfg_path,
        include_str!("../../firmware-config/examples/arm.toml"),
    )
    .unwrap();
    let mut dump = Command::new("candump")
        .args(["-L", "-r", "4194304", "vcan0"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("candump");
    sleep(Duration::from_millis(300));
    let mut fw = Command::new("dynamind-sim")
        .args(["firmware", "--iface", "vcan0", "--config"])
        .arg(&cfg_path)
        .args(["--duration-s", "30"])
        .spawn()
        .expect("dynamind-sim firmware");
    let mut bus = SocketCanBus::open_for_controller(&cfg).unwrap();
    let hb_period = Duration::from_millis(u64::from(cfg.control.heartbeat_period_ms));
    let mut seq = 0u8;
    // Heartbeats for `d` (or silence), draining the feedback so our receive queue never overflows.
    let mut phase = |d: Duration, beat: bool, bus: &mut SocketCanBus| {
        let t0 = Instant::now();
        let mut next = t0;
        while t0.elapsed() < d {
            if beat && Instant::now() >= next {
                let mut buf = [0u8; 2];
                HeartbeatRepr {
                    sequence: seq,
                    state: NodeState::Running,
                }
                .emit(&mut Heartbeat::new_unchecked(&mut buf[..]));
                let id =
                    dynamind_runtime::can::make_id(cfg.can.controller_heartbeat_id, false).unwrap();
                bus.send(&Frame::classic(id, &buf).unwrap())
                    .expect("heartbeat");
                seq = seq.wrapping_add(1);
                next += hb_period;
            }
            while let Ok(Some(_)) = bus.recv() {}
            sleep(Duration::from_millis(2));
        }
    };
    sleep(Duration::from_millis(500)); // the firmware opens its socket
    phase(Duration::from_millis(1500), true, &mut bus);
    phase(Duration::from_millis(1200), false, &mut bus); // > heartbeat_timeout_ms: must hold
    phase(Duration::from_millis(800), true, &mut bus);
    let st = Command::new("cansend")
        .args(["vcan0", &format!("{:03X}#0103", cfg.can.estop_id)]) // stop, source operator
        .status()
        .unwrap();
    assert!(st.success());
    phase(Duration::from_millis(800), true, &mut bus);
    let _ = Command::new("kill")
        .args(["-INT", &fw.id().to_string()])
        .status();
    assert!(fw.wait().unwrap().success(), "dynamind-sim firmware failed");
    sleep(Duration::from_millis(200));
    let _ = Command::new("kill")
        .args(["-INT", &dump.id().to_string()])
        .status();
    let mut text = String::new();
    std::io::Read::read_to_string(dump.stdout.as_mut().unwrap(), &mut text).unwrap();
    let _ = dump.wait();
    if let Some(out) = std::env::var_os("VCAN_OUT") {
        let _ = std::fs::write(Path::new(&out).join("firmware-faults.log"), &text);
    }
    let capture = parse_log(&text).expect("candump capture parses");

    // Heartbeat loss → Holding, from the capture alone.
    let (gaps, problems) = check_heartbeat_loss_hold(&cfg, &capture);
    assert_eq!(gaps, 1, "exactly the provoked gap");
    assert!(problems.is_empty(), "{problems:#?}");
    // E-stop → every joint feedback one tick later says holding; arm heartbeats say EStopped.
    let t_stop = capture
        .iter()
        .find(|e| e.frame.raw_id() == cfg.can.estop_id)
        .expect("cansend's e-stop in the capture")
        .time_us;
    let due = t_stop + u64::from(cfg.control.period_us());
    let mut checked = 0;
    for e in capture.iter().filter(|e| e.time_us > due) {
        let f = &e.frame;
        match Message::decode(&cfg, f.raw_id(), f.is_extended(), f.data()) {
            Ok(Message::JointFeedback { joint, repr }) => {
                checked += 1;
                assert!(
                    repr.status & dynamind_firmware_config::protocol::STATUS_HOLDING != 0,
                    "joint {joint} feedback {:.1} ms after the e-stop is not holding",
                    (e.time_us - t_stop) as f64 / 1000.0
                );
            }
            Ok(Message::ArmHeartbeat(h)) => {
                checked += 1;
                assert_eq!(
                    h.state,
                    NodeState::EStopped,
                    "arm heartbeat after the e-stop"
                );
            }
            _ => {}
        }
    }
    assert!(
        checked > 10,
        "too little traffic after the e-stop to judge ({checked} frames)"
    );
    println!(
        "VCAN-FIRMWARE-FAULTS frames={} heartbeat_gaps={gaps} after_estop_checked={checked}",
        capture.len()
    );
}
