//! `dynamind-sim firmware` on a real kernel vcan bus: commands move the arm, malformed frames are
//! counted, e-stop latches, SIGTERM prints the stat line and exits 0.
//!
//! Runs for real inside the QEMU guest of `ci/vcan/run.sh` (which creates vcan0), e.g.
//! `ci/vcan/run.sh --tests "-p dynamind-sim --test vcan_firmware" --bin target/debug/dynamind-sim`.
//! Elsewhere (no `VCAN_IFACE` or no vcan0) it prints why it skipped and passes, so
//! `cargo test --workspace` stays green on a host kernel without vcan.

use dynamind_firmware_config::protocol::{
    EStopCommand, EStopRepr, HeartbeatRepr, JointCommandRepr, MAX_PAYLOAD, Message, NodeState,
    STATUS_HOLDING, Source,
};
use embedded_can::{Frame as _, Id, StandardId};
use socketcan::{CanFrame, CanSocket, Socket};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn have_vcan() -> bool {
    let ok = std::env::var_os("VCAN_IFACE").is_some()
        && std::path::Path::new("/sys/class/net/vcan0").exists();
    if !ok {
        eprintln!("skipped: needs VCAN_IFACE set and a vcan0 interface (run under ci/vcan/run.sh)");
    }
    ok
}

/// The binary under test: beside the test binary in the guest's PATH, else cargo's build.
fn sim_bin() -> String {
    if let Ok(p) = std::env::var("DYNAMIND_SIM_BIN") {
        return p;
    }
    let built = env!("CARGO_BIN_EXE_dynamind-sim");
    if std::path::Path::new(built).exists() {
        built.to_string()
    } else {
        "dynamind-sim".to_string()
    }
}

fn send(sock: &CanSocket, cfg: &dynamind_firmware_config::DeviceConfig, msg: Message) {
    let mut buf = [0u8; MAX_PAYLOAD];
    let (id, len) = msg.encode(cfg, &mut buf).unwrap();
    let id = Id::Standard(StandardId::new(id as u16).unwrap());
    sock.write_frame(&CanFrame::new(id, &buf[..len]).unwrap())
        .unwrap();
}

/// Read frames for `d`, sending a controller heartbeat every 50 ms when `beat`.
fn pump(
    sock: &CanSocket,
    cfg: &dynamind_firmware_config::DeviceConfig,
    d: Duration,
    beat: bool,
    seen: &mut Vec<Message>,
) {
    let end = Instant::now() + d;
    let mut next_beat = Instant::now();
    let mut seq = 0u8;
    while Instant::now() < end {
        if beat && Instant::now() >= next_beat {
            seq = seq.wrapping_add(1);
            send(
                sock,
                cfg,
                Message::ControllerHeartbeat(HeartbeatRepr {
                    sequence: seq,
                    state: NodeState::Running,
                }),
            );
            next_beat += Duration::from_millis(50);
        }
        if let Ok(CanFrame::Data(f)) = sock.read_frame_timeout(Duration::from_millis(5)) {
            let id = match f.id() {
                Id::Standard(s) => u32::from(s.as_raw()),
                Id::Extended(e) => e.as_raw(),
            };
            if let Ok(m) = Message::decode(cfg, id, false, f.data()) {
                seen.push(m);
            }
        }
    }
}

#[test]
fn firmware_binary_tracks_commands_counts_malformed_latches_estop_and_stops_on_sigterm() {
    if !have_vcan() {
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let cfg_path = dir.path().join("arm.toml");
    std::fs::write(
        &cfg_path,
        include_str!("../../firmware-config/examples/arm.toml"),
    )
    .unwrap();
    let cfg = dynamind_firmware_config::load::load(&cfg_path).unwrap();
    let child = Command::new(sim_bin())
        .args([
            "firmware",
            "--iface",
            "vcan0",
            "--config",
            cfg_path.to_str().unwrap(),
        ])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start dynamind-sim firmware");
    let sock = CanSocket::open("vcan0").unwrap();
    let mut seen = Vec::new();
    pump(&sock, &cfg, Duration::from_millis(300), true, &mut seen);
    let j0 = &cfg.arm.joints[0];
    let cmd = JointCommandRepr {
        position_lsb: j0.rad_to_lsb(0.5),
        max_velocity_mrad_s: 0,
        sequence: 7,
        enable: true,
    };
    send(
        &sock,
        &cfg,
        Message::JointCommand {
            joint: 0,
            repr: cmd,
        },
    );
    sock.write_frame(
        &CanFrame::new(
            Id::Standard(StandardId::new(j0.command_id as u16).unwrap()),
            &[1, 2, 3],
        )
        .unwrap(),
    )
    .unwrap();
    seen.clear();
    pump(&sock, &cfg, Duration::from_millis(800), true, &mut seen);
    let last = seen
        .iter()
        .rev()
        .find_map(|m| match m {
            Message::JointFeedback { joint: 0, repr } => Some(*repr),
            _ => None,
        })
        .expect("joint 0 feedback on the bus");
    assert!(
        (j0.lsb_to_rad(last.position_lsb) - 0.5).abs() < 1e-3,
        "{last:?}"
    );
    assert_eq!(last.sequence, 7);
    send(
        &sock,
        &cfg,
        Message::EStop(EStopRepr {
            command: EStopCommand::Stop,
            source: Source::Operator,
        }),
    );
    seen.clear();
    pump(&sock, &cfg, Duration::from_millis(300), true, &mut seen);
    assert!(
        seen.iter()
            .any(|m| matches!(m, Message::ArmHeartbeat(h) if h.state == NodeState::EStopped))
    );
    assert!(seen.iter().any(
        |m| matches!(m, Message::JointFeedback { repr, .. } if repr.status & STATUS_HOLDING != 0)
    ));
    let pid = child.id().to_string();
    assert!(
        Command::new("kill")
            .args(["-TERM", &pid])
            .status()
            .unwrap()
            .success()
    );
    let out = child.wait_with_output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "exit {:?}: {text} {}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        text.contains("malformed 1") && text.contains("e-stops 1") && text.contains("1 accepted"),
        "{text}"
    );
}
