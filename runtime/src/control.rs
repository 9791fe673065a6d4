//! The control loop, in the order a tick runs: read the bus → read the newest camera frame →
//! engine step → safety filter → heartbeat → send commands → trace.
//!
//! Time and the bus are injected: `dynamind run` passes a [`MonotonicClock`] and SocketCAN, the
//! demo and the tests a [`SimClock`] and the virtual bus, so every safety rule can be driven
//! deterministically and checked frame by frame. Decoding untrusted frames ([`parse_frame`]) and
//! acting on them ([`ControlLoop::apply`]) are separate functions.
//!
//! Safety rules, all of which end in a *hold* (re-sending the last safe command) or a *stop*:
//! - the safety filter (joint limits, max step, gripper range, NaN/Inf → hold), see [`crate::safety`];
//! - a tick whose work ends after `scheduled + deadline_budget_us` discards its action and holds
//!   (counted, fault frame `DeadlineMissed`);
//! - no joint feedback for `feedback_timeout_ms` → hold (fault `FeedbackTimeout`) until it returns;
//! - an e-stop frame (or anything malformed on the e-stop id) → latched stop: disable frames every
//!   tick until an explicit reset frame, then re-synchronise on the measured positions;
//! - a stop request (SIGINT/SIGTERM in `run`) → one hold, then disable frames, then return;
//! - the bus down (interface down, bus-off) → hold, without running the policy, until a send gets
//!   through again; then an `InterfaceDown`/`BusOff` warning (detail = ticks held) reports it;
//! - the controller heartbeat goes out every `heartbeat_period_ms`, carrying the loop's state:
//!   from the tick on simulated time (demo, tests), or, with [`ControlLoop::with_heartbeat_thread`],
//!   from [`crate::heartbeat`]'s thread, which beats only while this loop makes progress.
//!
//! Every tick takes a last look at the bus right before it sends, and again before each enabled
//! frame: an e-stop that arrived while the engine ran, or while the command was going out, turns
//! the rest of this tick's commands into disable frames, not one more move. At most the one frame
//! being written as the e-stop landed can follow it enabled.

use crate::can::{Bus, BusErrorKind, Frame};
use crate::engine::{Engine, EngineError, StepInfo};
use crate::frames::FrameReader;
use crate::heartbeat::LoopStatus;
use crate::safety::{Command, SafetyFilter, Verdict};
use dynamind_firmware_config::config::CanMode;
use dynamind_firmware_config::protocol::{
    DecodeErrorKind, EStopCommand, FaultCode, FaultRepr, GripperCommandRepr, HeartbeatRepr,
    MAX_PAYLOAD, Message, NodeState, Severity, Source, mm_to_um, n_to_cn,
};
use dynamind_firmware_config::{DeviceConfig, MAX_JOINTS};
use std::cell::Cell;
use std::io::Write;
use std::rc::Rc;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

// ----- time ----------------------------------------------------------------------------------

/// The loop's notion of time, in microseconds from an arbitrary origin.
pub trait Clock {
    /// Now.
    fn now_us(&mut self) -> u64;
    /// Blocks until `t_us` (returns at once if it has passed).
    fn sleep_until_us(&mut self, t_us: u64);
    /// `t_us` as a real `Instant`, for backends that bound their retries (`None` if simulated).
    fn instant_at(&self, _t_us: u64) -> Option<Instant> {
        None
    }
}

/// Real monotonic time; sleeps to absolute deadlines so periods do not drift.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl Clock for MonotonicClock {
    fn now_us(&mut self) -> u64 {
        self.origin.elapsed().as_micros() as u64
    }
    fn sleep_until_us(&mut self, t_us: u64) {
        let now = self.now_us();
        if t_us > now {
            std::thread::sleep(std::time::Duration::from_micros(t_us - now));
        }
    }
    fn instant_at(&self, t_us: u64) -> Option<Instant> {
        self.origin
            .checked_add(std::time::Duration::from_micros(t_us))
    }
}

/// Simulated time shared by clones: tests and the demo advance it explicitly.
#[derive(Debug, Clone, Default)]
pub struct SimClock {
    now: Rc<Cell<u64>>,
}

impl SimClock {
    /// A clock at 0 µs.
    pub fn new() -> Self {
        Self::default()
    }
    /// Moves time forward by `us`.
    pub fn advance(&self, us: u64) {
        self.now.set(self.now.get() + us);
    }
    /// The current time without needing `&mut`.
    pub fn get(&self) -> u64 {
        self.now.get()
    }
}

