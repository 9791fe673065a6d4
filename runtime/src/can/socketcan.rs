//! SocketCAN backend: the [`Bus`] trait on a Linux CAN interface (`can0`, `vcan0`, …).
//!
//! What the control loop gets from it, beyond send and receive:
//! - classic CAN or CAN FD (with bit-rate switch) as `can.mode` says; an FD config on an
//!   interface whose MTU is classic is refused at open, not discovered on the first send;
//! - non-blocking I/O: [`Bus::recv`] never waits, [`Bus::send`] waits at most the bounded TX
//!   retry (ENOBUFS: the kernel's TX queue is full and the socketcan crate does not retry), cut
//!   short by the tick deadline the loop sets with [`Bus::set_tick_deadline`]; a frame
//!   that still does not fit is counted in [`BusStats::tx_dropped`] and reported as
//!   [`BusErrorKind::TxQueueFull`], so the loop holds instead of losing it silently;
//! - kernel filters for exactly the identifiers this node consumes (other traffic never wakes us);
//! - error frames decoded and counted ([`BusStats`]): bus-off latches [`BusErrorKind::BusOff`]
//!   until the controller reports a restart, so the loop holds with a clear fault;
//! - interface down/up: `ENETDOWN` becomes [`BusErrorKind::InterfaceDown`] on every call while the
//!   link is down and the bus resumes by itself when it is back up; an interface that disappears
//!   and comes back (USB adapter replugged) is reopened.
//!
//! Tested against a real kernel CAN stack (vcan in a QEMU guest): `runtime/tests/vcan_socketcan.rs`
//! and `ci/vcan/run.sh`.

use std::io;
use std::thread;
use std::time::{Duration, Instant};

use ::socketcan::id::FdFlags;
use ::socketcan::{
    CanAnyFrame, CanDataFrame, CanError, CanErrorFrame, CanFdFrame, CanFdSocket, CanFilter,
    CanFrame, CanRemoteFrame, CanSocket, ErrorCause, Socket, SocketOptions,
};
use dynamind_firmware_config::config::{CanMode, DeviceConfig};
use embedded_can::Frame as _;

use super::{Bus, BusError, BusErrorKind, Frame};

/// CAN FD interfaces report this MTU (`sizeof(struct canfd_frame)`); classic ones 16.
const CANFD_MTU: u32 = 72;
/// Error classes we subscribe to: everything the kernel reports.
const ERR_MASK_ALL: u32 = 0x1FFF_FFFF;
/// errno values (asm-generic/errno.h: the same on x86_64 and aarch64 Linux).
const ENXIO: i32 = 6;
const EAGAIN: i32 = 11;
const ENODEV: i32 = 19;
const EINVAL: i32 = 22;
const EMSGSIZE: i32 = 90;
const ENETDOWN: i32 = 100;
const ENOBUFS: i32 = 105;
/// `CAN_EFF_FLAG` / `CAN_RTR_FLAG` / `CAN_SFF_MASK` / `CAN_EFF_MASK` from linux/can.h.
const EFF_FLAG: u32 = 0x8000_0000;
const RTR_FLAG: u32 = 0x4000_0000;
const SFF_MASK: u32 = 0x0000_07FF;
const EFF_MASK: u32 = 0x1FFF_FFFF;

/// How [`SocketCanBus`] opens and drives its interface.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SocketCanOptions {
    /// Interface name, e.g. `can0`.
    pub interface: String,
    /// Classic CAN or CAN FD.
    pub mode: CanMode,
    /// True if the identifiers on this bus are 29-bit.
    pub extended_ids: bool,
    /// Identifiers this node receives; the kernel drops everything else. Empty = receive nothing.
    pub rx_ids: Vec<u32>,
    /// Longest a send retries a full TX queue before it counts a drop (µs).
    pub tx_retry_budget_us: u32,
    /// Pause between two TX retries (µs): long enough for the controller to free a mailbox.
    pub tx_retry_pause_us: u32,
}

