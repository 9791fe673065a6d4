//! The protocol for one configuration as a DBC file, so captures (`candump -L`) can be decoded
//! with standard tools (cantools, SavvyCAN, Vector tools).

use crate::config::DeviceConfig;
use std::fmt::Write as _;

struct Sig {
    name: String,
    start: u32,
    size: u32,
    signed: bool,
    factor: f64,
    min: f64,
    max: f64,
    unit: &'static str,
    values: &'static [(u32, &'static str)],
}

struct Msg {
    id: u32,
    name: String,
    len: u32,
    sender: &'static str,
    comment: &'static str,
    signals: Vec<Sig>,
}

fn sig(name: String, start: u32, size: u32, signed: bool, factor: f64, unit: &'static str) -> Sig {
    let (min, max) = if signed {
        (
            -(2f64.powi(size as i32 - 1)) * factor,
            (2f64.powi(size as i32 - 1) - 1.0) * factor,
        )
    } else {
        (0.0, (2f64.powi(size as i32) - 1.0) * factor)
    };
    Sig {
        name,
        start,
        size,
        signed,
        factor,
        min,
        max,
        unit,
        values: &[],
    }
}

const STATES: &[(u32, &str)] = &[
    (0, "Boot"),
    (1, "Ready"),
    (2, "Running"),
    (3, "Holding"),
    (4, "EStopped"),
    (5, "Fault"),
];
const SOURCES: &[(u32, &str)] = &[(1, "Controller"), (2, "Arm"), (3, "Operator")];
const ESTOP: &[(u32, &str)] = &[(1, "Stop"), (2, "Reset")];
const SEVERITY: &[(u32, &str)] = &[(0, "Info"), (1, "Warning"), (2, "Fault")];
const CODES: &[(u32, &str)] = &[
    (1, "HeartbeatLost"),
    (2, "FeedbackTimeout"),
    (3, "DeadlineMissed"),
    (4, "CommandClamped"),
    (5, "MalformedFrame"),
    (6, "EStopLatched"),
    (7, "BusOff"),
    (8, "TxOverflow"),
    (9, "NonFiniteAction"),
    (10, "Shutdown"),
    (11, "InterfaceDown"),
];

fn with_values(mut s: Sig, values: &'static [(u32, &'static str)]) -> Sig {
    s.values = values;
    s
}

fn flag(name: String, bit: u32) -> Sig {
    sig(name, bit, 1, false, 1.0, "")
}

