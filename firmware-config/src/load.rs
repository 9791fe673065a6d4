//! Loading a [`DeviceConfig`] from a TOML file (`std`).
//!
//! Every error names the file, the line and column, the field (`arm.joints[1].max_step_rad`) and
//! what is allowed. Syntax errors, unknown keys, missing keys and wrong types come from the TOML
//! parser with its position; rule violations come from [`DeviceConfig::validate`] and are located
//! by looking the field up in the parsed document.

use crate::config::{DeviceConfig, FieldPath, ValidationError};
use std::fmt;
use std::path::{Path, PathBuf};

/// A configuration file that could not be used.
#[derive(Debug, Clone, PartialEq)]
pub struct LoadError {
    /// The file.
    pub file: PathBuf,
    /// 1-based line, when known.
    pub line: Option<usize>,
    /// 1-based column, when known.
    pub column: Option<usize>,
    /// The field, when known (e.g. `control.rate_hz`).
    pub field: Option<String>,
    /// What is wrong and what is allowed.
    pub message: String,
    /// The rule that was broken, for rule violations (boxed: it is large and errors are rare).
    pub validation: Option<Box<ValidationError>>,
}

impl fmt::Display for LoadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.file.display())?;
        if let Some(line) = self.line {
            write!(f, ":{line}")?;
            if let Some(col) = self.column {
                write!(f, ":{col}")?;
            }
        }
        write!(f, ": ")?;
        if let Some(field) = &self.field
            && !self.message.starts_with(field.as_str())
        {
            write!(f, "{field}: ")?;
        }
        write!(f, "{}", self.message)
    }
}

impl std::error::Error for LoadError {}

/// Read, parse and validate a TOML configuration file.
pub fn load(path: &Path) -> Result<DeviceConfig, LoadError> {
    let text = std::fs::read_to_string(path).map_err(|e| LoadError {
        file: path.to_path_buf(),
        line: None,
        column: None,
        field: None,
        message: format!("cannot read the config file: {e}"),
        validation: None,
    })?;
    from_toml_str(&text, path)
}

/// Parse and validate configuration text; `file` is used in error messages only.
pub fn from_toml_str(text: &str, file: &Path) -> Result<DeviceConfig, LoadError> {
    let cfg: DeviceConfig = toml::from_str(text).map_err(|e| {
        let (line, column) = e
            .span()
            .map(|s| line_col(text, s.start))
            .map_or((None, None), |(l, c)| (Some(l), Some(c)));
        LoadError {
            file: file.to_path_buf(),
            line,
            column,
            field: None,
            message: e.message().trim_end().to_string(),
            validation: None,
        }
    })?;
    cfg.validate().map_err(|v| {
        let (line, column) = locate(text, &v.path)
            .map(|off| line_col(text, off))
            .map_or((None, None), |(l, c)| (Some(l), Some(c)));
        LoadError {
            file: file.to_path_buf(),
            line,
            column,
            field: Some(v.path.to_string()),
            message: v.to_string(),
            validation: Some(Box::new(v)),
        }
    })?;
    Ok(cfg)
}

fn line_col(text: &str, offset: usize) -> (usize, usize) {
    let before = &text[..offset.min(text.len())];
    let line = before.matches('\n').count() + 1;
    let col = before.rsplit('\n').next().map_or(0, |l| l.chars().count()) + 1;
    (line, col)
}

