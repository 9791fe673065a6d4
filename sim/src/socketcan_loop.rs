//! The firmware stand-in on a real SocketCAN interface (`dynamind-sim firmware`): non-blocking
//! reads, a tick at the control rate, the world stepped in real time.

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
}

impl std::fmt::Display for LoopReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let s = &self.firmware;
        write!(
            f,
            "firmware: {:.1} s, {} ticks ({} late), rx {} (malformed {}, unknown {}, non-data {}), \
             commands {} accepted / {} clamped / {} refused, heartbeats {} (lost {}), e-stops {} (resets {}), \
             tx {} (faults {}, dropped {})",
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
            self.tx_dropped
        )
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

/// Run the firmware on `iface` until `stop` is set; the world is stepped in real time.
pub fn run(
    cfg: &DeviceConfig,
    iface: &str,
    world: &mut World,
    stop: &AtomicBool,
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
    let period = Duration::from_micros(u64::from(cfg.control.period_us()));
    let start = Instant::now();
    let mut next_tick = start;
    let extended = cfg.extended_ids();
    let mut send_error: Option<io::Error> = None;
    while !stop.load(Ordering::Relaxed) {
        loop {
            match sock.recv().map_err(io_err("read"))? {
                None => break,
                Some(Err(())) => report.non_data_frames += 1,
                Some(Ok((id, ext, buf, len))) => {
                    let now_us = start.elapsed().as_micros() as u64;
                    fw.handle_frame(id, ext, &buf[..len], now_us);
                }
            }
        }
        let now = Instant::now();
        if now >= next_tick {
            if now > next_tick + period {
                report.late_ticks += 1;
                next_tick = now;
            }
            next_tick += period;
            let now_us = start.elapsed().as_micros() as u64;
            let tx_dropped = &mut report.tx_dropped;
            fw.tick(now_us, world, &mut |id, data| {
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
                    // ENOBUFS: the TX queue is full; real firmware drops and sends fresh state next tick.
                    Err(e)
                        if e.raw_os_error() == Some(105)
                            || e.kind() == io::ErrorKind::WouldBlock =>
                    {
                        *tx_dropped += 1
                    }
                    Err(e) => send_error = Some(e),
                }
            });
            if let Some(e) = send_error.take() {
                return Err(io_err("write")(e));
            }
        }
        let wait = next_tick.saturating_duration_since(Instant::now());
        std::thread::sleep(wait.min(Duration::from_millis(1)));
    }
    report.firmware = fw.stats().clone();
    report.elapsed_s = start.elapsed().as_secs_f64();
    Ok(report)
}
