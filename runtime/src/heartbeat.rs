//! The controller heartbeat on its own thread, so a slow tick cannot stretch its period, yet
//! still a proof that the control loop is alive.
//!
//! The loop publishes two things through a shared [`LoopStatus`]: a progress counter it advances at
//! the start and end of every tick, and the state the heartbeat reports (ready, running, holding,
//! e-stopped). [`run`] sends a heartbeat every `control.heartbeat_period_ms` on an absolute schedule
//! carrying that state, but only while [`Liveness`] says the loop is alive: the counter moved within
//! the last `heartbeat_timeout_ms + one control period` (a tick may take up to the arm's own
//! heartbeat timeout; the period covers the wait between ticks). When the counter stops, the thread
//! sends one `DeadlineMissed` fault (detail = ms since the last progress) and goes silent, so the arm
//! holds on heartbeat loss just as if the whole process had hung; it beats again as soon as the loop
//! moves. A heartbeat thread that kept beating while the loop hangs would hide the fault from the arm.
//! For the same reason a beat is decided again, not sent, when the thread was held up for more than
//! a period after deciding it (the process stopped and continued): that claim of life is stale.
//!
//! The thread sends through its own handle on the loop's bus ([`crate::can::shared::SharedBus`]),
//! so when that bus is wrapped in the candump [`crate::can::recorder::Recorder`] every heartbeat
//! lands in the same sent-frames log as the loop's commands.

use crate::can::{Bus, Frame, make_id};
use crate::control::Clock;
use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::config::CanMode;
use dynamind_firmware_config::protocol::{
    FaultCode, FaultRepr, HeartbeatRepr, MAX_PAYLOAD, Message, NodeState, Severity, Source,
};
use std::sync::atomic::{AtomicBool, AtomicU8, AtomicU64, Ordering};

/// What the control loop shares with the heartbeat thread (atomics only: no lock, no allocation).
#[derive(Debug)]
pub struct LoopStatus {
    progress: AtomicU64,
    state: AtomicU8,
    sequence: AtomicU8,
    finished: AtomicBool,
    beats: AtomicU64,
    send_errors: AtomicU64,
    stalls: AtomicU64,
}

impl Default for LoopStatus {
    fn default() -> Self {
        Self::new()
    }
}

impl LoopStatus {
    /// A status reporting `Ready` with no progress yet.
    pub fn new() -> Self {
        Self {
            progress: AtomicU64::new(0),
            state: AtomicU8::new(NodeState::Ready as u8),
            sequence: AtomicU8::new(0),
            finished: AtomicBool::new(false),
            beats: AtomicU64::new(0),
            send_errors: AtomicU64::new(0),
            stalls: AtomicU64::new(0),
        }
    }

    /// The loop made progress (called at the start and end of every tick).
    pub fn mark_progress(&self) {
        self.progress.fetch_add(1, Ordering::Release);
    }

    /// The progress counter.
    pub fn progress(&self) -> u64 {
        self.progress.load(Ordering::Acquire)
    }

    /// Sets the state the next heartbeats carry.
    pub fn publish(&self, state: NodeState) {
        self.state.store(state as u8, Ordering::Release);
    }

    /// The state heartbeats carry now.
    pub fn state(&self) -> NodeState {
        match self.state.load(Ordering::Acquire) {
            x if x == NodeState::Running as u8 => NodeState::Running,
            x if x == NodeState::Holding as u8 => NodeState::Holding,
            x if x == NodeState::EStopped as u8 => NodeState::EStopped,
            x if x == NodeState::Fault as u8 => NodeState::Fault,
            _ => NodeState::Ready,
        }
    }

    /// The next heartbeat sequence number (shared by the thread and the loop's final heartbeat).
    pub fn next_sequence(&self) -> u8 {
        self.sequence.fetch_add(1, Ordering::AcqRel)
    }

    /// The loop has ended (its own final heartbeat is out): the thread stops without sending.
    pub fn finish(&self) {
        self.finished.store(true, Ordering::Release);
    }

    /// Whether [`LoopStatus::finish`] was called.
    pub fn finished(&self) -> bool {
        self.finished.load(Ordering::Acquire)
    }

    /// Heartbeats the thread sent.
    pub fn beats(&self) -> u64 {
        self.beats.load(Ordering::Relaxed)
    }

