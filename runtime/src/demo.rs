//! `dynamind demo`: the bundled model drives the sim arm over the in-process virtual CAN bus.
//!
//! Per episode and tick `k` (simulated time `t = k · period`, so runs are reproducible):
//! the sim firmware ticks (moves the arm by the time since its last tick, emits feedback and its
//! heartbeat) → the camera renders the world into the frame ring → [`ControlLoop::tick`] (bus in,
//! newest frame, engine, safety filter, heartbeat, commands out) → the firmware consumes the frames
//! the loop sent. The frame ring is filled synchronously here, not by a capture thread, so the
//! episode is a deterministic function of the bundle and the seed (`dynamind run` uses a thread).
//!
//! Episodes: for each task family `f` (in `TaskFamily::ALL` order) and episode `e`, stream
//! `i = f · 1000 + e` gives `s = derive_seed(seed, i)`; the task is `Task::sample(family, Rng(s))`,
//! the world seed is `s`, the instruction phrasing is the same rng's next `below(HELD_OUT_FROM)` (a
//! seen phrasing), and the episode lasts at most `env::max_steps(task)` ticks or until success.
//! This is exactly the layout of the trainer's `dynamind-train eval` (trainer/src/eval.rs), so
//! `dynamind demo --seed S --episodes N` and `dynamind-train eval --seed S --episodes N` run the
//! same worlds and instructions; they differ only in the path an action takes (here: int8 bundle →
//! safety filter → CAN → firmware; there: burn model → `Env::step`).

use crate::can::recorder::Recorder;
use crate::can::virtual_bus::{Endpoint, VirtualBus};
use crate::can::{Bus, Frame};
use crate::control::{ControlLoop, Policy, SimClock, percentile_us};
use crate::engine::Engine;
use crate::frames::{FrameRing, FrameSource};
use dynamind_firmware_config::DeviceConfig;
use dynamind_sim::camera::Camera;
use dynamind_sim::env::DemoEpisode;
use dynamind_sim::firmware::Firmware;
use dynamind_sim::tasks::{Task, TaskFamily};
use dynamind_sim::world::World;
use std::cell::RefCell;
use std::io::Write;

/// What to run.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Episodes per task family.
    pub episodes_per_task: usize,
    /// Base seed.
    pub seed: u64,
    /// Families to run (all if empty).
    pub families: Vec<TaskFamily>,
}

/// One finished episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeResult {
    /// Task family.
    pub family: TaskFamily,
    /// Task id (e.g. `pick_place_bin/red`).
    pub task: String,
    /// The instruction given.
    pub instruction: String,
    /// World seed.
    pub seed: u64,
    /// Success at the end.
    pub success: bool,
    /// Subtasks done.
    pub subtasks_done: usize,
    /// Ticks run.
    pub ticks: usize,
}

/// The whole demo's outcome.
#[derive(Debug, Clone, Default)]
pub struct DemoReport {
    /// Every episode.
    pub episodes: Vec<EpisodeResult>,
    /// Wall time (µs) of every tick: bus in → frame → engine → safety → frames out.
    pub tick_us: Vec<u32>,
    /// Engine time per tick (frame + reason + act, µs).
    pub engine_us: Vec<u32>,
    /// Summed loop statistics.
    pub late_ticks: u64,
    /// Safety-filter step clamps.
    pub step_clamps: u64,
    /// Safety-filter limit clamps.
    pub limit_clamps: u64,
    /// Non-finite actions held.
    pub non_finite_actions: u64,
    /// Frames the runtime sent.
    pub frames_sent: u64,
    /// Frames the runtime received.
    pub frames_received: u64,
    /// Commands the firmware refused (no heartbeat / e-stop) — should be 0.
    pub firmware_refused: u64,
}

impl DemoReport {
    /// Success rate per family, in `TaskFamily::ALL` order: (family, successes, episodes).
    pub fn per_family(&self) -> Vec<(TaskFamily, usize, usize)> {
        TaskFamily::ALL
            .into_iter()
            .filter_map(|f| {
                let eps: Vec<_> = self.episodes.iter().filter(|e| e.family == f).collect();
                (!eps.is_empty()).then(|| (f, eps.iter().filter(|e| e.success).count(), eps.len()))
            })
            .collect()
    }

