//! The SocketCAN backend against a real kernel CAN stack, with can-utils' candump as the
//! independent witness of what went over the bus.
//!
//! Runs for real inside the QEMU guest of `ci/vcan/run.sh` (which creates vcan0 with FD MTU and
//! vcan1 with classic MTU, and provides candump, ip and tc). On a machine without vcan0 every test
//! prints why it skipped and passes, so `cargo test --workspace` stays green on a host kernel
//! without CAN. Run it for real with:
//!
//! ```text
//! ci/vcan/run.sh --arch x86_64 --tests "-p dynamind-runtime --test vcan_socketcan"
//! ```

use std::io::Read;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::thread::sleep;
use std::time::{Duration, Instant};

use dynamind_firmware_config::config::{CanMode, DeviceConfig};
use dynamind_runtime::can::socketcan::{OpenError, SocketCanBus, SocketCanOptions};
use dynamind_runtime::can::{Bus, BusErrorKind, Frame, StandardId};
use socketcan::{
    CanDataFrame, CanErrorFrame, CanFdFrame, CanFdSocket, CanFrame, CanSocket, EmbeddedFrame,
    Socket,
};

const PEER_TIMEOUT: Duration = Duration::from_secs(2);

/// True if `iface` exists; otherwise say why the test is skipped.
fn have(iface: &str) -> bool {
    if Path::new("/sys/class/net").join(iface).exists() {
        return true;
    }
    eprintln!("SKIP: no {iface} on this kernel (run ci/vcan/run.sh for the real-bus tests)");
    false
}

/// True inside the harness guest (root, ip and tc available), where tests may create interfaces.
fn in_harness() -> bool {
    let ok = std::env::var_os("VCAN_IFACE").is_some() && have("vcan0");
    if !ok {
        eprintln!("SKIP: needs the ci/vcan/run.sh guest (creates interfaces and qdiscs as root)");
    }
    ok
}

fn sh(cmd: &str, args: &[&str]) {
    let st = Command::new(cmd)
        .args(args)
        .status()
        .unwrap_or_else(|e| panic!("{cmd}: {e}"));
    assert!(st.success(), "{cmd} {args:?} failed: {st}");
}

fn tc() -> String {
    std::env::var("TC").unwrap_or_else(|_| "tc".into())
}

/// A fresh vcan interface for a test that changes link state or qdiscs (vcan0 stays untouched).
fn fresh_vcan(name: &str) {
    let _ = Command::new("ip")
        .args(["link", "del", name])
        .stderr(Stdio::null())
        .status();
    sh("ip", &["link", "add", "dev", name, "type", "vcan"]);
    sh("ip", &["link", "set", name, "up"]);
}

/// candump -L with a large receive buffer (its default one drops frames under emulation).
struct Candump {
    child: Child,
}

impl Candump {
    fn start(iface: &str) -> Self {
        let before = listeners(iface);
        let child = Command::new("candump")
            .args(["-L", "-r", "4194304", iface])
            .stdout(Stdio::piped())
            .spawn()
            .expect("candump (can-utils) must be on PATH in the vcan guest");
        // Frames sent before candump has bound its socket would be missing from the capture.
        let t0 = Instant::now();
        while listeners(iface) <= before {
            assert!(
                t0.elapsed() < Duration::from_secs(10),
                "candump never bound to {iface}"
            );
            sleep(Duration::from_millis(10));
        }
        Self { child }
    }

    /// Stop candump and return its capture as `ID#DATA` strings (timestamps and interface cut off).
    fn stop(mut self) -> Vec<String> {
        // A little time for the last frames to reach candump's socket before it exits.
        sleep(Duration::from_millis(200));
        sh("kill", &["-INT", &self.child.id().to_string()]);
        let mut out = String::new();
        self.child
            .stdout
            .take()
            .unwrap()
            .read_to_string(&mut out)
            .unwrap();
        let _ = self.child.wait();
        out.lines()
            .map(|l| l.rsplit(' ').next().unwrap_or("").to_string())
            .collect()
    }
}

