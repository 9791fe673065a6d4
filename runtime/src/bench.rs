//! `dynamind bench`: the real engine on recorded frames, measured the way the edge box runs it.
//!
//! For each `--bundle`: start-up (manifest + SHA-256 + tract load + optimise, i.e. the whole
//! [`Engine::load`]), then `--warmup` ticks, then `--ticks` measured ticks on frames recorded from
//! a scripted sim episode (recorded before timing, so rendering is not in the tick). Reported:
//! tick latency p50/p90/p99/p99.9/max, jitter (standard deviation and p99 − p50), per-graph
//! medians, ticks with and without a window closing, peak RSS (VmHWM), and heap allocations per
//! tick split into the runtime's own and tract's (by [`crate::alloc_probe`]; needs
//! [`CountingAlloc`] as the binary's global allocator, which `dynamind` installs).
//!
//! With `--ort-lib` (feature `ort-peer`) the same bundle also runs on ONNX Runtime through
//! [`crate::peer::PeerEngine`], interleaved with tract in blocks of [`BLOCK_TICKS`] ticks on the
//! same frames, so both see the same machine load; the report gives tract/ORT ratios per graph
//! and per tick, and the largest action difference between the two (the check that the peer did
//! the same work). Writes `bench.json` and one `<bundle>-latency.svg` (histogram + time series)
//! per bundle into `--out`.

use crate::alloc_probe;
use crate::engine::Engine;
use anyhow::{Context as _, bail};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Instant;

/// Ticks each engine runs before the other takes a turn (interleaving shares the machine's noise).
pub const BLOCK_TICKS: usize = 32;

static OWN_ALLOCS: AtomicU64 = AtomicU64::new(0);
static TRACT_ALLOCS: AtomicU64 = AtomicU64::new(0);

thread_local! {
    static COUNTING: Cell<bool> = const { Cell::new(false) };
}

/// A global allocator that forwards to the system allocator and, while [`count_allocs`] runs on
/// a thread, counts that thread's allocations as the runtime's own or tract's.
pub struct CountingAlloc;

impl CountingAlloc {
    #[inline]
    fn note() {
        // `try_with`: never panic inside the allocator during thread teardown.
        if COUNTING.try_with(Cell::get).unwrap_or(false) {
            if alloc_probe::in_tract() {
                TRACT_ALLOCS.fetch_add(1, Ordering::Relaxed);
            } else {
                OWN_ALLOCS.fetch_add(1, Ordering::Relaxed);
            }
        }
    }
}

