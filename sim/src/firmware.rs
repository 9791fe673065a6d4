//! The arm firmware stand-in: consumes the native CAN protocol's command frames and drives a
//! [`World`]'s arm like servo firmware, emitting joint and gripper feedback, the arm heartbeat
//! and fault frames exactly as `dynamind_firmware_config::protocol` defines them.
//!
//! Transport-agnostic: feed received frames to [`Firmware::handle_frame`] and call
//! [`Firmware::tick`] at the control rate with an `emit` callback that sends frames on any bus
//! (the in-process virtual bus of the runtime, or SocketCAN in [`crate::socketcan_loop`]).
//!
//! Behaviour (the protocol module's "semantics the firmware implements"):
//! * Joint targets outside the joint limits are clamped; the feedback's `limited` bit is set and a
//!   `CommandClamped` warning (detail = CAN id) is sent. A per-move velocity above the joint's
//!   limit is clamped to it; 0 means the joint's limit. Gripper openings outside the configured
//!   range and efforts above `max_effort_n` are clamped the same way.
//! * Commands are tracked only while a controller heartbeat arrived within
//!   `control.heartbeat_timeout_ms`. Without one (also before the first) the arm holds where it is,
//!   reports `Holding`, and refuses (counts and drops) commands; on loss it sends a
//!   `HeartbeatLost` fault. When heartbeats resume it holds until new commands arrive.
//! * Any frame on the e-stop id other than a valid reset latches the e-stop (fail safe): the arm
//!   holds, commands are refused, `EStopLatched` faults repeat each heartbeat period, until a reset.
//! * Malformed frames (bad length, reserved bits, undefined values, wrong id width) are counted,
//!   ignored and reported by a `MalformedFrame` warning (detail = CAN id); frames with unknown
//!   ids are counted and ignored silently (other nodes may share the bus).
//! * Feedback for every joint and the gripper is sent each tick; the arm heartbeat every
//!   `control.heartbeat_period_ms`.

use crate::world::World;
use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::protocol::{
    self, DecodeErrorKind, EStopCommand, FaultCode, FaultRepr, GripperFeedbackRepr, HeartbeatRepr,
    JointFeedbackRepr, MAX_PAYLOAD, Message, NodeState, Severity, Source,
};

/// What the firmware has counted since start.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct Stats {
    /// Frames passed to `handle_frame`.
    pub frames_received: u64,
    /// Malformed frames (ignored).
    pub malformed_frames: u64,
    /// Frames with identifiers this configuration does not use (ignored).
    pub unknown_frames: u64,
    /// Valid frames the arm does not act on (other nodes' feedback, faults, heartbeats).
    pub ignored_frames: u64,
    /// Joint and gripper commands accepted.
    pub accepted_commands: u64,
    /// Accepted commands that were clamped to a limit.
    pub clamped_commands: u64,
    /// Commands refused because the arm was holding or e-stopped.
    pub refused_commands: u64,
    /// Controller heartbeats received.
    pub heartbeats_received: u64,
    /// Times the controller heartbeat was lost.
    pub heartbeat_losses: u64,
    /// Times the e-stop latched.
    pub estops: u64,
    /// E-stop resets.
    pub resets: u64,
    /// Frames emitted.
    pub frames_emitted: u64,
    /// Fault frames emitted.
    pub faults_emitted: u64,
    /// Ticks run.
    pub ticks: u64,
}

/// The in-process arm firmware.
#[derive(Debug, Clone)]
pub struct Firmware {
    cfg: DeviceConfig,
    targets_rad: Vec<f32>,
    velocity_rad_s: Vec<f32>,
    joint_enabled: Vec<bool>,
    joint_limited: Vec<bool>,
    joint_seq: Vec<u8>,
    gripper_target_mm: Option<f32>,
    gripper_effort_cn: u16,
    gripper_enabled: bool,
    gripper_seq: u8,
    last_heartbeat_us: Option<u64>,
    alive: bool,
    /// Whether the world's arm was put on hold by the last tick.
    held: bool,
    estop: bool,
    estop_reported: bool,
    hb_seq: u8,
    next_heartbeat_us: u64,
    last_tick_us: Option<u64>,
    pending: Vec<FaultRepr>,
    stats: Stats,
}

