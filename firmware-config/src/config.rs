//! The device configuration: what the runtime needs to drive one arm over one CAN bus.
//!
//! The same types are read from TOML on the edge box ([`crate::load`], `std`) and decoded from a
//! [`crate::blob`] on firmware. [`DeviceConfig::validate`] is the single place where the rules live,
//! so both paths refuse the same configurations with the same messages.

use core::fmt;
use serde::{Deserialize, Serialize};

/// The most joints an arm may have (the protocol and the runtime's buffers are sized for it).
pub const MAX_JOINTS: usize = 8;
/// Highest standard (11-bit) CAN identifier.
pub const MAX_STANDARD_ID: u32 = 0x7FF;
/// Highest extended (29-bit) CAN identifier.
pub const MAX_EXTENDED_ID: u32 = 0x1FFF_FFFF;

/// A joint or part name, as written in the config.
pub type Name = heapless::String<24>;
/// A network interface name (Linux `IFNAMSIZ` is 16 including the NUL).
pub type InterfaceName = heapless::String<15>;
/// A file-system path on the device.
pub type PathText = heapless::String<128>;
/// A language instruction.
pub type InstructionText = heapless::String<160>;

/// The whole device configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceConfig {
    /// The CAN bus and the bus-wide frame identifiers.
    pub can: CanConfig,
    /// The arm: joints and gripper.
    pub arm: ArmConfig,
    /// Loop rate, heartbeat and timeouts.
    pub control: ControlConfig,
    /// The model bundle and the instruction to follow.
    pub model: ModelConfig,
}

/// Classic CAN (8-byte frames) or CAN FD (up to 64 bytes, optional bit-rate switch).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CanMode {
    /// ISO 11898-1 classic frames.
    Classic,
    /// CAN FD frames with bit-rate switch.
    Fd,
}

/// Width of the CAN identifiers used on this bus.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum IdFormat {
    /// 11-bit identifiers (0..=0x7FF).
    Standard,
    /// 29-bit identifiers (0..=0x1FFFFFFF).
    Extended,
}

/// The CAN interface and the identifiers of the bus-wide frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CanConfig {
    /// SocketCAN interface name, e.g. `can0` or `vcan0`.
    pub interface: InterfaceName,
    /// Nominal (arbitration) bit rate in bit/s.
    pub bitrate: u32,
    /// `classic` or `fd`.
    pub mode: CanMode,
    /// Data-phase bit rate in bit/s: required for `fd`, not allowed for `classic`.
    #[serde(default)]
    pub data_bitrate: Option<u32>,
    /// `standard` (11-bit) or `extended` (29-bit) identifiers.
    pub id_format: IdFormat,
    /// E-stop frames, both directions (should be the highest-priority id on the bus).
    pub estop_id: u32,
    /// Heartbeat frames sent by the controller (the runtime).
    pub controller_heartbeat_id: u32,
    /// Heartbeat frames sent by the arm firmware.
    pub arm_heartbeat_id: u32,
    /// Fault/status frames, both directions (the payload names the source).
    pub fault_id: u32,
}

/// The arm's joints and gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArmConfig {
    /// Revolute joints, base first.
    pub joints: heapless::Vec<JointConfig, MAX_JOINTS>,
    /// The parallel gripper.
    pub gripper: GripperConfig,
}

/// One revolute joint.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JointConfig {
    /// Human-readable name (used in logs and the DBC file).
    pub name: Name,
    /// Identifier of the position command frame for this joint.
    pub command_id: u32,
    /// Identifier of the state feedback frame from this joint.
    pub feedback_id: u32,
    /// Lower position limit (rad).
    pub min_position_rad: f32,
    /// Upper position limit (rad).
    pub max_position_rad: f32,
    /// Velocity limit the firmware enforces (rad/s).
    pub max_velocity_rad_s: f32,
    /// Largest change of the commanded target in one control tick (rad).
    pub max_step_rad: f32,
    /// Fixed-point scale of positions on the wire: one LSB is this many microradians.
    pub position_scale_urad: u32,
}

/// The parallel gripper.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GripperConfig {
    /// Identifier of the gripper command frame.
    pub command_id: u32,
    /// Identifier of the gripper feedback frame.
    pub feedback_id: u32,
    /// Opening when fully closed (mm).
    pub min_opening_mm: f32,
    /// Opening when fully open (mm).
    pub max_opening_mm: f32,
    /// Largest grip force the controller may command (N).
    pub max_effort_n: f32,
}

