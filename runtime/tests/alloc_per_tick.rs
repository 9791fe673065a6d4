//! Zero heap allocations of the runtime's own per steady-state tick, proven with a counting
//! global allocator. Allocations inside tract's graph runs (marked by
//! `dynamind_runtime::alloc_probe`) are counted separately and printed, not hidden:
//! `cargo test -p dynamind-runtime --test alloc_per_tick -- --nocapture`.

mod common;

use dynamind_exporter::fixture::tiny_spec;
use dynamind_firmware_config::model::Precision;
use dynamind_firmware_config::protocol::{JointFeedbackRepr, MAX_PAYLOAD, Message};
use dynamind_runtime::alloc_probe;
use dynamind_runtime::can::virtual_bus::VirtualBus;
use dynamind_runtime::can::{Bus, Frame};
use dynamind_runtime::control::{ControlLoop, Mode, SimClock};
use dynamind_runtime::engine::Engine;
use dynamind_runtime::frames::FrameRing;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicU64, Ordering};

struct Counting;

static OWN: AtomicU64 = AtomicU64::new(0);
static TRACT: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static ON: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    if ON.try_with(Cell::get).unwrap_or(false) {
        if alloc_probe::in_tract() {
            TRACT.fetch_add(1, Ordering::Relaxed);
        } else {
            OWN.fetch_add(1, Ordering::Relaxed);
        }
    }
}

// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

/// Counts (own, tract) allocations made by `f` on this thread.
fn count<R>(f: impl FnOnce() -> R) -> (R, u64, u64) {
    let (o0, t0) = (OWN.load(Ordering::Relaxed), TRACT.load(Ordering::Relaxed));
    ON.with(|c| c.set(true));
    let r = f();
    ON.with(|c| c.set(false));
    (
        r,
        OWN.load(Ordering::Relaxed) - o0,
        TRACT.load(Ordering::Relaxed) - t0,
    )
}

#[test]
fn steady_state_ticks_make_no_allocations_of_their_own() {
    // Chunks of 3 actions, so the chunk ring and its ensemble are part of every counted tick
    // (with action_chunk 1 the same ring holds one chunk).
    let spec = dynamind_firmware_config::model::ModelSpec {
        action_chunk: 3,
        ..tiny_spec()
    };
    let fx = common::bundle(&spec, 3, Precision::Fp32);
    let episodes = common::golden(&fx.run);
    let images: Vec<Vec<u8>> = episodes.iter().flat_map(|e| e.images.clone()).collect();
    let mut engine = Engine::load(&fx.bundle).unwrap();
    engine.reset(&episodes[0].instruction).unwrap();

    // Warm up past the point where every ring is full (L frames, K windows, 3 chunks).
    let warm = usize::from(fx.spec.context)
        .max(usize::from(fx.spec.max_windows) * usize::from(fx.spec.window))
        + 2;
    for i in 0..warm {
        engine.step(&images[i % images.len()]).unwrap();
    }
    let ticks = 200u64;
    let ((), own, tract) = count(|| {
        for i in 0..ticks as usize {
            engine.step(&images[i % images.len()]).unwrap();
        }
    });
    println!(
        "Engine::step, {ticks} steady-state ticks (frame + reason every {} ticks + act): own allocations {own}, tract allocations {tract} ({:.1}/tick)",
        fx.spec.window,
        tract as f64 / ticks as f64
    );
    assert_eq!(own, 0, "the engine allocated {own} times in {ticks} ticks");
    // The probe must be live: tract does allocate its outputs, so a zero here means the split is broken.
    assert!(tract > 0, "tract allocations were not attributed to tract");

    // The whole control tick: bus in, frame ring, engine, safety filter, last look, frames out.
    let cfg = dynamind_sim::default_config();
    let bus = VirtualBus::new();
    let mut arm = bus.endpoint();
    let mut ring = FrameRing::new(engine.image_len());
    let (mut writer, mut reader) = ring.split();
    // As `dynamind run` builds it: a shared bus (the heartbeat thread holds the other handle) and
    // the loop publishing its state and progress for that thread.
    let status = std::sync::Arc::new(dynamind_runtime::heartbeat::LoopStatus::new());
    let shared = dynamind_runtime::can::shared::SharedBus::new(bus.endpoint());
    let _heartbeat_handle = shared.handle();
    let mut lp = ControlLoop::new(&cfg, shared, engine).with_heartbeat_thread(status.clone());
    let mut clock = SimClock::new();
    let period = u64::from(cfg.control.period_us());
    let feedback = |arm: &mut dynamind_runtime::can::virtual_bus::Endpoint| {
        for (i, _) in cfg.arm.joints.iter().enumerate() {
            let msg = Message::JointFeedback {
                joint: i as u8,
                repr: JointFeedbackRepr {
                    position_lsb: 0,
                    velocity_mrad_s: 0,
                    sequence: 0,
                    status: 1,
                },
            };
            let mut buf = [0u8; MAX_PAYLOAD];
            let (id, len) = msg.encode(&cfg, &mut buf).unwrap();
            arm.send(&Frame::from_raw(id, false, &buf[..len]).unwrap())
                .unwrap();
        }
        while arm.recv().unwrap().is_some() {}
    };
    let mut run_tick = |k: u64, lp: &mut ControlLoop<'_, _, Engine>| {
        writer
            .write::<()>(k * period, |b| {
                b.copy_from_slice(&images[k as usize % images.len()]);
                Ok(())
            })
            .unwrap();
        let r = lp.tick(k * period, &mut clock, &mut reader);
        clock.advance(period);
        r
    };
    for k in 0..warm as u64 {
        feedback(&mut arm);
        run_tick(k, &mut lp);
    }
    let mut own_total = 0;
    let mut tract_total = 0;
    for k in warm as u64..warm as u64 + ticks {
        feedback(&mut arm);
        let (r, own, tract) = count(|| run_tick(k, &mut lp));
        assert_eq!(r.mode, Mode::Running);
        own_total += own;
        tract_total += tract;
    }
    println!(
        "ControlLoop::tick, {ticks} ticks: own allocations {own_total}, tract allocations {tract_total}"
    );
    assert_eq!(
        own_total, 0,
        "the control tick allocated {own_total} times in {ticks} ticks"
    );
    assert!(
        lp.stats().frames_sent > ticks * 4,
        "commands were sent: {:?}",
        lp.stats()
    );
    assert!(
        status.progress() >= 2 * ticks,
        "the loop published its progress"
    );
}