// SAFETY: every call is forwarded unchanged to `System`; the only extra work is a thread-local
// read and an atomic increment, neither of which allocates.
#[allow(unsafe_code)]
unsafe impl GlobalAlloc for CountingAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        Self::note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        Self::note();
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        Self::note();
        // SAFETY: same contract as the caller's.
        unsafe { System.realloc(ptr, layout, new_size) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Runs `f` and returns its result with the (own, tract) allocations it made on this thread, or
/// `None` for the counts if [`CountingAlloc`] is not the global allocator.
pub fn count_allocs<R>(f: impl FnOnce() -> R) -> (R, Option<(u64, u64)>) {
    let (o0, t0) = (
        OWN_ALLOCS.load(Ordering::Relaxed),
        TRACT_ALLOCS.load(Ordering::Relaxed),
    );
    COUNTING.with(|c| c.set(true));
    let r = f();
    COUNTING.with(|c| c.set(false));
    let counts = (
        OWN_ALLOCS.load(Ordering::Relaxed) - o0,
        TRACT_ALLOCS.load(Ordering::Relaxed) - t0,
    );
    (r, counting_installed().then_some(counts))
}

/// True if [`CountingAlloc`] is the process's global allocator (probed once with a real allocation).
pub fn counting_installed() -> bool {
    static PROBED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *PROBED.get_or_init(|| {
        let before = OWN_ALLOCS.load(Ordering::Relaxed);
        COUNTING.with(|c| c.set(true));
        let b = std::hint::black_box(Box::new(7u64));
        COUNTING.with(|c| c.set(false));
        drop(b);
        OWN_ALLOCS.load(Ordering::Relaxed) > before
    })
}

/// Flags of `dynamind bench`.
#[derive(clap::Args, Debug, Clone)]
pub struct BenchArgs {
    /// Model bundle directory; repeat for several (e.g. the fp32 and the int8 bundle of one run).
    #[arg(long, required = true)]
    pub bundle: Vec<PathBuf>,
    /// Measured ticks per bundle (and per engine).
    #[arg(long, default_value_t = 1000)]
    pub ticks: usize,
    /// Unmeasured ticks first (fills every ring and warms the caches).
    #[arg(long, default_value_t = 64)]
    pub warmup: usize,
    /// Distinct frames recorded from the sim episode (cycled through).
    #[arg(long, default_value_t = 256)]
    pub frames: usize,
    /// Seed of the recorded sim episode.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    /// Directory for bench.json and the latency SVGs (created if missing).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// libonnxruntime.so: also run each bundle on the ONNX Runtime peer (needs feature `ort-peer`).
    #[arg(long)]
    pub ort_lib: Option<PathBuf>,
}

impl BenchArgs {
    fn validate(&self) -> anyhow::Result<()> {
        if self.ticks == 0 {
            bail!("--ticks must be at least 1");
        }
        if self.frames == 0 {
            bail!("--frames must be at least 1");
        }
        for b in &self.bundle {
            if !b.join("manifest.json").is_file() {
                bail!(
                    "--bundle {}: no manifest.json there (make one with dynamind-export)",
                    b.display()
                );
            }
        }
        Ok(())
    }
}

/// Latency distribution of one series (µs).
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct Dist {
    /// Samples.
    pub n: usize,
    /// Median.
    pub p50_us: f64,
    /// 90th percentile.
    pub p90_us: f64,
    /// 99th percentile.
    pub p99_us: f64,
    /// 99.9th percentile.
    pub p999_us: f64,
    /// Largest sample.
    pub max_us: f64,
    /// Mean.
    pub mean_us: f64,
    /// Standard deviation (jitter).
    pub sd_us: f64,
}

impl Dist {
    /// The distribution of `samples` (nearest-rank percentiles); all zeros when empty.
    pub fn of(samples: &[f64]) -> Self {
        if samples.is_empty() {
            return Self::default();
        }
        let mut s = samples.to_vec();
        s.sort_by(f64::total_cmp);
        let n = s.len();
        let pct = |p: f64| s[((p * n as f64 / 100.0).ceil() as usize).clamp(1, n) - 1];
        let mean = s.iter().sum::<f64>() / n as f64;
        let var = s.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        Self {
            n,
            p50_us: pct(50.0),
            p90_us: pct(90.0),
            p99_us: pct(99.0),
            p999_us: pct(99.9),
            max_us: s[n - 1],
            mean_us: mean,
            sd_us: var.sqrt(),
        }
    }
}

/// Per-tick samples of one engine.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Series {
    /// Whole tick (µs).
    pub tick_us: Vec<f64>,
    /// Frame graph (µs).
    pub frame_us: Vec<f64>,
    /// Reason graph, only ticks where it ran (µs).
    pub reason_us: Vec<f64>,
    /// Act graph (µs).
    pub act_us: Vec<f64>,
    /// Whether a window closed at each tick.
    pub window_closed: Vec<bool>,
}

impl Series {
    fn ticks_where(&self, closed: bool) -> Vec<f64> {
        self.tick_us
            .iter()
            .zip(&self.window_closed)
            .filter(|(_, c)| **c == closed)
            .map(|(t, _)| *t)
            .collect()
    }

    /// Summary distributions: tick, tick with a window closing, tick without, and per graph.
    pub fn summary(&self) -> SeriesSummary {
        SeriesSummary {
            tick: Dist::of(&self.tick_us),
            tick_window_closed: Dist::of(&self.ticks_where(true)),
            tick_no_window: Dist::of(&self.ticks_where(false)),
            frame: Dist::of(&self.frame_us),
            reason: Dist::of(&self.reason_us),
            act: Dist::of(&self.act_us),
        }
    }
}

/// Distributions of one engine's run.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct SeriesSummary {
    /// Every tick.
    pub tick: Dist,
    /// Ticks where a fusion window closed (the reason graph ran).
    pub tick_window_closed: Dist,
    /// Ticks without a window closing.
    pub tick_no_window: Dist,
    /// Frame graph.
    pub frame: Dist,
    /// Reason graph.
    pub reason: Dist,
    /// Act graph.
    pub act: Dist,
}