/// Rates and timeouts of the control loop.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ControlConfig {
    /// Control (and camera) rate in Hz.
    pub rate_hz: u32,
    /// Period of the controller's heartbeat frames (ms).
    pub heartbeat_period_ms: u32,
    /// The arm holds position when no controller heartbeat arrived for this long (ms).
    pub heartbeat_timeout_ms: u32,
    /// The runtime holds when no joint feedback arrived for this long (ms).
    pub feedback_timeout_ms: u32,
    /// Budget for one tick's work (µs); a tick over budget holds the last safe command.
    pub deadline_budget_us: u32,
}

/// The model bundle and the task.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelConfig {
    /// Directory of the exported bundle (relative paths are relative to the config file).
    pub bundle: PathText,
    /// The language instruction the policy follows.
    pub instruction: InstructionText,
}

/// Where in the configuration a value lives, e.g. `arm.joints[1].max_position_rad`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FieldPath {
    /// Dotted table path, e.g. `arm.joints` or `control`.
    pub section: &'static str,
    /// Index into an array of tables (`[[arm.joints]]`), if any.
    pub index: Option<usize>,
    /// Key inside that table.
    pub field: &'static str,
}

impl FieldPath {
    const fn new(section: &'static str, field: &'static str) -> Self {
        Self {
            section,
            index: None,
            field,
        }
    }
    const fn joint(index: usize, field: &'static str) -> Self {
        Self {
            section: "arm.joints",
            index: Some(index),
            field,
        }
    }
}

impl fmt::Display for FieldPath {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.index {
            Some(i) => write!(f, "{}[{}].{}", self.section, i, self.field),
            None => write!(f, "{}.{}", self.section, self.field),
        }
    }
}

/// Why a configuration value was refused.
#[derive(Debug, Clone, Copy, PartialEq)]
#[non_exhaustive]
pub enum ValidationErrorKind {
    /// The arm has no joints.
    NoJoints,
    /// A text field is empty.
    Empty,
    /// An interface name has characters Linux does not accept.
    BadInterfaceName,
    /// A number is outside its allowed range `[min, max]`.
    OutOfRange {
        /// The value found.
        value: f64,
        /// Smallest allowed.
        min: f64,
        /// Largest allowed.
        max: f64,
    },
    /// A float is NaN or infinite.
    NotFinite,
    /// A lower limit is not below its upper limit.
    LimitsNotOrdered {
        /// The lower limit found.
        min: f64,
        /// The upper limit found.
        max: f64,
    },
    /// A CAN identifier does not fit the configured identifier width.
    IdTooWide {
        /// The identifier.
        id: u32,
        /// The largest identifier of the configured format.
        max: u32,
    },
    /// Two frames share one CAN identifier.
    DuplicateId {
        /// The identifier.
        id: u32,
        /// The other field that uses it.
        other: FieldPath,
    },
    /// Two joints share a name.
    DuplicateName {
        /// The joint that has the name first.
        other: usize,
    },
    /// `data_bitrate` is required for CAN FD.
    DataBitrateMissing,
    /// `data_bitrate` is only meaningful for CAN FD.
    DataBitrateForClassic,
    /// A step limit larger than the velocity limit allows in one tick.
    StepExceedsVelocity {
        /// `max_velocity_rad_s / rate_hz`.
        allowed: f64,
    },
    /// A timing value that must exceed another does not.
    TooShort {
        /// The value it must exceed.
        must_exceed: u32,
        /// The field holding that value.
        other: FieldPath,
    },
    /// The deadline budget is longer than the control period.
    DeadlineExceedsPeriod {
        /// The control period in µs.
        period_us: u32,
    },
    /// A position limit does not fit the wire format at this scale.
    ScaleOverflow,
}

