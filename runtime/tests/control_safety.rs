//! Each safety rule of the control loop, asserted on the CAN frames it actually sent.

#[path = "common/arm.rs"]
mod arm;

use arm::{Arm, Scripted, cfg, joint_commands};
use dynamind_firmware_config::protocol::{EStopCommand, FaultCode, Message, NodeState};
use dynamind_runtime::can::virtual_bus::VirtualBus;
use dynamind_runtime::can::{Bus, Frame};
use dynamind_runtime::control::{ControlLoop, Mode, SimClock};
use dynamind_runtime::frames::{FrameReader, FrameWriter};

const IMAGE: usize = 12;

struct Rig<'c> {
    cfg: &'c dynamind_firmware_config::DeviceConfig,
    clock: SimClock,
    arm: Arm,
    k: u64,
}

impl Rig<'_> {
    fn period(&self) -> u64 {
        u64::from(self.cfg.control.period_us())
    }

    /// One tick: publish a frame, run the loop, advance time by one period; returns what was sent.
    fn tick<B: Bus>(
        &mut self,
        lp: &mut ControlLoop<'_, B, Scripted>,
        w: &mut FrameWriter<'_>,
        r: &mut FrameReader<'_>,
    ) -> (dynamind_runtime::control::TickReport, Vec<Message>) {
        let t = self.k * self.period();
        self.clock.sleep_until_us_pub(t);
        w.write::<()>(t, |b| {
            b.fill(1);
            Ok(())
        })
        .unwrap();
        let mut c = self.clock.clone();
        let rep = lp.tick(t, &mut c, r);
        self.k += 1;
        (rep, self.arm.sent(self.cfg))
    }
}

trait SleepPub {
    fn sleep_until_us_pub(&self, t: u64);
}
impl SleepPub for SimClock {
    fn sleep_until_us_pub(&self, t: u64) {
        if t > self.get() {
            self.advance(t - self.get());
        }
    }
}

fn faults(msgs: &[Message]) -> Vec<FaultCode> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::Fault(f) => Some(f.code),
            _ => None,
        })
        .collect()
}

fn heartbeat_states(msgs: &[Message]) -> Vec<NodeState> {
    msgs.iter()
        .filter_map(|m| match m {
            Message::ControllerHeartbeat(h) => Some(h.state),
            _ => None,
        })
        .collect()
}

fn positions(cfg: &dynamind_firmware_config::DeviceConfig, msgs: &[Message]) -> Vec<f32> {
    joint_commands(cfg, msgs).iter().map(|c| c.1).collect()
}

fn approx(a: &[f32], b: &[f32]) -> bool {
    a.len() == b.len() && a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-4)
}

macro_rules! rig {
    ($cfg:ident, $bus:ident, $rig:ident, $ring:ident, $w:ident, $r:ident) => {
        let $cfg = cfg();
        let $bus = VirtualBus::new();
        let mut $rig = Rig {
            cfg: &$cfg,
            clock: SimClock::new(),
            arm: Arm::new(&$bus),
            k: 0,
        };
        let mut $ring = dynamind_runtime::frames::FrameRing::new(IMAGE);
        #[allow(unused_mut)]
        let (mut $w, mut $r) = $ring.split();
    };
}

#[test]
fn nothing_moves_before_feedback_then_starts_from_the_measured_position() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.5, 0.5, 0.5, 0.0]], rig.clock.clone());
    let calls = policy.calls.clone();
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::WaitingForFeedback);
    assert!(
        joint_commands(&cfg, &sent).is_empty(),
        "no command without feedback: {sent:?}"
    );
    assert_eq!(heartbeat_states(&sent), vec![NodeState::Ready]);
    assert_eq!(calls.get(), 0);
    rig.arm.feedback(&cfg, &[0.3, -0.2, 0.1]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::Running);
    // One max step (0.08, 0.1, 0.12) from the measured position toward 0.5.
    assert!(
        approx(&positions(&cfg, &sent), &[0.38, -0.1, 0.22]),
        "{sent:?}"
    );
}

#[test]
fn joint_limit_clamps_the_sent_target() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![9.0, -9.0, 0.0, 0.0]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[2.57, -2.65, 0.0]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert!(rep.verdict.unwrap().limit_clamped);
    assert!(
        approx(&positions(&cfg, &sent), &[2.6, -2.7, 0.0]),
        "{:?}",
        positions(&cfg, &sent)
    );
    assert_eq!(lp.stats().limit_clamps, 1);
}