#[test]
fn committed_demo_bundles_make_no_allocations_of_their_own_per_tick() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bundles");
    for name in ["demo-int8", "demo-fp32"] {
        let mut engine = Engine::load(&root.join(name)).unwrap();
        engine.reset("put the red block in the bin").unwrap();
        let image: Vec<u8> = (0..engine.image_len())
            .map(|i| (i * 7 % 251) as u8)
            .collect();
        let spec = engine.spec().clone();
        let warm = usize::from(spec.context)
            .max(usize::from(spec.max_windows) * usize::from(spec.window))
            + 2;
        for _ in 0..warm {
            engine.step(&image).unwrap();
        }
        let ticks = 64u64;
        let ((), own, tract) = count(|| {
            for _ in 0..ticks {
                engine.step(&image).unwrap();
            }
        });
        println!(
            "{name}: Engine::step, {ticks} steady-state ticks: own allocations {own}, tract allocations {tract} ({:.1}/tick)",
            tract as f64 / ticks as f64
        );
        assert_eq!(
            own, 0,
            "{name}: the engine allocated {own} times in {ticks} ticks"
        );
    }
}

/// Simulated time for the heartbeat thread's body: stops it after `beats` sleeps.
struct Beats {
    t_us: u64,
    n: u32,
    beats: u32,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl dynamind_runtime::control::Clock for Beats {
    fn now_us(&mut self) -> u64 {
        self.t_us
    }
    fn sleep_until_us(&mut self, t_us: u64) {
        self.t_us = self.t_us.max(t_us);
        self.n += 1;
        if self.n > self.beats {
            self.stop.store(true, Ordering::Relaxed);
        }
    }
}

#[test]
fn the_heartbeat_thread_makes_no_allocations_per_beat() {
    let cfg = dynamind_sim::default_config();
    let bus = VirtualBus::new();
    let mut peer = bus.endpoint();
    let mut ours = bus.endpoint();
    let status = dynamind_runtime::heartbeat::LoopStatus::new();
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let mut clock = Beats {
        t_us: 0,
        n: 0,
        beats: 100,
        stop: stop.clone(),
    };
    // 100 beats at 50 ms with the loop never moving: beats, one stall report, then silence.
    let ((), own, _) =
        count(|| dynamind_runtime::heartbeat::run(&cfg, &status, &mut ours, &mut clock, &stop));
    let mut frames = 0;
    while peer.recv().unwrap().is_some() {
        frames += 1;
    }
    println!("heartbeat thread, 100 beat times: own allocations {own}, frames {frames}");
    assert_eq!(own, 0, "the heartbeat thread allocated {own} times");
    assert_eq!(status.stalls(), 1);
    assert!(frames > 1, "it beat before the stall");
}