/// Receive sockets bound to `iface` (lines of /proc/net/can/rcvlist_all naming it).
fn listeners(iface: &str) -> usize {
    std::fs::read_to_string("/proc/net/can/rcvlist_all")
        .unwrap_or_default()
        .lines()
        .filter(|l| l.split_whitespace().next() == Some(iface))
        .count()
}

fn config(iface: &str) -> DeviceConfig {
    let text = include_str!("../../firmware-config/examples/arm.toml");
    let mut cfg =
        dynamind_firmware_config::load::from_toml_str(text, Path::new("arm.toml")).unwrap();
    cfg.can.interface = iface.try_into().unwrap();
    cfg
}

fn controller(iface: &str) -> SocketCanBus {
    SocketCanBus::open_for_controller(&config(iface)).expect("open SocketCAN bus")
}

fn peer(iface: &str) -> CanSocket {
    CanSocket::open(iface).expect("open peer socket")
}

fn std_id(id: u16) -> StandardId {
    StandardId::new(id).unwrap()
}

fn frame(id: u16, data: &[u8]) -> Frame {
    Frame::classic(std_id(id), data).unwrap()
}

/// The next data frame from the peer, as our Frame; fails the test after PEER_TIMEOUT.
fn peer_recv(p: &CanSocket) -> Frame {
    let mut got = p.read_frame_timeout(PEER_TIMEOUT);
    // A link that went down leaves ENETDOWN pending on every socket bound to it, reported once.
    if matches!(&got, Err(e) if e.kind() == std::io::ErrorKind::NetworkDown) {
        got = p.read_frame_timeout(PEER_TIMEOUT);
    }
    match got.expect("peer got no frame") {
        CanFrame::Data(d) => Frame::classic(d.id(), d.data()).unwrap(),
        other => panic!("peer got a non-data frame {other:?}"),
    }
}

/// Poll our bus until a frame arrives (recv never blocks).
fn bus_recv(bus: &mut SocketCanBus) -> Frame {
    let t0 = Instant::now();
    loop {
        if let Some(f) = bus.recv().expect("recv") {
            return f;
        }
        assert!(t0.elapsed() < PEER_TIMEOUT, "bus received nothing");
        sleep(Duration::from_millis(1));
    }
}

#[test]
fn classic_frames_both_ways_match_candump_and_filters_drop_foreign_ids() {
    if !have("vcan0") {
        return;
    }
    let cfg = config("vcan0");
    let mut bus = controller("vcan0");
    let p = peer("vcan0");
    let dump = Candump::start("vcan0");

    // 200 command-like frames from the runtime side, each with a distinct payload.
    let ids = [0x101u16, 0x102, 0x103, 0x120, 0x700];
    let mut sent = Vec::new();
    for i in 0..200u32 {
        let id = ids[i as usize % ids.len()];
        let f = frame(id, &i.to_le_bytes());
        bus.send(&f).expect("send");
        sent.push(f);
        assert_eq!(peer_recv(&p), f, "peer saw frame {i} differently");
    }
    // The peer sends what the arm would, plus ids the controller does not consume.
    let fb = cfg.arm.joints[0].feedback_id as u16;
    let wanted = [
        frame(fb, &[1, 2, 3, 4, 5, 6, 7, 8]),
        frame(0x1A0, &[9]),
        frame(0x701, &[0, 1]),
    ];
    let foreign = [
        frame(0x101, &[0xEE]),
        frame(0x555, &[0xEE]),
        frame(0x700, &[0xEE]),
    ];
    for (w, f) in wanted.iter().zip(&foreign) {
        p.write_frame(&CanDataFrame::new(f.id(), f.data()).unwrap())
            .unwrap();
        p.write_frame(&CanDataFrame::new(w.id(), w.data()).unwrap())
            .unwrap();
    }
    for w in &wanted {
        assert_eq!(
            bus_recv(&mut bus),
            *w,
            "the kernel filter let a foreign id through, or lost one"
        );
    }
    sleep(Duration::from_millis(50));
    assert_eq!(
        bus.recv().unwrap(),
        None,
        "a foreign id passed the kernel filters"
    );

    let capture = dump.stop();
    let expected: Vec<String> = sent
        .iter()
        .map(|f| f.to_string())
        .chain(
            foreign
                .iter()
                .zip(&wanted)
                .flat_map(|(f, w)| [f.to_string(), w.to_string()]),
        )
        .collect();
    assert_eq!(
        capture, expected,
        "candump's capture differs from what went over the bus"
    );
    let s = bus.stats();
    assert_eq!(
        (s.tx_frames, s.rx_frames, s.tx_dropped, s.error_frames),
        (200, 3, 0, 0)
    );
}