fn messages(cfg: &DeviceConfig) -> Vec<Msg> {
    let mut out = Vec::new();
    for j in &cfg.arm.joints {
        let n = j.name.as_str();
        let scale = f64::from(j.position_scale_urad) * 1e-6;
        let mut position = sig(format!("{n}_target"), 0, 32, true, scale, "rad");
        position.min = f64::from(j.min_position_rad);
        position.max = f64::from(j.max_position_rad);
        out.push(Msg {
            id: j.command_id,
            name: format!("JointCommand_{n}"),
            len: 8,
            sender: "Controller",
            comment: "Joint position command",
            signals: vec![
                position,
                sig(format!("{n}_max_velocity"), 32, 16, false, 0.001, "rad/s"),
                sig(format!("{n}_command_sequence"), 48, 8, false, 1.0, ""),
                flag(format!("{n}_enable"), 56),
            ],
        });
        let mut measured = sig(format!("{n}_position"), 0, 32, true, scale, "rad");
        measured.min = f64::from(j.min_position_rad);
        measured.max = f64::from(j.max_position_rad);
        out.push(Msg {
            id: j.feedback_id,
            name: format!("JointFeedback_{n}"),
            len: 8,
            sender: "Arm",
            comment: "Joint state feedback",
            signals: vec![
                measured,
                sig(format!("{n}_velocity"), 32, 16, true, 0.001, "rad/s"),
                sig(format!("{n}_feedback_sequence"), 48, 8, false, 1.0, ""),
                flag(format!("{n}_enabled"), 56),
                flag(format!("{n}_limited"), 57),
                flag(format!("{n}_holding"), 58),
                flag(format!("{n}_fault"), 59),
            ],
        });
    }
    let g = &cfg.arm.gripper;
    out.push(Msg {
        id: g.command_id,
        name: "GripperCommand".into(),
        len: 8,
        sender: "Controller",
        comment: "Gripper opening command",
        signals: vec![
            sig("gripper_target_opening".into(), 0, 32, false, 0.001, "mm"),
            sig("gripper_max_effort".into(), 32, 16, false, 0.01, "N"),
            sig("gripper_command_sequence".into(), 48, 8, false, 1.0, ""),
            flag("gripper_enable".into(), 56),
        ],
    });
    out.push(Msg {
        id: g.feedback_id,
        name: "GripperFeedback".into(),
        len: 8,
        sender: "Arm",
        comment: "Gripper feedback",
        signals: vec![
            sig("gripper_opening".into(), 0, 32, false, 0.001, "mm"),
            sig("gripper_effort".into(), 32, 16, false, 0.01, "N"),
            sig("gripper_feedback_sequence".into(), 48, 8, false, 1.0, ""),
            flag("gripper_enabled".into(), 56),
            flag("gripper_grasping".into(), 57),
            flag("gripper_holding".into(), 58),
            flag("gripper_fault".into(), 59),
        ],
    });
    for (id, name, sender) in [
        (
            cfg.can.controller_heartbeat_id,
            "ControllerHeartbeat",
            "Controller",
        ),
        (cfg.can.arm_heartbeat_id, "ArmHeartbeat", "Arm"),
    ] {
        let p = name.to_ascii_lowercase();
        out.push(Msg {
            id,
            name: name.into(),
            len: 2,
            sender,
            comment: "Heartbeat with a wrapping sequence counter",
            signals: vec![
                sig(format!("{p}_sequence"), 0, 8, false, 1.0, ""),
                with_values(sig(format!("{p}_state"), 8, 8, false, 1.0, ""), STATES),
            ],
        });
    }
    out.push(Msg {
        id: cfg.can.estop_id,
        name: "EStop".into(),
        len: 2,
        sender: "Controller",
        comment: "E-stop, both directions; latches until Reset",
        signals: vec![
            with_values(sig("estop_command".into(), 0, 8, false, 1.0, ""), ESTOP),
            with_values(sig("estop_source".into(), 8, 8, false, 1.0, ""), SOURCES),
        ],
    });
    out.push(Msg {
        id: cfg.can.fault_id,
        name: "Fault".into(),
        len: 8,
        sender: "Controller",
        comment: "Fault or status report, both directions",
        signals: vec![
            with_values(sig("fault_source".into(), 0, 8, false, 1.0, ""), SOURCES),
            with_values(sig("fault_severity".into(), 8, 8, false, 1.0, ""), SEVERITY),
            with_values(sig("fault_code".into(), 16, 16, false, 1.0, ""), CODES),
            sig("fault_detail".into(), 32, 32, false, 1.0, ""),
        ],
    });
    out
}

