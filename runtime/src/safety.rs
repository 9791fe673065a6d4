//! The safety filter between the engine and the bus: every action becomes joint and gripper
//! targets that respect the device configuration, or the last safe command is held.
//!
//! Rules, in order: a NaN/Inf anywhere in the action → hold the last safe command (nothing of a
//! corrupt action is trusted); each joint target is clamped to its limits, then to at most
//! `max_step_rad` away from the last safe target (like LeRobot's `max_relative_target`); the
//! gripper logit becomes fully closed or fully open, clamped to the configured opening range.

use dynamind_firmware_config::model::gripper_closes;
use dynamind_firmware_config::{DeviceConfig, MAX_JOINTS};

/// Joint and gripper targets, as sent to the arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Command {
    /// Joint position targets (rad); only `..joints` is meaningful.
    pub joint_rad: [f32; MAX_JOINTS],
    /// Number of joints.
    pub joints: usize,
    /// Gripper opening target (mm).
    pub gripper_mm: f32,
}

impl Command {
    /// A command holding the given joint positions with the gripper at `gripper_mm`.
    pub fn hold_at(positions_rad: &[f32], gripper_mm: f32) -> Self {
        let mut joint_rad = [0.0; MAX_JOINTS];
        let n = positions_rad.len().min(MAX_JOINTS);
        joint_rad[..n].copy_from_slice(&positions_rad[..n]);
        Self {
            joint_rad,
            joints: n,
            gripper_mm,
        }
    }

    /// The meaningful joint targets.
    pub fn joints_rad(&self) -> &[f32] {
        &self.joint_rad[..self.joints]
    }
}

/// What the filter did to one action (each flag is counted by the control loop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Verdict {
    /// The action had a NaN or infinity: the last safe command was held.
    pub non_finite: bool,
    /// At least one joint target was outside its limits.
    pub limit_clamped: bool,
    /// At least one joint target moved more than `max_step_rad` and was clamped.
    pub step_clamped: bool,
}

#[derive(Debug, Clone, Copy)]
struct JointLimits {
    min_rad: f32,
    max_rad: f32,
    max_step_rad: f32,
}

/// The filter, built once from a validated configuration.
#[derive(Debug, Clone)]
pub struct SafetyFilter {
    joints: heapless::Vec<JointLimits, MAX_JOINTS>,
    gripper_min_mm: f32,
    gripper_max_mm: f32,
}

impl SafetyFilter {
    /// The filter for `cfg` (which must have passed `DeviceConfig::validate`).
    pub fn new(cfg: &DeviceConfig) -> Self {
        let joints = cfg
            .arm
            .joints
            .iter()
            .map(|j| JointLimits {
                min_rad: j.min_position_rad,
                max_rad: j.max_position_rad,
                max_step_rad: j.max_step_rad,
            })
            .collect();
        Self {
            joints,
            gripper_min_mm: cfg.arm.gripper.min_opening_mm,
            gripper_max_mm: cfg.arm.gripper.max_opening_mm,
        }
    }

    /// Number of joints the filter expects (the action has one more value, the gripper).
    pub fn joints(&self) -> usize {
        self.joints.len()
    }

    /// A command for `action` (joint targets in rad, then the gripper logit, `> 0` = close) that is
    /// safe to send after `last` (the last command sent).
    pub fn filter(&self, action: &[f32], last: &Command) -> (Command, Verdict) {
        let n = self.joints.len();
        let mut verdict = Verdict::default();
        if action.len() != n + 1 || action.iter().any(|v| !v.is_finite()) {
            // A wrong-length action cannot come from a checked bundle; treat it like a corrupt one.
            verdict.non_finite = true;
            return (*last, verdict);
        }
        let mut cmd = *last;
        cmd.joints = n;
        for (i, lim) in self.joints.iter().enumerate() {
            let mut target = action[i];
            if target < lim.min_rad || target > lim.max_rad {
                target = target.clamp(lim.min_rad, lim.max_rad);
                verdict.limit_clamped = true;
            }
            let prev = last.joint_rad[i];
            let (lo, hi) = (prev - lim.max_step_rad, prev + lim.max_step_rad);
            if target < lo || target > hi {
                target = target.clamp(lo, hi);
                verdict.step_clamped = true;
            }
            // The step clamp may leave the range if `last` itself was outside it (e.g. a measured
            // start position beyond a tightened limit); limits win.
            cmd.joint_rad[i] = target.clamp(lim.min_rad, lim.max_rad);
        }
        let close = gripper_closes(action[n]);
        let mm = if close {
            self.gripper_min_mm
        } else {
            self.gripper_max_mm
        };
        cmd.gripper_mm = mm.clamp(self.gripper_min_mm, self.gripper_max_mm);
        (cmd, verdict)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use dynamind_firmware_config::load::from_toml_str;

    fn cfg() -> DeviceConfig {
        let text = include_str!("../../firmware-config/examples/arm.toml");
        from_toml_str(text, std::path::Path::new("arm.toml")).unwrap()
    }

    #[test]
    fn in_range_small_steps_pass_through() {
        let f = SafetyFilter::new(&cfg());
        let last = Command::hold_at(&[0.0, 0.0, 0.0], 80.0);
        let (cmd, v) = f.filter(&[0.05, -0.05, 0.1, 1.0], &last);
        assert_eq!(v, Verdict::default());
        assert_eq!(cmd.joints_rad(), &[0.05, -0.05, 0.1]);
        assert_eq!(cmd.gripper_mm, 0.0, "logit > 0 closes fully");
    }

    #[test]
    fn step_is_limited_to_max_step_rad_per_joint() {
        let f = SafetyFilter::new(&cfg());
        let last = Command::hold_at(&[0.0, 1.0, -1.0], 80.0);
        let (cmd, v) = f.filter(&[1.0, 0.0, -1.05, -3.0], &last);
        assert!(v.step_clamped && !v.limit_clamped);
        assert_eq!(cmd.joints_rad(), &[0.08, 0.9, -1.05]);
        assert_eq!(cmd.gripper_mm, 80.0, "logit <= 0 opens fully");
    }

    #[test]
    fn joint_limits_win_over_the_step() {
        let f = SafetyFilter::new(&cfg());
        let last = Command::hold_at(&[2.58, 0.0, 0.0], 80.0);
        let (cmd, v) = f.filter(&[9.0, 0.0, 0.0, 0.0], &last);
        assert!(v.limit_clamped);
        assert_eq!(cmd.joint_rad[0], 2.6);
    }

    #[test]
    fn nan_or_inf_holds_the_last_command() {
        let f = SafetyFilter::new(&cfg());
        let last = Command::hold_at(&[0.1, 0.2, 0.3], 40.0);
        for bad in [
            [f32::NAN, 0.0, 0.0, 0.0],
            [0.0, 0.0, f32::INFINITY, 0.0],
            [0.0, 0.0, 0.0, f32::NEG_INFINITY],
        ] {
            let (cmd, v) = f.filter(&bad, &last);
            assert!(v.non_finite);
            assert_eq!(cmd, last);
        }
        let (cmd, v) = f.filter(&[0.0, 0.0], &last);
        assert!(v.non_finite, "a short action is not trusted");
        assert_eq!(cmd, last);
    }
}
