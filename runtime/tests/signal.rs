//! SIGTERM during `ControlLoop::run` (real monotonic clock, a capture thread filling the frame
//! ring, an arm thread sending feedback): the loop holds, sends disable frames and returns.

#[path = "common/arm.rs"]
mod arm;

use arm::{Arm, Scripted, cfg, joint_commands};
use dynamind_firmware_config::protocol::{FaultCode, Message, NodeState};
use dynamind_runtime::can::virtual_bus::VirtualBus;
use dynamind_runtime::control::{ControlLoop, Mode, MonotonicClock, SimClock};
use dynamind_runtime::frames::FrameRing;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

#[test]
fn sigterm_holds_then_disables_then_returns() {
    let cfg = cfg();
    let bus = VirtualBus::new();
    let mut arm = Arm::new(&bus);
    let stop = Arc::new(AtomicBool::new(false));
    signal_hook::flag::register(signal_hook::consts::SIGTERM, Arc::clone(&stop)).unwrap();
    let policy = Scripted::new(vec![vec![0.05, 0.0, 0.0, 0.0]], SimClock::new());
    let mut lp = ControlLoop::new(&cfg, bus.endpoint(), policy);
    let mut ring = FrameRing::new(12);
    let (mut writer, mut reader) = ring.split();
    let done = AtomicBool::new(false);
    let mut log = Vec::new();
    std::thread::scope(|s| {
        // Capture thread: a frame every 10 ms.
        s.spawn(|| {
            let t0 = Instant::now();
            while !done.load(Ordering::Relaxed) {
                writer
                    .write::<()>(t0.elapsed().as_micros() as u64 + 1, |b| {
                        b.fill(7);
                        Ok(())
                    })
                    .unwrap();
                std::thread::sleep(Duration::from_millis(10));
            }
        });
        // Arm thread: feedback every 20 ms; SIGTERM after 400 ms; collects what the loop sent.
        let cfg2 = cfg.clone();
        let log = &mut log;
        let done = &done;
        s.spawn(move || {
            let t0 = Instant::now();
            let mut raised = false;
            while !done.load(Ordering::Relaxed) {
                arm.feedback(&cfg2, &[0.0; 3]);
                log.extend(arm.sent(&cfg2));
                if !raised && t0.elapsed() > Duration::from_millis(400) {
                    signal_hook::low_level::raise(signal_hook::consts::SIGTERM).unwrap();
                    raised = true;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
            log.extend(arm.sent(&cfg2));
        });
        let mut clock = MonotonicClock::new();
        lp.run(&mut clock, &mut reader, &stop, Some(100));
        done.store(true, Ordering::Relaxed);
    });
    assert!(stop.load(Ordering::Relaxed), "the signal reached the flag");
    assert_eq!(lp.mode(), Mode::ShutDown);
    assert!(
        lp.stats().ticks < 100,
        "stopped by the signal, not by max_ticks: {:?}",
        lp.stats()
    );
    assert!(
        lp.stats().ticks >= 4,
        "ran at 20 Hz before the signal: {:?}",
        lp.stats()
    );
    // The tail of the bus: a hold (enabled), then disable frames, the Shutdown fault, a heartbeat.
    let cmds = joint_commands(&cfg, &log);
    let n = cmds.len();
    assert!(n >= 6, "{log:?}");
    assert!(
        cmds[n - 6..n - 3].iter().all(|c| c.2),
        "hold before disabling: {:?}",
        &cmds[n - 6..]
    );
    assert!(
        cmds[n - 3..].iter().all(|c| !c.2),
        "disable frames last: {:?}",
        &cmds[n - 6..]
    );
    let tail: Vec<_> = log.iter().rev().take(2).collect();
    assert!(
        matches!(tail[0], Message::ControllerHeartbeat(h) if h.state == NodeState::Holding),
        "{tail:?}"
    );
    assert!(
        matches!(tail[1], Message::Fault(f) if f.code == FaultCode::Shutdown),
        "{tail:?}"
    );
}
