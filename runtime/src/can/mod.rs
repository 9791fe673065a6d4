//! CAN frames and the bus trait every backend implements (contract: docs/CONTRACTS.md §4).
//!
//! The control loop only sees [`Bus`]; the in-process [`virtual_bus`], SocketCAN
//! (`can::socketcan`), and the candump [`recorder`] are interchangeable behind it. [`Frame`]
//! implements [`embedded_can::Frame`], so code written against that trait works on every backend.
//!
//! The SocketCAN backend lives in `socketcan.rs` (its own issue); `build.rs` turns on
//! `cfg(dynamind_socketcan)` when that file exists. `dynamind run` then calls
//! `socketcan::SocketCanBus::open_for_controller(&DeviceConfig)` and uses it as
//! a [`Bus`].

pub mod recorder;
pub mod shared;
#[cfg(dynamind_socketcan)]
pub mod socketcan;
pub mod virtual_bus;

use core::fmt;

pub use embedded_can::{ExtendedId, Id, StandardId};

/// Largest payload a frame carries (CAN FD).
pub const MAX_DATA_LEN: usize = 64;
/// Largest payload of a classic CAN 2.0 frame.
pub const MAX_CLASSIC_LEN: usize = 8;

/// Valid CAN FD payload lengths above 8 bytes (a DLC maps to one of these).
const FD_LENGTHS: [usize; 7] = [12, 16, 20, 24, 32, 48, 64];

/// One CAN frame: identifier, extended flag, up to 64 data bytes and the FD flag.
///
/// Fixed size and `Copy`, so queues of frames never allocate per frame.
#[derive(Clone, Copy, PartialEq, Eq)]
pub struct Frame {
    /// Raw identifier (11 bits standard, 29 bits extended).
    raw_id: u32,
    /// True for a 29-bit identifier.
    extended: bool,
    /// True for a CAN FD frame (payload may exceed 8 bytes).
    fd: bool,
    /// True for a remote (RTR) frame; classic CAN only.
    remote: bool,
    /// Data length (for remote frames: the requested DLC).
    len: u8,
    /// Payload; only `..len` is meaningful.
    data: [u8; MAX_DATA_LEN],
}

impl Frame {
    /// A classic data frame; `None` if `data` is longer than 8 bytes.
    pub fn classic(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        if data.len() > MAX_CLASSIC_LEN {
            return None;
        }
        Some(Self::build(id.into(), data, false))
    }

    /// A CAN FD data frame; `None` unless `data.len()` is a valid FD length (0..=8, 12, 16, 20,
    /// 24, 32, 48, 64).
    pub fn fd(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        if !is_valid_fd_len(data.len()) {
            return None;
        }
        Some(Self::build(id.into(), data, true))
    }

    /// A classic data frame from a raw identifier; `None` if the id does not fit 11 bits
    /// (standard) / 29 bits (extended) or the data is longer than 8 bytes.
    pub fn from_raw(raw_id: u32, extended: bool, data: &[u8]) -> Option<Self> {
        Self::classic(make_id(raw_id, extended)?, data)
    }

    fn build(id: Id, data: &[u8], fd: bool) -> Self {
        let (raw_id, extended) = match id {
            Id::Standard(s) => (u32::from(s.as_raw()), false),
            Id::Extended(e) => (e.as_raw(), true),
        };
        let mut buf = [0u8; MAX_DATA_LEN];
        buf[..data.len()].copy_from_slice(data);
        Self {
            raw_id,
            extended,
            fd,
            remote: false,
            // Lengths were checked by the callers (<= 64).
            len: data.len() as u8,
            data: buf,
        }
    }

    /// The raw identifier (11 or 29 bits).
    pub fn raw_id(&self) -> u32 {
        self.raw_id
    }

    /// True for a CAN FD frame.
    pub fn is_fd(&self) -> bool {
        self.fd
    }
}

/// True if `len` is a payload length a CAN FD frame can carry.
pub fn is_valid_fd_len(len: usize) -> bool {
    len <= MAX_CLASSIC_LEN || FD_LENGTHS.contains(&len)
}

/// Builds an `Id` from a raw value; `None` if out of range for the chosen width.
pub fn make_id(raw_id: u32, extended: bool) -> Option<Id> {
    if extended {
        ExtendedId::new(raw_id).map(Id::Extended)
    } else {
        u16::try_from(raw_id)
            .ok()
            .and_then(StandardId::new)
            .map(Id::Standard)
    }
}

impl embedded_can::Frame for Frame {
    fn new(id: impl Into<Id>, data: &[u8]) -> Option<Self> {
        Self::classic(id, data)
    }

    fn new_remote(id: impl Into<Id>, dlc: usize) -> Option<Self> {
        if dlc > MAX_CLASSIC_LEN {
            return None;
        }
        let mut f = Self::build(id.into(), &[], false);
        f.remote = true;
        f.len = dlc as u8;
        Some(f)
    }

    fn is_extended(&self) -> bool {
        self.extended
    }

    fn is_remote_frame(&self) -> bool {
        self.remote
    }

    fn id(&self) -> Id {
        // The constructors only accept in-range ids, so this cannot fail; fall back to the
        // lowest-priority id rather than panicking if it ever did.
        make_id(self.raw_id, self.extended).unwrap_or(Id::Standard(StandardId::MAX))
    }

    fn dlc(&self) -> usize {
        self.len as usize
    }

    fn data(&self) -> &[u8] {
        if self.remote {
            &[]
        } else {
            &self.data[..self.len as usize]
        }
    }
}