/// Most distinct faults queued between two ticks (one per code; later ones update the detail).
const MAX_PENDING: usize = 8;

impl Firmware {
    /// Firmware for the arm described by `cfg`, holding until a controller heartbeat arrives.
    pub fn new(cfg: &DeviceConfig) -> Firmware {
        let n = cfg.arm.joints.len();
        Firmware {
            cfg: cfg.clone(),
            targets_rad: vec![f32::NAN; n],
            velocity_rad_s: cfg
                .arm
                .joints
                .iter()
                .map(|j| j.max_velocity_rad_s)
                .collect(),
            joint_enabled: vec![false; n],
            joint_limited: vec![false; n],
            joint_seq: vec![0; n],
            gripper_target_mm: None,
            gripper_effort_cn: 0,
            gripper_enabled: false,
            gripper_seq: 0,
            last_heartbeat_us: None,
            alive: false,
            held: false,
            estop: false,
            estop_reported: false,
            hb_seq: 0,
            next_heartbeat_us: 0,
            last_tick_us: None,
            pending: Vec::with_capacity(MAX_PENDING),
            stats: Stats::default(),
        }
    }

    /// Counters since start.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// Whether the e-stop is latched.
    pub fn estopped(&self) -> bool {
        self.estop
    }

    /// Whether the arm holds (no heartbeat, or e-stop).
    pub fn holding(&self) -> bool {
        self.estop || !self.alive
    }

    /// The state the arm heartbeat reports.
    pub fn state(&self) -> NodeState {
        if self.estop {
            NodeState::EStopped
        } else if self.last_heartbeat_us.is_none() {
            NodeState::Ready
        } else if !self.alive {
            NodeState::Holding
        } else {
            NodeState::Running
        }
    }

    /// The joint targets the firmware tracks (rad, after clamping; NaN = none yet, hold the pose).
    pub fn targets_rad(&self) -> &[f32] {
        &self.targets_rad
    }

    fn queue_fault(&mut self, code: FaultCode, severity: Severity, detail: u32) {
        if let Some(f) = self.pending.iter_mut().find(|f| f.code == code) {
            f.detail = detail;
        } else if self.pending.len() < MAX_PENDING {
            self.pending.push(FaultRepr {
                source: Source::Arm,
                severity,
                code,
                detail,
            });
        }
    }

    fn heartbeat_alive(&self, now_us: u64) -> bool {
        let timeout_us = u64::from(self.cfg.control.heartbeat_timeout_ms) * 1000;
        self.last_heartbeat_us
            .is_some_and(|t| now_us.saturating_sub(t) <= timeout_us)
    }