/// One bundle's measurements.
#[derive(Debug, Clone, serde::Serialize)]
pub struct BundleReport {
    /// The bundle directory.
    pub bundle: String,
    /// `fp32` or `int8`.
    pub precision: String,
    /// `Engine::load` wall time: manifest, SHA-256, tract load + optimise (ms).
    pub startup_ms: f64,
    /// ONNX Runtime session creation for the three graphs (ms), if the peer ran.
    pub peer_startup_ms: Option<f64>,
    /// Peak resident set (VmHWM) after tract's warm-up, before the peer was loaded (KiB).
    pub peak_rss_kib_tract: Option<u64>,
    /// Peak resident set at the end of the bundle's run (KiB).
    pub peak_rss_kib_end: Option<u64>,
    /// The runtime's own heap allocations per measured tick (mean), if counted.
    pub own_allocs_per_tick: Option<f64>,
    /// Heap allocations inside tract's graph runs per measured tick (mean), if counted.
    pub tract_allocs_per_tick: Option<f64>,
    /// tract's distributions.
    pub tract: SeriesSummary,
    /// The peer's distributions, if it ran.
    pub ort: Option<SeriesSummary>,
    /// Largest |tract action − ORT action| over the measured ticks, if the peer ran.
    pub max_action_diff: Option<f32>,
    /// Raw tract samples (for plots).
    #[serde(skip)]
    pub tract_series: Series,
    /// Raw peer samples.
    #[serde(skip)]
    pub ort_series: Option<Series>,
}

/// Sim episodes recorded as camera frames for benchmarks.
pub struct Recorded {
    /// The first episode's instruction.
    pub instruction: String,
    /// The arm's measured joint positions at the first frame.
    pub start_joints: Vec<f32>,
    /// `n` images of `3·height·width` bytes each.
    pub frames: Vec<Vec<u8>>,
}

/// Sim episodes recorded as frames, back to back, while the scripted expert moves the arm.
pub fn record_frames(height: usize, width: usize, n: usize, seed: u64) -> Recorded {
    use dynamind_sim::camera::Camera;
    use dynamind_sim::env::Env;
    use dynamind_sim::expert::Expert;
    use dynamind_sim::rng::Rng;
    use dynamind_sim::tasks::{Task, TaskFamily};
    let cfg = dynamind_sim::default_config();
    let camera = Camera::new(height, width);
    let mut frames = Vec::with_capacity(n);
    let mut rng = Rng::new(seed);
    let mut instruction = String::new();
    let mut start = Vec::new();
    // Episodes back to back until `n` frames: the expert moves the arm, so frames change as in use.
    while frames.len() < n {
        let task = Task::sample(
            TaskFamily::ALL[frames.len() % TaskFamily::ALL.len()],
            &mut rng,
        );
        let mut env = Env::new(&cfg, &task, seed, camera);
        if instruction.is_empty() {
            instruction = task.instruction(0);
            start = env.world().joint_positions().to_vec();
        }
        let mut expert = Expert::new(&task, seed);
        let mut action = vec![0.0f32; dynamind_sim::action_dim(&cfg)];
        while frames.len() < n && !env.done() && env.steps() < env.max_steps() {
            let mut img = vec![0u8; camera.frame_len()];
            env.observe(&mut img);
            frames.push(img);
            expert.act_into(env.world(), &mut action);
            if env.step(&action).is_err() {
                break;
            }
        }
    }
    Recorded {
        instruction,
        start_joints: start,
        frames,
    }
}

fn peak_rss_kib() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    line.split_whitespace().nth(1)?.parse().ok()
}

/// The ONNX Runtime side of a run, when built with `ort-peer`.
#[cfg(feature = "ort-peer")]
struct Peer {
    env: ort::environment::Environment,
}

#[cfg(feature = "ort-peer")]
impl Peer {
    fn new(lib: &Path) -> anyhow::Result<Self> {
        Ok(Self {
            env: crate::peer::init(lib)?,
        })
    }
}

/// Without the feature there is no peer: `--ort-lib` is refused before any work.
#[cfg(not(feature = "ort-peer"))]
enum Peer {}

#[cfg(not(feature = "ort-peer"))]
impl Peer {
    fn new(lib: &Path) -> anyhow::Result<Self> {
        bail!(
            "--ort-lib {}: this dynamind was built without the ONNX Runtime peer; rebuild with \
             `cargo build --release -p dynamind-runtime --features ort-peer`",
            lib.display()
        )
    }
}