/// A refused configuration value: where it is and why.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValidationError {
    /// The field.
    pub path: FieldPath,
    /// The reason.
    pub kind: ValidationErrorKind,
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        use ValidationErrorKind::*;
        write!(f, "{}: ", self.path)?;
        match self.kind {
            NoJoints => write!(
                f,
                "the arm needs at least one [[arm.joints]] table (at most {MAX_JOINTS})"
            ),
            Empty => write!(f, "must not be empty"),
            BadInterfaceName => write!(
                f,
                "interface names are 1-15 characters of letters, digits, '-', '_' or '.' (e.g. \"can0\")"
            ),
            OutOfRange { value, min, max } => {
                // Config floats are f32: print them as written, not as widened f64.
                let (value, min, max) = (value as f32, min as f32, max as f32);
                if min == f32::MIN_POSITIVE {
                    write!(f, "{value} is out of range; allowed: above 0 up to {max}")
                } else {
                    write!(f, "{value} is out of range; allowed: {min} to {max}")
                }
            }
            NotFinite => write!(f, "must be a finite number"),
            LimitsNotOrdered { min, max } => write!(
                f,
                "lower limit {} must be below the upper limit {}",
                min as f32, max as f32
            ),
            IdTooWide { id, max } => write!(
                f,
                "CAN id {id:#x} does not fit the configured can.id_format; allowed: 0x0 to {max:#x}"
            ),
            DuplicateId { id, other } => {
                write!(
                    f,
                    "CAN id {id:#x} is already used by {other}; every frame needs its own id"
                )
            }
            DuplicateName { other } => {
                write!(f, "joint name is already used by arm.joints[{other}]")
            }
            DataBitrateMissing => write!(f, "required when can.mode = \"fd\""),
            DataBitrateForClassic => {
                write!(
                    f,
                    "only allowed when can.mode = \"fd\"; remove it for classic CAN"
                )
            }
            StepExceedsVelocity { allowed } => write!(
                f,
                "larger than the velocity limit allows in one tick; allowed: at most {allowed} (max_velocity_rad_s / control.rate_hz)"
            ),
            TooShort { must_exceed, other } => {
                write!(f, "must be longer than {other} ({must_exceed})")
            }
            DeadlineExceedsPeriod { period_us } => write!(
                f,
                "must fit in one control period; allowed: 1 to {period_us} µs at this control.rate_hz"
            ),
            ScaleOverflow => write!(
                f,
                "position limits do not fit a 32-bit wire value at this position_scale_urad; use a coarser scale"
            ),
        }
    }
}

impl core::error::Error for ValidationError {}

/// Identifier of a frame defined by the configuration, for lookups from the bus side.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameRole {
    /// Joint `i` position command.
    JointCommand(usize),
    /// Joint `i` state feedback.
    JointFeedback(usize),
    /// Gripper command.
    GripperCommand,
    /// Gripper feedback.
    GripperFeedback,
    /// E-stop, either direction.
    EStop,
    /// Controller heartbeat.
    ControllerHeartbeat,
    /// Arm heartbeat.
    ArmHeartbeat,
    /// Fault/status, either direction.
    Fault,
}

fn ensure(ok: bool, path: FieldPath, kind: ValidationErrorKind) -> Result<(), ValidationError> {
    if ok {
        Ok(())
    } else {
        Err(ValidationError { path, kind })
    }
}

fn finite(value: f32, path: FieldPath) -> Result<(), ValidationError> {
    ensure(value.is_finite(), path, ValidationErrorKind::NotFinite)
}

fn range(value: f64, min: f64, max: f64, path: FieldPath) -> Result<(), ValidationError> {
    ensure(
        value >= min && value <= max,
        path,
        ValidationErrorKind::OutOfRange { value, min, max },
    )
}

fn positive_f32(value: f32, max: f64, path: FieldPath) -> Result<(), ValidationError> {
    finite(value, path)?;
    ensure(
        value > 0.0 && f64::from(value) <= max,
        path,
        ValidationErrorKind::OutOfRange {
            value: f64::from(value),
            min: f64::MIN_POSITIVE,
            max,
        },
    )
}

impl DeviceConfig {
    /// Check every rule; the first violation is returned with the field it concerns.
    pub fn validate(&self) -> Result<(), ValidationError> {
        self.validate_can()?;
        self.validate_control()?;
        self.validate_arm()?;
        self.validate_ids()?;
        ensure(
            !self.model.bundle.is_empty(),
            FieldPath::new("model", "bundle"),
            ValidationErrorKind::Empty,
        )?;
        ensure(
            !self.model.instruction.trim().is_empty(),
            FieldPath::new("model", "instruction"),
            ValidationErrorKind::Empty,
        )
    }