    /// Overall success rate in [0, 1].
    pub fn success_rate(&self) -> f64 {
        if self.episodes.is_empty() {
            return 0.0;
        }
        self.episodes.iter().filter(|e| e.success).count() as f64 / self.episodes.len() as f64
    }

    /// The human-readable summary `dynamind demo` prints.
    pub fn summary(&self) -> String {
        let mut s = String::new();
        s.push_str("task family          success   episodes\n");
        for (f, ok, n) in self.per_family() {
            s.push_str(&format!(
                "{:<20} {:>5.0} %   {ok}/{n}\n",
                f.name(),
                100.0 * ok as f64 / n as f64
            ));
        }
        let ticks: usize = self.episodes.iter().map(|e| e.ticks).sum();
        s.push_str(&format!(
            "overall              {:>5.1} %   {}/{}\nticks {ticks}, late {}, step clamps {}, limit clamps {}, non-finite {}, frames sent {}, received {}, refused by firmware {}\n",
            100.0 * self.success_rate(),
            self.episodes.iter().filter(|e| e.success).count(),
            self.episodes.len(),
            self.late_ticks,
            self.step_clamps,
            self.limit_clamps,
            self.non_finite_actions,
            self.frames_sent,
            self.frames_received,
            self.firmware_refused
        ));
        for (name, v) in [("tick", &self.tick_us), ("engine", &self.engine_us)] {
            s.push_str(&format!(
                "{name:<6} latency µs: p50 {}  p90 {}  p99 {}  max {}\n",
                percentile_us(v, 50.0),
                percentile_us(v, 90.0),
                percentile_us(v, 99.0),
                percentile_us(v, 100.0)
            ));
        }
        s
    }
}

/// The episodes the demo runs for `opts`: (family, task, world seed, phrasing).
pub fn episodes(opts: &DemoOptions) -> Vec<(TaskFamily, Task, u64, usize)> {
    let families: Vec<TaskFamily> = if opts.families.is_empty() {
        TaskFamily::ALL.to_vec()
    } else {
        opts.families.clone()
    };
    let mut out = Vec::new();
    for f in families {
        for e in 0..opts.episodes_per_task {
            let ep = DemoEpisode::new(opts.seed, f, e);
            out.push((f, ep.task, ep.world_seed, ep.phrasing));
        }
    }
    out
}