impl Clock for SimClock {
    fn now_us(&mut self) -> u64 {
        self.now.get()
    }
    fn sleep_until_us(&mut self, t_us: u64) {
        if t_us > self.now.get() {
            self.now.set(t_us);
        }
    }
}

// ----- the policy --------------------------------------------------------------------------

/// What turns a camera image into an action (the [`Engine`]; scripted policies in tests).
pub trait Policy {
    /// One step: image (u8 RGB `[3, H, W]`) and `last`, the joint targets last sent to the arm
    /// (its measured positions before the first command) → action (joint targets rad, gripper
    /// logit).
    fn step(&mut self, image: &[u8], last: &[f32]) -> Result<&[f32], EngineError>;
    /// What happened inside the last step, if the policy reports it.
    fn info(&self) -> Option<&StepInfo> {
        None
    }
}

impl Policy for Engine {
    fn step(&mut self, image: &[u8], last: &[f32]) -> Result<&[f32], EngineError> {
        Engine::step_from(self, image, last)
    }
    fn info(&self) -> Option<&StepInfo> {
        Some(Engine::info(self))
    }
}

impl<P: Policy + ?Sized> Policy for &mut P {
    fn step(&mut self, image: &[u8], last: &[f32]) -> Result<&[f32], EngineError> {
        (**self).step(image, last)
    }
    fn info(&self) -> Option<&StepInfo> {
        (**self).info()
    }
}

// ----- state and statistics ----------------------------------------------------------------

/// What the loop is doing this tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    /// No feedback from every joint yet: nothing to hold, no command sent.
    WaitingForFeedback,
    /// Policy in control.
    Running,
    /// Holding the last safe command (feedback lost or bus fault).
    Holding,
    /// E-stop latched: disable frames until a reset frame.
    EStopped,
    /// Stopped on request; the loop has ended.
    ShutDown,
}

impl Mode {
    /// Lower-case name for traces.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::WaitingForFeedback => "waiting",
            Self::Running => "running",
            Self::Holding => "holding",
            Self::EStopped => "estopped",
            Self::ShutDown => "shutdown",
        }
    }
    fn node_state(self) -> NodeState {
        match self {
            Self::WaitingForFeedback => NodeState::Ready,
            Self::Running => NodeState::Running,
            Self::Holding | Self::ShutDown => NodeState::Holding,
            Self::EStopped => NodeState::EStopped,
        }
    }
}

/// How [`ControlLoop::run_paced`] starts its ticks.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pacing {
    /// On absolute deadlines at `control.rate_hz`.
    Clock,
    /// Each new camera frame starts a tick (a camera that triggers the loop, or the sim camera
    /// stepping in lockstep); without a frame for one control period the loop ticks anyway.
    Camera,
}

/// Counters of everything the loop did or refused (all `u64`, no allocation).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Ticks run.
    pub ticks: u64,
    /// Ticks whose work overran the deadline budget (action discarded, held).
    pub late_ticks: u64,
    /// Whole control periods skipped because a tick overran into them.
    pub skipped_periods: u64,
    /// Ticks in [`Mode::Running`] that had no new camera frame (held).
    pub no_frame_ticks: u64,
    /// Actions with NaN/Inf (held).
    pub non_finite_actions: u64,
    /// Actions clamped to joint limits.
    pub limit_clamps: u64,
    /// Actions clamped to `max_step_rad`.
    pub step_clamps: u64,
    /// Ticks held because joint feedback timed out.
    pub feedback_timeout_ticks: u64,
    /// Ticks in the latched e-stop.
    pub estop_ticks: u64,
    /// E-stop frames (or malformed frames on the e-stop id) received.
    pub estops: u64,
    /// Engine errors (held).
    pub engine_errors: u64,
    /// Frames that did not decode (wrong length, reserved bits, unknown id …).
    pub malformed_frames: u64,
    /// Frames received.
    pub frames_received: u64,
    /// Frames sent.
    pub frames_sent: u64,
    /// Sends the bus refused (TX queue full, bus-off, interface down, …).
    pub send_errors: u64,
    /// Receive errors.
    pub recv_errors: u64,
    /// Heartbeats sent by the loop itself (inline mode, and the final one at shutdown).
    pub heartbeats: u64,
    /// Ticks held because the bus was down (interface down or bus-off).
    pub bus_down_ticks: u64,
    /// E-stops that arrived during a tick's work or its sending and stopped its commands (the
    /// last looks).
    pub estops_before_send: u64,
}