#[test]
fn max_step_per_tick_limits_each_command() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![1.0, 1.0, 1.0, 0.0]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    let mut got = Vec::new();
    for _ in 0..3 {
        rig.arm.feedback(&cfg, &[0.0, 0.0, 0.0]);
        let (_, sent) = rig.tick(&mut lp, &mut w, &mut r);
        got.push(positions(&cfg, &sent));
    }
    assert!(approx(&got[0], &[0.08, 0.1, 0.12]), "{got:?}");
    assert!(approx(&got[1], &[0.16, 0.2, 0.24]), "{got:?}");
    assert!(approx(&got[2], &[0.24, 0.3, 0.36]), "{got:?}");
    assert_eq!(lp.stats().step_clamps, 3);
}

#[test]
fn gripper_logit_maps_to_the_configured_opening_range() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(
        vec![vec![0.0, 0.0, 0.0, 3.0], vec![0.0, 0.0, 0.0, -3.0]],
        rig.clock.clone(),
    );
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    let mut openings = Vec::new();
    for _ in 0..2 {
        rig.arm.feedback(&cfg, &[0.0; 3]);
        let (_, sent) = rig.tick(&mut lp, &mut w, &mut r);
        for m in sent {
            if let Message::GripperCommand(g) = m {
                assert!(g.enable);
                assert_eq!(g.effort_cn, 4000, "max_effort_n 40 N");
                openings.push(g.opening_um);
            }
        }
    }
    assert_eq!(
        openings,
        vec![0, 80_000],
        "closed = min_opening_mm, open = max_opening_mm"
    );
}

#[test]
fn nan_action_holds_the_last_safe_command() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(
        vec![
            vec![0.05, 0.05, 0.05, 0.0],
            vec![f32::NAN, 0.0, 0.0, 0.0],
            vec![0.0, f32::INFINITY, 0.0, 0.0],
        ],
        rig.clock.clone(),
    );
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    for _ in 0..2 {
        rig.arm.feedback(&cfg, &[0.0; 3]);
        let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
        assert!(rep.verdict.unwrap().non_finite);
        assert_eq!(positions(&cfg, &sent), positions(&cfg, &first), "held");
        assert!(
            joint_commands(&cfg, &sent).iter().all(|c| c.2),
            "hold keeps the joints enabled"
        );
        assert_eq!(faults(&sent), vec![FaultCode::NonFiniteAction]);
    }
    assert_eq!(lp.stats().non_finite_actions, 2);
}

#[test]
fn late_tick_discards_its_action_and_holds() {
    rig!(cfg, bus, rig, ring, w, r);
    let mut policy = Scripted::new(
        vec![
            vec![0.05, 0.0, 0.0, 0.0],
            vec![0.1, 0.0, 0.0, 0.0],
            vec![0.15, 0.0, 0.0, 0.0],
        ],
        rig.clock.clone(),
    );
    // The second call takes longer than the 40 ms budget.
    policy.stall = vec![(1, u64::from(cfg.control.deadline_budget_us) + 1)];
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, late) = rig.tick(&mut lp, &mut w, &mut r);
    assert!(rep.late);
    assert_eq!(
        positions(&cfg, &late),
        positions(&cfg, &first),
        "late action not applied"
    );
    assert_eq!(faults(&late), vec![FaultCode::DeadlineMissed]);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, next) = rig.tick(&mut lp, &mut w, &mut r);
    assert!(!rep.late);
    assert!(
        approx(&positions(&cfg, &next)[..1], &[0.13]),
        "back to the policy, one step from 0.05: {next:?}"
    );
    assert_eq!(lp.stats().late_ticks, 1);
}

#[test]
fn heartbeat_goes_out_every_period_and_feedback_loss_holds() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.5, 0.0, 0.0, 0.0]], rig.clock.clone());
    let calls = policy.calls.clone();
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    let mut sequences = Vec::new();
    let mut last_positions = Vec::new();
    for _ in 0..3 {
        rig.arm.feedback(&cfg, &[0.0; 3]);
        let (_, sent) = rig.tick(&mut lp, &mut w, &mut r);
        for m in &sent {
            if let Message::ControllerHeartbeat(h) = m {
                sequences.push(h.sequence);
                assert_eq!(h.state, NodeState::Running);
            }
        }
        last_positions = positions(&cfg, &sent);
    }
    // 20 Hz loop, 50 ms heartbeat: one per tick, sequence counting up.
    assert_eq!(sequences, vec![0, 1, 2]);
    // Feedback stops: after feedback_timeout_ms (200 ms = 4 ticks) the loop holds.
    let calls_before = calls.get();
    let mut held_faults = Vec::new();
    let mut mode = Mode::Running;
    for _ in 0..8 {
        let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
        mode = rep.mode;
        if rep.mode == Mode::Holding {
            assert_eq!(
                positions(&cfg, &sent),
                last_positions,
                "hold re-sends the last safe command"
            );
            assert_eq!(heartbeat_states(&sent), vec![NodeState::Holding]);
            held_faults.extend(faults(&sent));
        } else {
            last_positions = positions(&cfg, &sent);
        }
    }
    assert_eq!(mode, Mode::Holding);
    assert_eq!(
        held_faults,
        vec![FaultCode::FeedbackTimeout],
        "one fault on entering the hold"
    );
    assert!(
        calls.get() - calls_before <= 4,
        "policy not run while holding"
    );
    // Feedback returns: running again.
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, _) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::Running);
}