#[test]
fn fd_mode_carries_64_byte_frames_with_bit_rate_switch() {
    if !have("vcan0") {
        return;
    }
    let mut opts = SocketCanOptions::for_controller(&config("vcan0"));
    opts.mode = CanMode::Fd;
    let mut bus = SocketCanBus::open(opts).expect("open FD bus on vcan0 (MTU 72)");
    let p = CanFdSocket::open("vcan0").unwrap();
    let dump = Candump::start("vcan0");

    let payload: Vec<u8> = (0..64).collect();
    let f = Frame::fd(std_id(0x101), &payload).unwrap();
    bus.send(&f).unwrap();
    let got = p.read_frame_timeout(PEER_TIMEOUT).unwrap();
    let fd: CanFdFrame = got.try_into().expect("peer must see an FD frame");
    assert_eq!(fd.data(), &payload[..]);
    assert!(fd.is_brs(), "FD frames go out with bit-rate switch");
    // Classic frames still work on an FD bus.
    bus.send(&frame(0x700, &[1])).unwrap();
    // And FD frames come in.
    let back = CanFdFrame::new(std_id(0x181), &[0xA5; 12]).unwrap();
    p.write_frame(&back).unwrap();
    let r = bus_recv(&mut bus);
    assert!(
        r.is_fd() && r.data() == [0xA5; 12] && r.raw_id() == 0x181,
        "{r}"
    );

    let capture = dump.stop();
    let hex: String = payload.iter().map(|b| format!("{b:02X}")).collect();
    // candump writes the FD flags nibble after "##": bit 0 = BRS (6.1 kernels also set FDF, 4).
    let (head, data) = capture[0].split_at(6);
    assert!(head.starts_with("101##"), "{}", capture[0]);
    let flags = u8::from_str_radix(&head[5..], 16).unwrap();
    assert!(flags & 1 == 1, "no BRS in candump's flags {flags:X}");
    assert_eq!(data, hex);
    assert_eq!(capture[1], "700#01");
    assert_eq!(capture.len(), 3, "{capture:?}");
}

#[test]
fn fd_config_on_a_classic_interface_is_refused_at_open() {
    if !have("vcan1") {
        return;
    }
    let mut opts = SocketCanOptions::for_controller(&config("vcan1"));
    opts.mode = CanMode::Fd;
    match SocketCanBus::open(opts) {
        Err(e @ OpenError::NotFd { .. }) => {
            let m = e.to_string();
            assert!(m.contains("vcan1") && m.contains("MTU is 16"), "{m}");
        }
        Err(e) => panic!("wrong error: {e}"),
        Ok(_) => panic!("an FD bus opened on a classic-MTU interface"),
    }
    // Classic config on the same interface: FD frames are refused by the backend, not the kernel.
    let mut bus = controller("vcan1");
    let fd = Frame::fd(std_id(0x101), &[0; 12]).unwrap();
    assert_eq!(bus.send(&fd).unwrap_err().kind(), BusErrorKind::Unsupported);
}