impl SocketCanOptions {
    /// Options for the controller (the runtime) on the bus of `cfg`: it consumes joint and gripper
    /// feedback, the arm's heartbeat, e-stop and fault frames.
    pub fn for_controller(cfg: &DeviceConfig) -> Self {
        let mut rx_ids: Vec<u32> = cfg.arm.joints.iter().map(|j| j.feedback_id).collect();
        rx_ids.extend([
            cfg.arm.gripper.feedback_id,
            cfg.can.arm_heartbeat_id,
            cfg.can.estop_id,
            cfg.can.fault_id,
        ]);
        Self {
            interface: cfg.can.interface.as_str().to_owned(),
            mode: cfg.can.mode,
            extended_ids: cfg.extended_ids(),
            rx_ids,
            // A tenth of the tick: a full queue may cost the tick some slack, never the deadline.
            tx_retry_budget_us: (cfg.control.period_us() / 10).clamp(200, 5_000),
            tx_retry_pause_us: 100,
        }
    }
}

/// Counters of everything the backend saw; the loop logs them and the tests assert on them.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct BusStats {
    /// Frames written to the kernel.
    pub tx_frames: u64,
    /// Data frames received (after the kernel filters).
    pub rx_frames: u64,
    /// Writes that found the TX queue full and were tried again.
    pub tx_retries: u64,
    /// Frames given up on after the retry budget: each one was reported as `TxQueueFull`.
    pub tx_dropped: u64,
    /// Error frames received, whatever their cause.
    pub error_frames: u64,
    /// Bus-off reports.
    pub bus_off: u64,
    /// Controller restarts after bus-off.
    pub restarts: u64,
    /// Controller problem reports (error warning/passive, RX/TX overflow).
    pub controller_problems: u64,
    /// Transmissions nobody acknowledged (no other node on the bus, or a cable fault).
    pub no_ack: u64,
    /// Protocol violations (bit, stuff, form, CRC errors) and bus errors.
    pub protocol_errors: u64,
    /// Lost arbitration reports.
    pub lost_arbitration: u64,
    /// Transceiver faults and TX timeouts.
    pub transceiver_faults: u64,
    /// Error causes this backend does not classify.
    pub other_errors: u64,
    /// Times the interface went down (or away).
    pub link_down: u64,
    /// Times it came back.
    pub link_up: u64,
}

/// Opening the interface failed: which interface and why.
#[derive(Debug, thiserror::Error)]
pub enum OpenError {
    /// The socket could not be opened or bound (interface missing, no permission, no CAN support).
    #[error(
        "SocketCAN interface {interface}: cannot open: {source} (does `ip link show {interface}` list it?)"
    )]
    Open {
        /// Interface name.
        interface: String,
        /// The OS error.
        source: io::Error,
    },
    /// A socket option (filters, error mask, non-blocking) was refused.
    #[error("SocketCAN interface {interface}: cannot set {what}: {source}")]
    Setup {
        /// Interface name.
        interface: String,
        /// The option.
        what: &'static str,
        /// The OS error.
        source: io::Error,
    },
    /// `can.mode = "fd"` but the interface only carries classic frames.
    #[error(
        "SocketCAN interface {interface}: can.mode = \"fd\" but the interface MTU is {mtu} (classic CAN); \
         use mode = \"classic\" or enable FD (`ip link set {interface} mtu 72` / `type can fd on`)"
    )]
    NotFd {
        /// Interface name.
        interface: String,
        /// The MTU found.
        mtu: u32,
    },
    /// An identifier in `rx_ids` does not fit the configured width.
    #[error("SocketCAN interface {interface}: receive id {id:#X} does not fit {width} identifiers")]
    BadId {
        /// Interface name.
        interface: String,
        /// The identifier.
        id: u32,
        /// "11-bit" or "29-bit".
        width: &'static str,
    },
}