impl fmt::Debug for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        // candump-style: readable in test failure messages.
        write!(f, "{self}")
    }
}

impl fmt::Display for Frame {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use embedded_can::Frame as _;
        if self.extended {
            write!(f, "{:08X}", self.raw_id)?;
        } else {
            write!(f, "{:03X}", self.raw_id)?;
        }
        if self.remote {
            return write!(f, "#R{}", self.len);
        }
        if self.fd {
            // candump writes the FD flags nibble after "##"; we only use 0 (no BRS/ESI).
            write!(f, "##0")?;
        } else {
            write!(f, "#")?;
        }
        for b in self.data() {
            write!(f, "{b:02X}")?;
        }
        Ok(())
    }
}

/// What went wrong on a bus, as a small closed set the control loop can act on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum BusErrorKind {
    /// The transmit queue is full (ENOBUFS); the frame was not sent.
    TxQueueFull,
    /// The controller is bus-off (too many errors); nothing can be sent until it recovers.
    BusOff,
    /// The interface does not exist or is down.
    InterfaceDown,
    /// A frame that the backend cannot represent (e.g. FD on a classic-only interface).
    Unsupported,
    /// Any other I/O failure.
    Io,
}

impl fmt::Display for BusErrorKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::TxQueueFull => "transmit queue full",
            Self::BusOff => "bus off",
            Self::InterfaceDown => "interface down",
            Self::Unsupported => "unsupported frame",
            Self::Io => "I/O error",
        })
    }
}

/// A bus error: a [`BusErrorKind`] plus a short, static description of where it happened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
#[error("CAN bus: {kind}: {detail}")]
pub struct BusError {
    kind: BusErrorKind,
    /// Static so creating an error on the hot path never allocates.
    detail: &'static str,
}

impl BusError {
    /// A new error of `kind` with a static `detail`.
    pub const fn new(kind: BusErrorKind, detail: &'static str) -> Self {
        Self { kind, detail }
    }

    /// What kind of failure this is.
    pub fn kind(&self) -> BusErrorKind {
        self.kind
    }

    /// Where it happened.
    pub fn detail(&self) -> &'static str {
        self.detail
    }
}

impl embedded_can::Error for BusError {
    fn kind(&self) -> embedded_can::ErrorKind {
        match self.kind {
            BusErrorKind::TxQueueFull => embedded_can::ErrorKind::Overrun,
            _ => embedded_can::ErrorKind::Other,
        }
    }
}

/// A CAN bus the control loop sends on and polls (contract: docs/CONTRACTS.md §4).
pub trait Bus {
    /// Queue one frame for sending; never blocks longer than the backend's bounded retry.
    fn send(&mut self, frame: &Frame) -> Result<(), BusError>;
    /// The next received frame, if one is waiting (non-blocking).
    fn recv(&mut self) -> Result<Option<Frame>, BusError>;
    /// The control loop's deadline for this tick (`None` on simulated time): a backend with a
    /// bounded send retry (SocketCAN on ENOBUFS) stops retrying there. Default: ignored.
    fn set_tick_deadline(&mut self, _deadline: Option<std::time::Instant>) {}
}

impl<B: Bus + ?Sized> Bus for &mut B {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).send(frame)
    }
    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        (**self).recv()
    }
    fn set_tick_deadline(&mut self, deadline: Option<std::time::Instant>) {
        (**self).set_tick_deadline(deadline)
    }
}

impl<B: Bus + ?Sized> Bus for Box<B> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        (**self).send(frame)
    }
    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        (**self).recv()
    }
    fn set_tick_deadline(&mut self, deadline: Option<std::time::Instant>) {
        (**self).set_tick_deadline(deadline)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use embedded_can::Frame as _;

    #[test]
    fn classic_frame_round_trips_id_and_data() {
        let f = Frame::from_raw(0x123, false, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap();
        assert_eq!(f.id(), Id::Standard(StandardId::new(0x123).unwrap()));
        assert_eq!(f.data(), &[0xDE, 0xAD, 0xBE, 0xEF]);
        assert_eq!(f.dlc(), 4);
        assert!(!f.is_extended() && !f.is_fd() && f.is_data_frame());
        assert_eq!(f.to_string(), "123#DEADBEEF");
    }

    #[test]
    fn rejects_out_of_range_ids_and_lengths() {
        assert!(
            Frame::from_raw(0x800, false, &[]).is_none(),
            "12-bit standard id"
        );
        assert!(
            Frame::from_raw(0x2000_0000, true, &[]).is_none(),
            "30-bit extended id"
        );
        assert!(
            Frame::from_raw(0x1, false, &[0; 9]).is_none(),
            "9 bytes classic"
        );
        let id = StandardId::new(1).unwrap();
        assert!(Frame::fd(id, &[0; 9]).is_none(), "9 is not an FD length");
        assert!(Frame::fd(id, &[0; 64]).is_some());
    }

    #[test]
    fn extended_and_fd_display_like_candump() {
        let f = Frame::from_raw(0x1ABCDE0, true, &[1]).unwrap();
        assert_eq!(f.to_string(), "01ABCDE0#01");
        let fd = Frame::fd(StandardId::new(0x10).unwrap(), &[0xAA; 12]).unwrap();
        assert_eq!(fd.to_string(), format!("010##0{}", "AA".repeat(12)));
        let r = Frame::new_remote(StandardId::new(0x10).unwrap(), 2).unwrap();
        assert_eq!(r.to_string(), "010#R2");
        assert!(r.data().is_empty());
    }
}