/// What one tick did (for traces, tests and the demo).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TickReport {
    /// The mode the tick ran in.
    pub mode: Mode,
    /// The command sent (if any).
    pub command: Option<Command>,
    /// What the safety filter did (if the policy ran).
    pub verdict: Option<Verdict>,
    /// The tick overran its deadline.
    pub late: bool,
    /// Microseconds from the tick's start to the end of its sends.
    pub work_us: u64,
}

/// Decoded view of a received frame: the only thing [`ControlLoop::apply`] ever sees.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Incoming {
    /// Position of joint `joint` (rad) and its status bits.
    JointFeedback {
        /// Joint index.
        joint: usize,
        /// Measured position (rad).
        position_rad: f32,
    },
    /// Gripper opening (mm).
    GripperFeedback {
        /// Measured opening (mm).
        opening_mm: f32,
    },
    /// E-stop: stop (or anything unreadable on the e-stop id) or reset.
    EStop {
        /// True for an explicit reset frame.
        reset: bool,
    },
    /// A frame for someone else, or information only (heartbeats, faults, other commands).
    Other,
    /// A frame that did not decode.
    Malformed,
}

/// Decodes one received frame against the configuration (no side effects).
pub fn parse_frame(cfg: &DeviceConfig, frame: &Frame) -> Incoming {
    use embedded_can::Frame as _;
    let id = frame.raw_id();
    match Message::decode(cfg, id, frame.is_extended(), frame.data()) {
        Ok(Message::JointFeedback { joint, repr }) => {
            match cfg.arm.joints.get(usize::from(joint)) {
                Some(j) => Incoming::JointFeedback {
                    joint: usize::from(joint),
                    position_rad: j.lsb_to_rad(repr.position_lsb),
                },
                None => Incoming::Malformed,
            }
        }
        Ok(Message::GripperFeedback(repr)) => Incoming::GripperFeedback {
            opening_mm: repr.opening_um as f32 / 1000.0,
        },
        Ok(Message::EStop(repr)) => Incoming::EStop {
            reset: repr.command == EStopCommand::Reset,
        },
        Ok(_) => Incoming::Other,
        // Fail safe: whatever arrives on the e-stop id and is not a valid reset is a stop.
        Err(_) if id == cfg.can.estop_id && frame.is_extended() == cfg.extended_ids() => {
            Incoming::EStop { reset: false }
        }
        Err(e) if e.kind == DecodeErrorKind::UnknownId => Incoming::Other,
        Err(_) => Incoming::Malformed,
    }
}

/// Latency samples kept for percentiles (preallocated; later samples are not kept).
const LATENCY_SAMPLES: usize = 1 << 16;

/// How a command went out.
enum Sent {
    /// Every frame went out.
    Heard,
    /// The bus refused a frame (the rest were still tried).
    NotHeard,
    /// An e-stop landed before an enabled frame; that frame and the rest were not sent.
    EStopLanded,
}

/// The control loop for one arm.
pub struct ControlLoop<'c, B: Bus, P: Policy> {
    cfg: &'c DeviceConfig,
    bus: B,
    policy: P,
    safety: SafetyFilter,
    mode: Mode,
    /// The last command sent with enable set; the hold target.
    last_safe: Option<Command>,
    measured_rad: [f32; MAX_JOINTS],
    last_feedback_us: [Option<u64>; MAX_JOINTS],
    gripper_mm: Option<f32>,
    estop_latched: bool,
    /// A reset arrived: re-synchronise on the measured positions before running.
    resync: bool,
    sequence: u8,
    heartbeat_sequence: u8,
    next_heartbeat_us: u64,
    /// Set by [`ControlLoop::with_heartbeat_thread`]: the thread beats, the loop publishes.
    status: Option<Arc<LoopStatus>>,
    /// The last send or receive found the bus down (interface down / bus-off): hold.
    bus_down: Option<BusErrorKind>,
    /// Ticks held since the bus went down.
    bus_down_ticks: u32,
    stats: Stats,
    latencies_us: Vec<u32>,
    trace: Option<Box<dyn Write + 'c>>,
}