/// The socket, in the flavour the mode asks for.
enum Sock {
    Classic(CanSocket),
    Fd(CanFdSocket),
}

/// One received item, before classification.
enum Rx {
    Data(Frame),
    Error(CanErrorFrame),
    Skip,
}

/// The SocketCAN implementation of [`Bus`].
pub struct SocketCanBus {
    opts: SocketCanOptions,
    /// `None` after the interface disappeared; reopened on the next call.
    sock: Option<Sock>,
    stats: BusStats,
    /// Latched by a bus-off error frame until a restart is reported.
    bus_off: bool,
    /// Set by ENETDOWN; cleared when a write succeeds or the link reports IFF_UP again.
    link_down: bool,
    /// The loop's end of tick: TX retries never run past it.
    tick_deadline: Option<Instant>,
}

impl SocketCanBus {
    /// Open the interface, install the receive filters and the error mask, go non-blocking.
    pub fn open(opts: SocketCanOptions) -> Result<Self, OpenError> {
        let sock = open_socket(&opts)?;
        Ok(Self {
            opts,
            sock: Some(sock),
            stats: BusStats::default(),
            bus_off: false,
            link_down: false,
            tick_deadline: None,
        })
    }

    /// Open the controller's side of the bus described by `cfg`.
    pub fn open_for_controller(cfg: &DeviceConfig) -> Result<Self, OpenError> {
        Self::open(SocketCanOptions::for_controller(cfg))
    }

    /// The options this bus was opened with.
    pub fn options(&self) -> &SocketCanOptions {
        &self.opts
    }

    /// Counters so far.
    pub fn stats(&self) -> BusStats {
        self.stats
    }

    /// True while the controller is bus-off (sends are refused until it restarts).
    pub fn is_bus_off(&self) -> bool {
        self.bus_off
    }

    /// True while the interface is down or missing.
    pub fn is_link_down(&self) -> bool {
        self.link_down || self.sock.is_none()
    }

    /// The socket, reopening it if the interface had disappeared.
    fn sock(&mut self) -> Result<&Sock, BusError> {
        if self.sock.is_none() {
            match open_socket(&self.opts) {
                Ok(s) => {
                    self.sock = Some(s);
                    self.link_down = false;
                    self.stats.link_up += 1;
                }
                Err(_) => {
                    return Err(BusError::new(
                        BusErrorKind::InterfaceDown,
                        "SocketCAN interface missing; reopening on every call",
                    ));
                }
            }
        }
        // Just set above when it was None.
        self.sock
            .as_ref()
            .ok_or(BusError::new(BusErrorKind::Io, "SocketCAN socket lost"))
    }

    /// Classify an OS error from a read or write, updating the link state.
    fn io_error(&mut self, e: &io::Error, on: &'static str) -> BusError {
        match e.raw_os_error() {
            Some(ENETDOWN) => {
                if !self.link_down {
                    self.link_down = true;
                    self.stats.link_down += 1;
                }
                BusError::new(BusErrorKind::InterfaceDown, on)
            }
            Some(ENODEV) | Some(ENXIO) => {
                // The interface is gone: the socket is unbound for good, so drop it and reopen.
                if !self.is_link_down() {
                    self.stats.link_down += 1;
                }
                self.sock = None;
                self.link_down = true;
                BusError::new(BusErrorKind::InterfaceDown, on)
            }
            Some(EINVAL) | Some(EMSGSIZE) => BusError::new(BusErrorKind::Unsupported, on),
            _ => BusError::new(BusErrorKind::Io, on),
        }
    }

    /// While the link is down, ask the kernel whether it is back (IFF_UP in sysfs).
    fn link_is_up(&self) -> bool {
        iface_flags(&self.opts.interface).is_some_and(|f| f & 1 == 1)
    }