#[test]
fn estop_latches_until_an_explicit_reset() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.5, 0.0, 0.0, 0.0]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    rig.tick(&mut lp, &mut w, &mut r);
    rig.arm.estop(&cfg, EStopCommand::Stop);
    for i in 0..5 {
        rig.arm.feedback(&cfg, &[0.2; 3]);
        let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
        assert_eq!(rep.mode, Mode::EStopped, "tick {i}");
        let cmds = joint_commands(&cfg, &sent);
        assert_eq!(cmds.len(), 3);
        assert!(
            cmds.iter().all(|c| !c.2),
            "disable frames while latched: {cmds:?}"
        );
        assert_eq!(heartbeat_states(&sent), vec![NodeState::EStopped]);
        if i == 0 {
            assert_eq!(faults(&sent), vec![FaultCode::EStopLatched]);
        }
    }
    rig.arm.estop(&cfg, EStopCommand::Reset);
    rig.arm.feedback(&cfg, &[0.2; 3]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::Running);
    // Re-synchronised on the measured 0.2 rad, then one max step toward 0.5.
    assert!(
        approx(&positions(&cfg, &sent), &[0.28, 0.1, 0.08]),
        "{:?}",
        positions(&cfg, &sent)
    );
}

#[test]
fn anything_malformed_on_the_estop_id_is_a_stop() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.0; 4]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    rig.tick(&mut lp, &mut w, &mut r);
    rig.arm
        .ep
        .send(&Frame::from_raw(cfg.can.estop_id, false, &[0xFF]).unwrap())
        .unwrap();
    // A malformed feedback frame is counted, not acted on.
    rig.arm
        .ep
        .send(&Frame::from_raw(cfg.arm.joints[0].feedback_id, false, &[1, 2]).unwrap())
        .unwrap();
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, _) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::EStopped);
    assert_eq!(lp.stats().malformed_frames, 1);
}

#[test]
fn shutdown_holds_then_disables() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.05, 0.0, 0.0, 0.0]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    let mut c = rig.clock.clone();
    lp.shutdown(&mut c);
    let sent = rig.arm.sent(&cfg);
    let cmds = joint_commands(&cfg, &sent);
    assert_eq!(
        cmds.len(),
        6,
        "one hold, then one disable, per joint: {sent:?}"
    );
    assert!(cmds[..3].iter().all(|c| c.2) && cmds[3..].iter().all(|c| !c.2));
    assert_eq!(
        cmds[..3].iter().map(|c| c.1).collect::<Vec<_>>(),
        positions(&cfg, &first)
    );
    assert_eq!(faults(&sent), vec![FaultCode::Shutdown]);
    assert_eq!(lp.mode(), Mode::ShutDown);
}

#[test]
fn an_estop_arriving_during_the_engine_step_stops_that_ticks_commands() {
    // Regression (vcan_session): the tick decided its mode before the engine ran and sent an
    // enabled command and a Running heartbeat after an e-stop that came in meanwhile.
    rig!(cfg, bus, rig, ring, w, r);
    let mut policy = Scripted::new(vec![vec![0.5, 0.0, 0.0, 0.0]], rig.clock.clone());
    let mut operator = Arm::new(&bus);
    let c2 = cfg.clone();
    policy.on_call = Some(Box::new(move |n| {
        if n == 1 {
            operator.estop(&c2, EStopCommand::Stop);
        }
    }));
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    let held = positions(&cfg, &first);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::EStopped);
    let cmds = joint_commands(&cfg, &sent);
    assert!(cmds.iter().all(|c| !c.2), "disable frames only: {cmds:?}");
    assert!(approx(&positions(&cfg, &sent), &held), "no move: {cmds:?}");
    assert_eq!(heartbeat_states(&sent), vec![NodeState::EStopped]);
    assert_eq!(faults(&sent), vec![FaultCode::EStopLatched]);
    assert_eq!(lp.stats().estops_before_send, 1);
}