/// The DBC text for `cfg` (identifiers, payload layouts, scales and units of every frame).
pub fn to_dbc(cfg: &DeviceConfig) -> String {
    let ext = if cfg.extended_ids() { 0x8000_0000 } else { 0 };
    let msgs = messages(cfg);
    let mut s = String::new();
    let _ = writeln!(s, "VERSION \"dynamind-edge protocol 1\"\n");
    let _ = writeln!(s, "NS_ :\n\tCM_\n\tVAL_\n");
    let _ = writeln!(s, "BS_:\n");
    let _ = writeln!(s, "BU_: Controller Arm\n");
    for m in &msgs {
        let receiver = if m.sender == "Controller" {
            "Arm"
        } else {
            "Controller"
        };
        let _ = writeln!(s, "BO_ {} {}: {} {}", m.id | ext, m.name, m.len, m.sender);
        for g in &m.signals {
            let _ = writeln!(
                s,
                " SG_ {} : {}|{}@1{} ({},0) [{}|{}] \"{}\" {}",
                g.name,
                g.start,
                g.size,
                if g.signed { '-' } else { '+' },
                g.factor,
                g.min,
                g.max,
                g.unit,
                receiver
            );
        }
        s.push('\n');
    }
    for m in &msgs {
        let _ = writeln!(s, "CM_ BO_ {} \"{}\";", m.id | ext, m.comment);
    }
    for m in &msgs {
        for g in m.signals.iter().filter(|g| !g.values.is_empty()) {
            let _ = write!(s, "VAL_ {} {}", m.id | ext, g.name);
            for (v, n) in g.values {
                let _ = write!(s, " {v} \"{n}\"");
            }
            let _ = writeln!(s, " ;");
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::tests::example;
    use crate::protocol::*;

    /// Decode one signal from a payload the way a DBC tool does (little-endian, `@1`).
    fn decode_signal(sig: &can_dbc::Signal, data: &[u8]) -> f64 {
        let mut raw: u64 = 0;
        for (i, b) in data.iter().enumerate() {
            raw |= u64::from(*b) << (8 * i);
        }
        let size = sig.size as u32;
        let mut v = (raw >> sig.start_bit) & ((1u64 << size) - 1);
        let signed = matches!(sig.value_type, can_dbc::ValueType::Signed);
        if signed && v & (1 << (size - 1)) != 0 {
            v |= !((1u64 << size) - 1);
        }
        let raw = if signed { v as i64 as f64 } else { v as f64 };
        raw * sig.factor + sig.offset
    }

    fn parse(cfg: &DeviceConfig) -> can_dbc::Dbc {
        let text = to_dbc(cfg);
        can_dbc::Dbc::try_from(text.as_str()).unwrap_or_else(|e| panic!("{e:?}\n{text}"))
    }

    fn find(dbc: &can_dbc::Dbc, id: u32) -> &can_dbc::Message {
        dbc.messages
            .iter()
            .find(|m| match m.id {
                can_dbc::MessageId::Standard(s) => u32::from(s) == id,
                can_dbc::MessageId::Extended(e) => e == id,
            })
            .unwrap_or_else(|| panic!("no message {id:#x}"))
    }

    fn value(m: &can_dbc::Message, name: &str, data: &[u8]) -> f64 {
        let s = m
            .signals
            .iter()
            .find(|s| s.name == name)
            .unwrap_or_else(|| panic!("no signal {name}"));
        decode_signal(s, data)
    }

    fn emit(cfg: &DeviceConfig, msg: Message) -> Vec<u8> {
        let mut buf = [0u8; MAX_PAYLOAD];
        let (_, len) = msg.encode(cfg, &mut buf).unwrap();
        buf[..len].to_vec()
    }

    #[test]
    fn every_configured_frame_is_a_message_with_its_length() {
        let cfg = example();
        let dbc = parse(&cfg);
        assert_eq!(dbc.messages.len(), cfg.frame_ids().count());
        for (id, path) in cfg.frame_ids() {
            let m = find(&dbc, id);
            let want = if path.field.contains("heartbeat") || path.field == "estop_id" {
                2
            } else {
                8
            };
            assert_eq!(m.size, want, "{path}");
            // signals stay inside the payload
            for s in &m.signals {
                assert!(s.start_bit + s.size <= 8 * m.size, "{}", s.name);
            }
        }
    }

    #[test]
    fn signals_decode_emitted_frames_to_physical_values() {
        let cfg = example();
        let dbc = parse(&cfg);
        let j = &cfg.arm.joints[1];
        let cmd = emit(
            &cfg,
            Message::JointCommand {
                joint: 1,
                repr: JointCommandRepr {
                    position_lsb: j.rad_to_lsb(-1.2345),
                    max_velocity_mrad_s: 1500,
                    sequence: 9,
                    enable: true,
                },
            },
        );
        let m = find(&dbc, j.command_id);
        assert!((value(m, "elbow_target", &cmd) + 1.2345).abs() < 1e-5);
        assert!((value(m, "elbow_max_velocity", &cmd) - 1.5).abs() < 1e-9);
        assert_eq!(value(m, "elbow_command_sequence", &cmd), 9.0);
        assert_eq!(value(m, "elbow_enable", &cmd), 1.0);

        let fb = emit(
            &cfg,
            Message::JointFeedback {
                joint: 1,
                repr: JointFeedbackRepr {
                    position_lsb: -200,
                    velocity_mrad_s: -250,
                    sequence: 3,
                    status: STATUS_ENABLED | STATUS_LIMITED,
                },
            },
        );
        let m = find(&dbc, j.feedback_id);
        assert!((value(m, "elbow_position", &fb) + 0.002).abs() < 1e-9);
        assert!((value(m, "elbow_velocity", &fb) + 0.25).abs() < 1e-9);
        assert_eq!(value(m, "elbow_limited", &fb), 1.0);
        assert_eq!(value(m, "elbow_holding", &fb), 0.0);

        let g = emit(
            &cfg,
            Message::GripperCommand(GripperCommandRepr {
                opening_um: 12_500,
                effort_cn: 2000,
                sequence: 1,
                enable: true,
            }),
        );
        let m = find(&dbc, cfg.arm.gripper.command_id);
        assert!((value(m, "gripper_target_opening", &g) - 12.5).abs() < 1e-9);
        assert!((value(m, "gripper_max_effort", &g) - 20.0).abs() < 1e-9);

        let gf = emit(
            &cfg,
            Message::GripperFeedback(GripperFeedbackRepr {
                opening_um: 3000,
                effort_cn: 150,
                sequence: 2,
                status: STATUS_GRASPING,
            }),
        );
        let m = find(&dbc, cfg.arm.gripper.feedback_id);
        assert!((value(m, "gripper_opening", &gf) - 3.0).abs() < 1e-9);
        assert_eq!(value(m, "gripper_grasping", &gf), 1.0);

        let hb = emit(
            &cfg,
            Message::ArmHeartbeat(HeartbeatRepr {
                sequence: 200,
                state: NodeState::Holding,
            }),
        );
        let m = find(&dbc, cfg.can.arm_heartbeat_id);
        assert_eq!(value(m, "armheartbeat_sequence", &hb), 200.0);
        assert_eq!(
            value(m, "armheartbeat_state", &hb),
            NodeState::Holding as u8 as f64
        );

        let es = emit(
            &cfg,
            Message::EStop(EStopRepr {
                command: EStopCommand::Reset,
                source: Source::Operator,
            }),
        );
        let m = find(&dbc, cfg.can.estop_id);
        assert_eq!(value(m, "estop_command", &es), 2.0);
        assert_eq!(value(m, "estop_source", &es), 3.0);

        let f = emit(
            &cfg,
            Message::Fault(FaultRepr {
                source: Source::Controller,
                severity: Severity::Fault,
                code: FaultCode::TxOverflow,
                detail: 0x101,
            }),
        );
        let m = find(&dbc, cfg.can.fault_id);
        assert_eq!(value(m, "fault_code", &f), 8.0);
        assert_eq!(value(m, "fault_detail", &f), 257.0);
        assert_eq!(value(m, "fault_severity", &f), 2.0);
    }

    #[test]
    fn value_tables_cover_every_enumerated_value() {
        let cfg = example();
        let dbc = parse(&cfg);
        let text = to_dbc(&cfg);
        for (code, name) in CODES {
            assert!(text.contains(&format!("{code} \"{name}\"")));
        }
        assert!(!dbc.value_descriptions.is_empty());
    }

    #[test]
    fn extended_ids_are_marked_extended() {
        let mut cfg = example();
        cfg.can.id_format = crate::config::IdFormat::Extended;
        cfg.arm.joints[0].command_id = 0x1ABC_DE01;
        cfg.validate().unwrap();
        let dbc = parse(&cfg);
        let m = find(&dbc, 0x1ABC_DE01);
        assert!(matches!(m.id, can_dbc::MessageId::Extended(_)));
    }
}