/// Runs the demo: `engine` drives the sim arm of `cfg` over a virtual bus. `candump`, if given,
/// receives every frame the runtime sent and received; `trace` one JSON line per tick.
pub fn run(
    cfg: &DeviceConfig,
    engine: &mut Engine,
    opts: &DemoOptions,
    mut candump: Option<&mut dyn Write>,
    mut trace: Option<&mut dyn Write>,
    mut progress: impl FnMut(&EpisodeResult),
) -> anyhow::Result<DemoReport> {
    let spec = engine.spec().clone();
    anyhow::ensure!(
        usize::from(spec.joints) == cfg.arm.joints.len(),
        "the bundle's model drives {} joints, the device config has {}",
        spec.joints,
        cfg.arm.joints.len()
    );
    let camera = Camera::new(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let mut report = DemoReport::default();
    let period_us = u64::from(cfg.control.period_us());
    let mut t_base_us: u64 = 1_700_000_000_000_000;
    for (family, task, seed, phrasing) in episodes(opts) {
        let instruction = task.instruction(phrasing);
        // One engine for every episode: reset clears its rings, nothing is reloaded.
        engine.reset(&instruction)?;
        let world = RefCell::new(World::new(cfg, &task, seed));
        let max_ticks = dynamind_sim::env::max_steps(&task);
        let ticks = episode(
            cfg,
            &mut *engine,
            &world,
            &camera,
            max_ticks,
            t_base_us,
            candump.as_deref_mut(),
            trace.as_deref_mut(),
            &mut report,
        )?;
        let world = world.into_inner();
        let result = EpisodeResult {
            family,
            task: task.id(),
            instruction,
            seed,
            success: world.success(),
            subtasks_done: world.subtasks_done(),
            ticks,
        };
        progress(&result);
        report.episodes.push(result);
        t_base_us += (max_ticks as u64 + 10) * period_us;
    }
    Ok(report)
}

/// Runs one episode on `world` with `policy` until success or `max_ticks`; returns the ticks run.
///
/// The policy may read the world through the same `RefCell` (e.g. a scripted expert in tests);
/// the firmware and camera borrow it only outside [`ControlLoop::tick`].
#[allow(clippy::too_many_arguments)]
pub fn episode<P: Policy>(
    cfg: &DeviceConfig,
    policy: P,
    world: &RefCell<World>,
    camera: &Camera,
    max_ticks: usize,
    t_base_us: u64,
    candump: Option<&mut (dyn Write + '_)>,
    trace: Option<&mut (dyn Write + '_)>,
    report: &mut DemoReport,
) -> anyhow::Result<usize> {
    let period_us = u64::from(cfg.control.period_us());
    let bus = VirtualBus::new();
    let mut arm_ep = bus.endpoint();
    let clock = SimClock::new();
    let stamp_clock = clock.clone();
    let runtime_ep: Box<dyn Bus + '_> = match candump {
        Some(out) => Box::new(Recorder::with_clock(
            bus.endpoint(),
            out,
            "vcan0",
            move || t_base_us + stamp_clock.get(),
        )),
        None => Box::new(bus.endpoint()),
    };
    let mut lp = ControlLoop::new(cfg, runtime_ep, policy);
    if let Some(out) = trace {
        lp = lp.with_trace(out);
    }
    let mut firmware = Firmware::new(cfg);
    let mut source = SimCameraSource {
        camera: *camera,
        world,
    };
    let mut ring = FrameRing::new(camera.frame_len());
    let (mut writer, mut reader) = ring.split();
    let mut ticks = 0;
    let mut clk = clock.clone();
    while ticks < max_ticks && !world.borrow().success() {
        let t = ticks as u64 * period_us;
        clock_set(&clock, t);
        firmware.tick(t, &mut world.borrow_mut(), &mut |id, data| {
            emit(&mut arm_ep, cfg, id, data)
        });
        writer.write(t + 1, |buf| source.capture(buf).map(|_| ()))?;
        // Deadlines run on simulated time (reproducible episodes); latency is wall time.
        let wall = std::time::Instant::now();
        let rep = lp.tick(t, &mut clk, &mut reader);
        report
            .tick_us
            .push(u32::try_from(wall.elapsed().as_micros()).unwrap_or(u32::MAX));
        if let (Some(info), Some(_)) = (lp.policy_mut().info(), rep.verdict) {
            report
                .engine_us
                .push(info.frame_us + info.reason_us + info.act_us);
        }
        while let Some(f) = arm_ep.recv()? {
            use embedded_can::Frame as _;
            firmware.handle_frame(f.raw_id(), f.is_extended(), f.data(), t);
        }
        ticks += 1;
    }
    let st = *lp.stats();
    report.late_ticks += st.late_ticks;
    report.step_clamps += st.step_clamps;
    report.limit_clamps += st.limit_clamps;
    report.non_finite_actions += st.non_finite_actions;
    report.frames_sent += st.frames_sent;
    report.frames_received += st.frames_received;
    report.firmware_refused += firmware.stats().refused_commands;
    Ok(ticks)
}

/// The sim camera as a [`FrameSource`]: renders the shared world each capture.
pub struct SimCameraSource<'w> {
    /// The renderer (the model's image size).
    pub camera: Camera,
    /// The world it looks at.
    pub world: &'w RefCell<World>,
}

impl FrameSource for SimCameraSource<'_> {
    fn capture(&mut self, out: &mut [u8]) -> anyhow::Result<bool> {
        anyhow::ensure!(
            out.len() == self.camera.frame_len(),
            "frame buffer has {} bytes, the camera renders {}",
            out.len(),
            self.camera.frame_len()
        );
        self.camera.render(&self.world.borrow(), out);
        Ok(true)
    }
}

fn clock_set(clock: &SimClock, t: u64) {
    if t > clock.get() {
        clock.advance(t - clock.get());
    }
}

/// Sends a firmware frame on the arm's endpoint (ids from the config are always in range).
fn emit(ep: &mut Endpoint, cfg: &DeviceConfig, id: u32, data: &[u8]) {
    if let Some(f) = Frame::from_raw(id, cfg.extended_ids(), data) {
        // A full virtual queue is counted by the bus itself; the loop sees stale feedback.
        let _ = ep.send(&f);
    }
}