/// A loaded peer engine, or nothing without the feature.
#[cfg(feature = "ort-peer")]
type PeerEngine = crate::peer::PeerEngine;

#[cfg(not(feature = "ort-peer"))]
enum PeerEngine {}

#[cfg(not(feature = "ort-peer"))]
impl PeerEngine {
    fn reset(&mut self, _: &str) -> anyhow::Result<()> {
        match *self {}
    }
    fn step(&mut self, _: &[u8]) -> anyhow::Result<&[f32]> {
        match *self {}
    }
    fn step_from(&mut self, _: &[u8], _: &[f32]) -> anyhow::Result<&[f32]> {
        match *self {}
    }
    fn sample(&self, _: f64, _: &mut Series) {
        match *self {}
    }
}

#[cfg(feature = "ort-peer")]
impl crate::peer::PeerEngine {
    fn sample(&self, tick_us: f64, s: &mut Series) {
        let i = self.info();
        s.tick_us.push(tick_us);
        s.frame_us.push(i.frame_us);
        if i.reasoned {
            s.reason_us.push(i.reason_us);
        }
        s.act_us.push(i.act_us);
        s.window_closed.push(i.window_closed);
    }
}

fn load_peer(peer: &Peer, bundle: &Path) -> anyhow::Result<PeerEngine> {
    #[cfg(feature = "ort-peer")]
    {
        crate::peer::PeerEngine::load(&peer.env, bundle)
            .with_context(|| format!("loading {} on ONNX Runtime", bundle.display()))
    }
    #[cfg(not(feature = "ort-peer"))]
    {
        let _ = bundle;
        match *peer {}
    }
}

fn sample_tract(engine: &Engine, tick_us: f64, s: &mut Series) {
    let i = engine.info();
    s.tick_us.push(tick_us);
    s.frame_us.push(f64::from(i.frame_us));
    if i.reason_us > 0 {
        s.reason_us.push(f64::from(i.reason_us));
    }
    s.act_us.push(f64::from(i.act_us));
    s.window_closed.push(i.window_closed);
}

/// Measures one bundle (see the module docs).
fn bench_bundle(
    args: &BenchArgs,
    bundle: &Path,
    peer: Option<&Peer>,
) -> anyhow::Result<BundleReport> {
    let t0 = Instant::now();
    let mut engine =
        Engine::load(bundle).with_context(|| format!("loading bundle {}", bundle.display()))?;
    let startup_ms = t0.elapsed().as_secs_f64() * 1e3;
    let spec = engine.spec();
    let Recorded {
        instruction,
        start_joints: start_pose,
        frames,
    } = record_frames(
        usize::from(spec.image_height),
        usize::from(spec.image_width),
        args.frames,
        args.seed,
    );
    let frame = |t: usize| frames[t % frames.len()].as_slice();
    // The first tick steps from the sim arm's start pose (what `action_horizon > 1` bundles need),
    // every later one from the engine's own previous command.
    let warmup = args.warmup.max(1);
    engine.reset(&instruction)?;
    engine.step_from(frame(0), &start_pose)?;
    for t in 1..warmup {
        engine.step(frame(t))?;
    }
    let peak_rss_kib_tract = peak_rss_kib();

    let mut ort = None;
    let mut peer_startup_ms = None;
    if let Some(p) = peer {
        let t0 = Instant::now();
        let mut e = load_peer(p, bundle)?;
        peer_startup_ms = Some(t0.elapsed().as_secs_f64() * 1e3);
        e.reset(&instruction)?;
        e.step_from(frame(0), &start_pose)?;
        for t in 1..warmup {
            e.step(frame(t))?;
        }
        ort = Some(e);
    }

    let a = engine.action_dim();
    let mut tract_actions = vec![0.0f32; args.ticks * a];
    let mut ort_actions = vec![0.0f32; if ort.is_some() { args.ticks * a } else { 0 }];
    let mut ts = Series::default();
    let mut os = Series::default();
    let (mut own, mut inside, mut counted) = (0u64, 0u64, true);
    let mut start = 0;
    while start < args.ticks {
        let end = (start + BLOCK_TICKS).min(args.ticks);
        for t in start..end {
            let img = frame(warmup + t);
            let slot = &mut tract_actions[t * a..(t + 1) * a];
            let ((r, dt), counts) = count_allocs(|| {
                let t0 = Instant::now();
                let r = engine.step(img).map(|act| slot.copy_from_slice(act));
                (r, t0.elapsed())
            });
            r?;
            match counts {
                Some((o, i)) => {
                    own += o;
                    inside += i;
                }
                None => counted = false,
            }
            sample_tract(&engine, dt.as_secs_f64() * 1e6, &mut ts);
        }
        if let Some(e) = ort.as_mut() {
            for t in start..end {
                let img = frame(warmup + t);
                let t0 = Instant::now();
                let act = e.step(img)?;
                let dt = t0.elapsed().as_secs_f64() * 1e6;
                ort_actions[t * a..(t + 1) * a].copy_from_slice(act);
                e.sample(dt, &mut os);
            }
        }
        start = end;
    }
    let n = args.ticks as f64;
    let max_action_diff = ort.as_ref().map(|_| {
        tract_actions
            .iter()
            .zip(&ort_actions)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0f32, f32::max)
    });
    Ok(BundleReport {
        bundle: bundle.display().to_string(),
        precision: format!("{:?}", engine.precision()).to_lowercase(),
        startup_ms,
        peer_startup_ms,
        peak_rss_kib_tract,
        peak_rss_kib_end: peak_rss_kib(),
        own_allocs_per_tick: counted.then(|| own as f64 / n),
        tract_allocs_per_tick: counted.then(|| inside as f64 / n),
        tract: ts.summary(),
        ort: ort.as_ref().map(|_| os.summary()),
        max_action_diff,
        tract_series: ts,
        ort_series: ort.map(|_| os),
    })
}

