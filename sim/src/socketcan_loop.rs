//! The firmware stand-in on a real SocketCAN interface (`dynamind-sim firmware`): non-blocking
//! reads, a tick at the control rate, the world stepped in real time — or, in lockstep, once per
//! command set, with the sim camera's frames published after each step ([`LoopOptions`]).

use crate::camera_stream::CameraServer;
use crate::firmware::{Firmware, Stats};
use crate::world::World;
use dynamind_firmware_config::DeviceConfig;
use dynamind_firmware_config::config::CanMode;
use embedded_can::{ExtendedId, Frame as _, Id, StandardId};
use socketcan::{CanAnyFrame, CanFdFrame, CanFdSocket, CanFrame, CanSocket, Socket};
use std::io;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

/// Why the loop stopped with an error.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum LoopError {
    /// The interface could not be opened.
    #[error("cannot open CAN interface {iface:?}: {source} (is it up? `ip link set {iface} up`)")]
    Open {
        /// The interface.
        iface: String,
        /// The OS error.
        source: io::Error,
    },
    /// Reading or writing failed for a reason other than a full queue.
    #[error("CAN interface {iface:?}: {what}: {source}")]
    Io {
        /// The interface.
        iface: String,
        /// What was being done.
        what: &'static str,
        /// The OS error.
        source: io::Error,
    },
}

/// What the loop did.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopReport {
    /// The firmware's counters.
    pub firmware: Stats,
    /// Frames dropped because the transmit queue was full (ENOBUFS).
    pub tx_dropped: u64,
    /// Remote and error frames received (ignored).
    pub non_data_frames: u64,
    /// Ticks that started more than one period late.
    pub late_ticks: u64,
    /// Wall time run (s).
    pub elapsed_s: f64,
    /// Reads and sends refused because the interface was down (ENETDOWN); the loop waits it out.
    pub net_down_errors: u64,
    /// World ticks (lockstep: one per command set, plus the first).
    pub world_ticks: u64,
    /// Camera frames published.
    pub frames_published: u64,
    /// How the lockstep episode ended (`None` while it runs, or without one).
    pub episode: Option<EpisodeOutcome>,
}

impl std::fmt::Display for LoopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.firmware;
        write!(
            f,
            "firmware: {:.1} s, {} ticks ({} late), rx {} (malformed {}, unknown {}, non-data {}), \
             commands {} accepted / {} clamped / {} refused, heartbeats {} (lost {}), e-stops {} (resets {}), \
             tx {} (faults {}, dropped {}), interface-down errors {}, world ticks {}, camera frames {}",
            self.elapsed_s,
            s.ticks,
            self.late_ticks,
            s.frames_received,
            s.malformed_frames,
            s.unknown_frames,
            self.non_data_frames,
            s.accepted_commands,
            s.clamped_commands,
            s.refused_commands,
            s.heartbeats_received,
            s.heartbeat_losses,
            s.estops,
            s.resets,
            s.frames_emitted,
            s.faults_emitted,
            self.tx_dropped,
            self.net_down_errors,
            self.world_ticks,
            self.frames_published
        )?;
        if let Some(e) = self.episode {
            write!(
                f,
                "\nEPISODE ticks={} success={} subtasks_done={}",
                e.ticks, e.success, e.subtasks_done
            )?;
        }
        Ok(())
    }
}

enum Sock {
    Classic(CanSocket),
    Fd(CanFdSocket),
}

/// A received data frame: id, extended flag, payload.
type Rx = (u32, bool, [u8; 64], usize);

fn raw_id(id: Id) -> (u32, bool) {
    match id {
        Id::Standard(s) => (u32::from(s.as_raw()), false),
        Id::Extended(e) => (e.as_raw(), true),
    }
}

fn data_frame<F: embedded_can::Frame>(f: &F) -> Rx {
    let (id, ext) = raw_id(f.id());
    let mut buf = [0u8; 64];
    let d = f.data();
    buf[..d.len()].copy_from_slice(d);
    (id, ext, buf, d.len())
}