    /// Process one received frame (identifier, extended flag, payload) at time `now_us`.
    pub fn handle_frame(&mut self, id: u32, extended: bool, data: &[u8], now_us: u64) {
        self.stats.frames_received += 1;
        if id == self.cfg.can.estop_id {
            // Fail safe: anything on the e-stop id that is not a valid reset is a stop.
            match Message::decode(&self.cfg, id, extended, data) {
                Ok(Message::EStop(e)) if e.command == EStopCommand::Reset => {
                    if self.estop {
                        self.estop = false;
                        self.estop_reported = false;
                        self.stats.resets += 1;
                    }
                }
                other => {
                    if other.is_err() {
                        self.stats.malformed_frames += 1;
                    }
                    if !self.estop {
                        self.estop = true;
                        self.stats.estops += 1;
                    }
                }
            }
            return;
        }
        let msg = match Message::decode(&self.cfg, id, extended, data) {
            Ok(m) => m,
            Err(e) => {
                let known = self.cfg.role_of(id).is_some();
                match e.kind {
                    DecodeErrorKind::UnknownId => self.stats.unknown_frames += 1,
                    DecodeErrorKind::WrongIdFormat if !known => self.stats.unknown_frames += 1,
                    _ => {
                        self.stats.malformed_frames += 1;
                        self.queue_fault(FaultCode::MalformedFrame, Severity::Warning, id);
                    }
                }
                return;
            }
        };
        match msg {
            Message::ControllerHeartbeat(_) => {
                self.stats.heartbeats_received += 1;
                self.last_heartbeat_us = Some(now_us);
            }
            Message::JointCommand { joint, repr } => {
                if self.refuse_command(now_us) {
                    return;
                }
                let i = usize::from(joint);
                let j = &self.cfg.arm.joints[i];
                let wanted = j.lsb_to_rad(repr.position_lsb);
                let target = j.clamp(wanted);
                let vmax = j.max_velocity_rad_s;
                let v_cmd = f32::from(repr.max_velocity_mrad_s) / 1000.0;
                let v = if repr.max_velocity_mrad_s == 0 {
                    vmax
                } else {
                    v_cmd.min(vmax)
                };
                let clamped = target != wanted || v_cmd > vmax;
                self.targets_rad[i] = target;
                self.velocity_rad_s[i] = v;
                self.joint_enabled[i] = repr.enable;
                self.joint_limited[i] = clamped;
                self.joint_seq[i] = repr.sequence;
                self.accept(clamped, j.command_id);
            }
            Message::GripperCommand(repr) => {
                if self.refuse_command(now_us) {
                    return;
                }
                let g = &self.cfg.arm.gripper;
                let wanted_mm = repr.opening_um as f32 / 1000.0;
                let mm = wanted_mm.clamp(g.min_opening_mm, g.max_opening_mm);
                let max_cn = protocol::n_to_cn(g.max_effort_n);
                let clamped = mm != wanted_mm || repr.effort_cn > max_cn;
                self.gripper_target_mm = Some(mm);
                self.gripper_effort_cn = repr.effort_cn.min(max_cn);
                self.gripper_enabled = repr.enable;
                self.gripper_seq = repr.sequence;
                let id = g.command_id;
                self.accept(clamped, id);
            }
            _ => self.stats.ignored_frames += 1,
        }
    }

    fn refuse_command(&mut self, now_us: u64) -> bool {
        // Judge liveness now, not at the last tick, so a command right after a fresh heartbeat counts.
        if self.estop || !self.heartbeat_alive(now_us) {
            self.stats.refused_commands += 1;
            return true;
        }
        false
    }

    fn accept(&mut self, clamped: bool, id: u32) {
        self.stats.accepted_commands += 1;
        if clamped {
            self.stats.clamped_commands += 1;
            self.queue_fault(FaultCode::CommandClamped, Severity::Warning, id);
        }
    }

    /// One firmware cycle at time `now_us`: decide run/hold, apply targets to `world`'s arm,
    /// advance `world` by the time since the previous tick (real motor time), then emit feedback,
    /// the heartbeat when due, and queued faults through `emit(id, payload)`.
    pub fn tick(&mut self, now_us: u64, world: &mut World, emit: &mut dyn FnMut(u32, &[u8])) {
        let dt_s = self.last_tick_us.map_or(0.0, |t| {
            now_us.saturating_sub(t).min(1_000_000) as f32 * 1e-6
        });
        self.tick_with_dt(now_us, dt_s, world, emit);
    }