    fn count_error_frame(&mut self, frame: CanErrorFrame) -> Option<BusError> {
        self.stats.error_frames += 1;
        let mut fault = None;
        for cause in CanError::from(frame).causes() {
            match cause {
                ErrorCause::BusOff => {
                    self.stats.bus_off += 1;
                    self.bus_off = true;
                    fault = Some(BusError::new(
                        BusErrorKind::BusOff,
                        "error frame: controller bus-off",
                    ));
                }
                ErrorCause::Restarted => {
                    self.stats.restarts += 1;
                    self.bus_off = false;
                }
                ErrorCause::Controller(_) => self.stats.controller_problems += 1,
                ErrorCause::NoAck => self.stats.no_ack += 1,
                ErrorCause::Protocol { .. } | ErrorCause::BusError => {
                    self.stats.protocol_errors += 1
                }
                ErrorCause::LostArbitration(_) => self.stats.lost_arbitration += 1,
                ErrorCause::Transceiver { .. } | ErrorCause::TransmitTimeout => {
                    self.stats.transceiver_faults += 1
                }
                // Error counters ride along with other classes; they are not a fault by themselves.
                ErrorCause::Counters { .. } => {}
                _ => self.stats.other_errors += 1,
            }
        }
        fault
    }
}

fn write_once(sock: &Sock, frame: &Frame) -> io::Result<()> {
    match sock {
        Sock::Classic(s) => s.write_frame(&to_classic(frame)?),
        Sock::Fd(s) => s.write_frame(&to_any(frame)?),
    }
}

impl Bus for SocketCanBus {
    /// Bound TX retries of the current tick by `deadline` (the loop sets it once per tick through
    /// the trait, so this must be the trait method, not an inherent one the loop never sees).
    fn set_tick_deadline(&mut self, deadline: Option<Instant>) {
        self.tick_deadline = deadline;
    }

    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        if self.bus_off {
            return Err(BusError::new(
                BusErrorKind::BusOff,
                "controller is bus-off; not sending until it restarts",
            ));
        }
        if frame.is_fd() && self.opts.mode == CanMode::Classic {
            return Err(BusError::new(
                BusErrorKind::Unsupported,
                "CAN FD frame on a bus configured classic",
            ));
        }
        let start = Instant::now();
        let budget_end = start + Duration::from_micros(u64::from(self.opts.tx_retry_budget_us));
        let end = match self.tick_deadline {
            Some(d) if d < budget_end => d,
            _ => budget_end,
        };
        let pause = Duration::from_micros(u64::from(self.opts.tx_retry_pause_us));
        loop {
            let sock = self.sock()?;
            let result = write_once(sock, frame);
            match result {
                Ok(()) => {
                    self.stats.tx_frames += 1;
                    if self.link_down {
                        self.link_down = false;
                        self.stats.link_up += 1;
                    }
                    return Ok(());
                }
                Err(e) if is_tx_full(&e) => {
                    if Instant::now() + pause > end {
                        self.stats.tx_dropped += 1;
                        return Err(BusError::new(
                            BusErrorKind::TxQueueFull,
                            "TX queue full (ENOBUFS) for the whole retry budget; frame dropped",
                        ));
                    }
                    self.stats.tx_retries += 1;
                    thread::sleep(pause);
                }
                Err(e) => return Err(self.io_error(&e, "SocketCAN write")),
            }
        }
    }

    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        if self.link_down && self.sock.is_some() {
            if !self.link_is_up() {
                return Err(BusError::new(
                    BusErrorKind::InterfaceDown,
                    "SocketCAN link is down",
                ));
            }
            self.link_down = false;
            self.stats.link_up += 1;
        }
        loop {
            let sock = self.sock()?;
            let rx = match sock {
                Sock::Classic(s) => s.read_frame().map(from_classic),
                Sock::Fd(s) => s.read_frame().map(from_any),
            };
            match rx {
                Ok(Rx::Data(f)) => {
                    self.stats.rx_frames += 1;
                    return Ok(Some(f));
                }
                Ok(Rx::Error(ef)) => {
                    if let Some(fault) = self.count_error_frame(ef) {
                        return Err(fault);
                    }
                }
                Ok(Rx::Skip) => {}
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => return Ok(None),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(self.io_error(&e, "SocketCAN read")),
            }
        }
    }
}