    /// Heartbeats (or stall faults) the bus refused.
    pub fn send_errors(&self) -> u64 {
        self.send_errors.load(Ordering::Relaxed)
    }

    /// Times the thread found the loop stalled and went silent.
    pub fn stalls(&self) -> u64 {
        self.stalls.load(Ordering::Relaxed)
    }
}

/// The liveness rule: the loop is alive while its progress counter moved within `window_us`.
#[derive(Debug, Clone, Copy)]
pub struct Liveness {
    window_us: u64,
    last_progress: Option<u64>,
    changed_at_us: u64,
    stall_reported: bool,
}

/// What the heartbeat thread does at one beat time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Beat {
    /// The loop is alive: send a heartbeat.
    Send,
    /// The loop just stalled (no progress for this many µs): report it once, send nothing.
    Stalled(u64),
    /// Still stalled: stay silent.
    Silent,
}

impl Liveness {
    /// The rule for `cfg`: a window of `heartbeat_timeout_ms` plus one control period.
    pub fn for_config(cfg: &DeviceConfig) -> Self {
        Self::new(
            u64::from(cfg.control.heartbeat_timeout_ms) * 1000 + u64::from(cfg.control.period_us()),
        )
    }

    /// A rule with an explicit window (µs).
    pub fn new(window_us: u64) -> Self {
        Self {
            window_us,
            last_progress: None,
            changed_at_us: 0,
            stall_reported: false,
        }
    }

    /// The window (µs).
    pub fn window_us(&self) -> u64 {
        self.window_us
    }

    /// Observes the counter at `now_us`; the first observation counts as progress.
    pub fn observe(&mut self, now_us: u64, progress: u64) -> Beat {
        if self.last_progress != Some(progress) {
            self.last_progress = Some(progress);
            self.changed_at_us = now_us;
            self.stall_reported = false;
        }
        let quiet_us = now_us.saturating_sub(self.changed_at_us);
        if quiet_us <= self.window_us {
            Beat::Send
        } else if !self.stall_reported {
            self.stall_reported = true;
            Beat::Stalled(quiet_us)
        } else {
            Beat::Silent
        }
    }
}

/// Builds one controller frame for `msg` (`None` only if the config's ids do not fit, which
/// validation rules out).
fn frame_for(cfg: &DeviceConfig, msg: &Message) -> Option<Frame> {
    let mut buf = [0u8; MAX_PAYLOAD];
    let (id, len) = msg.encode(cfg, &mut buf)?;
    let id = make_id(id, cfg.extended_ids())?;
    match cfg.can.mode {
        CanMode::Classic => Frame::classic(id, &buf[..len]),
        CanMode::Fd => Frame::fd(id, &buf[..len]),
    }
}

/// One heartbeat frame with the next sequence number of `status`.
pub fn heartbeat_frame(cfg: &DeviceConfig, status: &LoopStatus, state: NodeState) -> Option<Frame> {
    frame_for(
        cfg,
        &Message::ControllerHeartbeat(HeartbeatRepr {
            sequence: status.next_sequence(),
            state,
        }),
    )
}