/// Byte offset of the value of `path` in the document, or of its table if the key is absent.
fn locate(text: &str, path: &FieldPath) -> Option<usize> {
    use toml::de::{DeTable, DeValue};
    fn entry<'a, 'i>(table: &'a DeTable<'i>, key: &str) -> Option<&'a toml::Spanned<DeValue<'i>>> {
        table
            .iter()
            .find(|(k, _)| k.get_ref() == key)
            .map(|(_, v)| v)
    }
    let doc = DeTable::parse(text).ok()?;
    let mut table: &DeTable<'_> = doc.get_ref();
    let mut span = doc.span();
    let mut parts = path.section.split('.').peekable();
    while let Some(part) = parts.next() {
        let mut v = entry(table, part)?;
        if parts.peek().is_none()
            && let Some(i) = path.index
        {
            // `[[arm.joints]]` is an array of tables: step into the i-th one.
            v = v.get_ref().as_array()?.get(i)?;
        }
        span = v.span();
        table = v.get_ref().as_table()?;
    }
    Some(entry(table, path.field).map_or(span, |v| v.span()).start)
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = include_str!("../examples/arm.toml");

    fn err(text: &str) -> LoadError {
        from_toml_str(text, Path::new("arm.toml")).unwrap_err()
    }

    /// Replace the first occurrence of `from` (which must exist) in the good config.
    fn with(from: &str, to: &str) -> String {
        assert!(GOOD.contains(from), "fixture lacks {from:?}");
        GOOD.replacen(from, to, 1)
    }

    /// The last line containing `needle` (the second of two equal lines is the offending one).
    fn last_line_of(needle: &str, text: &str) -> usize {
        text.lines()
            .collect::<Vec<_>>()
            .iter()
            .rposition(|l| l.contains(needle))
            .unwrap()
            + 1
    }

    #[test]
    fn the_example_config_loads() {
        let cfg = from_toml_str(GOOD, Path::new("arm.toml")).unwrap();
        assert_eq!(cfg.arm.joints.len(), 3);
        assert_eq!(cfg.can.interface.as_str(), "vcan0");
    }

    /// Each case: a broken config, the field or text the error must name, and its line.
    #[test]
    fn bad_configs_each_get_their_own_error() {
        let cases: Vec<(String, &str, &str)> = vec![
            (
                with("rate_hz = 20", "rate_hz = 20\nspeed = 3"),
                "unknown field `speed`",
                "speed = 3",
            ),
            (
                with("min_position_rad = -2.6", "min_position_rad = 2.9"),
                "arm.joints[0].max_position_rad: lower limit 2.9 must be below",
                "max_position_rad = 2.6",
            ),
            (
                with("feedback_id = 0x182", "feedback_id = 0x181"),
                "arm.joints[1].feedback_id: CAN id 0x181 is already used by arm.joints[0].feedback_id",
                "feedback_id = 0x181",
            ),
            (
                with("command_id = 0x101", "command_id = 0x901"),
                "arm.joints[0].command_id: CAN id 0x901 does not fit",
                "command_id = 0x901",
            ),
            (
                with("rate_hz = 20", "rate_hz = 0"),
                "control.rate_hz: 0 is out of range; allowed: 1 to 1000",
                "rate_hz = 0",
            ),
            (
                with("max_step_rad = 0.08", "max_step_rad = 0.5"),
                "arm.joints[0].max_step_rad: larger than the velocity limit allows",
                "max_step_rad = 0.5",
            ),
            (
                with("mode = \"classic\"", "mode = \"fd\""),
                "can.data_bitrate: required when can.mode = \"fd\"",
                "[can]",
            ),
            (
                with("mode = \"classic\"", "mode = \"flexible\""),
                "unknown variant `flexible`",
                "mode = \"flexible\"",
            ),
            (
                with("interface = \"vcan0\"", "interface = \"vcan 0\""),
                "can.interface: interface names are",
                "interface = \"vcan 0\"",
            ),
            (
                with("heartbeat_timeout_ms = 250", "heartbeat_timeout_ms = 40"),
                "control.heartbeat_timeout_ms: must be longer than control.heartbeat_period_ms (50)",
                "heartbeat_timeout_ms = 40",
            ),
            (
                with("deadline_budget_us = 40000", "deadline_budget_us = 90000"),
                "control.deadline_budget_us: must fit in one control period; allowed: 1 to 50000",
                "deadline_budget_us = 90000",
            ),
            (
                with("max_velocity_rad_s = 2.0", "max_velocity_rad_s = -1.0"),
                "arm.joints[0].max_velocity_rad_s: -1 is out of range",
                "max_velocity_rad_s = -1.0",
            ),
            (
                with("max_opening_mm = 80.0", "max_opening_mm = -5.0"),
                "arm.gripper.max_opening_mm: -5 is out of range",
                "max_opening_mm = -5.0",
            ),
            (
                with("bitrate = 1000000", "bitrate = 5"),
                "can.bitrate: 5 is out of range; allowed: 10000 to 1000000",
                "bitrate = 5",
            ),
            (
                with(
                    "instruction = \"put the red block in the bin\"",
                    "instruction = \"  \"",
                ),
                "model.instruction: must not be empty",
                "instruction = \"  \"",
            ),
            (
                with("[arm.gripper]", "[arm.grip]"),
                "unknown field `grip`",
                "[arm.grip]",
            ),
            (
                with("bitrate = 1000000", "bitrate = \"fast\""),
                "invalid type: string \"fast\", expected u32",
                "bitrate = \"fast\"",
            ),
            (
                with("rate_hz = 20", "rate_hz = 20\nrate_hz = 30"),
                "duplicate key",
                "rate_hz = 30",
            ),
            (
                with("name = \"elbow\"", "name = \"shoulder\""),
                "arm.joints[1].name: joint name is already used by arm.joints[0]",
                "name = \"shoulder\"",
            ),
        ];
        let mut messages = std::collections::HashSet::new();
        for (text, expect, at) in &cases {
            let e = err(text);
            let shown = e.to_string();
            assert!(shown.starts_with("arm.toml:"), "{shown}");
            assert!(shown.contains(expect), "expected {expect:?} in {shown:?}");
            let want = last_line_of(at, text);
            assert_eq!(e.line, Some(want), "{shown}");
            assert!(
                messages.insert(e.message.clone()),
                "message repeated: {shown}"
            );
        }
        assert!(cases.len() >= 10);
    }

    #[test]
    fn too_many_joints_is_refused_with_a_line() {
        let joint = GOOD.split("[[arm.joints]]").nth(1).unwrap();
        let mut text = GOOD.to_string();
        for _ in 0..6 {
            text.push_str("[[arm.joints]]");
            text.push_str(joint.split("[arm.gripper]").next().unwrap());
        }
        let e = err(&text);
        assert!(e.line.is_some(), "{e}");
    }

    #[test]
    fn missing_file_names_the_file() {
        let e = load(Path::new("/nonexistent/arm.toml")).unwrap_err();
        assert!(
            e.to_string()
                .starts_with("/nonexistent/arm.toml: cannot read"),
            "{e}"
        );
    }
}