/// ENOBUFS is what a full qdisc/driver queue returns; EAGAIN is a full socket send buffer.
fn is_tx_full(e: &io::Error) -> bool {
    matches!(e.raw_os_error(), Some(ENOBUFS) | Some(EAGAIN))
}

fn open_socket(opts: &SocketCanOptions) -> Result<Sock, OpenError> {
    let iface = &opts.interface;
    let setup = |what: &'static str| {
        let interface = iface.clone();
        move |source| OpenError::Setup {
            interface,
            what,
            source,
        }
    };
    let filters = filters(opts)?;
    let sock = match opts.mode {
        CanMode::Classic => {
            Sock::Classic(CanSocket::open(iface).map_err(|source| OpenError::Open {
                interface: iface.clone(),
                source,
            })?)
        }
        CanMode::Fd => {
            // CAN_RAW_FD_FRAMES succeeds on a classic interface; the first FD write would then fail
            // with EINVAL mid-run. Refuse the mismatch now, while the operator is watching.
            if let Some(mtu) = iface_mtu(iface)
                && mtu < CANFD_MTU
            {
                return Err(OpenError::NotFd {
                    interface: iface.clone(),
                    mtu,
                });
            }
            Sock::Fd(CanFdSocket::open(iface).map_err(|source| OpenError::Open {
                interface: iface.clone(),
                source,
            })?)
        }
    };
    let (filter_res, err_res, nb_res) = match &sock {
        Sock::Classic(s) => (
            set_rx_filters(s, &filters),
            s.set_error_filter(ERR_MASK_ALL),
            s.set_nonblocking(true),
        ),
        Sock::Fd(s) => (
            set_rx_filters(s, &filters),
            s.set_error_filter(ERR_MASK_ALL),
            s.set_nonblocking(true),
        ),
    };
    filter_res.map_err(setup("receive filters"))?;
    err_res.map_err(setup("error frame mask"))?;
    nb_res.map_err(setup("non-blocking mode"))?;
    Ok(sock)
}

fn set_rx_filters<S: SocketOptions>(s: &S, filters: &[(u32, u32)]) -> io::Result<()> {
    if filters.is_empty() {
        s.set_filter_drop_all()
    } else {
        let f: Vec<CanFilter> = filters.iter().map(|&p| CanFilter::from(p)).collect();
        s.set_filters(&f)
    }
}

/// One exact-match kernel filter `(id, mask)` per consumed id: frames of that id and width only.
fn filters(opts: &SocketCanOptions) -> Result<Vec<(u32, u32)>, OpenError> {
    opts.rx_ids
        .iter()
        .map(|&id| {
            if opts.extended_ids {
                if id > EFF_MASK {
                    return Err(bad_id(opts, id, "29-bit"));
                }
                Ok((id | EFF_FLAG, EFF_MASK | EFF_FLAG | RTR_FLAG))
            } else {
                if id > SFF_MASK {
                    return Err(bad_id(opts, id, "11-bit"));
                }
                Ok((id, SFF_MASK | EFF_FLAG | RTR_FLAG))
            }
        })
        .collect()
}

fn bad_id(opts: &SocketCanOptions, id: u32, width: &'static str) -> OpenError {
    OpenError::BadId {
        interface: opts.interface.clone(),
        id,
        width,
    }
}

/// `/sys/class/net/IFACE/mtu`, if readable.
fn iface_mtu(iface: &str) -> Option<u32> {
    sysfs_number(iface, "mtu", 10)
}

