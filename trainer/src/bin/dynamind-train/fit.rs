//! `dynamind-train fit`.

use anyhow::{Context, bail};
use burn::tensor::Device;
use clap::{Args, ValueEnum};
use dynamind_firmware_config::model::{EncoderHead, Proprio, Variant, Weighting};
use dynamind_trainer::data::{Episode, embed_instruction, load_dataset};
use dynamind_trainer::files::{
    CONFIG_FILE, GOLDEN_FILE, GoldenEpisode, MODEL_FILE, SPEC_FILE, load_model, read_config,
    save_model, write_golden, write_json,
};
use dynamind_trainer::infer::Stepper;
use dynamind_trainer::losses::SeqReduce;
use dynamind_trainer::train::{
    CHECKPOINT_DIR, CSV_HEADER, LogRow, PretrainKey, RECIPE_STEPS, TrainConfig, Trainer,
};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Loss log file name inside a run directory.
pub const CSV_FILE: &str = "losses.csv";
/// Loss plot file name inside a run directory.
pub const PNG_FILE: &str = "losses.png";
/// Encoder pre-training loss log inside a run directory (`TrainConfig::encoder_pretrain_steps`).
pub const PRETRAIN_CSV_FILE: &str = "pretrain.csv";

#[derive(Debug, Clone, Copy, ValueEnum)]
enum VariantArg {
    Dynamind,
    Bc,
    LanguageGoal,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum WeightingArg {
    Learned,
    Equal,
    Random,
    RandomFrame,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum HeadArg {
    Flatten,
    SpatialSoftmax,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ProprioArg {
    None,
    Input,
    Residual,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum ReduceArg {
    MeanCosine,
    CosineOfMean,
}

/// Flags of `fit`.
#[derive(Args, Debug)]
pub struct FitArgs {
    /// Demonstration data set directory (written by `dynamind-sim record` or `dynamind-train
    /// dagger`); several, comma-separated or repeated, train on their episodes together, in order
    /// (DAgger's aggregate: the demonstrations and each round's relabelled rollouts).
    #[arg(long, required = true, value_delimiter = ',')]
    data: Vec<PathBuf>,
    /// Run directory to create (or to continue with --resume).
    #[arg(long)]
    out: PathBuf,
    /// Optimiser steps (policy steps; encoder pre-training comes before them).
    #[arg(long, default_value_t = RECIPE_STEPS)]
    steps: usize,
    /// Seed of initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// A full training configuration (JSON, as written to config.json) to start from; the other
    /// flags below still override it when given. Without it: the default recipe
    /// (`TrainConfig::recipe`, the demo model's).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Model family: the method or a baseline.
    #[arg(long, value_enum)]
    variant: Option<VariantArg>,
    /// Frame weighting inside windows (ablation).
    #[arg(long, value_enum)]
    weighting: Option<WeightingArg>,
    /// Frames per window C (K becomes 64/C, the segment C·K frames).
    #[arg(long)]
    window: Option<u16>,
    /// What the image encoder's linear layer reads: the flattened conv output or keypoints.
    #[arg(long, value_enum)]
    encoder_head: Option<HeadArg>,
    /// Condition the image encoder on the instruction (FiLM after every conv layer; the frame
    /// graph of its bundle then takes the instruction embedding too).
    #[arg(long)]
    encoder_film: bool,
    /// What the action transformer knows of the measured joints: `input` adds them to the newest
    /// frame token, `residual` also makes the joint outputs offsets from them. Such a model trains
    /// and evaluates here; the exporter does not export it yet.
    #[arg(long, value_enum)]
    proprio: Option<ProprioArg>,
    /// Output channels of the conv layers, comma-separated (with --conv-strides).
    #[arg(long, value_delimiter = ',')]
    conv_channels: Option<Vec<u16>>,
    /// Stride of each conv layer, comma-separated.
    #[arg(long, value_delimiter = ',')]
    conv_strides: Option<Vec<u8>>,
    /// Ticks ahead the joint outputs aim (1 = this tick's command; the runtime steps 1/H of the
    /// way from the last command toward them each tick).
    #[arg(long)]
    action_horizon: Option<u8>,
    /// Actions the act head predicts per tick, k (action chunking: each tick uses the mean of the
    /// k chunks' predictions for it; 1 = one action per tick; the runtime refuses k > 1).
    #[arg(long)]
    action_chunk: Option<u8>,
    /// Segments per batch.
    #[arg(long)]
    batch: Option<usize>,
    /// Frames per training segment (multiple of C, at most C·K).
    #[arg(long)]
    segment_frames: Option<usize>,
    /// Peak learning rate of the policy steps; also the encoder pre-training's unless
    /// --encoder-pretrain-lr or the configuration sets that one.
    #[arg(long)]
    lr: Option<f64>,
    /// Learning rate of the encoder pre-training (constant).
    #[arg(long)]
    encoder_pretrain_lr: Option<f64>,
    /// Detach the dynamics before the reasoner (paper §3.1) instead of end-to-end (appendix C.1).
    #[arg(long)]
    detach_dynamics: bool,
    /// How D(H, q) reduces a window sequence.
    #[arg(long, value_enum)]
    seq_reduce: Option<ReduceArg>,
    /// Steps over which the hybrid ground-truth-goal probability decays to its end value.
    #[arg(long)]
    hybrid_decay_steps: Option<usize>,
    /// Probability a trained tick sees no action history.
    #[arg(long)]
    action_dropout: Option<f32>,
    /// Gaussian noise (rad) on the action history's joint targets.
    #[arg(long)]
    action_noise_rad: Option<f32>,
    /// Weight of the semantic-consistency loss (eq. 4).
    #[arg(long)]
    consistency_weight: Option<f32>,
    /// Weight of the visual-saliency loss (eq. 5, the paper's λ).
    #[arg(long)]
    saliency_weight: Option<f32>,
    /// Weight of the auxiliary target loss: a training-only linear read-out of the actor's state
    /// must give the named block's image position (not in the paper; 0 = off; the recipe: 1).
    #[arg(long)]
    target_aux_weight: Option<f32>,
    /// Weight of the auxiliary blocks loss: a training-only linear read-out of each frame
    /// embedding must give every block's image position (0 = off; the recipe: 1).
    #[arg(long)]
    blocks_aux_weight: Option<f32>,
    /// Weight of the auxiliary joints loss: a training-only linear read-out of each frame
    /// embedding must give the arm's measured joint positions (0 = off; the recipe: 1).
    #[arg(long)]
    joints_aux_weight: Option<f32>,
    /// Weight of the auxiliary frame target loss: a training-only linear read-out of each frame
    /// embedding must give the named block's image position (0 = off; the recipe: 8; meant for
    /// --encoder-film, where the embedding can know which block is named).
    #[arg(long)]
    frame_target_aux_weight: Option<f32>,
    /// Weight of the auxiliary frame destination loss: a training-only linear read-out of each
    /// frame embedding must give the image position of the region the block goes to (the bin or
    /// a zone; 0 = off; the recipe: 8; meant for --encoder-film, like the frame target).
    #[arg(long)]
    frame_dest_aux_weight: Option<f32>,
    /// Weight of the auxiliary frame gripper loss: a training-only linear read-out of each frame
    /// embedding must give the gripper centre's image position (forward kinematics of the
    /// measured joints; 0 = off, the default).
    #[arg(long)]
    frame_gripper_aux_weight: Option<f32>,
    /// Weight of the auxiliary frame nearness loss: a training-only linear read-out of each frame
    /// embedding must give how near the gripper is to the named block (1 at the block, falling
    /// off over a few centimetres; 0 = off, the default).
    #[arg(long)]
    frame_near_aux_weight: Option<f32>,
    /// Weight of the score guard: keeps each window's FrameScorer sum above the floor where eq. 2
    /// is the weighted mean of its frames (below it the dynamics shrink toward 0; default 1,
    /// 0 = off).
    #[arg(long)]
    score_guard_weight: Option<f32>,
    /// Factor on the gradient the policy losses send into the image encoder (1 = end to end;
    /// 0 = the encoder learns only from the frame read-outs). Needs an unfrozen encoder: the
    /// recipe's is frozen (0), so this goes with a --config that is not.
    #[arg(long)]
    encoder_grad_scale: Option<f32>,
    /// Steps of training the encoder alone on the blocks/joints read-outs before the policy.
    #[arg(long)]
    encoder_pretrain_steps: Option<usize>,
    /// Keep the encoder as pre-training left it: the policy steps read each frame's embedding
    /// from a table computed once instead of running the encoder on every batch (faster steps;
    /// sets the encoder gradient scale to 0). The recipe has it; this is for a --config that
    /// does not.
    #[arg(long)]
    encoder_frozen: bool,
    /// Weight of the action loss on each episode's first-window ticks (others weigh 1).
    #[arg(long)]
    first_window_action_weight: Option<f32>,
    /// Weight of the action loss on ticks near a demonstrated grasp or release (others weigh 1;
    /// the larger of this and the first-window weight where both apply).
    #[arg(long)]
    grip_event_action_weight: Option<f32>,
    /// Ticks before and after each gripper switch that --grip-event-action-weight covers.
    #[arg(long)]
    grip_event_ticks: Option<usize>,
    /// Trained ticks per segment (0 = every tick).
    #[arg(long)]
    actor_ticks: Option<usize>,
    /// Use at most this many episodes of the data sets (the first ones, in --data order).
    #[arg(long)]
    max_episodes: Option<usize>,
    /// Continue from OUT/checkpoint (same configuration; only --steps may change).
    #[arg(long)]
    resume: bool,
    /// Instead of pre-training the encoder, start from the pre-training of run DIR (its
    /// `pretrained.bpk`): it must have used the same data, seed, encoder and pre-training
    /// settings (`pretrained.json`); the policy may differ. The run then trains exactly as if it
    /// had pre-trained itself.
    #[arg(long, value_name = "DIR")]
    pretrained_from: Option<PathBuf>,
    /// With --pretrained-from: that pre-training may have used other data (e.g. the
    /// demonstrations a DAgger set extends); every other field of its key must still match, and
    /// this run's `pretrained.json` is that key. The run is then not what pre-training on its own
    /// data would give.
    #[arg(long, requires = "pretrained_from")]
    pretrained_on_other_data: bool,
}

/// A training configuration file (`--config`, or a run's `config.json`).
fn build_config(a: &FitArgs) -> anyhow::Result<TrainConfig> {
    let mut cfg = match &a.config {
        Some(p) => {
            let mut c = read_config(p)?;
            c.steps = a.steps;
            c.seed = a.seed;
            c
        }
        None => TrainConfig::recipe(a.steps, a.seed),
    };
    if let Some(v) = a.variant {
        cfg.spec.variant = match v {
            VariantArg::Dynamind => Variant::Dynamind,
            VariantArg::Bc => Variant::Bc,
            VariantArg::LanguageGoal => Variant::LanguageGoal,
        };
    }
    if let Some(w) = a.weighting {
        cfg.spec.weighting = match w {
            WeightingArg::Learned => Weighting::Learned,
            WeightingArg::Equal => Weighting::Equal,
            WeightingArg::Random => Weighting::Random,
            WeightingArg::RandomFrame => Weighting::RandomFrame,
        };
    }
    if let Some(c) = a.window {
        cfg.spec.window = c;
        // Keep the reasoner's horizon at 64 frames and the segment as long as it, as in the
        // recipe (32 frames, or one window, until 2026-12-23).
        cfg.spec.max_windows = (64 / c.max(1)).clamp(1, 64);
        cfg.segment_frames = usize::from(c) * usize::from(cfg.spec.max_windows);
    }
    if let Some(h) = a.encoder_head {
        cfg.spec.encoder_head = match h {
            HeadArg::Flatten => EncoderHead::Flatten,
            HeadArg::SpatialSoftmax => EncoderHead::SpatialSoftmax,
        };
    }
    if a.encoder_film {
        cfg.spec.encoder_film = true;
    }
    if let Some(p) = a.proprio {
        cfg.spec.proprio = match p {
            ProprioArg::None => Proprio::None,
            ProprioArg::Input => Proprio::Input,
            ProprioArg::Residual => Proprio::Residual,
        };
    }
    if let Some(c) = &a.conv_channels {
        cfg.spec.conv_channels = heapless::Vec::from_slice(c)
            .map_err(|_| anyhow::anyhow!("--conv-channels: at most 8 layers"))?;
    }
    if let Some(s) = &a.conv_strides {
        cfg.spec.conv_strides = heapless::Vec::from_slice(s)
            .map_err(|_| anyhow::anyhow!("--conv-strides: at most 8 layers"))?;
    }
    if let Some(h) = a.action_horizon {
        cfg.spec.action_horizon = h;
    }
    if let Some(k) = a.action_chunk {
        cfg.spec.action_chunk = k;
    }
    if let Some(b) = a.batch {
        cfg.batch = b;
    }
    if let Some(t) = a.segment_frames {
        cfg.segment_frames = t;
    }
    if let Some(lr) = a.lr {
        cfg.lr = lr;
    }
    if a.detach_dynamics {
        cfg.detach_dynamics = true;
    }
    if let Some(r) = a.seq_reduce {
        cfg.seq_reduce = match r {
            ReduceArg::MeanCosine => SeqReduce::MeanCosine,
            ReduceArg::CosineOfMean => SeqReduce::CosineOfMean,
        };
    }
    if let Some(p) = a.action_dropout {
        cfg.action_dropout = p;
    }
    if let Some(x) = a.action_noise_rad {
        cfg.action_noise_rad = x;
    }
    if let Some(x) = a.consistency_weight {
        cfg.loss_weights.consistency = x;
    }
    if let Some(x) = a.saliency_weight {
        cfg.loss_weights.saliency = x;
    }
    if let Some(x) = a.target_aux_weight {
        cfg.loss_weights.target_aux = x;
    }
    if let Some(x) = a.blocks_aux_weight {
        cfg.loss_weights.blocks_aux = x;
    }
    if let Some(x) = a.joints_aux_weight {
        cfg.loss_weights.joints_aux = x;
    }
    if let Some(x) = a.frame_target_aux_weight {
        cfg.loss_weights.frame_target_aux = x;
    }
    if let Some(x) = a.frame_dest_aux_weight {
        cfg.loss_weights.frame_dest_aux = x;
    }
    if let Some(x) = a.frame_gripper_aux_weight {
        cfg.loss_weights.frame_gripper_aux = x;
    }
    if let Some(x) = a.frame_near_aux_weight {
        cfg.loss_weights.frame_near_aux = x;
    }
    if let Some(x) = a.score_guard_weight {
        cfg.loss_weights.score_guard = x;
    }
    if a.encoder_frozen {
        cfg.encoder_frozen = true;
        cfg.encoder_grad_scale = 0.0;
    }
    if let Some(x) = a.encoder_grad_scale {
        cfg.encoder_grad_scale = x;
    }
    if let Some(n) = a.encoder_pretrain_steps {
        cfg.encoder_pretrain_steps = n;
    }
    if let Some(x) = a.encoder_pretrain_lr {
        cfg.encoder_pretrain_lr = Some(x);
    }
    if let Some(x) = a.first_window_action_weight {
        cfg.first_window_action_weight = x;
    }
    if let Some(x) = a.grip_event_action_weight {
        cfg.grip_event_action_weight = x;
    }
    if let Some(n) = a.grip_event_ticks {
        cfg.grip_event_ticks = n;
    }
    if let Some(n) = a.actor_ticks {
        cfg.actor_ticks = n;
    }
    if let Some(n) = a.hybrid_decay_steps {
        cfg.hybrid.decay_steps = n;
    }
    cfg.validate()
        .map_err(|e| anyhow::anyhow!("training configuration: {e}"))?;
    Ok(cfg)
}

/// Run `fit`.
pub fn fit(a: FitArgs) -> anyhow::Result<()> {
    let cfg = build_config(&a)?;
    if a.pretrained_from.is_some() && (a.resume || cfg.encoder_pretrain_steps == 0) {
        bail!(
            "--pretrained-from: {}",
            if a.resume {
                "a resumed run is past its pre-training"
            } else {
                "this run has no encoder pre-training (--encoder-pretrain-steps)"
            }
        );
    }
    let mut episodes = Vec::new();
    for dir in &a.data {
        episodes.extend(load_dataset(dir, &cfg.spec)?);
    }
    if let Some(n) = a.max_episodes {
        episodes.truncate(n.max(1));
    }
    let frames: usize = episodes.iter().map(|e| e.steps).sum();
    let data = a
        .data
        .iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(",");
    eprintln!(
        "data: {} episodes, {frames} frames from {}; model {:?}/{:?}, D={}, C={}, K={}, L={}",
        episodes.len(),
        data,
        cfg.spec.variant,
        cfg.spec.weighting,
        cfg.spec.embed_dim,
        cfg.spec.window,
        cfg.spec.max_windows,
        cfg.spec.context
    );
    let mut pretrain_key = PretrainKey::new(&cfg, &data, &episodes);
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let ckpt = a.out.join(CHECKPOINT_DIR);
    let csv_path = a.out.join(CSV_FILE);
    let (mut trainer, mut rows) = if a.resume {
        let tr = Trainer::resume(cfg.clone(), &episodes, &ckpt)?;
        let rows = read_log(&csv_path)?
            .into_iter()
            .filter(|r| r.step < tr.step)
            .collect();
        (tr, rows)
    } else {
        if ckpt.exists() || csv_path.exists() {
            bail!(
                "{} already holds a run; pass --resume to continue it or choose another --out",
                a.out.display()
            );
        }
        let mut tr = Trainer::new(cfg.clone(), &episodes);
        if let Some(from) = &a.pretrained_from {
            // Before any file of the new run is written: a refused key leaves no run files behind.
            if a.pretrained_on_other_data {
                pretrain_key = tr.load_pretrained_on_other_data(from, &pretrain_key)?;
            } else {
                tr.load_pretrained(from, &pretrain_key)?;
            }
        }
        (tr, Vec::new())
    };
    write_json(&a.out.join(CONFIG_FILE), &cfg)?;
    write_json(&a.out.join(SPEC_FILE), &cfg.spec)?;
    // Rewrite the log so a resumed run has exactly one row per step.
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(&csv_path)
            .with_context(|| format!("creating {}", csv_path.display()))?,
    );
    writeln!(csv, "{CSV_HEADER}")?;
    for r in &rows {
        writeln!(csv, "{}", r.csv())?;
    }
    if trainer.step == 0 && cfg.encoder_pretrain_steps > 0 {
        match &a.pretrained_from {
            Some(from) => {
                let log = from.join(PRETRAIN_CSV_FILE);
                std::fs::copy(&log, a.out.join(PRETRAIN_CSV_FILE))
                    .with_context(|| format!("copying {}", log.display()))?;
                eprintln!("encoder pre-training: taken from {}", from.display());
            }
            None => pretrain(&mut trainer, &episodes, &a.out.join(PRETRAIN_CSV_FILE))?,
        }
        trainer.save_pretrained(&a.out, &pretrain_key)?;
    }
    if cfg.encoder_frozen {
        let t = std::time::Instant::now();
        trainer.freeze_encoder(&episodes);
        eprintln!(
            "frozen encoder: embedded {frames} frames in {:.0} s",
            t.elapsed().as_secs_f64()
        );
    }
    let t0 = std::time::Instant::now();
    let start = trainer.step;
    while trainer.step < cfg.steps {
        let row = trainer.step(&episodes);
        writeln!(csv, "{}", row.csv())?;
        if !row.total.is_finite() {
            csv.flush()?;
            let bad: Vec<&str> = [
                ("consistency", row.consistency),
                ("saliency", row.saliency),
                ("dynamics", row.dynamics),
                ("action_mse", row.action_mse),
                ("action_bce", row.action_bce),
                ("aux", row.aux),
                ("score_guard", row.score_guard),
            ]
            .into_iter()
            .filter(|(_, v)| !v.is_finite())
            .map(|(n, _)| n)
            .collect();
            bail!(
                "step {}: the loss is not finite ({}; not finite: {}; the row is in {}); \
                 lower --lr",
                row.step,
                row.total,
                bad.join(", "),
                csv_path.display()
            );
        }
        progress(&row, cfg.steps, start, t0);
        rows.push(row);
        if cfg.checkpoint_every > 0 && trainer.step % cfg.checkpoint_every == 0 {
            csv.flush()?;
            trainer.save_checkpoint(&ckpt)?;
        }
    }
    csv.flush()?;
    eprintln!();
    trainer.save_checkpoint(&ckpt)?;
    let model_path = a.out.join(MODEL_FILE);
    save_model(trainer.model(), &model_path)?;
    dynamind_trainer::plot::write_png(&rows, &a.out.join(PNG_FILE))
        .context("writing the loss plot")?;
    write_golden_file(&a.out, &cfg, &episodes)?;
    let secs = t0.elapsed().as_secs_f64();
    let trained = cfg.steps - start;
    eprintln!(
        "done: {trained} steps in {secs:.0} s ({:.1} episode frames/s) → {}",
        trainer.frames_trained as f64 / secs.max(1e-9),
        a.out.display()
    );
    Ok(())
}

/// Encoder pre-training of a fresh run, its loss per step written to `path` (`step,loss`).
fn pretrain(trainer: &mut Trainer, episodes: &[Episode], path: &Path) -> anyhow::Result<()> {
    let steps = trainer.cfg.encoder_pretrain_steps;
    let mut csv = std::io::BufWriter::new(
        std::fs::File::create(path).with_context(|| format!("creating {}", path.display()))?,
    );
    writeln!(csv, "step,loss")?;
    let t0 = std::time::Instant::now();
    let mut written = Ok(());
    let mut acc = 0.0;
    trainer.pretrain_encoder(episodes, |step, loss| {
        if written.is_ok() {
            written = writeln!(csv, "{step},{loss:.6}");
        }
        acc += loss;
        if (step + 1) % 50 == 0 || step + 1 == steps {
            eprint!(
                "\rencoder pre-training {}/{}: read-out loss {:.4} (mean of the last steps), {:.0} s   ",
                step + 1,
                steps,
                acc / ((step % 50) + 1) as f32,
                t0.elapsed().as_secs_f64()
            );
            acc = 0.0;
        }
    });
    eprintln!();
    written.with_context(|| format!("writing {}", path.display()))?;
    csv.flush()
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

fn read_log(path: &Path) -> anyhow::Result<Vec<LogRow>> {
    if !path.exists() {
        return Ok(Vec::new());
    }
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .enumerate()
        .skip(1)
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            LogRow::parse(l)
                .with_context(|| format!("{}: line {}: not a loss row", path.display(), i + 1))
        })
        .collect()
}

fn progress(r: &LogRow, steps: usize, start: usize, t0: std::time::Instant) {
    let done = r.step + 1;
    let width = 30;
    let fill = done * width / steps.max(1);
    let el = t0.elapsed().as_secs_f64();
    let eta = el / (done - start).max(1) as f64 * (steps - done) as f64;
    eprint!(
        "\r[{}{}] {done}/{steps} loss {:.4} (act {:.4}+{:.4} dyn {:.4} cons {:.3} sal {:.3} guard {:.3}) {:.0} frames/s eta {:.0}s ",
        "#".repeat(fill),
        ".".repeat(width - fill),
        r.total,
        r.action_mse,
        r.action_bce,
        r.dynamics,
        r.consistency,
        r.saliency,
        r.score_guard,
        r.frames_per_s,
        eta
    );
}

/// Flags of `golden`.
#[derive(clap::Args, Debug)]
pub struct GoldenArgs {
    /// Run directory written by `fit` (model.safetensors, config.json).
    #[arg(long)]
    run: PathBuf,
    /// The data set the run was trained on (its episodes are the golden's camera frames).
    #[arg(long)]
    data: PathBuf,
    /// As `fit --max-episodes`.
    #[arg(long)]
    max_episodes: Option<usize>,
}

/// Run `golden`: rewrite a run's `golden.safetensors` from its saved weights, as `fit` writes it
/// at the end (for runs trained before the golden file carried what their graphs now need).
pub fn golden(a: GoldenArgs) -> anyhow::Result<()> {
    let cfg = read_config(&a.run.join(CONFIG_FILE))?;
    let mut episodes = load_dataset(&a.data, &cfg.spec)?;
    if let Some(n) = a.max_episodes {
        episodes.truncate(n.max(1));
    }
    write_golden_file(&a.run, &cfg, &episodes)?;
    eprintln!("wrote {}", a.run.join(GOLDEN_FILE).display());
    Ok(())
}

/// The golden file: step-by-step inference with the weights as saved, on the camera frames of two
/// demonstrations (at most 40 and 72 ticks, so the frame ring wraps and the dynamics ring can).
fn write_golden_file(out: &Path, cfg: &TrainConfig, episodes: &[Episode]) -> anyhow::Result<()> {
    let device = Device::flex();
    let model = load_model(&cfg.spec, &out.join(MODEL_FILE), &device)?;
    let d = usize::from(cfg.spec.embed_dim);
    let px = 3 * usize::from(cfg.spec.image_height) * usize::from(cfg.spec.image_width);
    // The second is the longest demonstration of another family, so the rings wrap if they can.
    let second = (0..episodes.len())
        .filter(|&i| episodes.len() == 1 || (i != 0 && episodes[i].family != episodes[0].family))
        .max_by_key(|&i| episodes[i].steps)
        .unwrap_or(episodes.len() - 1);
    let mut golden = Vec::new();
    for (ei, want) in [(0usize, 40usize), (second, 72)] {
        let ep = &episodes[ei];
        let ticks = want.min(ep.steps);
        let q = embed_instruction(&ep.instruction, d);
        let mut st = Stepper::new(
            &model,
            &cfg.spec,
            std::slice::from_ref(&q),
            &[ep.start_joints().to_vec()],
            &device,
            cfg.seed,
        );
        let j = cfg.spec.action_dim() - 1;
        let recs = (0..ticks)
            .map(|t| {
                st.step(
                    &ep.frames[t * px..(t + 1) * px],
                    &ep.joints[t * j..(t + 1) * j],
                )
                .remove(0)
            })
            .collect();
        golden.push(GoldenEpisode {
            instruction: ep.instruction.clone(),
            start_joints: ep.start_joints().to_vec(),
            ticks: recs,
        });
    }
    write_golden(&out.join(GOLDEN_FILE), &cfg.spec, &golden)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Fit {
        #[command(flatten)]
        a: FitArgs,
    }

    fn config(args: &[&str]) -> TrainConfig {
        let base = ["fit", "--data", "d", "--out", "r"];
        build_config(&Fit::parse_from(base.iter().chain(args)).a).unwrap()
    }

    #[test]
    fn without_a_config_file_fit_trains_the_recipe_exactly() {
        // fit used to override the recipe's hybrid decay (steps / 5) with steps / 2 when no
        // --config was given, so what it trained was not `TrainConfig::recipe`.
        assert_eq!(config(&[]), TrainConfig::recipe(RECIPE_STEPS, 0));
        assert_eq!(
            config(&["--steps", "700", "--seed", "3"]),
            TrainConfig::recipe(700, 3)
        );
        // A flag still overrides its field, and only that field.
        let mut want = TrainConfig::recipe(RECIPE_STEPS, 0);
        want.hybrid.decay_steps = 900;
        assert_eq!(config(&["--hybrid-decay-steps", "900"]), want);
    }

    #[test]
    fn window_keeps_the_reasoner_at_64_frames_and_the_segment_at_its_ring() {
        for (c, k) in [(2u16, 32u16), (4, 16), (8, 8), (16, 4)] {
            let cfg = config(&["--window", &c.to_string()]);
            assert_eq!((cfg.spec.window, cfg.spec.max_windows), (c, k));
            assert_eq!(cfg.segment_frames, 64, "C = {c}");
            cfg.validate().unwrap();
        }
    }

    #[test]
    fn encoder_frozen_sets_the_gradient_scale_to_zero_and_refuses_another() {
        // The recipe is frozen; an older end-to-end configuration is frozen by the flag.
        assert!(TrainConfig::recipe(RECIPE_STEPS, 0).encoder_frozen);
        let old = concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../runs/compare-dest/dynamind-s0/config.json"
        );
        let mut want = read_config(Path::new(old)).unwrap();
        assert!(!want.encoder_frozen && want.encoder_grad_scale == 0.1);
        want.encoder_frozen = true;
        want.encoder_grad_scale = 0.0;
        let args = ["--config", old, "--steps", "2500", "--encoder-frozen"];
        assert_eq!(config(&args), want);
        let base = [
            "fit",
            "--data",
            "d",
            "--out",
            "r",
            "--encoder-grad-scale",
            "0.1",
        ];
        let msg = build_config(&Fit::parse_from(base).a)
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("encoder_grad_scale = 0.1") && msg.contains("encoder_frozen"),
            "{msg}"
        );
    }
}