    /// Like [`Firmware::tick`], but the world advances by `dt_s` whatever the time since the last
    /// tick: lockstep runs step it once per command set (a fixed `dt_s`) and tick with `dt_s = 0`
    /// in between, so liveness, feedback and heartbeats stay on real time while the trajectory
    /// does not depend on it.
    pub fn tick_with_dt(
        &mut self,
        now_us: u64,
        dt_s: f32,
        world: &mut World,
        emit: &mut dyn FnMut(u32, &[u8]),
    ) {
        self.stats.ticks += 1;
        let alive = self.heartbeat_alive(now_us);
        if self.alive && !alive {
            self.stats.heartbeat_losses += 1;
            self.queue_fault(
                FaultCode::HeartbeatLost,
                Severity::Fault,
                self.cfg.can.controller_heartbeat_id,
            );
        }
        self.alive = alive;
        let holding = self.holding();
        if self.last_tick_us.is_none() {
            self.next_heartbeat_us = now_us;
        }
        if holding {
            if !self.held {
                world.hold();
                self.held = true;
            }
            // Targets from before the hold are stale: after it, untouched joints keep their pose.
            self.targets_rad.fill(f32::NAN);
            self.gripper_target_mm = None;
        } else {
            self.held = false;
            #[allow(clippy::needless_range_loop)] // four parallel per-joint arrays
            for i in 0..self.targets_rad.len() {
                if self.targets_rad[i].is_nan() || !self.joint_enabled[i] {
                    // No command since the hold, or disabled: hold this joint where it is.
                    self.targets_rad[i] = world.joint_positions()[i];
                    self.velocity_rad_s[i] = self.cfg.arm.joints[i].max_velocity_rad_s;
                }
                world.set_joint_target(i, self.targets_rad[i], Some(self.velocity_rad_s[i]));
            }
            match self.gripper_target_mm {
                Some(mm) if self.gripper_enabled => {
                    world.set_gripper_target_mm(mm);
                }
                _ => {
                    let now_mm = world.gripper_opening_mm();
                    world.set_gripper_target_mm(now_mm);
                }
            }
        }
        self.last_tick_us = Some(now_us);
        world.step(dt_s);
        self.emit_feedback(world, emit);
        if now_us >= self.next_heartbeat_us {
            let period_us = u64::from(self.cfg.control.heartbeat_period_ms) * 1000;
            self.next_heartbeat_us = if self.next_heartbeat_us + period_us > now_us {
                self.next_heartbeat_us + period_us
            } else {
                now_us + period_us
            };
            self.send(
                emit,
                &Message::ArmHeartbeat(HeartbeatRepr {
                    sequence: self.hb_seq,
                    state: self.state(),
                }),
            );
            self.hb_seq = self.hb_seq.wrapping_add(1);
            if self.estop {
                // A latched stop is re-reported each heartbeat period so late listeners see it.
                self.estop_reported = false;
            }
        }
        if self.estop && !self.estop_reported {
            self.estop_reported = true;
            self.queue_fault(
                FaultCode::EStopLatched,
                Severity::Fault,
                self.cfg.can.estop_id,
            );
        }
        let pending = std::mem::take(&mut self.pending);
        for f in &pending {
            self.stats.faults_emitted += 1;
            self.send(emit, &Message::Fault(*f));
        }
        self.pending = pending;
        self.pending.clear();
    }

    fn emit_feedback(&mut self, world: &World, emit: &mut dyn FnMut(u32, &[u8])) {
        let holding = self.holding();
        let fault = if self.estop {
            protocol::STATUS_FAULT
        } else {
            0
        };
        let hold = if holding { protocol::STATUS_HOLDING } else { 0 };
        for i in 0..self.targets_rad.len() {
            let j = &self.cfg.arm.joints[i];
            let enabled = if !holding && self.joint_enabled[i] {
                protocol::STATUS_ENABLED
            } else {
                0
            };
            let limited = if self.joint_limited[i] {
                protocol::STATUS_LIMITED
            } else {
                0
            };
            let v = (world.joint_velocities()[i] * 1000.0)
                .round()
                .clamp(-32768.0, 32767.0) as i16;
            let msg = Message::JointFeedback {
                joint: i as u8,
                repr: JointFeedbackRepr {
                    position_lsb: j.rad_to_lsb(world.joint_positions()[i]),
                    velocity_mrad_s: v,
                    sequence: self.joint_seq[i],
                    status: enabled | limited | hold | fault,
                },
            };
            self.send(emit, &msg);
        }
        let grasping = world.carried().is_some();
        let enabled = if !holding && self.gripper_enabled {
            protocol::STATUS_ENABLED
        } else {
            0
        };
        let msg = Message::GripperFeedback(GripperFeedbackRepr {
            opening_um: protocol::mm_to_um(world.gripper_opening_mm()),
            effort_cn: if grasping { self.gripper_effort_cn } else { 0 },
            sequence: self.gripper_seq,
            status: enabled
                | if grasping {
                    protocol::STATUS_GRASPING
                } else {
                    0
                }
                | hold
                | fault,
        });
        self.send(emit, &msg);
    }

