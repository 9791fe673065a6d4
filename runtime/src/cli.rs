//! The `dynamind` command line: raw flags → validated inputs → one of the commands.

use anyhow::{Context as _, bail};
use clap::{Parser, Subcommand};
use dynamind_firmware_config::DeviceConfig;
use dynamind_runtime::camera::{CameraOptions, V4l2Source};
use dynamind_runtime::can::recorder::{self, Recorder};
use dynamind_runtime::can::shared::SharedBus;
use dynamind_runtime::can::virtual_bus::VirtualBus;
use dynamind_runtime::can::{Bus, Frame};
use dynamind_runtime::control::{ControlLoop, MonotonicClock, Pacing, SimClock, percentile_us};
use dynamind_runtime::demo::{self, DemoOptions};
use dynamind_runtime::engine::Engine;
use dynamind_runtime::frames::{FrameRing, FrameSource, PngDirSource, SimCameraStream};
use dynamind_runtime::heartbeat::{self, LoopStatus};
use dynamind_sim::tasks::TaskFamily;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

#[derive(Parser, Debug)]
#[command(
    name = "dynamind",
    version,
    about = "DynaMind Edge runtime: a DynaMind policy driving a robot arm over CAN."
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// The bundled model drives the sim arm over the in-process virtual CAN bus for a few tasks,
    /// then prints success per task, ticks and latency percentiles.
    Demo {
        /// Model bundle directory (manifest.json + ONNX graphs); default: the demo bundle built
        /// into this binary (runtime/bundles/demo-int8).
        #[arg(long)]
        bundle: Option<PathBuf>,
        /// Episodes per task family.
        #[arg(long, default_value_t = 4)]
        episodes: usize,
        /// Base seed of the episodes (tasks and worlds derive from it).
        #[arg(long, default_value_t = 1000)]
        seed: u64,
        /// Only these task families (comma-separated, e.g. `reach,push`); default all.
        #[arg(long, value_delimiter = ',')]
        families: Vec<String>,
        /// Write every CAN frame the runtime sent and received, in candump -L format.
        #[arg(long)]
        candump: Option<PathBuf>,
        /// Write one JSON line per control tick (score, window closes, goal, command, timings).
        #[arg(long)]
        trace: Option<PathBuf>,
        /// Write the per-episode results as JSON.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// Drive a real arm: the device config's CAN interface (SocketCAN) and a frame source.
    Run {
        /// Device configuration (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Directory of PNG camera frames (read in name order, looped), until a V4L2 source exists.
        #[arg(long, conflicts_with = "sim_camera")]
        frames: Option<PathBuf>,
        /// The sim firmware's camera: the Unix socket of `dynamind-sim firmware --camera-socket`
        /// (waits up to 60 s for it); the run ends when its stream ends (the episode is over).
        #[arg(long)]
        sim_camera: Option<PathBuf>,
        /// V4L2 camera device, e.g. /dev/video0: YUYV at the offered size closest to the model's,
        /// asked for `control.rate_hz`, resampled to the model's H×W.
        #[arg(long, conflicts_with_all = ["frames", "sim_camera"])]
        camera: Option<PathBuf>,
        /// Follow this instruction instead of the config's `model.instruction`.
        #[arg(long)]
        instruction: Option<String>,
        /// What starts a tick: `clock` (every 1/rate_hz s) or `camera` (each new frame; without
        /// one for 1/rate_hz s the loop ticks anyway and holds).
        #[arg(long, default_value = "clock", value_parser = ["clock", "camera"])]
        pace: String,
        /// Stop after this many ticks (default: until SIGINT/SIGTERM).
        #[arg(long)]
        ticks: Option<u64>,
        /// Write every CAN frame sent and received, in candump -L format.
        #[arg(long)]
        candump: Option<PathBuf>,
        /// Write one JSON line per control tick.
        #[arg(long)]
        trace: Option<PathBuf>,
    },
    /// Validate a device config and its bundle, run the model once on a blank frame and print the
    /// CAN frames the runtime would send.
    Check {
        /// Device configuration (TOML).
        #[arg(long)]
        config: PathBuf,
    },
    /// Measure the engine on recorded sim frames: tick latency percentiles, jitter, start-up,
    /// peak RSS, allocations per tick; with --ort-lib also the ONNX Runtime peer and the ratios.
    Bench(dynamind_runtime::bench::BenchArgs),
    /// Read a candump -L log, decode it with the protocol, and optionally send it again.
    Replay {
        /// The candump log.
        file: PathBuf,
        /// Decode frames with this device config's protocol ids.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Send the frames onto this device config's SocketCAN interface, with the original timing.
        #[arg(long, requires = "config")]
        send: bool,
    },
}

