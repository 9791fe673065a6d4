//! Command-line parsing and the subcommands (validated flags first, then work).

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use dynamind_firmware_config::DeviceConfig;
use dynamind_sim::camera::Camera;
use dynamind_sim::dataset::{self, Split};
use dynamind_sim::tasks::{Task, TaskFamily};
use dynamind_sim::world::World;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::sync::atomic::AtomicBool;

#[derive(Debug, Parser)]
#[command(
    name = "dynamind-sim",
    version,
    about = "DynaMind Edge simulated arm, camera, expert and firmware stand-in"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Record scripted-expert demonstrations into a data set directory (docs/CONTRACTS.md §1).
    Record {
        /// Task families to cycle through, comma-separated: reach, pick_place_bin,
        /// pick_place_zone, push, composite (default: all).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "reach,pick_place_bin,pick_place_zone,push,composite"
        )]
        tasks: Vec<String>,
        /// Number of episodes.
        #[arg(long)]
        episodes: usize,
        /// Base seed; the same seed and flags give byte-identical files.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory (created if missing).
        #[arg(long)]
        out: PathBuf,
        /// Image height in pixels (8 to 256).
        #[arg(long, default_value_t = 64)]
        height: usize,
        /// Image width in pixels (8 to 256).
        #[arg(long, default_value_t = 64)]
        width: usize,
        /// Instruction phrasings to use: `train` or `held-out`.
        #[arg(long, default_value = "train")]
        split: String,
        /// Device config (joint count, limits, rate); default: the example arm.
        #[arg(long)]
        config: Option<PathBuf>,
        /// Recovery demonstrations: the share of episodes (0 to 1) that start with a decoy
        /// heading for a block the instruction does not name before the expert takes over
        /// (the decoy's ticks are marked `detour_ticks` in the index). 0: plain demonstrations.
        #[arg(long, default_value_t = 0.0)]
        detour_prob: f32,
        /// Detour length in ticks, `MIN,MAX` (drawn uniformly per episode).
        #[arg(long, value_delimiter = ',', default_values_t = [3, 12])]
        detour_ticks: Vec<usize>,
        /// Recovery demonstrations of a missed grasp: the share of pick-and-place episodes
        /// (0 to 1) whose first close is a fumbler's, aiming beside the block, before the expert
        /// re-opens and grasps (the fumbler's ticks are marked `detour_ticks`). 0: none.
        #[arg(long, default_value_t = 0.0)]
        fumble_prob: f32,
        /// How far beside the block the fumbler aims, `MIN,MAX` in mm (drawn uniformly).
        #[arg(long, value_delimiter = ',', default_values_t = dataset::Fumbles::DEFAULT_OFFSET_MM)]
        fumble_offset_mm: Vec<f32>,
    },
    /// Draw one recorded episode file as a PNG strip (`.png`) or a GIF animation (`.gif`).
    Render {
        /// An `ep_NNNNN.safetensors` file.
        #[arg(long)]
        episode: PathBuf,
        /// Output file; the extension picks the format.
        #[arg(long)]
        out: PathBuf,
        /// PNG: show every N-th frame (the last is always shown).
        #[arg(long, default_value_t = 4)]
        every: usize,
        /// PNG: frames per row.
        #[arg(long, default_value_t = 12)]
        per_row: usize,
        /// Pixel scale factor (1 to 16).
        #[arg(long, default_value_t = 2)]
        scale: usize,
    },
    /// Run the expert on seeded episodes of each family and print its success rate.
    ExpertEval {
        /// Episodes per family.
        #[arg(long, default_value_t = 200)]
        episodes: usize,
        /// Base seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Families to evaluate (default: all).
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "reach,pick_place_bin,pick_place_zone,push,composite"
        )]
        tasks: Vec<String>,
        /// Exit non-zero if any family is below this success rate (0 to 1).
        #[arg(long, default_value_t = 0.98)]
        min_success: f64,
        /// Device config; default: the example arm.
        #[arg(long)]
        config: Option<PathBuf>,
    },
    /// Run the arm firmware stand-in on a SocketCAN interface until SIGINT/SIGTERM.
    Firmware {
        /// SocketCAN interface, e.g. vcan0.
        #[arg(long)]
        iface: String,
        /// Device config (TOML).
        #[arg(long)]
        config: PathBuf,
        /// Task whose scene the simulated arm works in, e.g. pick_place_bin/red.
        #[arg(long, default_value = "pick_place_bin/red")]
        task: String,
        /// Seed of the scene layout.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Stop after this many seconds (default: run until a signal).
        #[arg(long)]
        duration_s: Option<f64>,
        /// Publish the camera's view of the world on this Unix socket after every world step
        /// (`dynamind run --sim-camera PATH` reads it).
        #[arg(long)]
        camera_socket: Option<PathBuf>,
        /// Lockstep: step the world by this many milliseconds once per command set received,
        /// instead of by the real time elapsed (reproducible under emulation). Use the rate the
        /// episode was defined at (the demo: 50 ms).
        #[arg(long)]
        lockstep_step_ms: Option<f64>,
        /// The scene, task and length of `dynamind demo --seed SEED`'s episode INDEX of FAMILY
        /// (`SEED:FAMILY:INDEX`, e.g. `1000:reach:3`; overrides --task and --seed). With
        /// --lockstep-step-ms the episode ends after its step budget or on success, and its outcome
        /// is printed as `EPISODE ticks=… success=… subtasks_done=…`.
        #[arg(long)]
        demo_episode: Option<String>,
    },
}

