//! The DynaMind Edge native CAN protocol.
//!
//! Every frame's identifier comes from the [`DeviceConfig`](crate::DeviceConfig); payloads are
//! little-endian, fixed-point with the units in the field names, and exactly the length given
//! below (the same bytes are used on classic CAN and CAN FD; all lengths are valid FD lengths).
//! Reserved flag bits must be zero: a frame with one set is malformed.
//!
//! | frame | id (config) | direction | len | bytes |
//! |---|---|---|---|---|
//! | joint command | `arm.joints[i].command_id` | controller → arm | 8 | `0..4` position (i32, LSB = `position_scale_urad` µrad), `4..6` max velocity (u16, mrad/s, 0 = joint limit), `6` sequence, `7` flags (bit 0 enable) |
//! | gripper command | `arm.gripper.command_id` | controller → arm | 8 | `0..4` opening (u32, µm), `4..6` effort (u16, cN), `6` sequence, `7` flags (bit 0 enable) |
//! | joint feedback | `arm.joints[i].feedback_id` | arm → controller | 8 | `0..4` position (i32, LSB as above), `4..6` velocity (i16, mrad/s), `6` sequence of the last command applied, `7` status (bit 0 enabled, 1 limited, 2 holding, 3 fault) |
//! | gripper feedback | `arm.gripper.feedback_id` | arm → controller | 8 | `0..4` opening (u32, µm), `4..6` effort (u16, cN), `6` sequence, `7` status (bit 0 enabled, 1 grasping, 2 holding, 3 fault) |
//! | heartbeat | `can.controller_heartbeat_id` / `can.arm_heartbeat_id` | both | 2 | `0` sequence (wraps), `1` state ([`NodeState`]) |
//! | e-stop | `can.estop_id` | both | 2 | `0` command (1 stop, 2 reset), `1` source ([`Source`]) |
//! | fault/status | `can.fault_id` | both | 8 | `0` source ([`Source`]), `1` severity (0 info, 1 warning, 2 fault), `2..4` code ([`FaultCode`], u16), `4..8` detail (u32) |
//!
//! Semantics the firmware implements: a joint command moves the joint toward the target at no
//! more than the velocity limit, clamped to the joint limits (the feedback's `limited` bit says so);
//! without a controller heartbeat for `control.heartbeat_timeout_ms` the arm holds position; an
//! e-stop latches until a reset frame. A frame on the e-stop id that is not a valid reset is treated
//! as a stop (fail safe).
//!
//! Each frame type is a view over a byte buffer (`new_checked` validates the length, after which no
//! accessor panics) and a representation with `parse` / `emit`, as in smoltcp.

use crate::config::{DeviceConfig, FrameRole};
use core::fmt;

/// Why a payload is not a valid frame of its type.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[non_exhaustive]
pub enum Error {
    /// The payload is shorter than the frame type needs.
    Truncated {
        /// Bytes present.
        len: usize,
        /// Bytes required.
        need: usize,
    },
    /// The payload is longer than the frame type allows.
    TooLong {
        /// Bytes present.
        len: usize,
        /// Bytes allowed.
        allowed: usize,
    },
    /// A reserved flag bit is set.
    ReservedBits {
        /// The byte offset of the flags.
        offset: usize,
        /// The flags byte.
        value: u8,
    },
    /// An enumerated field holds an undefined value.
    UnknownValue {
        /// The field's name.
        field: &'static str,
        /// The value found.
        value: u16,
    },
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            Error::Truncated { len, need } => write!(f, "payload has {len} bytes, needs {need}"),
            Error::TooLong { len, allowed } => {
                write!(f, "payload has {len} bytes, at most {allowed} allowed")
            }
            Error::ReservedBits { offset, value } => {
                write!(f, "reserved bits set in byte {offset} ({value:#04x})")
            }
            Error::UnknownValue { field, value } => write!(f, "undefined {field} value {value}"),
        }
    }
}

impl core::error::Error for Error {}

fn check_len(len: usize, need: usize) -> Result<(), Error> {
    if len < need {
        Err(Error::Truncated { len, need })
    } else if len > need {
        Err(Error::TooLong { len, allowed: need })
    } else {
        Ok(())
    }
}

fn check_flags(value: u8, known: u8, offset: usize) -> Result<u8, Error> {
    if value & !known != 0 {
        Err(Error::ReservedBits { offset, value })
    } else {
        Ok(value)
    }
}

fn le_u16(b: &[u8], at: usize) -> u16 {
    u16::from_le_bytes([b[at], b[at + 1]])
}
fn le_u32(b: &[u8], at: usize) -> u32 {
    u32::from_le_bytes([b[at], b[at + 1], b[at + 2], b[at + 3]])
}