    fn validate_can(&self) -> Result<(), ValidationError> {
        let can = &self.can;
        let iface = FieldPath::new("can", "interface");
        ensure(!can.interface.is_empty(), iface, ValidationErrorKind::Empty)?;
        ensure(
            can.interface
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')),
            iface,
            ValidationErrorKind::BadInterfaceName,
        )?;
        range(
            f64::from(can.bitrate),
            10_000.0,
            1_000_000.0,
            FieldPath::new("can", "bitrate"),
        )?;
        let data = FieldPath::new("can", "data_bitrate");
        match (can.mode, can.data_bitrate) {
            (CanMode::Fd, None) => Err(ValidationError {
                path: data,
                kind: ValidationErrorKind::DataBitrateMissing,
            }),
            (CanMode::Classic, Some(_)) => Err(ValidationError {
                path: data,
                kind: ValidationErrorKind::DataBitrateForClassic,
            }),
            (CanMode::Fd, Some(rate)) => {
                range(f64::from(rate), f64::from(can.bitrate), 8_000_000.0, data)
            }
            (CanMode::Classic, None) => Ok(()),
        }
    }

    fn validate_control(&self) -> Result<(), ValidationError> {
        let c = &self.control;
        let rate = FieldPath::new("control", "rate_hz");
        range(f64::from(c.rate_hz), 1.0, 1000.0, rate)?;
        let hb = FieldPath::new("control", "heartbeat_period_ms");
        range(f64::from(c.heartbeat_period_ms), 1.0, 10_000.0, hb)?;
        ensure(
            c.heartbeat_timeout_ms > c.heartbeat_period_ms,
            FieldPath::new("control", "heartbeat_timeout_ms"),
            ValidationErrorKind::TooShort {
                must_exceed: c.heartbeat_period_ms,
                other: hb,
            },
        )?;
        let period_ms = 1000 / c.rate_hz;
        ensure(
            c.feedback_timeout_ms > period_ms,
            FieldPath::new("control", "feedback_timeout_ms"),
            ValidationErrorKind::TooShort {
                must_exceed: period_ms,
                other: rate,
            },
        )?;
        let period_us = self.control.period_us();
        ensure(
            c.deadline_budget_us >= 1 && c.deadline_budget_us <= period_us,
            FieldPath::new("control", "deadline_budget_us"),
            ValidationErrorKind::DeadlineExceedsPeriod { period_us },
        )
    }

    fn validate_arm(&self) -> Result<(), ValidationError> {
        let joints = &self.arm.joints;
        ensure(
            !joints.is_empty(),
            FieldPath::new("arm", "joints"),
            ValidationErrorKind::NoJoints,
        )?;
        for (i, j) in joints.iter().enumerate() {
            let name = FieldPath::joint(i, "name");
            ensure(!j.name.is_empty(), name, ValidationErrorKind::Empty)?;
            if let Some(other) = joints[..i].iter().position(|o| o.name == j.name) {
                return Err(ValidationError {
                    path: name,
                    kind: ValidationErrorKind::DuplicateName { other },
                });
            }
            let min = FieldPath::joint(i, "min_position_rad");
            let max = FieldPath::joint(i, "max_position_rad");
            finite(j.min_position_rad, min)?;
            finite(j.max_position_rad, max)?;
            range(f64::from(j.min_position_rad), -8.0, 8.0, min)?;
            range(f64::from(j.max_position_rad), -8.0, 8.0, max)?;
            ensure(
                j.min_position_rad < j.max_position_rad,
                max,
                ValidationErrorKind::LimitsNotOrdered {
                    min: f64::from(j.min_position_rad),
                    max: f64::from(j.max_position_rad),
                },
            )?;
            let vel = FieldPath::joint(i, "max_velocity_rad_s");
            positive_f32(j.max_velocity_rad_s, 100.0, vel)?;
            let step = FieldPath::joint(i, "max_step_rad");
            positive_f32(j.max_step_rad, 8.0, step)?;
            let allowed = f64::from(j.max_velocity_rad_s) / f64::from(self.control.rate_hz);
            ensure(
                f64::from(j.max_step_rad) <= allowed * (1.0 + 1e-6),
                step,
                ValidationErrorKind::StepExceedsVelocity { allowed },
            )?;
            let scale = FieldPath::joint(i, "position_scale_urad");
            range(f64::from(j.position_scale_urad), 1.0, 1_000_000.0, scale)?;
            let widest = j.min_position_rad.abs().max(j.max_position_rad.abs());
            ensure(
                f64::from(widest) * 1e6 / f64::from(j.position_scale_urad) < f64::from(i32::MAX),
                scale,
                ValidationErrorKind::ScaleOverflow,
            )?;
        }
        let g = &self.arm.gripper;
        let gmin = FieldPath::new("arm.gripper", "min_opening_mm");
        let gmax = FieldPath::new("arm.gripper", "max_opening_mm");
        finite(g.min_opening_mm, gmin)?;
        finite(g.max_opening_mm, gmax)?;
        range(f64::from(g.min_opening_mm), 0.0, 1000.0, gmin)?;
        range(f64::from(g.max_opening_mm), 0.0, 1000.0, gmax)?;
        ensure(
            g.min_opening_mm < g.max_opening_mm,
            gmax,
            ValidationErrorKind::LimitsNotOrdered {
                min: f64::from(g.min_opening_mm),
                max: f64::from(g.max_opening_mm),
            },
        )?;
        positive_f32(
            g.max_effort_n,
            600.0,
            FieldPath::new("arm.gripper", "max_effort_n"),
        )
    }