impl Sock {
    /// The next data frame, `Ok(None)` when nothing is waiting; remote/error frames → `Err(None)`.
    fn recv(&self) -> io::Result<Option<Result<Rx, ()>>> {
        let r = match self {
            Sock::Classic(s) => s.read_frame().map(|f| match f {
                CanFrame::Data(d) => Ok(data_frame(&d)),
                _ => Err(()),
            }),
            Sock::Fd(s) => s.read_frame().map(|f| match f {
                CanAnyFrame::Normal(d) => Ok(data_frame(&d)),
                CanAnyFrame::Fd(d) => Ok(data_frame(&d)),
                _ => Err(()),
            }),
        };
        match r {
            Ok(x) => Ok(Some(x)),
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(None),
            Err(e) => Err(e),
        }
    }

    fn send(&self, id: Id, data: &[u8]) -> io::Result<()> {
        let bad = || io::Error::new(io::ErrorKind::InvalidInput, "frame does not fit");
        match self {
            Sock::Classic(s) => s.write_frame(&CanFrame::new(id, data).ok_or_else(bad)?),
            Sock::Fd(s) => s.write_frame(&CanFdFrame::new(id, data).ok_or_else(bad)?),
        }
    }
}

/// How [`run_with`] steps the world and what it serves.
#[derive(Default)]
pub struct LoopOptions<'a> {
    /// Lockstep: step the world by this much (s) once per command set received (the gripper
    /// command closes a set: the controller sends it after the joints), not by the real time
    /// elapsed, so emulation jitter cannot change the trajectory. Liveness, feedback and heartbeats
    /// stay on real time (ticks with no world step in between).
    pub lockstep_dt_s: Option<f32>,
    /// Publish the world as the camera sees it after every world step (lockstep: the first frame
    /// once a client is connected, and nothing is sent on the bus before that).
    pub camera: Option<&'a mut CameraServer>,
    /// Lockstep episode: after this many world ticks, or on success, the episode is over: the
    /// camera stream ends and the world stops stepping (the firmware keeps holding and reporting).
    pub episode_max_ticks: Option<usize>,
}

/// The end of a lockstep episode.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct EpisodeOutcome {
    /// World ticks run (the first, with no step, included: `dynamind demo` counts the same way).
    pub ticks: usize,
    /// The task succeeded.
    pub success: bool,
    /// Subtasks done.
    pub subtasks_done: usize,
}

/// Run the firmware on `iface` until `stop` is set; the world is stepped in real time.
pub fn run(
    cfg: &DeviceConfig,
    iface: &str,
    world: &mut World,
    stop: &AtomicBool,
) -> Result<LoopReport, LoopError> {
    run_with(cfg, iface, world, stop, LoopOptions::default())
}

/// ENETDOWN: the interface is down; firmware on a real bus waits for it to come back.
const ENETDOWN: i32 = 100;
/// ENOBUFS: the transmit queue is full.
const ENOBUFS: i32 = 105;