/// Has the operator press the e-stop right after the loop's first joint command frame goes out,
/// once armed: an e-stop landing in the middle of a command.
struct EStopMidCommand<'c> {
    inner: dynamind_runtime::can::virtual_bus::Endpoint,
    operator: Arm,
    cfg: &'c dynamind_firmware_config::DeviceConfig,
    armed: std::rc::Rc<std::cell::Cell<bool>>,
}

impl Bus for EStopMidCommand<'_> {
    fn send(&mut self, frame: &Frame) -> Result<(), dynamind_runtime::can::BusError> {
        use embedded_can::Frame as _;
        let sent = self.inner.send(frame);
        let msg = Message::decode(self.cfg, frame.raw_id(), frame.is_extended(), frame.data());
        if self.armed.get() && matches!(msg, Ok(Message::JointCommand { .. })) {
            self.armed.set(false);
            self.operator.estop(self.cfg, EStopCommand::Stop);
        }
        sent
    }
    fn recv(&mut self) -> Result<Option<Frame>, dynamind_runtime::can::BusError> {
        self.inner.recv()
    }
}

#[test]
fn an_estop_landing_mid_command_stops_the_rest_of_it() {
    // Regression (vcan_session on the emulated aarch64 box): the last look came only before the
    // first frame, and an e-stop landing just after it let the whole command follow (4 enabled
    // frames 0.4–1.0 ms after the e-stop on the bus).
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.5, 0.0, 0.0, 0.0]], rig.clock.clone());
    let armed = std::rc::Rc::new(std::cell::Cell::new(false));
    let bus_side = EStopMidCommand {
        inner: bus.endpoint(),
        operator: Arm::new(&bus),
        cfg: &cfg,
        armed: armed.clone(),
    };
    let mut lp = ControlLoop::new(&cfg, bus_side, policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    let held = positions(&cfg, &first);
    assert_eq!(joint_commands(&cfg, &first).len(), 3);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    armed.set(true);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::EStopped);
    assert_eq!(rep.command.map(|c| c.joint_rad[0]), Some(held[0]));
    let cmds = joint_commands(&cfg, &sent);
    // The one frame written before the e-stop landed, then disable frames of the held command.
    assert_eq!(cmds.len(), 4, "{cmds:?}");
    assert!(cmds[0].2, "the frame already sent: {cmds:?}");
    assert!(
        cmds[1..].iter().all(|c| !c.2),
        "then disables only: {cmds:?}"
    );
    assert!(approx(&positions(&cfg, &sent)[1..], &held), "{cmds:?}");
    let grippers: Vec<bool> = sent
        .iter()
        .filter_map(|m| match m {
            Message::GripperCommand(g) => Some(g.enable),
            _ => None,
        })
        .collect();
    assert_eq!(
        grippers,
        vec![false],
        "the gripper never got this tick's enable"
    );
    assert_eq!(faults(&sent), vec![FaultCode::EStopLatched]);
    assert_eq!(lp.stats().estops_before_send, 1);
    // The next tick is e-stopped from its start: disables only.
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::EStopped);
    assert!(joint_commands(&cfg, &sent).iter().all(|c| !c.2));
}

#[test]
fn shutdown_while_estopped_only_disables_and_still_reports_estopped() {
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.05, 0.0, 0.0, 0.0]], rig.clock.clone());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    rig.tick(&mut lp, &mut w, &mut r);
    rig.arm.estop(&cfg, EStopCommand::Stop);
    rig.tick(&mut lp, &mut w, &mut r);
    let mut c = rig.clock.clone();
    lp.shutdown(&mut c);
    let sent = rig.arm.sent(&cfg);
    let cmds = joint_commands(&cfg, &sent);
    assert_eq!(cmds.len(), 3, "only the disable, no enabled hold: {sent:?}");
    assert!(cmds.iter().all(|c| !c.2));
    // The latch is still in force when the runtime exits: its last heartbeat says so.
    assert_eq!(heartbeat_states(&sent), vec![NodeState::EStopped]);
}