    fn validate_ids(&self) -> Result<(), ValidationError> {
        let max = match self.can.id_format {
            IdFormat::Standard => MAX_STANDARD_ID,
            IdFormat::Extended => MAX_EXTENDED_ID,
        };
        let mut seen: heapless::Vec<(u32, FieldPath), { 2 * MAX_JOINTS + 6 }> =
            heapless::Vec::new();
        for (id, path) in self.frame_ids() {
            ensure(id <= max, path, ValidationErrorKind::IdTooWide { id, max })?;
            if let Some(&(_, other)) = seen.iter().find(|(seen_id, _)| *seen_id == id) {
                return Err(ValidationError {
                    path,
                    kind: ValidationErrorKind::DuplicateId { id, other },
                });
            }
            // Capacity is 2 per joint + 6 bus-wide ids, exactly what frame_ids yields.
            let _ = seen.push((id, path));
        }
        Ok(())
    }

    /// Every configured frame identifier with the field that defines it, in config order.
    pub fn frame_ids(&self) -> impl Iterator<Item = (u32, FieldPath)> + '_ {
        let can = &self.can;
        let g = &self.arm.gripper;
        let bus = [
            (can.estop_id, FieldPath::new("can", "estop_id")),
            (
                can.controller_heartbeat_id,
                FieldPath::new("can", "controller_heartbeat_id"),
            ),
            (
                can.arm_heartbeat_id,
                FieldPath::new("can", "arm_heartbeat_id"),
            ),
            (can.fault_id, FieldPath::new("can", "fault_id")),
            (g.command_id, FieldPath::new("arm.gripper", "command_id")),
            (g.feedback_id, FieldPath::new("arm.gripper", "feedback_id")),
        ];
        let joints = self.arm.joints.iter().enumerate().flat_map(|(i, j)| {
            [
                (j.command_id, FieldPath::joint(i, "command_id")),
                (j.feedback_id, FieldPath::joint(i, "feedback_id")),
            ]
        });
        bus.into_iter().chain(joints)
    }

    /// What a received or sent identifier means on this bus, if anything.
    pub fn role_of(&self, id: u32) -> Option<FrameRole> {
        let can = &self.can;
        let g = &self.arm.gripper;
        if id == can.estop_id {
            return Some(FrameRole::EStop);
        }
        if id == can.controller_heartbeat_id {
            return Some(FrameRole::ControllerHeartbeat);
        }
        if id == can.arm_heartbeat_id {
            return Some(FrameRole::ArmHeartbeat);
        }
        if id == can.fault_id {
            return Some(FrameRole::Fault);
        }
        if id == g.command_id {
            return Some(FrameRole::GripperCommand);
        }
        if id == g.feedback_id {
            return Some(FrameRole::GripperFeedback);
        }
        for (i, j) in self.arm.joints.iter().enumerate() {
            if id == j.command_id {
                return Some(FrameRole::JointCommand(i));
            }
            if id == j.feedback_id {
                return Some(FrameRole::JointFeedback(i));
            }
        }
        None
    }

    /// Whether identifiers on this bus are 29-bit.
    pub fn extended_ids(&self) -> bool {
        self.can.id_format == IdFormat::Extended
    }
}

impl ControlConfig {
    /// The control period in microseconds.
    pub fn period_us(&self) -> u32 {
        1_000_000 / self.rate_hz.max(1)
    }
}

impl JointConfig {
    /// Radians to the wire's fixed-point value, saturating at the i32 range.
    pub fn rad_to_lsb(&self, rad: f32) -> i32 {
        let lsb = f64::from(rad) * 1e6 / f64::from(self.position_scale_urad.max(1));
        // `as` saturates and maps NaN to 0; callers pass filtered, finite targets.
        round_f64(lsb) as i32
    }