impl<'c, B: Bus, P: Policy> ControlLoop<'c, B, P> {
    /// A loop for `cfg` (already validated) on `bus`, driven by `policy`.
    pub fn new(cfg: &'c DeviceConfig, bus: B, policy: P) -> Self {
        Self {
            cfg,
            bus,
            policy,
            safety: SafetyFilter::new(cfg),
            mode: Mode::WaitingForFeedback,
            last_safe: None,
            measured_rad: [0.0; MAX_JOINTS],
            last_feedback_us: [None; MAX_JOINTS],
            gripper_mm: None,
            estop_latched: false,
            resync: false,
            sequence: 0,
            heartbeat_sequence: 0,
            next_heartbeat_us: 0,
            status: None,
            bus_down: None,
            bus_down_ticks: 0,
            stats: Stats::default(),
            latencies_us: Vec::with_capacity(LATENCY_SAMPLES),
            trace: None,
        }
    }

    /// Writes one JSON line per tick to `out`.
    pub fn with_trace(mut self, out: impl Write + 'c) -> Self {
        self.trace = Some(Box::new(out));
        self
    }

    /// Hands the heartbeat to a [`crate::heartbeat::run`] thread reading `status`: the loop then
    /// publishes its state and progress there instead of sending heartbeats from the tick (it still
    /// sends the final one at shutdown, numbered from `status`).
    pub fn with_heartbeat_thread(mut self, status: Arc<LoopStatus>) -> Self {
        status.publish(self.node_state());
        status.mark_progress();
        self.status = Some(status);
        self
    }