fn ratio(a: f64, b: f64) -> String {
    if b > 0.0 && a > 0.0 {
        format!("{:.2}", a / b)
    } else {
        "-".into()
    }
}

/// The human-readable report of one run: per bundle distributions, then the tract/ORT ratio table.
pub fn format_report(reports: &[BundleReport]) -> String {
    let mut s = String::new();
    for r in reports {
        let mib =
            |k: Option<u64>| k.map_or("?".into(), |k| format!("{:.1} MiB", k as f64 / 1024.0));
        let allocs = |v: Option<f64>| v.map_or("not counted".into(), |v| format!("{v:.2}"));
        let _ = writeln!(
            s,
            "bundle {} ({}): start-up {:.0} ms{}, peak RSS {} (tract) / {} (end), allocations per tick: own {}, inside tract {}",
            r.bundle,
            r.precision,
            r.startup_ms,
            r.peer_startup_ms
                .map_or(String::new(), |m| format!(" (ORT sessions {m:.0} ms)")),
            mib(r.peak_rss_kib_tract),
            mib(r.peak_rss_kib_end),
            allocs(r.own_allocs_per_tick),
            allocs(r.tract_allocs_per_tick),
        );
        let _ = writeln!(
            s,
            "  {:<22} {:>5} {:>8} {:>8} {:>8} {:>8} {:>8} {:>8}",
            "µs", "n", "p50", "p90", "p99", "p99.9", "max", "sd"
        );
        let mut row = |name: &str, d: &Dist| {
            let _ = writeln!(
                s,
                "  {:<22} {:>5} {:>8.0} {:>8.0} {:>8.0} {:>8.0} {:>8.0} {:>8.1}",
                name, d.n, d.p50_us, d.p90_us, d.p99_us, d.p999_us, d.max_us, d.sd_us
            );
        };
        for (who, sum) in [("tract", Some(&r.tract)), ("ort", r.ort.as_ref())] {
            let Some(m) = sum else { continue };
            row(&format!("{who} tick"), &m.tick);
            row(&format!("{who} tick (window)"), &m.tick_window_closed);
            row(&format!("{who} tick (no window)"), &m.tick_no_window);
            row(&format!("{who} frame"), &m.frame);
            row(&format!("{who} reason"), &m.reason);
            row(&format!("{who} act"), &m.act);
        }
        if let Some(d) = r.max_action_diff {
            let _ = writeln!(s, "  max |action tract − action ORT| = {d:.2e}");
        }
    }
    if reports.iter().any(|r| r.ort.is_some()) {
        let _ = writeln!(
            s,
            "\ntract/ORT ratio of medians (same run, interleaved blocks of {BLOCK_TICKS} ticks; < 1 = tract faster)"
        );
        let _ = writeln!(
            s,
            "| bundle | frame | reason | act | tick | tick (window) | tick (no window) | tick p99 |"
        );
        let _ = writeln!(s, "|---|---|---|---|---|---|---|---|");
        for r in reports {
            let Some(o) = &r.ort else { continue };
            let t = &r.tract;
            let _ = writeln!(
                s,
                "| {} ({}) | {} | {} | {} | {} | {} | {} | {} |",
                Path::new(&r.bundle)
                    .file_name()
                    .map_or(r.bundle.clone(), |n| n.to_string_lossy().into_owned()),
                r.precision,
                ratio(t.frame.p50_us, o.frame.p50_us),
                ratio(t.reason.p50_us, o.reason.p50_us),
                ratio(t.act.p50_us, o.act.p50_us),
                ratio(t.tick.p50_us, o.tick.p50_us),
                ratio(t.tick_window_closed.p50_us, o.tick_window_closed.p50_us),
                ratio(t.tick_no_window.p50_us, o.tick_no_window.p50_us),
                ratio(t.tick.p99_us, o.tick.p99_us),
            );
        }
    }
    s
}