fn load_config(path: Option<&Path>) -> Result<DeviceConfig> {
    match path {
        None => Ok(dynamind_sim::default_config()),
        Some(p) => Ok(dynamind_firmware_config::load::load(p)?),
    }
}

fn families(names: &[String]) -> Result<Vec<TaskFamily>> {
    let v = names
        .iter()
        .map(|n| n.trim().parse::<TaskFamily>().context("--tasks"))
        .collect::<Result<Vec<_>>>()?;
    if v.is_empty() {
        bail!("--tasks: give at least one task family");
    }
    Ok(v)
}

/// `SEED:FAMILY:INDEX` → the demo's episode.
fn parse_demo_episode(spec: &str) -> Result<dynamind_sim::env::DemoEpisode> {
    let parts: Vec<&str> = spec.split(':').collect();
    let [seed, family, index] = parts[..] else {
        bail!("--demo-episode {spec:?}: expected SEED:FAMILY:INDEX, e.g. 1000:reach:3");
    };
    let seed: u64 = seed
        .parse()
        .with_context(|| format!("--demo-episode {spec:?}: seed {seed:?} is not a whole number"))?;
    let family: TaskFamily = family
        .parse()
        .with_context(|| format!("--demo-episode {spec:?}: family"))?;
    let index: usize = index.parse().with_context(|| {
        format!("--demo-episode {spec:?}: index {index:?} is not a whole number")
    })?;
    Ok(dynamind_sim::env::DemoEpisode::new(seed, family, index))
}