/// Run the firmware on `iface` until `stop` is set, as `opts` says.
pub fn run_with(
    cfg: &DeviceConfig,
    iface: &str,
    world: &mut World,
    stop: &AtomicBool,
    mut opts: LoopOptions<'_>,
) -> Result<LoopReport, LoopError> {
    let open_err = |source| LoopError::Open {
        iface: iface.to_string(),
        source,
    };
    let io_err = |what: &'static str| {
        move |source| LoopError::Io {
            iface: iface.to_string(),
            what,
            source,
        }
    };
    let sock = match cfg.can.mode {
        CanMode::Classic => Sock::Classic(CanSocket::open(iface).map_err(open_err)?),
        CanMode::Fd => Sock::Fd(CanFdSocket::open(iface).map_err(open_err)?),
    };
    match &sock {
        Sock::Classic(s) => s.set_nonblocking(true),
        Sock::Fd(s) => s.set_nonblocking(true),
    }
    .map_err(io_err("set non-blocking"))?;
    let mut fw = Firmware::new(cfg);
    let mut report = LoopReport::default();
    let lockstep = opts.lockstep_dt_s;
    let mut period = Duration::from_micros(u64::from(cfg.control.period_us()));
    if lockstep.is_some() {
        // Real-time ticks only watch and report in lockstep: at least every heartbeat period, so
        // a lost controller heartbeat is noticed (and shown in the arm's heartbeat) in time.
        period = period.min(Duration::from_millis(u64::from(
            cfg.control.heartbeat_period_ms,
        )));
    }
    let start = Instant::now();
    let mut next_tick = start;
    let extended = cfg.extended_ids();
    let mut send_error: Option<io::Error> = None;
    // Lockstep with a camera: nothing happens on the bus until the camera has a client.
    let mut started = !(lockstep.is_some() && opts.camera.is_some());
    let mut episode_over = false;
    let gripper_cmd = cfg.arm.gripper.command_id;
    while !stop.load(Ordering::Relaxed) {
        let mut command_set = false;
        loop {
            match sock.recv() {
                Ok(None) => break,
                Ok(Some(Err(()))) => report.non_data_frames += 1,
                Ok(Some(Ok((id, ext, buf, len)))) => {
                    let now_us = start.elapsed().as_micros() as u64;
                    fw.handle_frame(id, ext, &buf[..len], now_us);
                    command_set |= id == gripper_cmd && ext == extended;
                }
                Err(e) if e.raw_os_error() == Some(ENETDOWN) => {
                    report.net_down_errors += 1;
                    break;
                }
                Err(e) => return Err(io_err("read")(e)),
            }
        }
        if let Some(cam) = opts.camera.as_deref_mut()
            && !episode_over
        {
            cam.poll_accept()
                .map_err(io_err("accept a sim camera client"))?;
        }
        let now = Instant::now();
        // Which tick, if any: a world step (lockstep, on a command set, or the first one), or a
        // real-time tick (the world steps by the time elapsed; in lockstep, not at all).
        let mut world_dt = None;
        if let Some(dt) = lockstep {
            if !started && opts.camera.as_deref().is_some_and(|c| c.connected()) {
                started = true;
                world_dt = Some(0.0);
            } else if started && command_set && !episode_over {
                world_dt = Some(dt);
            }
        }
        let due = started && now >= next_tick;
        if world_dt.is_some() || due {
            if due {
                if now > next_tick + period {
                    report.late_ticks += 1;
                    next_tick = now;
                }
                next_tick += period;
            }
            let now_us = start.elapsed().as_micros() as u64;
            let tx_dropped = &mut report.tx_dropped;
            let mut emit = |id: u32, data: &[u8]| {
                let id = if extended {
                    ExtendedId::new(id).map(Id::Extended)
                } else {
                    u16::try_from(id)
                        .ok()
                        .and_then(StandardId::new)
                        .map(Id::Standard)
                };
                let Some(id) = id else { return };
                match sock.send(id, data) {
                    Ok(()) => {}
                    // ENOBUFS: the TX queue is full; ENETDOWN: the link is down. Real firmware
                    // drops and sends fresh state next tick.
                    Err(e)
                        if matches!(e.raw_os_error(), Some(ENOBUFS | ENETDOWN))
                            || e.kind() == io::ErrorKind::WouldBlock =>
                    {
                        *tx_dropped += 1
                    }
                    Err(e) => send_error = Some(e),
                }
            };
            match (lockstep, world_dt) {
                (None, _) => fw.tick(now_us, world, &mut emit),
                (Some(_), Some(dt)) => fw.tick_with_dt(now_us, dt, world, &mut emit),
                (Some(_), None) => fw.tick_with_dt(now_us, 0.0, world, &mut emit),
            }
            if let Some(e) = send_error.take() {
                return Err(io_err("write")(e));
            }
            if world_dt.is_some() {
                report.world_ticks += 1;
                let over = world.success()
                    || opts
                        .episode_max_ticks
                        .is_some_and(|m| report.world_ticks as usize >= m);
                if let Some(cam) = opts.camera.as_deref_mut() {
                    if !over {
                        // A client that went away ends the episode too (the runtime stopped).
                        if cam.publish(world).is_err() {
                            episode_over = true;
                        }
                    } else {
                        cam.close();
                    }
                    report.frames_published = cam.frames_sent();
                }
                if over && !episode_over {
                    episode_over = true;
                    report.episode = Some(EpisodeOutcome {
                        ticks: report.world_ticks as usize,
                        success: world.success(),
                        subtasks_done: world.subtasks_done(),
                    });
                }
            }
        }
        let wait = next_tick.saturating_duration_since(Instant::now());
        // Lockstep answers a command set at once: poll the socket often.
        let cap = if !started {
            Duration::from_millis(5)
        } else if lockstep.is_some() {
            Duration::from_micros(1000)
        } else {
            Duration::from_millis(1)
        };
        std::thread::sleep(wait.min(cap));
    }
    report.firmware = fw.stats().clone();
    report.elapsed_s = start.elapsed().as_secs_f64();
    Ok(report)
}