/// `/sys/class/net/IFACE/flags` (IFF_* bits), if readable.
fn iface_flags(iface: &str) -> Option<u32> {
    sysfs_number(iface, "flags", 16)
}

fn sysfs_number(iface: &str, file: &str, radix: u32) -> Option<u32> {
    let text = std::fs::read_to_string(format!("/sys/class/net/{iface}/{file}")).ok()?;
    let t = text.trim();
    let t = t.strip_prefix("0x").unwrap_or(t);
    u32::from_str_radix(t, radix).ok()
}

fn invalid(what: &'static str) -> io::Error {
    io::Error::new(io::ErrorKind::InvalidInput, what)
}

fn to_classic(f: &Frame) -> io::Result<CanFrame> {
    if f.is_remote_frame() {
        CanRemoteFrame::new_remote(f.id(), f.dlc())
            .map(CanFrame::Remote)
            .ok_or_else(|| invalid("remote frame not representable"))
    } else {
        CanDataFrame::new(f.id(), f.data())
            .map(CanFrame::Data)
            .ok_or_else(|| invalid("classic frame not representable"))
    }
}

fn to_any(f: &Frame) -> io::Result<CanAnyFrame> {
    if f.is_fd() {
        // Bit-rate switch on: the data phase runs at can.data_bitrate, which is why FD is configured.
        CanFdFrame::with_flags(f.id(), f.data(), FdFlags::BRS)
            .map(CanAnyFrame::Fd)
            .ok_or_else(|| invalid("FD frame not representable"))
    } else {
        to_classic(f).map(CanAnyFrame::from)
    }
}

fn from_classic(f: CanFrame) -> Rx {
    match f {
        CanFrame::Data(d) => Frame::classic(d.id(), d.data()).map_or(Rx::Skip, Rx::Data),
        CanFrame::Remote(r) => Frame::new_remote(r.id(), r.dlc()).map_or(Rx::Skip, Rx::Data),
        CanFrame::Error(e) => Rx::Error(e),
    }
}