macro_rules! view {
    ($(#[$meta:meta])* $name:ident, $len:expr) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq)]
        pub struct $name<T: AsRef<[u8]>> {
            buffer: T,
        }

        impl<T: AsRef<[u8]>> $name<T> {
            /// Payload length of this frame type in bytes.
            pub const LEN: usize = $len;

            /// Wrap a buffer without checking its length (accessors may panic).
            pub const fn new_unchecked(buffer: T) -> Self {
                Self { buffer }
            }

            /// Wrap a buffer whose length is exactly [`Self::LEN`].
            pub fn new_checked(buffer: T) -> Result<Self, Error> {
                check_len(buffer.as_ref().len(), $len)?;
                Ok(Self { buffer })
            }

            /// The wrapped buffer.
            pub fn into_inner(self) -> T {
                self.buffer
            }
        }
    };
}

/// Flag: the joint or gripper should track the command (clear = hold / disable).
pub const FLAG_ENABLE: u8 = 0x01;
/// Status: the actuator is enabled.
pub const STATUS_ENABLED: u8 = 0x01;
/// Status (joint): the last command was clamped to a limit.
pub const STATUS_LIMITED: u8 = 0x02;
/// Status (gripper): the gripper holds an object.
pub const STATUS_GRASPING: u8 = 0x02;
/// Status: holding position (heartbeat lost or e-stop latched).
pub const STATUS_HOLDING: u8 = 0x04;
/// Status: a fault is active.
pub const STATUS_FAULT: u8 = 0x08;
const STATUS_KNOWN: u8 = STATUS_ENABLED | STATUS_LIMITED | STATUS_HOLDING | STATUS_FAULT;

// ----- joint command -----------------------------------------------------------------------

view!(
    /// Joint position command (controller → arm).
    JointCommand,
    8
);

impl<T: AsRef<[u8]>> JointCommand<T> {
    /// Target position in wire LSBs.
    pub fn position_lsb(&self) -> i32 {
        le_u32(self.buffer.as_ref(), 0) as i32
    }
    /// Velocity limit for this move in mrad/s (0 = the joint's limit).
    pub fn max_velocity_mrad_s(&self) -> u16 {
        le_u16(self.buffer.as_ref(), 4)
    }
    /// Sequence counter.
    pub fn sequence(&self) -> u8 {
        self.buffer.as_ref()[6]
    }
    /// Flags byte.
    pub fn flags(&self) -> u8 {
        self.buffer.as_ref()[7]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> JointCommand<T> {
    /// Set the target position in wire LSBs.
    pub fn set_position_lsb(&mut self, v: i32) {
        self.buffer.as_mut()[0..4].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the velocity limit (mrad/s).
    pub fn set_max_velocity_mrad_s(&mut self, v: u16) {
        self.buffer.as_mut()[4..6].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the sequence counter.
    pub fn set_sequence(&mut self, v: u8) {
        self.buffer.as_mut()[6] = v;
    }
    /// Set the flags byte.
    pub fn set_flags(&mut self, v: u8) {
        self.buffer.as_mut()[7] = v;
    }
}

/// A parsed joint position command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointCommandRepr {
    /// Target position in wire LSBs (see `JointConfig::rad_to_lsb`).
    pub position_lsb: i32,
    /// Velocity limit for this move in mrad/s (0 = the joint's limit).
    pub max_velocity_mrad_s: u16,
    /// Sequence counter, echoed in feedback.
    pub sequence: u8,
    /// Track the target (false = hold).
    pub enable: bool,
}

impl JointCommandRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &JointCommand<T>) -> Result<Self, Error> {
        let flags = check_flags(frame.flags(), FLAG_ENABLE, 7)?;
        Ok(Self {
            position_lsb: frame.position_lsb(),
            max_velocity_mrad_s: frame.max_velocity_mrad_s(),
            sequence: frame.sequence(),
            enable: flags & FLAG_ENABLE != 0,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        JointCommand::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut JointCommand<T>) {
        frame.set_position_lsb(self.position_lsb);
        frame.set_max_velocity_mrad_s(self.max_velocity_mrad_s);
        frame.set_sequence(self.sequence);
        frame.set_flags(if self.enable { FLAG_ENABLE } else { 0 });
    }
}

// ----- gripper command ---------------------------------------------------------------------

view!(
    /// Gripper command (controller → arm).
    GripperCommand,
    8
);

impl<T: AsRef<[u8]>> GripperCommand<T> {
    /// Target opening in µm.
    pub fn opening_um(&self) -> u32 {
        le_u32(self.buffer.as_ref(), 0)
    }
    /// Grip force limit in cN.
    pub fn effort_cn(&self) -> u16 {
        le_u16(self.buffer.as_ref(), 4)
    }
    /// Sequence counter.
    pub fn sequence(&self) -> u8 {
        self.buffer.as_ref()[6]
    }
    /// Flags byte.
    pub fn flags(&self) -> u8 {
        self.buffer.as_ref()[7]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> GripperCommand<T> {
    /// Set the opening (µm).
    pub fn set_opening_um(&mut self, v: u32) {
        self.buffer.as_mut()[0..4].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the force limit (cN).
    pub fn set_effort_cn(&mut self, v: u16) {
        self.buffer.as_mut()[4..6].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the sequence counter.
    pub fn set_sequence(&mut self, v: u8) {
        self.buffer.as_mut()[6] = v;
    }
    /// Set the flags byte.
    pub fn set_flags(&mut self, v: u8) {
        self.buffer.as_mut()[7] = v;
    }
}

/// A parsed gripper command.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperCommandRepr {
    /// Target opening (µm).
    pub opening_um: u32,
    /// Grip force limit (cN).
    pub effort_cn: u16,
    /// Sequence counter.
    pub sequence: u8,
    /// Track the target (false = hold).
    pub enable: bool,
}

impl GripperCommandRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &GripperCommand<T>) -> Result<Self, Error> {
        let flags = check_flags(frame.flags(), FLAG_ENABLE, 7)?;
        Ok(Self {
            opening_um: frame.opening_um(),
            effort_cn: frame.effort_cn(),
            sequence: frame.sequence(),
            enable: flags & FLAG_ENABLE != 0,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        GripperCommand::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut GripperCommand<T>) {
        frame.set_opening_um(self.opening_um);
        frame.set_effort_cn(self.effort_cn);
        frame.set_sequence(self.sequence);
        frame.set_flags(if self.enable { FLAG_ENABLE } else { 0 });
    }
}

// ----- joint feedback ----------------------------------------------------------------------

view!(
    /// Joint state feedback (arm → controller).
    JointFeedback,
    8
);

impl<T: AsRef<[u8]>> JointFeedback<T> {
    /// Measured position in wire LSBs.
    pub fn position_lsb(&self) -> i32 {
        le_u32(self.buffer.as_ref(), 0) as i32
    }
    /// Measured velocity in mrad/s.
    pub fn velocity_mrad_s(&self) -> i16 {
        le_u16(self.buffer.as_ref(), 4) as i16
    }
    /// Sequence of the last command applied.
    pub fn sequence(&self) -> u8 {
        self.buffer.as_ref()[6]
    }
    /// Status bits.
    pub fn status(&self) -> u8 {
        self.buffer.as_ref()[7]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> JointFeedback<T> {
    /// Set the position (LSB).
    pub fn set_position_lsb(&mut self, v: i32) {
        self.buffer.as_mut()[0..4].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the velocity (mrad/s).
    pub fn set_velocity_mrad_s(&mut self, v: i16) {
        self.buffer.as_mut()[4..6].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the sequence.
    pub fn set_sequence(&mut self, v: u8) {
        self.buffer.as_mut()[6] = v;
    }
    /// Set the status bits.
    pub fn set_status(&mut self, v: u8) {
        self.buffer.as_mut()[7] = v;
    }
}

/// Parsed joint feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct JointFeedbackRepr {
    /// Measured position (LSB).
    pub position_lsb: i32,
    /// Measured velocity (mrad/s).
    pub velocity_mrad_s: i16,
    /// Sequence of the last command applied.
    pub sequence: u8,
    /// Status bits (`STATUS_*`).
    pub status: u8,
}

impl JointFeedbackRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &JointFeedback<T>) -> Result<Self, Error> {
        Ok(Self {
            position_lsb: frame.position_lsb(),
            velocity_mrad_s: frame.velocity_mrad_s(),
            sequence: frame.sequence(),
            status: check_flags(frame.status(), STATUS_KNOWN, 7)?,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        JointFeedback::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut JointFeedback<T>) {
        frame.set_position_lsb(self.position_lsb);
        frame.set_velocity_mrad_s(self.velocity_mrad_s);
        frame.set_sequence(self.sequence);
        frame.set_status(self.status);
    }
}

// ----- gripper feedback --------------------------------------------------------------------

view!(
    /// Gripper feedback (arm → controller).
    GripperFeedback,
    8
);

impl<T: AsRef<[u8]>> GripperFeedback<T> {
    /// Measured opening (µm).
    pub fn opening_um(&self) -> u32 {
        le_u32(self.buffer.as_ref(), 0)
    }
    /// Measured grip force (cN).
    pub fn effort_cn(&self) -> u16 {
        le_u16(self.buffer.as_ref(), 4)
    }
    /// Sequence of the last command applied.
    pub fn sequence(&self) -> u8 {
        self.buffer.as_ref()[6]
    }
    /// Status bits.
    pub fn status(&self) -> u8 {
        self.buffer.as_ref()[7]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> GripperFeedback<T> {
    /// Set the opening (µm).
    pub fn set_opening_um(&mut self, v: u32) {
        self.buffer.as_mut()[0..4].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the force (cN).
    pub fn set_effort_cn(&mut self, v: u16) {
        self.buffer.as_mut()[4..6].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the sequence.
    pub fn set_sequence(&mut self, v: u8) {
        self.buffer.as_mut()[6] = v;
    }
    /// Set the status bits.
    pub fn set_status(&mut self, v: u8) {
        self.buffer.as_mut()[7] = v;
    }
}

/// Parsed gripper feedback.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct GripperFeedbackRepr {
    /// Measured opening (µm).
    pub opening_um: u32,
    /// Measured grip force (cN).
    pub effort_cn: u16,
    /// Sequence of the last command applied.
    pub sequence: u8,
    /// Status bits (`STATUS_*`, bit 1 = grasping).
    pub status: u8,
}

impl GripperFeedbackRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &GripperFeedback<T>) -> Result<Self, Error> {
        Ok(Self {
            opening_um: frame.opening_um(),
            effort_cn: frame.effort_cn(),
            sequence: frame.sequence(),
            status: check_flags(frame.status(), STATUS_KNOWN, 7)?,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        GripperFeedback::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut GripperFeedback<T>) {
        frame.set_opening_um(self.opening_um);
        frame.set_effort_cn(self.effort_cn);
        frame.set_sequence(self.sequence);
        frame.set_status(self.status);
    }
}

// ----- heartbeat ---------------------------------------------------------------------------

/// What a node reports in its heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum NodeState {
    /// Starting up, not yet accepting commands.
    Boot = 0,
    /// Ready, not moving.
    Ready = 1,
    /// Running: commands are tracked.
    Running = 2,
    /// Holding position (safety hold).
    Holding = 3,
    /// E-stop latched.
    EStopped = 4,
    /// A fault is active.
    Fault = 5,
}

impl NodeState {
    fn from_u8(v: u8) -> Result<Self, Error> {
        Ok(match v {
            0 => Self::Boot,
            1 => Self::Ready,
            2 => Self::Running,
            3 => Self::Holding,
            4 => Self::EStopped,
            5 => Self::Fault,
            _ => {
                return Err(Error::UnknownValue {
                    field: "state",
                    value: v.into(),
                });
            }
        })
    }
}

view!(
    /// Heartbeat (both directions, each on its own id).
    Heartbeat,
    2
);

impl<T: AsRef<[u8]>> Heartbeat<T> {
    /// Sequence counter (wraps at 255).
    pub fn sequence(&self) -> u8 {
        self.buffer.as_ref()[0]
    }
    /// Raw state byte.
    pub fn state(&self) -> u8 {
        self.buffer.as_ref()[1]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> Heartbeat<T> {
    /// Set the sequence counter.
    pub fn set_sequence(&mut self, v: u8) {
        self.buffer.as_mut()[0] = v;
    }
    /// Set the state byte.
    pub fn set_state(&mut self, v: u8) {
        self.buffer.as_mut()[1] = v;
    }
}

/// A parsed heartbeat.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct HeartbeatRepr {
    /// Sequence counter.
    pub sequence: u8,
    /// Node state.
    pub state: NodeState,
}

impl HeartbeatRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &Heartbeat<T>) -> Result<Self, Error> {
        Ok(Self {
            sequence: frame.sequence(),
            state: NodeState::from_u8(frame.state())?,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        Heartbeat::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut Heartbeat<T>) {
        frame.set_sequence(self.sequence);
        frame.set_state(self.state as u8);
    }
}

// ----- e-stop ------------------------------------------------------------------------------

/// Who sent an e-stop or fault frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Source {
    /// The runtime.
    Controller = 1,
    /// The arm firmware.
    Arm = 2,
    /// An operator's e-stop button or tool (e.g. `cansend`).
    Operator = 3,
}

impl Source {
    fn from_u8(v: u8) -> Result<Self, Error> {
        Ok(match v {
            1 => Self::Controller,
            2 => Self::Arm,
            3 => Self::Operator,
            _ => {
                return Err(Error::UnknownValue {
                    field: "source",
                    value: v.into(),
                });
            }
        })
    }
}

/// E-stop command byte.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum EStopCommand {
    /// Stop now and latch.
    Stop = 1,
    /// Clear a latched stop (explicit operator action).
    Reset = 2,
}

view!(
    /// E-stop (both directions).
    EStop,
    2
);

impl<T: AsRef<[u8]>> EStop<T> {
    /// Raw command byte.
    pub fn command(&self) -> u8 {
        self.buffer.as_ref()[0]
    }
    /// Raw source byte.
    pub fn source(&self) -> u8 {
        self.buffer.as_ref()[1]
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> EStop<T> {
    /// Set the command byte.
    pub fn set_command(&mut self, v: u8) {
        self.buffer.as_mut()[0] = v;
    }
    /// Set the source byte.
    pub fn set_source(&mut self, v: u8) {
        self.buffer.as_mut()[1] = v;
    }
}

/// A parsed e-stop frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct EStopRepr {
    /// Stop or reset.
    pub command: EStopCommand,
    /// Who sent it.
    pub source: Source,
}

impl EStopRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &EStop<T>) -> Result<Self, Error> {
        let command = match frame.command() {
            1 => EStopCommand::Stop,
            2 => EStopCommand::Reset,
            v => {
                return Err(Error::UnknownValue {
                    field: "command",
                    value: v.into(),
                });
            }
        };
        Ok(Self {
            command,
            source: Source::from_u8(frame.source())?,
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        EStop::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut EStop<T>) {
        frame.set_command(self.command as u8);
        frame.set_source(self.source as u8);
    }
}

// ----- fault / status ----------------------------------------------------------------------

/// How serious a reported condition is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u8)]
pub enum Severity {
    /// Informational (e.g. a clean shutdown).
    Info = 0,
    /// Degraded but still running.
    Warning = 1,
    /// The sender holds or stopped.
    Fault = 2,
}

/// What went wrong.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u16)]
#[non_exhaustive]
pub enum FaultCode {
    /// The controller heartbeat stopped; the arm holds.
    HeartbeatLost = 1,
    /// Joint feedback stopped; the controller holds.
    FeedbackTimeout = 2,
    /// A control tick overran its deadline; the last safe command was held.
    DeadlineMissed = 3,
    /// A command was outside the limits and was clamped.
    CommandClamped = 4,
    /// A malformed frame was received and ignored (detail = CAN id).
    MalformedFrame = 5,
    /// An e-stop is latched.
    EStopLatched = 6,
    /// The CAN controller went bus-off.
    BusOff = 7,
    /// The transmit queue was full and a frame was dropped (detail = CAN id).
    TxOverflow = 8,
    /// The policy produced NaN/Inf; the controller held.
    NonFiniteAction = 9,
    /// The controller is shutting down (signal or exit) and disabled the arm.
    Shutdown = 10,
    /// The CAN interface went down.
    InterfaceDown = 11,
}

impl FaultCode {
    fn from_u16(v: u16) -> Result<Self, Error> {
        use FaultCode::*;
        Ok(match v {
            1 => HeartbeatLost,
            2 => FeedbackTimeout,
            3 => DeadlineMissed,
            4 => CommandClamped,
            5 => MalformedFrame,
            6 => EStopLatched,
            7 => BusOff,
            8 => TxOverflow,
            9 => NonFiniteAction,
            10 => Shutdown,
            11 => InterfaceDown,
            _ => {
                return Err(Error::UnknownValue {
                    field: "code",
                    value: v,
                });
            }
        })
    }
}

view!(
    /// Fault / status report (both directions).
    Fault,
    8
);

impl<T: AsRef<[u8]>> Fault<T> {
    /// Raw source byte.
    pub fn source(&self) -> u8 {
        self.buffer.as_ref()[0]
    }
    /// Raw severity byte.
    pub fn severity(&self) -> u8 {
        self.buffer.as_ref()[1]
    }
    /// Raw fault code.
    pub fn code(&self) -> u16 {
        le_u16(self.buffer.as_ref(), 2)
    }
    /// Code-specific detail.
    pub fn detail(&self) -> u32 {
        le_u32(self.buffer.as_ref(), 4)
    }
}

impl<T: AsRef<[u8]> + AsMut<[u8]>> Fault<T> {
    /// Set the source byte.
    pub fn set_source(&mut self, v: u8) {
        self.buffer.as_mut()[0] = v;
    }
    /// Set the severity byte.
    pub fn set_severity(&mut self, v: u8) {
        self.buffer.as_mut()[1] = v;
    }
    /// Set the code.
    pub fn set_code(&mut self, v: u16) {
        self.buffer.as_mut()[2..4].copy_from_slice(&v.to_le_bytes());
    }
    /// Set the detail.
    pub fn set_detail(&mut self, v: u32) {
        self.buffer.as_mut()[4..8].copy_from_slice(&v.to_le_bytes());
    }
}

/// A parsed fault / status report.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FaultRepr {
    /// Who reports.
    pub source: Source,
    /// How serious.
    pub severity: Severity,
    /// What.
    pub code: FaultCode,
    /// Code-specific detail (e.g. the CAN id of a malformed frame).
    pub detail: u32,
}

impl FaultRepr {
    /// Parse a checked view.
    pub fn parse<T: AsRef<[u8]>>(frame: &Fault<T>) -> Result<Self, Error> {
        let severity = match frame.severity() {
            0 => Severity::Info,
            1 => Severity::Warning,
            2 => Severity::Fault,
            v => {
                return Err(Error::UnknownValue {
                    field: "severity",
                    value: v.into(),
                });
            }
        };
        Ok(Self {
            source: Source::from_u8(frame.source())?,
            severity,
            code: FaultCode::from_u16(frame.code())?,
            detail: frame.detail(),
        })
    }
    /// Payload length.
    pub const fn buffer_len(&self) -> usize {
        Fault::<&[u8]>::LEN
    }
    /// Write into a view.
    pub fn emit<T: AsRef<[u8]> + AsMut<[u8]>>(&self, frame: &mut Fault<T>) {
        frame.set_source(self.source as u8);
        frame.set_severity(self.severity as u8);
        frame.set_code(self.code as u16);
        frame.set_detail(self.detail);
    }
}

// ----- messages on a configured bus -------------------------------------------------------

/// Any frame of the protocol, with the joint index where it has one.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Message {
    /// Joint `joint` position command.
    JointCommand {
        /// Joint index.
        joint: u8,
        /// The command.
        repr: JointCommandRepr,
    },
    /// Gripper command.
    GripperCommand(GripperCommandRepr),
    /// Joint `joint` feedback.
    JointFeedback {
        /// Joint index.
        joint: u8,
        /// The feedback.
        repr: JointFeedbackRepr,
    },
    /// Gripper feedback.
    GripperFeedback(GripperFeedbackRepr),
    /// Controller heartbeat.
    ControllerHeartbeat(HeartbeatRepr),
    /// Arm heartbeat.
    ArmHeartbeat(HeartbeatRepr),
    /// E-stop.
    EStop(EStopRepr),
    /// Fault / status.
    Fault(FaultRepr),
}

/// A frame that could not be decoded, with its identifier.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeError {
    /// The CAN identifier of the frame.
    pub id: u32,
    /// What was wrong.
    pub kind: DecodeErrorKind,
}

/// Why a frame could not be decoded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DecodeErrorKind {
    /// The identifier is not part of this configuration.
    UnknownId,
    /// The identifier's width does not match `can.id_format`.
    WrongIdFormat,
    /// The payload is malformed for its frame type.
    Payload(Error),
}

impl fmt::Display for DecodeError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "frame {:#x}: ", self.id)?;
        match self.kind {
            DecodeErrorKind::UnknownId => write!(f, "identifier not used by this configuration"),
            DecodeErrorKind::WrongIdFormat => {
                write!(f, "identifier width does not match can.id_format")
            }
            DecodeErrorKind::Payload(e) => write!(f, "{e}"),
        }
    }
}

impl core::error::Error for DecodeError {}

/// The largest payload any protocol frame has.
pub const MAX_PAYLOAD: usize = 8;

impl Message {
    /// Decode a frame received on a bus configured by `cfg`.
    pub fn decode(
        cfg: &DeviceConfig,
        id: u32,
        extended: bool,
        data: &[u8],
    ) -> Result<Self, DecodeError> {
        let err = |kind| DecodeError { id, kind };
        if extended != cfg.extended_ids() {
            return Err(err(DecodeErrorKind::WrongIdFormat));
        }
        let role = cfg.role_of(id).ok_or(err(DecodeErrorKind::UnknownId))?;
        let p = |e| err(DecodeErrorKind::Payload(e));
        Ok(match role {
            FrameRole::JointCommand(i) => Message::JointCommand {
                joint: i as u8,
                repr: JointCommandRepr::parse(&JointCommand::new_checked(data).map_err(p)?)
                    .map_err(p)?,
            },
            FrameRole::JointFeedback(i) => Message::JointFeedback {
                joint: i as u8,
                repr: JointFeedbackRepr::parse(&JointFeedback::new_checked(data).map_err(p)?)
                    .map_err(p)?,
            },
            FrameRole::GripperCommand => Message::GripperCommand(
                GripperCommandRepr::parse(&GripperCommand::new_checked(data).map_err(p)?)
                    .map_err(p)?,
            ),
            FrameRole::GripperFeedback => Message::GripperFeedback(
                GripperFeedbackRepr::parse(&GripperFeedback::new_checked(data).map_err(p)?)
                    .map_err(p)?,
            ),
            FrameRole::ControllerHeartbeat => Message::ControllerHeartbeat(
                HeartbeatRepr::parse(&Heartbeat::new_checked(data).map_err(p)?).map_err(p)?,
            ),
            FrameRole::ArmHeartbeat => Message::ArmHeartbeat(
                HeartbeatRepr::parse(&Heartbeat::new_checked(data).map_err(p)?).map_err(p)?,
            ),
            FrameRole::EStop => {
                Message::EStop(EStopRepr::parse(&EStop::new_checked(data).map_err(p)?).map_err(p)?)
            }
            FrameRole::Fault => {
                Message::Fault(FaultRepr::parse(&Fault::new_checked(data).map_err(p)?).map_err(p)?)
            }
        })
    }

    /// Encode into `buf`; returns the identifier and the payload length.
    ///
    /// Returns `None` when the message names a joint the configuration does not have.
    pub fn encode(&self, cfg: &DeviceConfig, buf: &mut [u8; MAX_PAYLOAD]) -> Option<(u32, usize)> {
        let joint = |i: u8| cfg.arm.joints.get(usize::from(i));
        Some(match self {
            Message::JointCommand { joint: i, repr } => {
                repr.emit(&mut JointCommand::new_unchecked(&mut buf[..8]));
                (joint(*i)?.command_id, 8)
            }
            Message::JointFeedback { joint: i, repr } => {
                repr.emit(&mut JointFeedback::new_unchecked(&mut buf[..8]));
                (joint(*i)?.feedback_id, 8)
            }
            Message::GripperCommand(repr) => {
                repr.emit(&mut GripperCommand::new_unchecked(&mut buf[..8]));
                (cfg.arm.gripper.command_id, 8)
            }
            Message::GripperFeedback(repr) => {
                repr.emit(&mut GripperFeedback::new_unchecked(&mut buf[..8]));
                (cfg.arm.gripper.feedback_id, 8)
            }
            Message::ControllerHeartbeat(repr) => {
                repr.emit(&mut Heartbeat::new_unchecked(&mut buf[..2]));
                (cfg.can.controller_heartbeat_id, 2)
            }
            Message::ArmHeartbeat(repr) => {
                repr.emit(&mut Heartbeat::new_unchecked(&mut buf[..2]));
                (cfg.can.arm_heartbeat_id, 2)
            }
            Message::EStop(repr) => {
                repr.emit(&mut EStop::new_unchecked(&mut buf[..2]));
                (cfg.can.estop_id, 2)
            }
            Message::Fault(repr) => {
                repr.emit(&mut Fault::new_unchecked(&mut buf[..8]));
                (cfg.can.fault_id, 8)
            }
        })
    }
}

/// Millimetres to the gripper's wire unit (µm), saturating; negative and NaN give 0.
pub fn mm_to_um(mm: f32) -> u32 {
    let um = f64::from(mm) * 1000.0;
    if um.is_nan() || um <= 0.0 {
        0
    } else {
        crate::config::round_f64(um.min(f64::from(u32::MAX))) as u32
    }
}

/// Newtons to the gripper's wire unit (cN), saturating; negative and NaN give 0.
pub fn n_to_cn(n: f32) -> u16 {
    let cn = f64::from(n) * 100.0;
    if cn.is_nan() || cn <= 0.0 {
        0
    } else {
        crate::config::round_f64(cn.min(f64::from(u16::MAX))) as u16
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::tests::example;
    use proptest::prelude::*;

    #[test]
    fn joint_command_bytes_both_ways() {
        // position -12345 LSB, 1500 mrad/s, seq 7, enabled
        let bytes = [0xC7, 0xCF, 0xFF, 0xFF, 0xDC, 0x05, 0x07, 0x01];
        let repr =
            JointCommandRepr::parse(&JointCommand::new_checked(&bytes[..]).unwrap()).unwrap();
        assert_eq!(
            repr,
            JointCommandRepr {
                position_lsb: -12345,
                max_velocity_mrad_s: 1500,
                sequence: 7,
                enable: true
            }
        );
        let mut out = [0u8; 8];
        repr.emit(&mut JointCommand::new_unchecked(&mut out[..]));
        assert_eq!(out, bytes);
    }

    #[test]
    fn gripper_command_bytes_both_ways() {
        // 80 mm = 80000 µm = 0x13880, 40 N = 4000 cN = 0x0FA0, seq 255, disabled
        let bytes = [0x80, 0x38, 0x01, 0x00, 0xA0, 0x0F, 0xFF, 0x00];
        let repr =
            GripperCommandRepr::parse(&GripperCommand::new_checked(&bytes[..]).unwrap()).unwrap();
        assert_eq!(repr.opening_um, 80_000);
        assert_eq!(repr.effort_cn, 4000);
        assert_eq!(repr.sequence, 255);
        assert!(!repr.enable);
        let mut out = [0u8; 8];
        repr.emit(&mut GripperCommand::new_unchecked(&mut out[..]));
        assert_eq!(out, bytes);
    }

    #[test]
    fn feedback_bytes_both_ways() {
        let bytes = [0x10, 0x27, 0x00, 0x00, 0x18, 0xFC, 0x03, 0x05];
        let repr =
            JointFeedbackRepr::parse(&JointFeedback::new_checked(&bytes[..]).unwrap()).unwrap();
        assert_eq!(repr.position_lsb, 10_000);
        assert_eq!(repr.velocity_mrad_s, -1000);
        assert_eq!(repr.sequence, 3);
        assert_eq!(repr.status, STATUS_ENABLED | STATUS_HOLDING);
        let mut out = [0u8; 8];
        repr.emit(&mut JointFeedback::new_unchecked(&mut out[..]));
        assert_eq!(out, bytes);

        let g = [0xE8, 0x03, 0x00, 0x00, 0x64, 0x00, 0x09, 0x03];
        let repr =
            GripperFeedbackRepr::parse(&GripperFeedback::new_checked(&g[..]).unwrap()).unwrap();
        assert_eq!(repr.opening_um, 1000);
        assert_eq!(repr.status & STATUS_GRASPING, STATUS_GRASPING);
        let mut out = [0u8; 8];
        repr.emit(&mut GripperFeedback::new_unchecked(&mut out[..]));
        assert_eq!(out, g);
    }

    #[test]
    fn heartbeat_estop_fault_bytes_both_ways() {
        let hb = HeartbeatRepr::parse(&Heartbeat::new_checked(&[0x2A, 0x02][..]).unwrap()).unwrap();
        assert_eq!(
            hb,
            HeartbeatRepr {
                sequence: 42,
                state: NodeState::Running
            }
        );
        let mut out = [0u8; 2];
        hb.emit(&mut Heartbeat::new_unchecked(&mut out[..]));
        assert_eq!(out, [0x2A, 0x02]);

        let es = EStopRepr::parse(&EStop::new_checked(&[0x01, 0x03][..]).unwrap()).unwrap();
        assert_eq!(
            es,
            EStopRepr {
                command: EStopCommand::Stop,
                source: Source::Operator
            }
        );
        es.emit(&mut EStop::new_unchecked(&mut out[..]));
        assert_eq!(out, [0x01, 0x03]);

        let bytes = [0x02, 0x02, 0x01, 0x00, 0x00, 0x07, 0x00, 0x00];
        let f = FaultRepr::parse(&Fault::new_checked(&bytes[..]).unwrap()).unwrap();
        assert_eq!(
            f,
            FaultRepr {
                source: Source::Arm,
                severity: Severity::Fault,
                code: FaultCode::HeartbeatLost,
                detail: 0x700
            }
        );
        let mut out = [0u8; 8];
        f.emit(&mut Fault::new_unchecked(&mut out[..]));
        assert_eq!(out, bytes);
    }

    #[test]
    fn malformed_payloads_are_refused() {
        assert_eq!(
            JointCommand::new_checked(&[0u8; 7][..]).unwrap_err(),
            Error::Truncated { len: 7, need: 8 }
        );
        assert_eq!(
            Heartbeat::new_checked(&[0u8; 3][..]).unwrap_err(),
            Error::TooLong { len: 3, allowed: 2 }
        );
        let reserved = [0, 0, 0, 0, 0, 0, 0, 0x80];
        assert_eq!(
            JointCommandRepr::parse(&JointCommand::new_checked(&reserved[..]).unwrap())
                .unwrap_err(),
            Error::ReservedBits {
                offset: 7,
                value: 0x80
            }
        );
        assert!(matches!(
            HeartbeatRepr::parse(&Heartbeat::new_checked(&[0, 9][..]).unwrap()),
            Err(Error::UnknownValue {
                field: "state",
                value: 9
            })
        ));
        assert!(matches!(
            EStopRepr::parse(&EStop::new_checked(&[7, 1][..]).unwrap()),
            Err(Error::UnknownValue {
                field: "command",
                ..
            })
        ));
    }

    #[test]
    fn decode_names_the_frame() {
        let cfg = example();
        let e = Message::decode(&cfg, 0x181, false, &[1, 2, 3]).unwrap_err();
        assert_eq!(e.id, 0x181);
        assert_eq!(e.to_string(), "frame 0x181: payload has 3 bytes, needs 8");
        assert_eq!(
            Message::decode(&cfg, 0x333, false, &[0; 8])
                .unwrap_err()
                .kind,
            DecodeErrorKind::UnknownId
        );
        assert_eq!(
            Message::decode(&cfg, 0x181, true, &[0; 8])
                .unwrap_err()
                .kind,
            DecodeErrorKind::WrongIdFormat
        );
    }

    #[test]
    fn unit_conversions_saturate() {
        assert_eq!(mm_to_um(80.0), 80_000);
        assert_eq!(mm_to_um(-1.0), 0);
        assert_eq!(mm_to_um(f32::NAN), 0);
        assert_eq!(n_to_cn(1e9), u16::MAX);
    }

    fn arb_message() -> impl Strategy<Value = Message> {
        let state = prop_oneof![
            Just(NodeState::Boot),
            Just(NodeState::Ready),
            Just(NodeState::Running),
            Just(NodeState::Holding),
            Just(NodeState::EStopped),
            Just(NodeState::Fault)
        ];
        let source = prop_oneof![
            Just(Source::Controller),
            Just(Source::Arm),
            Just(Source::Operator)
        ];
        prop_oneof![
            (
                0u8..3,
                any::<i32>(),
                any::<u16>(),
                any::<u8>(),
                any::<bool>()
            )
                .prop_map(
                    |(joint, position_lsb, max_velocity_mrad_s, sequence, enable)| {
                        Message::JointCommand {
                            joint,
                            repr: JointCommandRepr {
                                position_lsb,
                                max_velocity_mrad_s,
                                sequence,
                                enable,
                            },
                        }
                    }
                ),
            (any::<u32>(), any::<u16>(), any::<u8>(), any::<bool>()).prop_map(
                |(opening_um, effort_cn, sequence, enable)| Message::GripperCommand(
                    GripperCommandRepr {
                        opening_um,
                        effort_cn,
                        sequence,
                        enable
                    }
                )
            ),
            (0u8..3, any::<i32>(), any::<i16>(), any::<u8>(), 0u8..16).prop_map(
                |(joint, position_lsb, velocity_mrad_s, sequence, status)| Message::JointFeedback {
                    joint,
                    repr: JointFeedbackRepr {
                        position_lsb,
                        velocity_mrad_s,
                        sequence,
                        status
                    }
                }
            ),
            (any::<u32>(), any::<u16>(), any::<u8>(), 0u8..16).prop_map(
                |(opening_um, effort_cn, sequence, status)| Message::GripperFeedback(
                    GripperFeedbackRepr {
                        opening_um,
                        effort_cn,
                        sequence,
                        status
                    }
                )
            ),
            (any::<u8>(), state.clone()).prop_map(
                |(sequence, state)| Message::ControllerHeartbeat(HeartbeatRepr { sequence, state })
            ),
            (any::<u8>(), state).prop_map(|(sequence, state)| Message::ArmHeartbeat(
                HeartbeatRepr { sequence, state }
            )),
            (
                prop_oneof![Just(EStopCommand::Stop), Just(EStopCommand::Reset)],
                source.clone()
            )
                .prop_map(|(command, source)| Message::EStop(EStopRepr { command, source })),
            (source, 1u16..=11, any::<u32>()).prop_map(|(source, code, detail)| Message::Fault(
                FaultRepr {
                    source,
                    severity: Severity::Warning,
                    code: FaultCode::from_u16(code).unwrap(),
                    detail
                }
            )),
        ]
    }

    proptest! {
        #[test]
        fn every_message_round_trips(msg in arb_message()) {
            let cfg = example();
            let mut buf = [0u8; MAX_PAYLOAD];
            let (id, len) = msg.encode(&cfg, &mut buf).unwrap();
            prop_assert_eq!(Message::decode(&cfg, id, false, &buf[..len]).unwrap(), msg);
        }

        #[test]
        fn arbitrary_bytes_parse_then_reemit_identically(id_pick in 0usize..12, data in proptest::collection::vec(any::<u8>(), 0..10)) {
            // The fuzz property: whatever decodes re-encodes to the same bytes; nothing panics.
            let cfg = example();
            let (id, _) = cfg.frame_ids().nth(id_pick).unwrap();
            if let Ok(msg) = Message::decode(&cfg, id, false, &data) {
                let mut buf = [0u8; MAX_PAYLOAD];
                let (id2, len) = msg.encode(&cfg, &mut buf).unwrap();
                prop_assert_eq!(id2, id);
                prop_assert_eq!(&buf[..len], &data[..]);
            }
        }
    }
}