/// Parses the command line and runs the command.
pub fn run() -> anyhow::Result<ExitCode> {
    match Cli::parse().command {
        Command::Demo {
            bundle,
            episodes,
            seed,
            families,
            candump,
            trace,
            json,
        } => {
            let families = families
                .iter()
                .map(|f| {
                    f.parse::<TaskFamily>()
                        .map_err(|e| anyhow::anyhow!("--families {f:?}: {e}"))
                })
                .collect::<anyhow::Result<Vec<_>>>()?;
            demo_cmd(
                bundle.as_deref(),
                DemoOptions {
                    episodes_per_task: episodes,
                    seed,
                    families,
                },
                candump,
                trace,
                json,
            )
        }
        Command::Run {
            config,
            frames,
            sim_camera,
            camera,
            instruction,
            pace,
            ticks,
            candump,
            trace,
        } => {
            // (clap refuses more than one at once.)
            let source = match (frames, sim_camera, camera) {
                (Some(dir), _, _) => Some(CameraChoice::PngDir(dir)),
                (None, Some(sock), _) => Some(CameraChoice::SimStream(sock)),
                (None, None, Some(dev)) => Some(CameraChoice::V4l2(dev)),
                (None, None, None) => None,
            };
            let pacing = if pace == "camera" {
                Pacing::Camera
            } else {
                Pacing::Clock
            };
            run_cmd(&config, source, instruction, pacing, ticks, candump, trace)
        }
        Command::Check { config } => check_cmd(&config),
        Command::Replay { file, config, send } => replay_cmd(&file, config.as_deref(), send),
        Command::Bench(args) => dynamind_runtime::bench::run_cli(&args),
    }
}

fn create(path: &Path) -> anyhow::Result<BufWriter<std::fs::File>> {
    Ok(BufWriter::new(std::fs::File::create(path).with_context(
        || format!("cannot create {}", path.display()),
    )?))
}

fn load_bundle(dir: &Path) -> anyhow::Result<Engine> {
    if !dir.join("manifest.json").exists() {
        bail!(
            "model bundle {} not found (no manifest.json). Make it with `scripts/make-demo-bundle.sh` \
             (sim record → train → export), or pass --bundle DIR",
            dir.display()
        );
    }
    Engine::load(dir).with_context(|| format!("loading bundle {}", dir.display()))
}