    /// The wire's fixed-point value to radians.
    pub fn lsb_to_rad(&self, lsb: i32) -> f32 {
        (f64::from(lsb) * f64::from(self.position_scale_urad) * 1e-6) as f32
    }

    /// Clamp a target into this joint's position limits.
    pub fn clamp(&self, rad: f32) -> f32 {
        rad.clamp(self.min_position_rad, self.max_position_rad)
    }
}

/// Round half away from zero without `std` (`f64::round` is not in `core` on stable).
pub(crate) fn round_f64(x: f64) -> f64 {
    let t = x as i64 as f64; // truncation toward zero; fine within the i32 range we use
    let frac = x - t;
    if frac >= 0.5 {
        t + 1.0
    } else if frac <= -0.5 {
        t - 1.0
    } else {
        t
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A valid 3-joint configuration; tests change one field each.
    pub fn example() -> DeviceConfig {
        let joint = |name: &str, cmd: u32, fb: u32| JointConfig {
            name: Name::try_from(name).unwrap(),
            command_id: cmd,
            feedback_id: fb,
            min_position_rad: -2.5,
            max_position_rad: 2.5,
            max_velocity_rad_s: 3.0,
            max_step_rad: 0.1,
            position_scale_urad: 10,
        };
        let mut joints = heapless::Vec::new();
        joints.push(joint("shoulder", 0x101, 0x181)).unwrap();
        joints.push(joint("elbow", 0x102, 0x182)).unwrap();
        joints.push(joint("wrist", 0x103, 0x183)).unwrap();
        DeviceConfig {
            can: CanConfig {
                interface: InterfaceName::try_from("vcan0").unwrap(),
                bitrate: 1_000_000,
                mode: CanMode::Classic,
                data_bitrate: None,
                id_format: IdFormat::Standard,
                estop_id: 0x010,
                controller_heartbeat_id: 0x700,
                arm_heartbeat_id: 0x701,
                fault_id: 0x080,
            },
            arm: ArmConfig {
                joints,
                gripper: GripperConfig {
                    command_id: 0x120,
                    feedback_id: 0x1A0,
                    min_opening_mm: 0.0,
                    max_opening_mm: 80.0,
                    max_effort_n: 40.0,
                },
            },
            control: ControlConfig {
                rate_hz: 20,
                heartbeat_period_ms: 50,
                heartbeat_timeout_ms: 250,
                feedback_timeout_ms: 200,
                deadline_budget_us: 40_000,
            },
            model: ModelConfig {
                bundle: PathText::try_from("bundles/demo").unwrap(),
                instruction: InstructionText::try_from("put the red block in the bin").unwrap(),
            },
        }
    }

    #[test]
    fn example_is_valid() {
        example().validate().unwrap();
    }

    #[test]
    fn fixed_point_round_trips_within_one_lsb() {
        let j = &example().arm.joints[0];
        for rad in [-2.5f32, -1.0, -0.123_456, 0.0, 0.000_004, 1.5, 2.5] {
            let back = j.lsb_to_rad(j.rad_to_lsb(rad));
            assert!((back - rad).abs() <= 5e-6 + 1e-7, "{rad} -> {back}");
        }
        assert_eq!(j.rad_to_lsb(0.000_015_1), 2, "rounds to nearest");
        assert_eq!(j.rad_to_lsb(0.000_014_9), 1);
        assert_eq!(j.rad_to_lsb(-0.000_015_1), -2, "symmetric around zero");
    }

    #[test]
    fn duplicate_ids_name_both_fields() {
        let mut c = example();
        c.arm.gripper.feedback_id = 0x182;
        let e = c.validate().unwrap_err();
        assert_eq!(e.path.to_string(), "arm.joints[1].feedback_id");
        assert!(matches!(
            e.kind,
            ValidationErrorKind::DuplicateId { id: 0x182, other } if other.to_string() == "arm.gripper.feedback_id"
        ));
    }

    #[test]
    fn role_lookup_matches_frame_ids() {
        let c = example();
        assert_eq!(c.role_of(0x182), Some(FrameRole::JointFeedback(1)));
        assert_eq!(c.role_of(0x010), Some(FrameRole::EStop));
        assert_eq!(c.role_of(0x555), None);
        assert_eq!(c.frame_ids().count(), 12);
    }
}