    /// Counters so far.
    pub fn stats(&self) -> &Stats {
        &self.stats
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// Tick work times recorded so far (µs).
    pub fn latencies_us(&self) -> &[u32] {
        &self.latencies_us
    }

    /// The bus.
    pub fn bus_mut(&mut self) -> &mut B {
        &mut self.bus
    }

    /// The policy.
    pub fn policy_mut(&mut self) -> &mut P {
        &mut self.policy
    }

    /// Ends the loop, returning the bus and policy.
    pub fn into_parts(self) -> (B, P) {
        (self.bus, self.policy)
    }

    /// Runs ticks at the configured rate on absolute deadlines until `stop` is set (then shuts
    /// down) or `max_ticks` have run.
    pub fn run(
        &mut self,
        clock: &mut impl Clock,
        frames: &mut FrameReader<'_>,
        stop: &AtomicBool,
        max_ticks: Option<u64>,
    ) {
        self.run_paced(Pacing::Clock, clock, frames, stop, max_ticks)
    }

    /// Like [`ControlLoop::run`], with the ticks paced by `pacing`.
    pub fn run_paced(
        &mut self,
        pacing: Pacing,
        clock: &mut impl Clock,
        frames: &mut FrameReader<'_>,
        stop: &AtomicBool,
        max_ticks: Option<u64>,
    ) {
        if pacing == Pacing::Camera {
            return self.run_on_frames(clock, frames, stop, max_ticks);
        }
        let period = u64::from(self.cfg.control.period_us());
        let start = clock.now_us();
        let mut k: u64 = 0;
        loop {
            if stop.load(Ordering::Relaxed) {
                self.shutdown(clock);
                return;
            }
            if max_ticks.is_some_and(|m| k >= m) {
                return;
            }
            let scheduled = start + k * period;
            clock.sleep_until_us(scheduled);
            self.tick(scheduled, clock, frames);
            k += 1;
            // A tick that overran whole periods: skip them instead of bursting to catch up.
            let now = clock.now_us();
            let due = (now - start) / period + 1;
            if due > k + 1 {
                self.stats.skipped_periods += due - 1 - k;
                k = due - 1;
            }
        }
    }

    /// Camera pacing: each new frame starts a tick; without one for a control period, the loop
    /// ticks anyway (and holds), so feedback timeouts and e-stops are still acted on. A tick that
    /// did not use the waiting frame (waiting for feedback, holding, e-stopped) leaves it for the
    /// policy and makes the next tick wait the full period: an unused frame never makes the loop
    /// spin (a flood of disable frames while e-stopped), and the first frame is still the one
    /// the policy sees first when feedback arrives (what keeps lockstep episodes reproducible).
    fn run_on_frames(
        &mut self,
        clock: &mut impl Clock,
        frames: &mut FrameReader<'_>,
        stop: &AtomicBool,
        max_ticks: Option<u64>,
    ) {
        let period = u64::from(self.cfg.control.period_us());
        // Poll for the frame in small sleeps: no lock, no allocation; 1 ms is far below a tick.
        const POLL_US: u64 = 1000;
        let mut k: u64 = 0;
        let mut used_last = true;
        loop {
            if stop.load(Ordering::Relaxed) {
                self.shutdown(clock);
                return;
            }
            if max_ticks.is_some_and(|m| k >= m) {
                return;
            }
            let waited_from = clock.now_us();
            loop {
                let frame_ready = used_last && frames.has_new();
                let now = clock.now_us();
                if frame_ready || stop.load(Ordering::Relaxed) || now >= waited_from + period {
                    break;
                }
                clock.sleep_until_us(now + POLL_US);
            }
            let scheduled = clock.now_us();
            let taken = frames.taken();
            self.tick(scheduled, clock, frames);
            used_last = frames.taken() > taken;
            k += 1;
        }
    }

    /// One tick scheduled at `scheduled_us`: read bus → frame → step → safety → send.
    pub fn tick(
        &mut self,
        scheduled_us: u64,
        clock: &mut impl Clock,
        frames: &mut FrameReader<'_>,
    ) -> TickReport {
        let start = clock.now_us();
        let deadline = scheduled_us + u64::from(self.cfg.control.deadline_budget_us);
        self.stats.ticks += 1;
        if let Some(s) = &self.status {
            s.mark_progress();
        }
        self.bus.set_tick_deadline(clock.instant_at(deadline));

        // 1. Everything the bus has for us: decode, then act on it.
        self.receive(start);

        // 2. Which mode this tick runs in.
        self.mode = self.decide_mode(start);
        self.publish();

        // 3. Newest frame → engine → safety filter (only when the policy is in control).
        let mut verdict = None;
        let mut late = false;
        let mut command = self.last_safe;
        match self.mode {
            Mode::Running => {
                let last = self.last_safe.unwrap_or_else(|| self.measured_command());
                match frames.latest() {
                    None => self.stats.no_frame_ticks += 1,
                    Some(image) => match self.policy.step(&image, last.joints_rad()) {
                        Err(_) => {
                            self.stats.engine_errors += 1;
                        }
                        Ok(action) => {
                            let (cmd, v) = self.safety.filter(action, &last);
                            if clock.now_us() > deadline {
                                // Too late to act on: the world has moved on since the frame.
                                late = true;
                            } else {
                                verdict = Some(v);
                                command = Some(cmd);
                            }
                        }
                    },
                }
                if late {
                    self.stats.late_ticks += 1;
                    self.send_fault(
                        Severity::Warning,
                        FaultCode::DeadlineMissed,
                        self.stats.ticks as u32,
                    );
                }
                if let Some(v) = verdict {
                    self.count_verdict(v);
                }
            }
            Mode::Holding => {
                if self.bus_down.is_some() {
                    self.stats.bus_down_ticks += 1;
                    self.bus_down_ticks = self.bus_down_ticks.saturating_add(1);
                }
            }
            Mode::EStopped => self.stats.estop_ticks += 1,
            Mode::WaitingForFeedback | Mode::ShutDown => command = None,
        }

        // 4. The last look before acting: the engine may have run for a while, and an e-stop that
        // came in meanwhile must stop this tick's commands, not the next tick's. Sending looks
        // again before every enabled frame (step 6).
        let look_us = clock.now_us();
        if !self.estop_latched && self.estop_landed(look_us) {
            self.estop_stops_this_tick();
            verdict = None;
            command = self.last_safe;
        }

        // Whether this tick starts with the bus down: its first successful send ends the outage.
        let was_down = self.bus_down;

        // 5. Heartbeat on its own period, before the commands: firmware that just (re)gained our
        // heartbeat then accepts this tick's commands. With a heartbeat thread, it beats instead.
        if self.status.is_none() && start >= self.next_heartbeat_us {
            self.send_heartbeat();
            let hb = u64::from(self.cfg.control.heartbeat_period_ms) * 1000;
            // Absolute schedule, no drift; skip missed beats rather than bursting.
            self.next_heartbeat_us = if self.next_heartbeat_us == 0 {
                start + hb
            } else {
                self.next_heartbeat_us + hb
            };
            if self.next_heartbeat_us <= start {
                self.next_heartbeat_us = start + hb;
            }
        }

        // 6. Send: the command (or hold), or disable frames while e-stopped.
        match (self.mode, command) {
            (Mode::EStopped, Some(cmd)) => {
                self.send_command(&cmd, false, look_us);
            }
            (Mode::Running | Mode::Holding, Some(cmd)) => {
                match self.send_command(&cmd, true, look_us) {
                    // Only a command the arm got is the base of the next step limit and the hold.
                    Sent::Heard => self.last_safe = Some(cmd),
                    Sent::NotHeard => {}
                    Sent::EStopLanded => {
                        // Mid-command: the rest of the tick is what step 4 would have done.
                        self.estop_stops_this_tick();
                        verdict = None;
                        command = self.last_safe;
                        if let Some(held) = command {
                            self.send_command(&held, false, look_us);
                        }
                    }
                }
            }
            _ => {}
        }
        if let (Some(kind), None) = (was_down, self.bus_down) {
            // Back on the bus: say what happened while nothing could be said.
            let code = if kind == BusErrorKind::BusOff {
                FaultCode::BusOff
            } else {
                FaultCode::InterfaceDown
            };
            self.send_fault(Severity::Warning, code, self.bus_down_ticks);
            self.bus_down_ticks = 0;
        }
        if let Some(s) = &self.status {
            s.mark_progress();
        }

        let work_us = clock.now_us().saturating_sub(start);
        if self.latencies_us.len() < self.latencies_us.capacity() {
            self.latencies_us
                .push(u32::try_from(work_us).unwrap_or(u32::MAX));
        }
        let report = TickReport {
            mode: self.mode,
            command: if self.mode == Mode::WaitingForFeedback {
                None
            } else {
                command
            },
            verdict,
            late,
            work_us,
        };

        // 6. Trace line.
        if self.trace.is_some() {
            self.write_trace(start, &report);
        }
        report
    }

    /// Stops on request: one hold of the last safe command, then disable frames, a `Shutdown`
    /// fault and a final heartbeat.
    pub fn shutdown(&mut self, clock: &mut impl Clock) {
        let now_us = clock.now_us();
        self.mode = Mode::ShutDown;
        self.publish();
        if let Some(cmd) = self.last_safe {
            // No enable frame while an e-stop is latched: only the disable.
            if !self.estop_latched {
                self.send_command(&cmd, true, now_us);
            }
            self.send_command(&cmd, false, now_us);
        }
        self.send_fault(Severity::Info, FaultCode::Shutdown, 0);
        self.send_heartbeat();
        if let Some(s) = &self.status {
            s.finish();
        }
    }

    /// The state the heartbeat reports: a latched e-stop wins over every mode, shutdown included.
    fn node_state(&self) -> NodeState {
        if self.estop_latched {
            NodeState::EStopped
        } else {
            self.mode.node_state()
        }
    }

    /// An e-stop seen after the tick chose its mode stops this tick's commands: the tick becomes
    /// an e-stopped one (the caller sends disable frames of the last safe command).
    fn estop_stops_this_tick(&mut self) {
        self.stats.estops_before_send += 1;
        self.stats.estop_ticks += 1;
        self.mode = Mode::EStopped;
        self.publish();
    }

    fn publish(&self) {
        if let Some(s) = &self.status {
            s.publish(self.node_state());
        }
    }

    fn receive(&mut self, now_us: u64) {
        loop {
            match self.bus.recv() {
                Ok(Some(frame)) => {
                    self.stats.frames_received += 1;
                    let incoming = parse_frame(self.cfg, &frame);
                    self.apply(now_us, incoming);
                }
                Ok(None) => break,
                Err(e) => {
                    self.stats.recv_errors += 1;
                    if matches!(e.kind(), BusErrorKind::BusOff | BusErrorKind::InterfaceDown) {
                        self.bus_down = Some(e.kind());
                    }
                    break;
                }
            }
        }
    }

    /// Acts on one decoded frame.
    pub fn apply(&mut self, now_us: u64, incoming: Incoming) {
        match incoming {
            Incoming::JointFeedback {
                joint,
                position_rad,
            } => {
                self.measured_rad[joint] = position_rad;
                self.last_feedback_us[joint] = Some(now_us);
            }
            Incoming::GripperFeedback { opening_mm } => self.gripper_mm = Some(opening_mm),
            Incoming::EStop { reset: false } => {
                self.stats.estops += 1;
                if !self.estop_latched {
                    self.estop_latched = true;
                    self.send_fault(Severity::Fault, FaultCode::EStopLatched, 0);
                }
            }
            Incoming::EStop { reset: true } => {
                if self.estop_latched {
                    self.estop_latched = false;
                    self.resync = true;
                }
            }
            Incoming::Malformed => self.stats.malformed_frames += 1,
            Incoming::Other => {}
        }
    }

    fn decide_mode(&mut self, now_us: u64) -> Mode {
        let joints = self.cfg.arm.joints.len();
        let feedback = &self.last_feedback_us[..joints];
        if self.estop_latched {
            return Mode::EStopped;
        }
        if feedback.iter().any(Option::is_none) {
            return Mode::WaitingForFeedback;
        }
        if self.last_safe.is_none() || self.resync {
            // Start from where the arm is, never from a stale or default target.
            self.last_safe = Some(self.measured_command());
            self.resync = false;
        }
        let timeout_us = u64::from(self.cfg.control.feedback_timeout_ms) * 1000;
        let oldest = feedback.iter().flatten().copied().min().unwrap_or(0);
        if now_us.saturating_sub(oldest) > timeout_us {
            self.stats.feedback_timeout_ticks += 1;
            if self.mode != Mode::Holding {
                self.send_fault(Severity::Fault, FaultCode::FeedbackTimeout, 0);
            }
            return Mode::Holding;
        }
        if self.bus_down.is_some() {
            // The arm cannot hear us: never let the policy move ahead of what it last received.
            return Mode::Holding;
        }
        Mode::Running
    }

    fn measured_command(&self) -> Command {
        let n = self.cfg.arm.joints.len();
        Command::hold_at(
            &self.measured_rad[..n],
            self.gripper_mm
                .unwrap_or(self.cfg.arm.gripper.max_opening_mm),
        )
    }

    fn count_verdict(&mut self, v: Verdict) {
        if v.non_finite {
            self.stats.non_finite_actions += 1;
            self.send_fault(
                Severity::Warning,
                FaultCode::NonFiniteAction,
                self.stats.ticks as u32,
            );
        }
        if v.limit_clamped {
            self.stats.limit_clamps += 1;
        }
        if v.step_clamped {
            self.stats.step_clamps += 1;
        }
    }

    /// Sends one command (every joint, then the gripper) and says how it went out ([`Sent`]).
    ///
    /// Before every enabled frame it reads the bus once more (`now_us` stamps what it hears): an
    /// e-stop that lands while the command goes out ends it there, so at most the one frame being
    /// written as the e-stop arrived goes out enabled after it. Seen on the emulated aarch64 box:
    /// a look only before the first frame let a whole command (4 frames, 0.4–1.0 ms) follow it.
    fn send_command(&mut self, cmd: &Command, enable: bool, now_us: u64) -> Sent {
        use dynamind_firmware_config::protocol::JointCommandRepr;
        let mut all = true;
        let sequence = self.sequence;
        self.sequence = self.sequence.wrapping_add(1);
        for (i, j) in self.cfg.arm.joints.iter().enumerate() {
            if enable && self.estop_landed(now_us) {
                return Sent::EStopLanded;
            }
            let repr = JointCommandRepr {
                position_lsb: j.rad_to_lsb(cmd.joint_rad[i]),
                // 0 = the firmware's own velocity limit for the joint.
                max_velocity_mrad_s: 0,
                sequence,
                enable,
            };
            all &= self.send(Message::JointCommand {
                joint: i as u8,
                repr,
            });
        }
        if enable && self.estop_landed(now_us) {
            return Sent::EStopLanded;
        }
        let g = &self.cfg.arm.gripper;
        all &= self.send(Message::GripperCommand(GripperCommandRepr {
            opening_um: mm_to_um(cmd.gripper_mm),
            effort_cn: n_to_cn(g.max_effort_n),
            sequence,
            enable,
        }));
        if all { Sent::Heard } else { Sent::NotHeard }
    }

    /// One more look at the bus (step 4, and before each enabled frame): true if an e-stop is
    /// latched now.
    fn estop_landed(&mut self, now_us: u64) -> bool {
        if !self.estop_latched {
            self.receive(now_us);
        }
        self.estop_latched
    }

    fn send_heartbeat(&mut self) {
        let sequence = match &self.status {
            // One sequence across the thread's beats and this one.
            Some(s) => s.next_sequence(),
            None => self.heartbeat_sequence,
        };
        let repr = HeartbeatRepr {
            sequence,
            state: self.node_state(),
        };
        self.heartbeat_sequence = self.heartbeat_sequence.wrapping_add(1);
        self.stats.heartbeats += 1;
        self.send(Message::ControllerHeartbeat(repr));
    }

    fn send_fault(&mut self, severity: Severity, code: FaultCode, detail: u32) {
        self.send(Message::Fault(FaultRepr {
            source: Source::Controller,
            severity,
            code,
            detail,
        }));
    }

    /// Sends one message; true if the bus took it.
    fn send(&mut self, msg: Message) -> bool {
        let mut buf = [0u8; MAX_PAYLOAD];
        let Some((id, len)) = msg.encode(self.cfg, &mut buf) else {
            return false;
        };
        let id = crate::can::make_id(id, self.cfg.extended_ids());
        let frame = id.and_then(|id| match self.cfg.can.mode {
            CanMode::Classic => Frame::classic(id, &buf[..len]),
            CanMode::Fd => Frame::fd(id, &buf[..len]),
        });
        let Some(frame) = frame else { return false };
        match self.bus.send(&frame) {
            Ok(()) => {
                self.stats.frames_sent += 1;
                self.bus_down = None;
                true
            }
            Err(e) => {
                self.stats.send_errors += 1;
                if matches!(e.kind(), BusErrorKind::BusOff | BusErrorKind::InterfaceDown) {
                    self.bus_down = Some(e.kind());
                    if self.mode == Mode::Running {
                        // The arm will not hear us; its heartbeat timeout makes it hold.
                        self.mode = Mode::Holding;
                    }
                }
                false
            }
        }
    }

    fn write_trace(&mut self, t_us: u64, r: &TickReport) {
        let info = self
            .policy
            .info()
            .copied()
            .filter(|_| r.verdict.is_some() || r.late);
        let n = self.cfg.arm.joints.len();
        let bus_down = self.bus_down.is_some();
        let Some(out) = self.trace.as_mut() else {
            return;
        };
        let mut line = || -> std::io::Result<()> {
            write!(
                out,
                "{{\"tick\":{},\"t_us\":{},\"mode\":\"{}\",\"late\":{},\"bus_down\":{}",
                self.stats.ticks,
                t_us,
                r.mode.as_str(),
                r.late,
                bus_down
            )?;
            if let Some(i) = info {
                write!(
                    out,
                    ",\"score\":{},\"window_closed\":{},\"windows\":{},\"dynamics_norm\":{},\"goal_source\":\"{}\",\"frame_us\":{},\"reason_us\":{},\"act_us\":{}",
                    json_f32(i.score),
                    i.window_closed,
                    i.windows,
                    json_f32(i.goal_norm),
                    i.goal_source.map_or("none", |g| g.as_str()),
                    i.frame_us,
                    i.reason_us,
                    i.act_us
                )?;
                write!(out, ",\"action\":[")?;
                for (k, v) in i.action[..i.action_len].iter().enumerate() {
                    write!(out, "{}{}", if k > 0 { "," } else { "" }, json_f32(*v))?;
                }
                write!(out, "]")?;
            }
            if let Some(c) = r.command {
                write!(out, ",\"command_rad\":[")?;
                for (k, v) in c.joint_rad[..n].iter().enumerate() {
                    write!(out, "{}{}", if k > 0 { "," } else { "" }, json_f32(*v))?;
                }
                write!(out, "],\"gripper_mm\":{}", json_f32(c.gripper_mm))?;
            }
            writeln!(out, ",\"work_us\":{}}}", r.work_us)
        };
        // A trace that cannot be written must not stop the arm.
        let _ = line();
    }
}

/// A float as JSON (`null` for NaN/Inf, which JSON cannot hold).
struct JsonF32(f32);

impl std::fmt::Display for JsonF32 {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        if self.0.is_finite() {
            write!(f, "{}", self.0)
        } else {
            f.write_str("null")
        }
    }
}

fn json_f32(v: f32) -> JsonF32 {
    JsonF32(v)
}

/// Latency percentile `p` (0–100) of `samples` (µs), by sorting a copy.
pub fn percentile_us(samples: &[u32], p: f64) -> u32 {
    if samples.is_empty() {
        return 0;
    }
    let mut v = samples.to_vec();
    v.sort_unstable();
    let idx = ((p / 100.0) * (v.len() - 1) as f64).round() as usize;
    v[idx.min(v.len() - 1)]
}