    fn send(&mut self, emit: &mut dyn FnMut(u32, &[u8]), msg: &Message) {
        let mut buf = [0u8; MAX_PAYLOAD];
        if let Some((id, len)) = msg.encode(&self.cfg, &mut buf) {
            self.stats.frames_emitted += 1;
            emit(id, &buf[..len]);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::Task;
    use dynamind_firmware_config::protocol::{EStopRepr, GripperCommandRepr, JointCommandRepr};

    /// A firmware, its world and a clock, with frame-level helpers.
    struct Rig {
        cfg: DeviceConfig,
        fw: Firmware,
        world: World,
        now_us: u64,
        out: Vec<Message>,
        seq: u8,
    }

    impl Rig {
        fn new() -> Rig {
            let cfg = crate::default_config();
            let world = World::new(&cfg, &Task::from_id("reach/red").unwrap(), 1);
            Rig {
                fw: Firmware::new(&cfg),
                cfg,
                world,
                now_us: 0,
                out: Vec::new(),
                seq: 0,
            }
        }
        fn send(&mut self, msg: Message) {
            let mut buf = [0u8; MAX_PAYLOAD];
            let (id, len) = msg.encode(&self.cfg, &mut buf).unwrap();
            self.fw.handle_frame(id, false, &buf[..len], self.now_us);
        }
        fn heartbeat(&mut self) {
            self.seq = self.seq.wrapping_add(1);
            self.send(Message::ControllerHeartbeat(HeartbeatRepr {
                sequence: self.seq,
                state: NodeState::Running,
            }));
        }
        fn joint(&mut self, joint: u8, rad: f32) {
            let position_lsb = self.cfg.arm.joints[usize::from(joint)].rad_to_lsb(rad);
            self.seq = self.seq.wrapping_add(1);
            let repr = JointCommandRepr {
                position_lsb,
                max_velocity_mrad_s: 0,
                sequence: self.seq,
                enable: true,
            };
            self.send(Message::JointCommand { joint, repr });
        }
        /// Advance the clock by `ms` and tick, collecting decoded output frames.
        fn tick(&mut self, ms: u64) {
            self.now_us += ms * 1000;
            let (cfg, out) = (&self.cfg, &mut self.out);
            self.fw.tick(self.now_us, &mut self.world, &mut |id, data| {
                out.push(
                    Message::decode(cfg, id, false, data).expect("firmware emits valid frames"),
                );
            });
        }
        fn faults(&self) -> Vec<FaultRepr> {
            self.out
                .iter()
                .filter_map(|m| {
                    if let Message::Fault(f) = m {
                        Some(*f)
                    } else {
                        None
                    }
                })
                .collect()
        }
        fn last_feedback(&self, joint: u8) -> JointFeedbackRepr {
            self.out
                .iter()
                .rev()
                .find_map(|m| match m {
                    Message::JointFeedback { joint: j, repr } if *j == joint => Some(*repr),
                    _ => None,
                })
                .unwrap()
        }
        fn last_state(&self) -> NodeState {
            self.out
                .iter()
                .rev()
                .find_map(|m| {
                    if let Message::ArmHeartbeat(h) = m {
                        Some(h.state)
                    } else {
                        None
                    }
                })
                .unwrap()
        }
        fn position(&self, joint: u8) -> f32 {
            self.cfg.arm.joints[usize::from(joint)]
                .lsb_to_rad(self.last_feedback(joint).position_lsb)
        }
    }

    #[test]
    fn commands_move_the_joint_at_its_velocity_limit_and_feedback_echoes_them() {
        let mut r = Rig::new();
        r.tick(50);
        assert_eq!(r.last_state(), NodeState::Ready);
        r.heartbeat();
        r.joint(0, 1.0);
        let seq = r.seq;
        r.tick(50);
        let v = r.cfg.arm.joints[0].max_velocity_rad_s;
        assert!((r.position(0) - v * 0.05).abs() < 2e-5, "{}", r.position(0));
        let fb = r.last_feedback(0);
        assert_eq!(fb.sequence, seq);
        assert_eq!(fb.status, protocol::STATUS_ENABLED);
        assert!(
            (f32::from(fb.velocity_mrad_s) - v * 1000.0).abs() <= 1.0,
            "{}",
            fb.velocity_mrad_s
        );
        for _ in 0..20 {
            r.heartbeat();
            r.tick(50);
        }
        assert!((r.position(0) - 1.0).abs() < 2e-5);
        assert_eq!(r.last_state(), NodeState::Running);
        assert_eq!(r.fw.stats().accepted_commands, 1);
        // The gripper closes on command and reports its opening in µm.
        r.heartbeat();
        r.send(Message::GripperCommand(GripperCommandRepr {
            opening_um: 0,
            effort_cn: 1000,
            sequence: 9,
            enable: true,
        }));
        for _ in 0..10 {
            r.heartbeat();
            r.tick(50);
        }
        let g = r
            .out
            .iter()
            .rev()
            .find_map(|m| {
                if let Message::GripperFeedback(g) = m {
                    Some(*g)
                } else {
                    None
                }
            })
            .unwrap();
        assert_eq!(g.opening_um, 0);
        assert_eq!(g.sequence, 9);
    }

    #[test]
    fn commands_beyond_limits_are_clamped_and_reported() {
        let mut r = Rig::new();
        r.heartbeat();
        r.joint(1, 9.0);
        r.tick(50);
        assert_eq!(r.fw.targets_rad()[1], r.cfg.arm.joints[1].max_position_rad);
        assert_eq!(r.fw.stats().clamped_commands, 1);
        assert_ne!(r.last_feedback(1).status & protocol::STATUS_LIMITED, 0);
        let f = r.faults();
        assert_eq!(f.len(), 1);
        assert_eq!(
            (f[0].code, f[0].severity, f[0].detail),
            (FaultCode::CommandClamped, Severity::Warning, 0x102)
        );
        // A velocity above the joint's limit is clamped too; the gripper's range and effort also.
        r.heartbeat();
        let repr = JointCommandRepr {
            position_lsb: 0,
            max_velocity_mrad_s: 60_000,
            sequence: 1,
            enable: true,
        };
        r.send(Message::JointCommand { joint: 0, repr });
        r.send(Message::GripperCommand(GripperCommandRepr {
            opening_um: 500_000,
            effort_cn: 60_000,
            sequence: 2,
            enable: true,
        }));
        assert_eq!(r.fw.stats().clamped_commands, 3);
        r.joint(2, 0.5);
        assert_eq!(
            r.fw.stats().clamped_commands,
            3,
            "in-range commands are not clamped"
        );
    }

    #[test]
    fn heartbeat_loss_holds_reports_and_refuses_until_heartbeats_and_commands_return() {
        let mut r = Rig::new();
        r.heartbeat();
        r.joint(0, 2.0);
        r.tick(50);
        r.heartbeat();
        r.tick(50);
        let before = r.position(0);
        assert!(before > 0.05);
        // No more heartbeats: within the 250 ms timeout the arm keeps moving, then it holds.
        let mut lost_at = None;
        for k in 0..10 {
            r.tick(50);
            if lost_at.is_none() && r.fw.holding() {
                lost_at = Some(k);
            }
        }
        assert_eq!(
            lost_at,
            Some(4),
            "holds on the first tick more than 250 ms after the last heartbeat"
        );
        let held = r.position(0);
        assert!(held < 2.0 - 0.1, "stopped short of the target");
        r.tick(50);
        assert_eq!(r.position(0), held, "holds");
        assert_eq!(r.last_state(), NodeState::Holding);
        assert_ne!(r.last_feedback(0).status & protocol::STATUS_HOLDING, 0);
        let lost: Vec<_> = r
            .faults()
            .into_iter()
            .filter(|f| f.code == FaultCode::HeartbeatLost)
            .collect();
        assert_eq!(lost.len(), 1, "reported once");
        assert_eq!(r.fw.stats().heartbeat_losses, 1);
        r.joint(0, -1.0);
        assert_eq!(r.fw.stats().refused_commands, 1);
        // Heartbeats resume: the old target is not resumed; the arm holds until a new command.
        r.heartbeat();
        r.tick(50);
        r.heartbeat();
        r.tick(50);
        assert_eq!(r.last_state(), NodeState::Running);
        assert!((r.position(0) - held).abs() < 1e-4);
        r.joint(0, -1.0);
        r.heartbeat();
        r.tick(50);
        assert!(r.position(0) < held - 0.05);
    }

    #[test]
    fn estop_latches_until_reset_and_anything_else_on_its_id_stops() {
        let mut r = Rig::new();
        r.heartbeat();
        r.joint(0, 2.0);
        r.tick(50);
        r.send(Message::EStop(EStopRepr {
            command: EStopCommand::Stop,
            source: Source::Operator,
        }));
        r.heartbeat();
        r.tick(50);
        let held = r.position(0);
        for _ in 0..5 {
            r.heartbeat();
            r.joint(0, -2.0);
            r.tick(50);
        }
        assert_eq!(
            r.position(0),
            held,
            "latched: commands refused, heartbeats do not clear it"
        );
        assert_eq!(r.fw.stats().refused_commands, 5);
        assert_eq!(r.last_state(), NodeState::EStopped);
        assert_ne!(r.last_feedback(0).status & protocol::STATUS_FAULT, 0);
        assert!(
            r.faults()
                .iter()
                .filter(|f| f.code == FaultCode::EStopLatched)
                .count()
                >= 5
        );
        r.send(Message::EStop(EStopRepr {
            command: EStopCommand::Reset,
            source: Source::Operator,
        }));
        r.heartbeat();
        r.tick(50);
        assert_eq!(r.last_state(), NodeState::Running);
        assert_eq!(r.position(0), held, "a reset alone does not move the arm");
        // A malformed frame on the e-stop id is a stop too (fail safe) and counts as malformed.
        let estop_id = r.cfg.can.estop_id;
        r.fw.handle_frame(estop_id, false, &[0xFF], r.now_us);
        assert!(r.fw.estopped());
        assert_eq!(r.fw.stats().malformed_frames, 1);
        assert_eq!(r.fw.stats().estops, 2);
    }

    #[test]
    fn malformed_frames_are_counted_reported_and_ignored() {
        let mut r = Rig::new();
        r.heartbeat();
        r.joint(0, 0.5);
        let cmd = r.cfg.arm.joints[0].command_id;
        let now = r.now_us;
        r.fw.handle_frame(cmd, false, &[0x10, 0x27, 0, 0, 0, 0, 1], now); // 7 bytes
        r.fw.handle_frame(cmd, false, &[0x10, 0x27, 0, 0, 0, 0, 1, 0x81], now); // reserved bit
        r.fw.handle_frame(cmd, true, &[0x10, 0x27, 0, 0, 0, 0, 1, 1], now); // 29-bit id on an 11-bit bus
        r.fw.handle_frame(0x555, false, &[1, 2, 3], now); // not ours
        let hb = r.cfg.can.controller_heartbeat_id;
        r.fw.handle_frame(hb, false, &[1, 77], now); // undefined state
        r.tick(50);
        let s = r.fw.stats();
        assert_eq!(
            (s.malformed_frames, s.unknown_frames, s.accepted_commands),
            (4, 1, 1)
        );
        assert!(
            (r.fw.targets_rad()[0] - 0.5).abs() < 1e-5,
            "the good command stands"
        );
        let f = r.faults();
        assert_eq!(f.len(), 1, "one report per tick: {f:?}");
        assert_eq!(f[0].code, FaultCode::MalformedFrame);
        assert_eq!(f[0].detail, hb, "names the last offending id");
    }

    #[test]
    fn lockstep_ticks_move_the_world_by_their_dt_not_by_the_time_elapsed() {
        let mut r = Rig::new();
        let tick = |r: &mut Rig, dt_s: f32| {
            let (cfg, out) = (&r.cfg, &mut r.out);
            let mut emit =
                |id: u32, data: &[u8]| out.push(Message::decode(cfg, id, false, data).unwrap());
            r.fw.tick_with_dt(r.now_us, dt_s, &mut r.world, &mut emit);
        };
        tick(&mut r, 0.0);
        // 400 ms later, with a fresh heartbeat and a command: a dt-0 tick reports, does not move.
        r.now_us += 400_000;
        r.heartbeat();
        r.joint(0, 2.0);
        tick(&mut r, 0.0);
        assert_eq!(r.position(0), 0.0, "a dt-0 tick does not move the arm");
        // A lockstep tick moves by exactly its dt (50 ms at the velocity limit), not the 410 ms
        // since the first tick.
        r.now_us += 10_000;
        r.heartbeat();
        tick(&mut r, 0.05);
        let v = r.cfg.arm.joints[0].max_velocity_rad_s;
        assert!((r.position(0) - v * 0.05).abs() < 2e-5, "{}", r.position(0));
    }

    #[test]
    fn arm_heartbeat_follows_its_period_and_feedback_every_tick() {
        let mut r = Rig::new();
        for _ in 0..100 {
            r.heartbeat();
            r.tick(10);
        }
        let hbs: Vec<u8> = r
            .out
            .iter()
            .filter_map(|m| {
                if let Message::ArmHeartbeat(h) = m {
                    Some(h.sequence)
                } else {
                    None
                }
            })
            .collect();
        assert_eq!(hbs.len(), 20, "every 50 ms over one second");
        assert!(hbs.windows(2).all(|w| w[1] == w[0].wrapping_add(1)));
        let fb = r
            .out
            .iter()
            .filter(|m| matches!(m, Message::JointFeedback { joint: 2, .. }))
            .count();
        assert_eq!(fb, 100);
        assert_eq!(r.fw.stats().faults_emitted, 0);
    }

    #[test]
    fn the_expert_solves_a_task_through_can_frames_alone() {
        // Controller side: expert actions encoded as protocol frames; arm side: this firmware.
        let cfg = crate::default_config();
        let task = Task::from_id("pick_place_zone/green/right+push/red/left").unwrap();
        let mut world = World::new(&cfg, &task, 21);
        let mut expert = crate::expert::Expert::new(&task, 21);
        let mut fw = Firmware::new(&cfg);
        let mut fb_seen = 0;
        let g = &cfg.arm.gripper;
        for t in 0..crate::env::max_steps(&task) as u64 {
            let now_us = t * 50_000;
            let a = expert.act(&world);
            let mut frames = vec![Message::ControllerHeartbeat(HeartbeatRepr {
                sequence: t as u8,
                state: NodeState::Running,
            })];
            for (i, j) in cfg.arm.joints.iter().enumerate() {
                let repr = JointCommandRepr {
                    position_lsb: j.rad_to_lsb(a[i]),
                    max_velocity_mrad_s: 0,
                    sequence: t as u8,
                    enable: true,
                };
                frames.push(Message::JointCommand {
                    joint: i as u8,
                    repr,
                });
            }
            let mm = if crate::gripper_closes(a[3]) {
                g.min_opening_mm
            } else {
                g.max_opening_mm
            };
            frames.push(Message::GripperCommand(GripperCommandRepr {
                opening_um: protocol::mm_to_um(mm),
                effort_cn: 2000,
                sequence: t as u8,
                enable: true,
            }));
            for m in frames {
                let mut buf = [0u8; MAX_PAYLOAD];
                let (id, len) = m.encode(&cfg, &mut buf).unwrap();
                fw.handle_frame(id, false, &buf[..len], now_us);
            }
            fw.tick(now_us + 50_000, &mut world, &mut |id, _| {
                fb_seen += usize::from(id == 0x181)
            });
            if world.success() {
                break;
            }
        }
        assert!(world.success(), "{} of 2 subtasks", world.subtasks_done());
        assert_eq!(fw.stats().refused_commands, 0);
        assert_eq!(fw.stats().clamped_commands, 0);
        assert!(fb_seen > 20);
    }
}