#[test]
fn kernel_error_frames_are_counted_and_bus_off_holds_until_restart() {
    if !have("vcan0") {
        return;
    }
    let mut bus = controller("vcan0");
    let p = peer("vcan0");
    // Error frames as a CAN controller driver would report them (class bits of linux/can/error.h).
    let err = |class: u32, data: [u8; 8]| CanErrorFrame::new_error(class, &data).unwrap();
    p.write_frame(&err(0x004, [0, 0x20, 0, 0, 0, 0, 0, 0]))
        .unwrap(); // CRTL: TX passive
    p.write_frame(&err(0x020, [0; 8])).unwrap(); // no ACK
    p.write_frame(&err(0x008, [0, 0, 0x04, 0x0A, 0, 0, 0, 0]))
        .unwrap(); // PROT: bit stuffing
    p.write_frame(&err(0x040, [0; 8])).unwrap(); // bus-off
    p.write_frame(&CanDataFrame::new(std_id(0x181), &[1]).unwrap())
        .unwrap();

    let t0 = Instant::now();
    let fault = loop {
        match bus.recv() {
            Err(e) => break e,
            Ok(Some(f)) => panic!("data frame {f} before the bus-off report"),
            Ok(None) => assert!(t0.elapsed() < PEER_TIMEOUT, "no error frames arrived"),
        }
    };
    assert_eq!(fault.kind(), BusErrorKind::BusOff);
    assert!(bus.is_bus_off());
    let s = bus.stats();
    assert_eq!(
        (
            s.error_frames,
            s.controller_problems,
            s.no_ack,
            s.protocol_errors,
            s.bus_off
        ),
        (4, 1, 1, 1, 1)
    );
    // While bus-off nothing is sent: the peer must not see this frame.
    assert_eq!(
        bus.send(&frame(0x101, &[0xBB])).unwrap_err().kind(),
        BusErrorKind::BusOff
    );
    // The data frame queued behind the bus-off report is still delivered.
    assert_eq!(bus_recv(&mut bus), frame(0x181, &[1]));
    // The controller restarts: sending resumes.
    p.write_frame(&err(0x100, [0; 8])).unwrap();
    sleep(Duration::from_millis(50));
    assert_eq!(bus.recv().unwrap(), None);
    assert!(!bus.is_bus_off());
    bus.send(&frame(0x101, &[0xCC])).unwrap();
    assert_eq!(
        peer_recv(&p),
        frame(0x101, &[0xCC]),
        "the frame refused during bus-off leaked out"
    );
    assert_eq!(bus.stats().restarts, 1);
}