fn demo_cmd(
    bundle: Option<&Path>,
    opts: DemoOptions,
    candump: Option<PathBuf>,
    trace: Option<PathBuf>,
    json: Option<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let cfg = dynamind_sim::default_config();
    let (mut engine, bundle) = match bundle {
        Some(dir) => (load_bundle(dir)?, dir.display().to_string()),
        None => (
            Engine::load_embedded().context("loading the built-in demo bundle")?,
            "built-in demo-int8".to_string(),
        ),
    };
    let spec = engine.spec();
    println!(
        "bundle {} ({:?}, {:?}, D={} C={} K={} L={}), {} episodes per task family, seed {}",
        bundle,
        engine.precision(),
        spec.variant,
        spec.embed_dim,
        spec.window,
        spec.max_windows,
        spec.context,
        opts.episodes_per_task,
        opts.seed
    );
    let mut candump_out = candump.as_deref().map(create).transpose()?;
    let mut trace_out = trace.as_deref().map(create).transpose()?;
    let started = std::time::Instant::now();
    let report = demo::run(
        &cfg,
        &mut engine,
        &opts,
        candump_out.as_mut().map(|w| w as &mut dyn Write),
        trace_out.as_mut().map(|w| w as &mut dyn Write),
        |e| {
            println!(
                "  {:<40} seed {:>20}  {:>4} ticks  {}",
                e.task,
                e.seed,
                e.ticks,
                if e.success { "success" } else { "fail" }
            )
        },
    )?;
    for (w, p) in [(candump_out, &candump), (trace_out, &trace)] {
        if let (Some(mut w), Some(p)) = (w, p) {
            w.flush()
                .with_context(|| format!("writing {}", p.display()))?;
        }
    }
    print!("{}", report.summary());
    println!("wall time {:.1} s", started.elapsed().as_secs_f64());
    if let Some(path) = json {
        let eps: Vec<_> = report
            .episodes
            .iter()
            .map(|e| {
                serde_json::json!({"family": e.family.name(), "task": e.task, "instruction": e.instruction,
                    "seed": e.seed, "success": e.success, "subtasks_done": e.subtasks_done, "ticks": e.ticks})
            })
            .collect();
        let doc = serde_json::json!({"bundle": bundle, "success_rate": report.success_rate(), "episodes": eps});
        std::fs::write(&path, serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// Loads a config and resolves its bundle path (relative to the config file).
fn load_config(path: &Path) -> anyhow::Result<(DeviceConfig, PathBuf)> {
    let cfg = dynamind_firmware_config::load::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
    let bundle = Path::new(cfg.model.bundle.as_str());
    let bundle = if bundle.is_relative() {
        path.parent().unwrap_or(Path::new(".")).join(bundle)
    } else {
        bundle.to_path_buf()
    };
    Ok((cfg, bundle))
}

fn engine_for(cfg: &DeviceConfig, bundle: &Path) -> anyhow::Result<Engine> {
    let mut engine = load_bundle(bundle)?;
    let joints = usize::from(engine.spec().joints);
    if joints != cfg.arm.joints.len() {
        bail!(
            "bundle {} drives {joints} joints but the config's [[arm.joints]] has {}",
            bundle.display(),
            cfg.arm.joints.len()
        );
    }
    engine.reset(cfg.model.instruction.as_str())?;
    Ok(engine)
}

fn check_cmd(config: &Path) -> anyhow::Result<ExitCode> {
    let (cfg, bundle) = load_config(config)?;
    println!(
        "config {}: valid ({} joints, {} Hz, CAN {} {:?})",
        config.display(),
        cfg.arm.joints.len(),
        cfg.control.rate_hz,
        cfg.can.interface,
        cfg.can.mode
    );
    let engine = engine_for(&cfg, &bundle)?;
    println!(
        "bundle {}: SHA-256 and shapes match the spec ({:?}, {:?})",
        bundle.display(),
        engine.precision(),
        engine.spec().variant
    );
    // One tick on a blank frame, with a stand-in arm reporting every joint at the middle of its range.
    let bus = VirtualBus::new();
    let mut arm = bus.endpoint();
    let mut sent = Vec::new();
    let mut lp = ControlLoop::new(
        &cfg,
        Recorder::with_clock(bus.endpoint(), &mut sent, cfg.can.interface.as_str(), || 0),
        engine,
    );
    for (i, j) in cfg.arm.joints.iter().enumerate() {
        use dynamind_firmware_config::protocol::{JointFeedbackRepr, MAX_PAYLOAD, Message};
        let mid = 0.5 * (j.min_position_rad + j.max_position_rad);
        let msg = Message::JointFeedback {
            joint: i as u8,
            repr: JointFeedbackRepr {
                position_lsb: j.rad_to_lsb(mid),
                velocity_mrad_s: 0,
                sequence: 0,
                status: 1,
            },
        };
        let mut buf = [0u8; MAX_PAYLOAD];
        let (id, len) = msg.encode(&cfg, &mut buf).context("encoding feedback")?;
        arm.send(&Frame::from_raw(id, cfg.extended_ids(), &buf[..len]).context("feedback id")?)?;
    }
    let mut ring = FrameRing::new(lp.policy_mut().image_len());
    let (mut writer, mut reader) = ring.split();
    writer
        .write::<()>(1, |b| {
            b.fill(0);
            Ok(())
        })
        .ok();
    let report = lp.tick(0, &mut SimClock::new(), &mut reader);
    let mut clock = SimClock::new();
    lp.shutdown(&mut clock);
    drop(lp);
    println!(
        "first tick ({:?}): rx = the stand-in arm's feedback, tx = what the runtime sends (then its shutdown):",
        report.mode
    );
    let text = String::from_utf8_lossy(&sent);
    for line in text.lines() {
        let entry = recorder::parse_line(line).map_err(|e| anyhow::anyhow!("internal: {e}"))?;
        use dynamind_firmware_config::config::FrameRole;
        let dir = match cfg.role_of(entry.frame.raw_id()) {
            Some(
                FrameRole::JointFeedback(_) | FrameRole::GripperFeedback | FrameRole::ArmHeartbeat,
            ) => "rx",
            _ => "tx",
        };
        println!("  {dir} {}  {}", line, describe(&cfg, &entry.frame));
    }
    Ok(ExitCode::SUCCESS)
}

fn describe(cfg: &DeviceConfig, frame: &Frame) -> String {
    use embedded_can::Frame as _;
    match dynamind_firmware_config::protocol::Message::decode(
        cfg,
        frame.raw_id(),
        frame.is_extended(),
        frame.data(),
    ) {
        Ok(m) => format!("{m:?}"),
        Err(e) => format!("<{e}>"),
    }
}

fn replay_cmd(file: &Path, config: Option<&Path>, send: bool) -> anyhow::Result<ExitCode> {
    let text =
        std::fs::read_to_string(file).with_context(|| format!("cannot read {}", file.display()))?;
    let entries = recorder::parse_log(&text).with_context(|| format!("{}", file.display()))?;
    let cfg = config.map(load_config).transpose()?.map(|(c, _)| c);
    let mut bad = 0;
    for e in &entries {
        match &cfg {
            Some(cfg) => {
                let d = describe(cfg, &e.frame);
                bad += usize::from(d.starts_with('<'));
                println!("{e}  {d}");
            }
            None => println!("{e}"),
        }
    }
    let span_us = entries.last().map_or(0, |l| l.time_us - entries[0].time_us);
    println!(
        "{} frames over {:.3} s, {} that do not decode",
        entries.len(),
        span_us as f64 * 1e-6,
        bad
    );
    if send {
        let cfg = cfg.context("--send needs --config")?;
        let mut bus = open_socketcan(&cfg)?;
        let t0 = std::time::Instant::now();
        let n = recorder::replay(&entries, &mut bus, |dt| {
            let due = std::time::Duration::from_micros(dt);
            if let Some(wait) = due.checked_sub(t0.elapsed()) {
                std::thread::sleep(wait);
            }
        })?;
        println!("sent {n} frames on {}", cfg.can.interface);
    }
    Ok(if bad > 0 {
        ExitCode::from(3)
    } else {
        ExitCode::SUCCESS
    })
}

#[cfg(dynamind_socketcan)]
fn open_socketcan(cfg: &DeviceConfig) -> anyhow::Result<impl Bus> {
    dynamind_runtime::can::socketcan::SocketCanBus::open_for_controller(cfg)
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("opening SocketCAN interface {}", cfg.can.interface))
}

#[cfg(not(dynamind_socketcan))]
fn open_socketcan(cfg: &DeviceConfig) -> anyhow::Result<VirtualBus> {
    bail!(
        "SocketCAN backend not built: this dynamind has no runtime/src/can/socketcan.rs, so it cannot open {}",
        cfg.can.interface
    )
}

/// Where `dynamind run` gets its frames.
enum CameraChoice {
    /// `--frames DIR`.
    PngDir(PathBuf),
    /// `--sim-camera SOCKET`.
    SimStream(PathBuf),
    /// `--camera /dev/videoN`.
    V4l2(PathBuf),
}

fn run_cmd(
    config: &Path,
    camera: Option<CameraChoice>,
    instruction: Option<String>,
    pacing: Pacing,
    ticks: Option<u64>,
    candump: Option<PathBuf>,
    trace: Option<PathBuf>,
) -> anyhow::Result<ExitCode> {
    let (cfg, bundle) = load_config(config)?;
    let Some(camera) = camera else {
        bail!(
            "no camera: pass --camera /dev/videoN (V4L2), --frames DIR (a directory of PNG frames) or --sim-camera SOCKET"
        );
    };
    let mut engine = engine_for(&cfg, &bundle)?;
    // Warm up: the first run of each graph is several times slower (lazy initialisation, cold
    // caches), and on the arm it would be a missed deadline. One step on a blank frame, then a
    // reset, so the first real tick starts from empty rings (and its output, stepped from an
    // arbitrary zero pose, is thrown away).
    let zeros = vec![0.0f32; usize::from(engine.spec().joints)];
    engine
        .step_from(&vec![0u8; engine.image_len()], &zeros)
        .context("warm-up step on a blank frame")?;
    let text = instruction
        .as_deref()
        .unwrap_or(cfg.model.instruction.as_str());
    engine
        .reset(text)
        .with_context(|| format!("instruction {text:?}"))?;
    let spec = engine.spec();
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let mut source: Box<dyn FrameSource + Send> = match &camera {
        CameraChoice::PngDir(dir) => {
            let mut s = PngDirSource::open(dir, h, w, true)?;
            // Fail on a bad first frame now, not inside the loop.
            let mut probe = vec![0u8; engine.image_len()];
            s.capture(&mut probe).context("reading the first frame")?;
            Box::new(s)
        }
        CameraChoice::SimStream(sock) => Box::new(
            SimCameraStream::connect(sock, h, w, std::time::Duration::from_secs(60))
                .context("--sim-camera")?,
        ),
        CameraChoice::V4l2(dev) => {
            let opts = CameraOptions {
                frame_rate_hz: Some(cfg.control.rate_hz),
                ..CameraOptions::default()
            };
            let mut cam = V4l2Source::open_with(dev, h, w, &opts)?;
            // A camera that opens but never delivers fails here, not inside the loop.
            let mut probe = vec![0u8; engine.image_len()];
            cam.capture_frame(&mut probe)
                .context("reading the first frame")?;
            let n = cam.negotiated();
            println!(
                "camera {}: {} {:?}, {} {}x{} at {}, resampled to {w}x{h}",
                dev.display(),
                n.driver,
                n.card,
                n.fourcc,
                n.width_px,
                n.height_px,
                n.frame_rate_hz
                    .map_or("the driver's rate".into(), |hz| format!("{hz:.1} Hz"))
            );
            Box::new(cam)
        }
    };
    let bus = open_socketcan(&cfg)?;
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, Arc::clone(&stop))
            .context("installing signal handlers")?;
    }
    let mut candump_out = candump.as_deref().map(create).transpose()?;
    let trace_out = trace.as_deref().map(create).transpose()?;
    let iface = cfg.can.interface.to_string();
    let period = std::time::Duration::from_micros(u64::from(cfg.control.period_us()));
    let mut ring = FrameRing::new(engine.image_len());
    let (mut writer, mut reader) = ring.split();
    let capture_failed = AtomicBool::new(false);
    let camera_ended = AtomicBool::new(false);
    let status = Arc::new(LoopStatus::new());
    let hb_stop = AtomicBool::new(false);
    let stats = std::thread::scope(|s| -> anyhow::Result<_> {
        let stop_ref = &stop;
        let failed = &capture_failed;
        let ended = &camera_ended;
        s.spawn(move || {
            let mut clock = MonotonicClock::new();
            use dynamind_runtime::control::Clock as _;
            let paced = source.paced();
            while !stop_ref.load(Ordering::Relaxed) {
                let t = clock.now_us() + 1;
                let mut more = true;
                match writer.write(t, |b| source.capture(b).map(|m| more = m)) {
                    Ok(_) if !more => {
                        // The end of a finite stream (the sim's episode is over): stop the arm.
                        ended.store(true, Ordering::Relaxed);
                        stop_ref.store(true, Ordering::Relaxed);
                        return;
                    }
                    Ok(false) if paced => {
                        // Every buffer waits for the loop, so nothing was captured: a paced
                        // source would spin here. The camera keeps filling its own queue.
                        std::thread::sleep(period / 10);
                    }
                    Ok(_) => {}
                    Err(e) => {
                        eprintln!("dynamind: camera: {e:#}; holding");
                        failed.store(true, Ordering::Relaxed);
                        return;
                    }
                }
                if !paced {
                    std::thread::sleep(period);
                }
            }
        });
        let bus: Box<dyn Bus + Send + '_> = match candump_out.as_mut() {
            Some(w) => Box::new(Recorder::new(bus, w, &iface)),
            None => Box::new(bus),
        };
        // One bus, two senders: the loop and the heartbeat thread, both through the recorder.
        let shared = SharedBus::new(bus);
        let mut hb_bus = shared.handle();
        let hb_status = Arc::clone(&status);
        let (cfg_ref, hb_stop_ref) = (&cfg, &hb_stop);
        let hb = s.spawn(move || {
            heartbeat::run(
                cfg_ref,
                &hb_status,
                &mut hb_bus,
                &mut MonotonicClock::new(),
                hb_stop_ref,
            )
        });
        let mut lp =
            ControlLoop::new(&cfg, shared, &mut engine).with_heartbeat_thread(Arc::clone(&status));
        if let Some(t) = trace_out {
            lp = lp.with_trace(t);
        }
        let mut clock = MonotonicClock::new();
        lp.run_paced(pacing, &mut clock, &mut reader, &stop, ticks);
        if !stop.load(Ordering::Relaxed) {
            // Reached --ticks: stop the arm the same way a signal does.
            lp.shutdown(&mut clock);
        }
        stop.store(true, Ordering::Relaxed);
        hb_stop.store(true, Ordering::Relaxed);
        let _ = hb.join();
        let lat = lp.latencies_us().to_vec();
        Ok((
            *lp.stats(),
            lat,
            reader.stale(),
            reader.dropped(),
            reader.taken(),
        ))
    })?;
    if let Some(mut w) = candump_out {
        w.flush().context("writing the candump log")?;
    }
    let (st, lat, stale, dropped, taken) = stats;
    println!(
        "ticks {}, late {}, skipped periods {}, no-frame {}, frames used {taken}, stale frames {stale}, dropped frames {dropped}, feedback-timeout ticks {}, bus-down ticks {}, e-stops {} ({} stopped a tick's commands), malformed {}, sent {}, send errors {}; heartbeats {} (send errors {}, loop stalls {}); tick µs p50 {} p99 {} max {}",
        st.ticks,
        st.late_ticks,
        st.skipped_periods,
        st.no_frame_ticks,
        st.feedback_timeout_ticks,
        st.bus_down_ticks,
        st.estops,
        st.estops_before_send,
        st.malformed_frames,
        st.frames_sent,
        st.send_errors,
        status.beats() + st.heartbeats,
        status.send_errors(),
        status.stalls(),
        percentile_us(&lat, 50.0),
        percentile_us(&lat, 99.0),
        percentile_us(&lat, 100.0)
    );
    if camera_ended.load(Ordering::Relaxed) {
        println!("the camera stream ended: stopped");
    }
    if capture_failed.load(Ordering::Relaxed) {
        bail!("the camera failed during the run (see above)");
    }
    Ok(ExitCode::SUCCESS)
}