#[test]
fn a_downed_bus_holds_without_the_policy_then_reports_when_back() {
    use dynamind_runtime::can::BusErrorKind;
    rig!(cfg, bus, rig, ring, w, r);
    // The policy would walk joint 0 toward 1 rad, one max step per tick.
    let policy = Scripted::new(vec![vec![1.0, 0.0, 0.0, 0.0]], rig.clock.clone());
    let calls = policy.calls.clone();
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (_, first) = rig.tick(&mut lp, &mut w, &mut r);
    let last_heard = positions(&cfg, &first);
    lp.bus_mut()
        .inject_send_fault(Some(BusErrorKind::InterfaceDown));
    for _ in 0..4 {
        rig.arm.feedback(&cfg, &[0.0; 3]);
        rig.tick(&mut lp, &mut w, &mut r);
    }
    let during = calls.get();
    assert_eq!(
        lp.stats().bus_down_ticks,
        3,
        "the first failed tick finds out, then 3 held"
    );
    lp.bus_mut().inject_send_fault(None);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    // Back: the hold target is the last command the arm heard, and the outage is reported.
    assert_eq!(rep.mode, Mode::Holding);
    assert!(approx(&positions(&cfg, &sent), &last_heard), "{sent:?}");
    let report: Vec<_> = sent
        .iter()
        .filter_map(|m| match m {
            Message::Fault(f) if f.code == FaultCode::InterfaceDown => Some(f.detail),
            _ => None,
        })
        .collect();
    assert_eq!(report, vec![4], "one report, detail = ticks held");
    // The policy ran only on the tick that found the bus down, and runs again now.
    assert_eq!(during, 2);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    let (rep, sent) = rig.tick(&mut lp, &mut w, &mut r);
    assert_eq!(rep.mode, Mode::Running);
    let next = positions(&cfg, &sent);
    assert!(
        (next[0] - last_heard[0] - cfg.arm.joints[0].max_step_rad).abs() < 1e-4,
        "one max step from what the arm last heard: {next:?} vs {last_heard:?}"
    );
}

#[test]
fn camera_pacing_does_not_spin_on_a_frame_the_tick_left_unused() {
    use dynamind_runtime::control::Pacing;
    rig!(cfg, bus, rig, ring, w, r);
    let policy = Scripted::new(vec![vec![0.0; 4]], rig.clock.clone());
    let calls = policy.calls.clone();
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    rig.arm.feedback(&cfg, &[0.0; 3]);
    rig.arm.estop(&cfg, EStopCommand::Stop);
    w.write::<()>(0, |b| {
        b.fill(1);
        Ok(())
    })
    .unwrap();
    let mut c = rig.clock.clone();
    let stop = std::sync::atomic::AtomicBool::new(false);
    lp.run_paced(Pacing::Camera, &mut c, &mut r, &stop, Some(4));
    // The new frame starts the first tick at once; e-stopped, it is not used, so the next ticks
    // come one control period apart, not as fast as the loop can spin.
    assert_eq!(calls.get(), 0, "the policy never ran while e-stopped");
    assert_eq!(lp.stats().ticks, 4);
    let p = u64::from(cfg.control.period_us());
    assert!(
        rig.clock.get() >= 3 * p,
        "4 ticks in {} µs",
        rig.clock.get()
    );
    assert_eq!(
        heartbeat_states(&rig.arm.sent(&cfg)),
        vec![NodeState::EStopped; 4]
    );
}

/// Records the deadlines the loop hands to the bus (SocketCAN bounds its ENOBUFS retry by them).
struct DeadlineBus<B> {
    inner: B,
    seen: Vec<Option<std::time::Instant>>,
}

impl<B: Bus> Bus for DeadlineBus<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), dynamind_runtime::can::BusError> {
        self.inner.send(frame)
    }
    fn recv(&mut self) -> Result<Option<Frame>, dynamind_runtime::can::BusError> {
        self.inner.recv()
    }
    fn set_tick_deadline(&mut self, deadline: Option<std::time::Instant>) {
        self.seen.push(deadline);
    }
}

#[test]
fn each_tick_hands_its_real_deadline_to_the_bus() {
    let cfg = cfg();
    let bus = VirtualBus::new();
    let policy = Scripted::new(vec![vec![0.0; 4]], SimClock::new());
    let mut lp = ControlLoop::new(
        &cfg,
        DeadlineBus {
            inner: bus.endpoint(),
            seen: Vec::new(),
        },
        policy,
    );
    let mut ring = dynamind_runtime::frames::FrameRing::new(IMAGE);
    let (_w, mut r) = ring.split();
    let before = std::time::Instant::now();
    let mut clock = dynamind_runtime::control::MonotonicClock::new();
    lp.tick(0, &mut clock, &mut r);
    lp.tick(0, &mut SimClock::new(), &mut r);
    let (bus, _) = lp.into_parts();
    let budget = std::time::Duration::from_micros(u64::from(cfg.control.deadline_budget_us));
    let real = bus.seen[0].expect("a real clock gives a real deadline");
    assert!(
        real >= before + budget && real <= std::time::Instant::now() + budget,
        "{real:?}"
    );
    assert_eq!(bus.seen[1], None, "simulated time has no real deadline");
}