#[test]
fn full_tx_queue_is_retried_within_budget_then_counted_as_a_drop() {
    if !in_harness() {
        return;
    }
    let iface = "vcan2";
    fresh_vcan(iface);
    // A token bucket that holds one 16-byte frame and drains one per ~1.3 ms: a back-to-back
    // burst finds the queue full (ENOBUFS), exactly like a busy controller's TX ring.
    let tc = tc();
    sh(
        &tc,
        &[
            "qdisc", "add", "dev", iface, "root", "tbf", "rate", "100kbit", "burst", "16", "limit",
            "16",
        ],
    );
    let mut opts = SocketCanOptions::for_controller(&config(iface));
    opts.tx_retry_budget_us = 50_000;
    opts.tx_retry_pause_us = 200;
    let mut bus = SocketCanBus::open(opts).unwrap();
    let dump = Candump::start(iface);
    let burst: Vec<Frame> = (0..30u8).map(|i| frame(0x101, &[i; 8])).collect();
    for f in &burst {
        bus.send(f)
            .expect("with a 50 ms budget every frame fits eventually");
    }
    let s = bus.stats();
    assert!(
        s.tx_retries > 0,
        "the burst never hit a full queue: the test proves nothing"
    );
    assert_eq!((s.tx_frames, s.tx_dropped), (30, 0));
    let capture = dump.stop();
    let expected: Vec<String> = burst.iter().map(|f| f.to_string()).collect();
    assert_eq!(
        capture, expected,
        "retried frames must go out once each, in order"
    );

    // A queue that never drains within the budget: each failure is reported and counted.
    sh(
        &tc,
        &[
            "qdisc", "change", "dev", iface, "root", "tbf", "rate", "8bit", "burst", "16", "limit",
            "16",
        ],
    );
    let mut opts = SocketCanOptions::for_controller(&config(iface));
    opts.tx_retry_budget_us = 2_000;
    opts.tx_retry_pause_us = 250;
    let mut bus = SocketCanBus::open(opts).unwrap();
    let mut errors = 0;
    for f in &burst[..6] {
        if let Err(e) = bus.send(f) {
            assert_eq!(e.kind(), BusErrorKind::TxQueueFull);
            errors += 1;
        }
    }
    let s = bus.stats();
    assert!(
        errors >= 4,
        "a stuck queue must refuse frames, got {errors} errors"
    );
    assert_eq!(
        s.tx_dropped, errors,
        "every refused frame is counted, none lost silently"
    );
    // Bounded: at most budget/pause + 1 retries per dropped frame.
    assert!(
        s.tx_retries <= errors * (2_000 / 250 + 1),
        "retries {} unbounded",
        s.tx_retries
    );
    // A tick deadline already passed: no retry at all, an immediate counted drop.
    bus.set_tick_deadline(Some(Instant::now()));
    let before = bus.stats();
    assert_eq!(
        bus.send(&burst[0]).unwrap_err().kind(),
        BusErrorKind::TxQueueFull
    );
    let after = bus.stats();
    assert_eq!(
        (after.tx_retries, after.tx_dropped),
        (before.tx_retries, before.tx_dropped + 1)
    );
    sh("ip", &["link", "del", iface]);
}

#[test]
fn interface_down_is_reported_on_every_call_and_recovers_when_up() {
    if !in_harness() {
        return;
    }
    let iface = "vcan3";
    fresh_vcan(iface);
    let mut bus = controller(iface);
    let p = peer(iface);
    bus.send(&frame(0x700, &[1])).unwrap();
    assert_eq!(peer_recv(&p), frame(0x700, &[1]));

    sh("ip", &["link", "set", iface, "down"]);
    for _ in 0..3 {
        assert_eq!(
            bus.send(&frame(0x700, &[2])).unwrap_err().kind(),
            BusErrorKind::InterfaceDown
        );
        assert_eq!(bus.recv().unwrap_err().kind(), BusErrorKind::InterfaceDown);
    }
    assert!(bus.is_link_down());

    sh("ip", &["link", "set", iface, "up"]);
    assert_eq!(
        bus.recv().unwrap(),
        None,
        "recv resumes once the link is up"
    );
    bus.send(&frame(0x700, &[3])).unwrap();
    assert_eq!(peer_recv(&p), frame(0x700, &[3]));
    p.write_frame(&CanDataFrame::new(std_id(0x701), &[4]).unwrap())
        .unwrap();
    assert_eq!(bus_recv(&mut bus), frame(0x701, &[4]));
    let s = bus.stats();
    assert_eq!((s.link_down, s.link_up), (1, 1));

    // The interface disappears (adapter unplugged) and comes back: the bus reopens by itself.
    sh("ip", &["link", "del", iface]);
    assert_eq!(
        bus.send(&frame(0x700, &[5])).unwrap_err().kind(),
        BusErrorKind::InterfaceDown
    );
    assert_eq!(
        bus.send(&frame(0x700, &[5])).unwrap_err().kind(),
        BusErrorKind::InterfaceDown
    );
    fresh_vcan(iface);
    let p = peer(iface);
    bus.send(&frame(0x700, &[6]))
        .expect("reopened after the interface came back");
    assert_eq!(peer_recv(&p), frame(0x700, &[6]));
    assert_eq!(bus.stats().link_down, 2);
    sh("ip", &["link", "del", iface]);
}