/// The heartbeat thread's body: beats on `bus` every `heartbeat_period_ms` while the loop behind
/// `status` is alive, until `stop` is set or the loop [finishes](LoopStatus::finish).
pub fn run(
    cfg: &DeviceConfig,
    status: &LoopStatus,
    bus: &mut impl Bus,
    clock: &mut impl Clock,
    stop: &AtomicBool,
) {
    let period_us = u64::from(cfg.control.heartbeat_period_ms) * 1000;
    let mut liveness = Liveness::for_config(cfg);
    let mut next_us = clock.now_us();
    loop {
        clock.sleep_until_us(next_us);
        if stop.load(Ordering::Relaxed) || status.finished() {
            return;
        }
        let now_us = clock.now_us();
        let frame = match liveness.observe(now_us, status.progress()) {
            // A heartbeat claims the loop is alive now. A thread held up since it decided (the
            // process stopped and continued, a descheduled vCPU) would send a stale claim after
            // the arm's timeout, for a loop that may not have moved: decide again at once instead.
            Beat::Send => {
                let send_us = clock.now_us();
                if send_us > now_us + period_us {
                    next_us = send_us;
                    continue;
                }
                heartbeat_frame(cfg, status, status.state())
            }
            Beat::Stalled(quiet_us) => {
                status.stalls.fetch_add(1, Ordering::Relaxed);
                frame_for(
                    cfg,
                    &Message::Fault(FaultRepr {
                        source: Source::Controller,
                        severity: Severity::Fault,
                        code: FaultCode::DeadlineMissed,
                        detail: u32::try_from(quiet_us / 1000).unwrap_or(u32::MAX),
                    }),
                )
            }
            Beat::Silent => None,
        };
        if let Some(f) = frame {
            // The bus's own deadline for this send: the next beat (a retry past it is pointless).
            bus.set_tick_deadline(clock.instant_at(next_us + period_us));
            match bus.send(&f) {
                Ok(()) if f.raw_id() == cfg.can.controller_heartbeat_id => {
                    status.beats.fetch_add(1, Ordering::Relaxed);
                }
                Ok(()) => {}
                Err(_) => {
                    status.send_errors.fetch_add(1, Ordering::Relaxed);
                }
            }
        }
        // Absolute schedule, no drift; a beat missed by a descheduled thread is skipped, not burst.
        next_us += period_us;
        if next_us <= now_us {
            next_us = now_us + period_us;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::virtual_bus::VirtualBus;
    use crate::control::SimClock;
    use embedded_can::Frame as _;

    #[test]
    fn beats_while_the_counter_moves_and_reports_a_stall_once() {
        let mut l = Liveness::new(300);
        // Progress every 100 µs: always alive.
        for k in 0..10u64 {
            assert_eq!(l.observe(k * 100, k), Beat::Send, "tick {k}");
        }
        // The counter stops at 9 (last change at 900 µs): alive up to 1200, then one stall report.
        assert_eq!(l.observe(1100, 9), Beat::Send);
        assert_eq!(l.observe(1200, 9), Beat::Send);
        assert_eq!(l.observe(1250, 9), Beat::Stalled(350));
        assert_eq!(l.observe(1300, 9), Beat::Silent);
        assert_eq!(l.observe(5000, 9), Beat::Silent);
        // The loop moves again: beats resume at once.
        assert_eq!(l.observe(5100, 10), Beat::Send);
        assert_eq!(l.observe(5400, 10), Beat::Send);
        assert_eq!(l.observe(5500, 10), Beat::Stalled(400));
    }

    #[test]
    fn status_carries_the_published_state() {
        let s = LoopStatus::new();
        assert_eq!(s.state(), NodeState::Ready);
        for st in [NodeState::Running, NodeState::Holding, NodeState::EStopped] {
            s.publish(st);
            assert_eq!(s.state(), st);
        }
        assert_eq!((s.next_sequence(), s.next_sequence()), (0, 1));
    }

    /// Simulated time for the real thread body: `on_sleep` plays the loop; a sleep past
    /// `until_us` sets the stop flag.
    ///
    /// `freeze: Some((at, for))`: the first time the thread reads the clock at or after `at`, the
    /// whole process stops for `for` µs right after that read (SIGSTOP between decision and send).
    struct Scripted {
        clock: SimClock,
        until_us: u64,
        stop: std::sync::Arc<AtomicBool>,
        on_sleep: Box<dyn FnMut(u64)>,
        freeze: Option<(u64, u64)>,
    }

    impl Clock for Scripted {
        fn now_us(&mut self) -> u64 {
            let t = self.clock.get();
            if let Some((at, us)) = self.freeze
                && t >= at
            {
                self.freeze = None;
                self.clock.advance(us);
            }
            t
        }
        fn sleep_until_us(&mut self, t_us: u64) {
            self.clock.sleep_until_us(t_us);
            (self.on_sleep)(t_us);
            if t_us > self.until_us {
                self.stop.store(true, Ordering::Relaxed);
            }
        }
    }

    #[test]
    fn the_thread_goes_silent_while_the_loop_stalls_and_carries_its_state() {
        let cfg = dynamind_sim::default_config();
        let bus = VirtualBus::new();
        let mut arm = bus.endpoint();
        let mut ours = bus.endpoint();
        let status = std::sync::Arc::new(LoopStatus::new());
        status.publish(NodeState::Running);
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        // The loop progresses every 50 ms until 500 ms, then hangs; from 1500 ms it moves again,
        // e-stopped.
        let st = std::sync::Arc::clone(&status);
        let mut clock = Scripted {
            clock: SimClock::new(),
            until_us: 2_000_000,
            stop: std::sync::Arc::clone(&stop),
            on_sleep: Box::new(move |t| {
                if t >= 1_500_000 {
                    st.publish(NodeState::EStopped);
                }
                if (t <= 500_000 || t >= 1_500_000) && t % 50_000 == 0 {
                    st.mark_progress();
                }
            }),
            freeze: None,
        };
        run(&cfg, &status, &mut ours, &mut clock, &stop);
        let mut beats = Vec::new();
        let mut stall_faults = Vec::new();
        while let Ok(Some(f)) = arm.recv() {
            match Message::decode(&cfg, f.raw_id(), f.is_extended(), f.data()).unwrap() {
                Message::ControllerHeartbeat(h) => beats.push(h.state),
                Message::Fault(fr) if fr.code == FaultCode::DeadlineMissed => {
                    stall_faults.push(fr.detail)
                }
                m => panic!("unexpected {m:?}"),
            }
        }
        // Window = 250 ms heartbeat timeout + 50 ms period: beats at 0..=800 ms (17), one stall
        // report at 850 ms (350 ms quiet), silence until 1500 ms, then e-stopped beats to 2000 (11).
        assert_eq!(stall_faults, vec![350], "one stall report");
        assert_eq!(status.stalls(), 1);
        let running = beats.iter().filter(|s| **s == NodeState::Running).count();
        let estopped = beats.iter().filter(|s| **s == NodeState::EStopped).count();
        assert_eq!((running, estopped), (17, 11), "{beats:?}");
        assert_eq!(status.beats(), beats.len() as u64);
    }

    /// A bus that stamps each sent frame with the simulated time.
    struct Stamped {
        clock: SimClock,
        sent: Vec<(u64, Frame)>,
    }

    impl Bus for Stamped {
        fn send(&mut self, frame: &Frame) -> Result<(), crate::can::BusError> {
            self.sent.push((self.clock.get(), *frame));
            Ok(())
        }
        fn recv(&mut self) -> Result<Option<Frame>, crate::can::BusError> {
            Ok(None)
        }
    }

    #[test]
    fn a_beat_decided_before_the_process_stopped_is_not_sent_after_it_continues() {
        // The loop progresses every 50 ms until 500 ms; the process stops for 1.5 s right after
        // the thread decided the 550 ms beat; after the continue the loop needs until 2300 ms to
        // move again (its tick was cut in two). The arm must see one gap, not a stale beat at
        // 2050 ms that splits it in two.
        let cfg = dynamind_sim::default_config();
        let status = std::sync::Arc::new(LoopStatus::new());
        status.publish(NodeState::Running);
        let stop = std::sync::Arc::new(AtomicBool::new(false));
        let st = std::sync::Arc::clone(&status);
        let sim = SimClock::new();
        let mut bus = Stamped {
            clock: sim.clone(),
            sent: Vec::new(),
        };
        let mut clock = Scripted {
            clock: sim,
            until_us: 3_000_000,
            stop: std::sync::Arc::clone(&stop),
            on_sleep: Box::new(move |t| {
                if (t <= 500_000 || t >= 2_300_000) && t % 50_000 == 0 {
                    st.mark_progress();
                }
            }),
            freeze: Some((550_000, 1_500_000)),
        };
        run(&cfg, &status, &mut bus, &mut clock, &stop);
        let (mut beats, mut stalls) = (Vec::new(), Vec::new());
        for (t, f) in &bus.sent {
            match Message::decode(&cfg, f.raw_id(), f.is_extended(), f.data()) {
                Ok(Message::ControllerHeartbeat(_)) => beats.push(*t),
                Ok(Message::Fault(fr)) if fr.code == FaultCode::DeadlineMissed => {
                    stalls.push((*t, fr.detail))
                }
                _ => {}
            }
        }
        let timeout_us = u64::from(cfg.control.heartbeat_timeout_ms) * 1000;
        let gaps: Vec<(u64, u64)> = beats
            .windows(2)
            .filter(|w| w[1] - w[0] > timeout_us)
            .map(|w| (w[0], w[1]))
            .collect();
        assert_eq!(gaps, vec![(500_000, 2_300_000)], "beats at {beats:?}");
        // The stall is reported once, at the continue: 1.55 s after the last progress (500 ms).
        assert_eq!(stalls, vec![(2_050_000, 1550)]);
        assert_eq!(status.stalls(), 1);
    }
}