fn from_any(f: CanAnyFrame) -> Rx {
    match f {
        CanAnyFrame::Normal(d) => from_classic(CanFrame::Data(d)),
        CanAnyFrame::Remote(r) => from_classic(CanFrame::Remote(r)),
        CanAnyFrame::Error(e) => Rx::Error(e),
        CanAnyFrame::Fd(d) => Frame::fd(d.id(), d.data()).map_or(Rx::Skip, Rx::Data),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(ids: &[u32], extended: bool) -> SocketCanOptions {
        SocketCanOptions {
            interface: "vcan0".into(),
            mode: CanMode::Classic,
            extended_ids: extended,
            rx_ids: ids.to_vec(),
            tx_retry_budget_us: 1000,
            tx_retry_pause_us: 100,
        }
    }

    /// The example device config shipped with firmware-config.
    fn example() -> DeviceConfig {
        let text = include_str!("../../../firmware-config/examples/arm.toml");
        dynamind_firmware_config::load::from_toml_str(text, std::path::Path::new("arm.toml"))
            .unwrap()
    }

    #[test]
    fn controller_consumes_feedback_heartbeat_estop_fault_only() {
        let cfg = example();
        let o = SocketCanOptions::for_controller(&cfg);
        for j in &cfg.arm.joints {
            assert!(o.rx_ids.contains(&j.feedback_id));
            assert!(
                !o.rx_ids.contains(&j.command_id),
                "own commands must be filtered out"
            );
        }
        assert!(o.rx_ids.contains(&cfg.can.estop_id));
        assert!(o.rx_ids.contains(&cfg.can.arm_heartbeat_id));
        assert!(!o.rx_ids.contains(&cfg.can.controller_heartbeat_id));
        assert!(o.tx_retry_budget_us >= 200 && o.tx_retry_budget_us <= cfg.control.period_us());
    }

    #[test]
    fn filters_match_exact_ids_of_the_configured_width() {
        let f = filters(&opts(&[0x181], false)).unwrap();
        assert_eq!(f, [(0x181, SFF_MASK | EFF_FLAG | RTR_FLAG)]);
        let f = filters(&opts(&[0x1234_5678], true)).unwrap();
        assert_eq!(
            f,
            [(0x1234_5678 | EFF_FLAG, EFF_MASK | EFF_FLAG | RTR_FLAG)]
        );
    }

    #[test]
    fn out_of_width_id_is_refused_with_the_interface_named() {
        let e = filters(&opts(&[0x800], false)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "SocketCAN interface vcan0: receive id 0x800 does not fit 11-bit identifiers"
        );
    }

    #[test]
    fn missing_interface_is_a_clear_open_error() {
        let mut o = opts(&[0x181], false);
        o.interface = "nosuchcan9".into();
        let e = SocketCanBus::open(o)
            .err()
            .expect("open of a missing interface must fail");
        let msg = e.to_string();
        assert!(
            msg.contains("nosuchcan9") && msg.contains("cannot open"),
            "{msg}"
        );
    }

    #[test]
    fn frames_convert_both_ways() {
        let f = Frame::from_raw(0x123, false, &[1, 2, 3]).unwrap();
        let Rx::Data(back) = from_classic(to_classic(&f).unwrap()) else {
            panic!("not data")
        };
        assert_eq!(back, f);
        let fd = Frame::fd(f.id(), &[7; 12]).unwrap();
        let any = to_any(&fd).unwrap();
        assert!(matches!(any, CanAnyFrame::Fd(ref d) if d.is_brs()));
        let Rx::Data(back) = from_any(any) else {
            panic!("not data")
        };
        assert_eq!(back, fd);
        let e = Frame::from_raw(0x1ABC_DEF0, true, &[]).unwrap();
        let Rx::Data(back) = from_classic(to_classic(&e).unwrap()) else {
            panic!("not data")
        };
        assert_eq!(back, e);
    }

    #[test]
    fn error_frames_are_decoded_and_counted() {
        let cfg = example();
        // A bus whose socket is absent: counting does not touch the socket.
        let mut bus = SocketCanBus {
            opts: SocketCanOptions::for_controller(&cfg),
            sock: None,
            stats: BusStats::default(),
            bus_off: false,
            link_down: false,
            tick_deadline: None,
        };
        // CAN_ERR_CRTL (0x4) with TX_PASSIVE in data[1]; CAN_ERR_ACK (0x20); CAN_ERR_BUSOFF (0x40).
        let crtl = CanErrorFrame::new_error(0x4, &[0, 0x20, 0, 0, 0, 0, 0, 0]).unwrap();
        assert!(bus.count_error_frame(crtl).is_none());
        let ack = CanErrorFrame::new_error(0x20, &[0; 8]).unwrap();
        assert!(bus.count_error_frame(ack).is_none());
        let off = CanErrorFrame::new_error(0x40, &[0; 8]).unwrap();
        assert_eq!(
            bus.count_error_frame(off).map(|e| e.kind()),
            Some(BusErrorKind::BusOff)
        );
        assert!(bus.is_bus_off());
        let s = bus.stats();
        assert_eq!(
            (s.error_frames, s.controller_problems, s.no_ack, s.bus_off),
            (3, 1, 1, 1)
        );
        // Sends are refused while bus-off, before touching the (absent) socket.
        let f = Frame::from_raw(0x101, false, &[0; 8]).unwrap();
        assert_eq!(bus.send(&f).unwrap_err().kind(), BusErrorKind::BusOff);
        // CAN_ERR_RESTARTED (0x100) clears it.
        let restarted = CanErrorFrame::new_error(0x100, &[0; 8]).unwrap();
        assert!(bus.count_error_frame(restarted).is_none());
        assert!(!bus.is_bus_off());
        assert_eq!(bus.stats().restarts, 1);
    }
}