/// Parse the command line and run the subcommand.
pub fn run() -> Result<ExitCode> {
    match Cli::parse().command {
        Command::Record {
            tasks,
            episodes,
            seed,
            out,
            height,
            width,
            split,
            config,
            detour_prob,
            detour_ticks,
            fumble_prob,
            fumble_offset_mm,
        } => {
            let fams = families(&tasks)?;
            let detours = dataset::Detours::from_flags(detour_prob, &detour_ticks)
                .map_err(|e| anyhow::anyhow!("--detour-prob/--detour-ticks: {e}"))?;
            let fumbles = dataset::Fumbles::from_flags(fumble_prob, &fumble_offset_mm)
                .map_err(|e| anyhow::anyhow!("--fumble-prob/--fumble-offset-mm: {e}"))?;
            for (name, v) in [("--height", height), ("--width", width)] {
                if !(8..=256).contains(&v) {
                    bail!("{name} {v} is out of range; allowed: 8 to 256");
                }
            }
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            let split = match split.as_str() {
                "train" => Split::Train,
                "held-out" => Split::HeldOut,
                other => bail!("--split {other:?}: allowed: train, held-out"),
            };
            let cfg = load_config(config.as_deref())?;
            let index = dataset::record_with_recovery(
                &out,
                &cfg,
                &fams,
                episodes,
                seed,
                Camera::new(height, width),
                split,
                dataset::Recovery { detours, fumbles },
            )
            .with_context(|| format!("recording into {}", out.display()))?;
            let ok = index.episodes.iter().filter(|e| e.success).count();
            let steps: usize = index.episodes.iter().map(|e| e.steps).sum();
            println!(
                "recorded {} episodes ({} successful, {} steps) into {}",
                index.episodes.len(),
                ok,
                steps,
                out.display()
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::Render {
            episode,
            out,
            every,
            per_row,
            scale,
        } => {
            let ep = dataset::load_episode_file(&episode)?;
            match out.extension().and_then(|e| e.to_str()) {
                Some("png") => {
                    dynamind_sim::render::write_strip_png(&ep, &out, every, per_row, scale)?
                }
                Some("gif") => {
                    dynamind_sim::render::write_gif(&ep, &out, scale, 5)?;
                }
                _ => bail!(
                    "--out {}: the file name must end in .png or .gif",
                    out.display()
                ),
            }
            println!(
                "{}: {} ({} steps, success {})",
                out.display(),
                ep.info.instruction,
                ep.steps(),
                ep.info.success
            );
            Ok(ExitCode::SUCCESS)
        }
        Command::ExpertEval {
            episodes,
            seed,
            tasks,
            min_success,
            config,
        } => {
            let fams = families(&tasks)?;
            if episodes == 0 {
                bail!("--episodes must be at least 1");
            }
            if !(0.0..=1.0).contains(&min_success) {
                bail!("--min-success {min_success} is out of range; allowed: 0 to 1");
            }
            let cfg = load_config(config.as_deref())?;
            let mut all_ok = true;
            for fam in fams {
                let r = dynamind_sim::expert::evaluate(&cfg, fam, episodes, seed);
                println!(
                    "{:<16} {:>4}/{:<4} = {:6.2} %  (median {} ticks, max {})",
                    fam.name(),
                    r.successes,
                    r.episodes,
                    100.0 * r.rate(),
                    r.median_steps,
                    r.max_steps
                );
                all_ok &= r.rate() >= min_success;
            }
            Ok(if all_ok {
                ExitCode::SUCCESS
            } else {
                ExitCode::FAILURE
            })
        }
        Command::Firmware {
            iface,
            config,
            task,
            seed,
            duration_s,
            camera_socket,
            lockstep_step_ms,
            demo_episode,
        } => {
            let cfg = dynamind_firmware_config::load::load(&config)?;
            let (task, seed, episode_max_ticks) = match demo_episode.as_deref() {
                Some(spec) => {
                    let ep = parse_demo_episode(spec)?;
                    eprintln!(
                        "dynamind-sim firmware: demo episode {spec}: task {}, world seed {}, {} ticks at most, instruction {:?}",
                        ep.task.id(),
                        ep.world_seed,
                        ep.max_ticks(),
                        ep.instruction()
                    );
                    let max = ep.max_ticks();
                    (ep.task, ep.world_seed, Some(max))
                }
                None => (Task::from_id(&task).context("--task")?, seed, None),
            };
            if let Some(d) = duration_s.filter(|d| !(*d > 0.0 && d.is_finite())) {
                bail!("--duration-s {d} must be a positive number of seconds");
            }
            if let Some(ms) = lockstep_step_ms.filter(|ms| !(*ms > 0.0 && *ms <= 1000.0)) {
                bail!("--lockstep-step-ms {ms} is out of range; allowed: above 0 up to 1000");
            }
            let stop = Arc::new(AtomicBool::new(false));
            for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
                signal_hook::flag::register(sig, Arc::clone(&stop))
                    .context("installing the signal handler")?;
            }
            if let Some(d) = duration_s {
                let stop = Arc::clone(&stop);
                std::thread::spawn(move || {
                    std::thread::sleep(std::time::Duration::from_secs_f64(d));
                    stop.store(true, std::sync::atomic::Ordering::Relaxed);
                });
            }
            let mut world = World::new(&cfg, &task, seed);
            eprintln!(
                "dynamind-sim firmware: {} joints on {iface}, control {} Hz",
                cfg.arm.joints.len(),
                cfg.control.rate_hz
            );
            let mut camera = camera_socket
                .as_deref()
                .map(|p| {
                    dynamind_sim::camera_stream::CameraServer::bind(p, Camera::default())
                        .with_context(|| format!("--camera-socket {}", p.display()))
                })
                .transpose()?;
            let opts = dynamind_sim::socketcan_loop::LoopOptions {
                lockstep_dt_s: lockstep_step_ms.map(|ms| (ms / 1000.0) as f32),
                camera: camera.as_mut(),
                episode_max_ticks: episode_max_ticks.filter(|_| lockstep_step_ms.is_some()),
            };
            let report =
                dynamind_sim::socketcan_loop::run_with(&cfg, &iface, &mut world, &stop, opts)?;
            println!("{report}");
            Ok(ExitCode::SUCCESS)
        }
    }
}