/// An SVG with the tick-latency histogram (left) and time series (right), tract and, if it ran,
/// ORT overlaid.
pub fn latency_svg(r: &BundleReport) -> String {
    let (w, h, pad) = (1000.0f64, 360.0f64, 50.0f64);
    let series: Vec<(&str, &str, &[f64])> =
        std::iter::once(("tract", "#1f77b4", r.tract_series.tick_us.as_slice()))
            .chain(
                r.ort_series
                    .iter()
                    .map(|s| ("ORT", "#d62728", s.tick_us.as_slice())),
            )
            .collect();
    // Axis up to the largest p99.9 so one outlier does not squash the plot; larger ones are clipped.
    let top = series
        .iter()
        .map(|(_, _, v)| Dist::of(v).p999_us)
        .fold(1.0f64, f64::max)
        * 1.05;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" font-size="12">"#
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    let _ = writeln!(
        s,
        r#"<text x="{}" y="18" text-anchor="middle">{} ({}) tick latency, µs</text>"#,
        w / 2.0,
        xml(&r.bundle),
        r.precision
    );
    let pw = (w - 3.0 * pad) / 2.0;
    let ph = h - 2.0 * pad;
    // Histogram: 60 bins over [0, top].
    let bins = 60usize;
    let counts: Vec<Vec<usize>> = series
        .iter()
        .map(|(_, _, v)| {
            let mut c = vec![0usize; bins];
            for &x in *v {
                let b = ((x / top) * bins as f64) as usize;
                c[b.min(bins - 1)] += 1;
            }
            c
        })
        .collect();
    let cmax = counts.iter().flatten().copied().max().unwrap_or(1).max(1) as f64;
    let (x0, y0) = (pad, pad + ph);
    axes(&mut s, x0, pad, pw, ph, top, "tick µs", "ticks");
    for (k, (name, colour, _)) in series.iter().enumerate() {
        for (b, &c) in counts[k].iter().enumerate() {
            let bw = pw / bins as f64;
            let bh = c as f64 / cmax * ph;
            let _ = writeln!(
                s,
                r#"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="{colour}" fill-opacity="0.5"/>"#,
                x0 + b as f64 * bw,
                y0 - bh,
                bw,
                bh
            );
        }
        let _ = writeln!(
            s,
            r#"<text x="{:.1}" y="{:.1}" fill="{colour}">{name}</text>"#,
            x0 + pw - 60.0,
            pad + 15.0 + 15.0 * k as f64
        );
    }
    // Time series.
    let x1 = 2.0 * pad + pw;
    let n = series
        .iter()
        .map(|(_, _, v)| v.len())
        .max()
        .unwrap_or(1)
        .max(1) as f64;
    axes(&mut s, x1, pad, pw, ph, n, "tick", "µs");
    for (_, colour, v) in &series {
        let mut pts = String::new();
        for (i, &y) in v.iter().enumerate() {
            let _ = write!(
                pts,
                "{:.1},{:.1} ",
                x1 + i as f64 / n * pw,
                y0 - (y.min(top) / top) * ph
            );
        }
        let _ = writeln!(
            s,
            r#"<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="0.7"/>"#
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{x1}" y="{}" font-size="10">y axis 0–{top:.0} µs (values above are clipped)</text>"#,
        h - 8.0
    );
    s.push_str("</svg>\n");
    s
}

#[allow(clippy::too_many_arguments)]
fn axes(s: &mut String, x: f64, y: f64, w: f64, h: f64, xmax: f64, xlabel: &str, ylabel: &str) {
    let _ = writeln!(
        s,
        r#"<rect x="{x}" y="{y}" width="{w}" height="{h}" fill="none" stroke="black"/>"#
    );
    for i in 0..=4 {
        let fx = x + w * f64::from(i) / 4.0;
        let _ = writeln!(
            s,
            r#"<text x="{fx:.1}" y="{:.1}" text-anchor="middle" font-size="10">{:.0}</text>"#,
            y + h + 14.0,
            xmax * f64::from(i) / 4.0
        );
    }
    let _ = writeln!(
        s,
        r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{xlabel}</text><text x="{:.1}" y="{:.1}">{ylabel}</text>"#,
        x + w / 2.0,
        y + h + 30.0,
        x,
        y - 5.0
    );
}

fn xml(text: &str) -> String {
    text.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

fn svg_name(bundle: &str) -> String {
    let base = Path::new(bundle)
        .file_name()
        .map_or("bundle".into(), |n| n.to_string_lossy().into_owned());
    format!("{base}-latency.svg")
}

/// `dynamind bench`: measures every `--bundle`, prints the report and writes the files.
pub fn run_cli(args: &BenchArgs) -> anyhow::Result<ExitCode> {
    args.validate()?;
    let peer = args.ort_lib.as_deref().map(Peer::new).transpose()?;
    let mut reports = Vec::with_capacity(args.bundle.len());
    for b in &args.bundle {
        reports.push(bench_bundle(args, b, peer.as_ref())?);
    }
    print!("{}", format_report(&reports));
    if let Some(out) = &args.out {
        std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
        let doc = serde_json::json!({
            "ticks": args.ticks,
            "warmup": args.warmup,
            "frames": args.frames,
            "seed": args.seed,
            "block_ticks": BLOCK_TICKS,
            "ort_lib": args.ort_lib.as_ref().map(|p| p.display().to_string()),
            "bundles": reports,
        });
        let json = out.join("bench.json");
        std::fs::write(&json, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", json.display()))?;
        for r in &reports {
            let path = out.join(svg_name(&r.bundle));
            std::fs::write(&path, latency_svg(r))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        println!("wrote {} and the latency SVGs", json.display());
    }
    Ok(ExitCode::SUCCESS)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn percentiles_are_nearest_rank() {
        let v: Vec<f64> = (1..=1000).map(f64::from).collect();
        let d = Dist::of(&v);
        assert_eq!(
            (d.p50_us, d.p90_us, d.p99_us, d.p999_us, d.max_us),
            (500.0, 900.0, 990.0, 999.0, 1000.0)
        );
        assert!((d.mean_us - 500.5).abs() < 1e-9);
        assert_eq!(Dist::of(&[]), Dist::default());
    }

    #[test]
    fn window_ticks_are_split_from_the_others() {
        let s = Series {
            tick_us: vec![1.0, 10.0, 2.0, 20.0],
            window_closed: vec![false, true, false, true],
            ..Series::default()
        };
        let m = s.summary();
        assert_eq!(m.tick_window_closed.max_us, 20.0);
        assert_eq!(m.tick_no_window.max_us, 2.0);
        assert_eq!(m.tick.n, 4);
    }

    #[test]
    fn recorded_frames_change_as_the_arm_moves() {
        let Recorded {
            instruction,
            start_joints,
            frames,
        } = record_frames(64, 64, 40, 3);
        assert!(!instruction.is_empty());
        assert_eq!(start_joints.len(), 3, "one start position per sim joint");
        assert_eq!(frames.len(), 40);
        assert!(frames.iter().all(|f| f.len() == 3 * 64 * 64));
        assert!(
            frames.windows(2).any(|w| w[0] != w[1]),
            "the sim camera saw no motion"
        );
    }

    /// A random-weight tiny-spec bundle exported at `precision` into `dir/bundle`.
    fn tiny_bundle(dir: &Path, precision: dynamind_firmware_config::model::Precision) -> PathBuf {
        use dynamind_exporter::{CalibrationSource, ExportOptions, export, fixture};
        let run = dir.join("run");
        let bundle = dir.join("bundle");
        fixture::random_run(&run, &fixture::tiny_spec(), 5).unwrap();
        let opts = ExportOptions {
            precision,
            latency_runs: 0,
            calibration: Some(CalibrationSource::GoldenFrames),
            ..ExportOptions::default()
        };
        export(&run, &bundle, &opts).unwrap();
        bundle
    }

    fn args(bundle: PathBuf, out: Option<PathBuf>, ort_lib: Option<PathBuf>) -> BenchArgs {
        BenchArgs {
            bundle: vec![bundle],
            ticks: 40,
            warmup: 8,
            frames: 16,
            seed: 2,
            out,
            ort_lib,
        }
    }

    #[test]
    fn a_real_run_reports_every_tick_and_writes_json_and_svg() {
        let dir = tempfile::tempdir().unwrap();
        let bundle = tiny_bundle(dir.path(), dynamind_firmware_config::model::Precision::Fp32);
        let out = dir.path().join("out");
        let a = args(bundle.clone(), Some(out.clone()), None);
        run_cli(&a).unwrap();
        let r = bench_bundle(&a, &bundle, None).unwrap();
        assert_eq!(r.tract.tick.n, 40);
        // Tiny spec: window C = 2, so every other tick closes a window and runs the reasoner.
        assert_eq!(r.tract.tick_window_closed.n, 20);
        assert_eq!(r.tract.reason.n, 20);
        assert!(r.tract.tick.p50_us > 0.0 && r.tract.tick.max_us >= r.tract.tick.p999_us);
        assert!(r.startup_ms > 0.0);
        assert!(r.ort.is_none() && r.max_action_diff.is_none());
        // The lib's test binary does not install CountingAlloc, so nothing may be claimed.
        assert_eq!(r.own_allocs_per_tick, None);
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("bench.json")).unwrap())
                .unwrap();
        assert_eq!(json["bundles"][0]["tract"]["tick"]["n"], 40);
        let svg = std::fs::read_to_string(out.join("bundle-latency.svg")).unwrap();
        assert!(
            svg.starts_with("<svg") && svg.contains("<polyline"),
            "{svg:.200}"
        );
    }

    #[test]
    fn an_unusable_ort_lib_is_refused_naming_the_path() {
        let e = match Peer::new(Path::new("/nonexistent/libonnxruntime.so")) {
            Ok(_) => panic!("a missing library was accepted"),
            Err(e) => format!("{e:#}"),
        };
        assert!(e.contains("/nonexistent/libonnxruntime.so"), "{e}");
        // Without the feature the message says how to rebuild; with it, how to install.
        let hint = if cfg!(feature = "ort-peer") {
            "install-onnxruntime.sh"
        } else {
            "--features ort-peer"
        };
        assert!(e.contains(hint), "{e}");
    }

    /// Needs ORT_DYLIB_PATH (scripts/install-onnxruntime.sh prints it); .ci/run sets it.
    #[cfg(feature = "ort-peer")]
    #[test]
    fn the_ort_peer_computes_the_same_actions_as_tract() {
        let lib = std::env::var_os("ORT_DYLIB_PATH")
            .expect("set ORT_DYLIB_PATH to libonnxruntime.so (scripts/install-onnxruntime.sh)");
        let dir = tempfile::tempdir().unwrap();
        let bundle = tiny_bundle(dir.path(), dynamind_firmware_config::model::Precision::Fp32);
        let a = args(bundle.clone(), None, Some(PathBuf::from(&lib)));
        let peer = Peer::new(Path::new(&lib)).unwrap();
        let r = bench_bundle(&a, &bundle, Some(&peer)).unwrap();
        let ort = r.ort.expect("peer ran");
        assert_eq!(ort.tick.n, 40);
        assert_eq!(ort.reason.n, r.tract.reason.n, "same reason schedule");
        let diff = r.max_action_diff.unwrap();
        assert!(diff < 1e-4, "fp32 tract and ORT actions differ by {diff}");
    }

    #[test]
    fn bad_flags_are_refused_with_the_flag_name() {
        let args = BenchArgs {
            bundle: vec![PathBuf::from("/nonexistent")],
            ticks: 10,
            warmup: 0,
            frames: 4,
            seed: 1,
            out: None,
            ort_lib: None,
        };
        let e = args.validate().unwrap_err().to_string();
        assert!(e.contains("--bundle /nonexistent"), "{e}");
        let e = BenchArgs { ticks: 0, ..args }
            .validate()
            .unwrap_err()
            .to_string();
        assert!(e.contains("--ticks"), "{e}");
    }
}
