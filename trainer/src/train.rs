//! The training configuration, the loss of one batch, and the optimisation loop with CSV logging
//! and checkpoints.

use crate::data::{
    BLOCKS_XY, Batch, Episode, FrameTruth, embed_instruction, gripper_xy, nearness, per_frame,
    sample_batch, sample_frames,
};
use crate::files::{FileError, err, read_json, write_json};
use crate::losses::{
    SeqReduce, action_losses, consistency_loss, fuse, highest_variance_index, host, masked_mse,
    saliency_loss, scalar, score_guard_loss, tensor,
};
use crate::model::{
    AuxHeads, DynaMind, Encoder, TrainNet, index_tensor, newest_slot_proprio, pick_per_row,
};
use crate::rng::Rng;
use burn::module::Module;
use burn::optim::grad_clipping::GradientClippingConfig;
use burn::optim::{AdamWConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor};
use dynamind_firmware_config::model::{ModelSpec, Proprio, Variant, Weighting};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Weights of the loss terms (the paper uses 1 for all).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LossWeights {
    /// `L_consistency` (eq. 4).
    pub consistency: f32,
    /// `L_saliency` (eq. 5), the paper's λ.
    pub saliency: f32,
    /// Dynamics MSE of the reasoner.
    pub dynamics: f32,
    /// Action loss (joint MSE + gripper BCE).
    pub action: f32,
    /// Masked MSE of a linear read-out of the actor's frame-token state to the named block's
    /// image position (`Episode::target_xy`); 0 = off. Not in the paper: a training-only signal
    /// for the image → target map (trainer README, lab log e16–e25).
    #[serde(default)]
    pub target_aux: f32,
    /// Masked MSE of a linear read-out of each `e_t` to every block's image position; 0 = off.
    #[serde(default)]
    pub blocks_aux: f32,
    /// MSE of a linear read-out of each `e_t` to the arm's measured joint positions (rad); 0 = off.
    #[serde(default)]
    pub joints_aux: f32,
    /// Masked MSE of a linear read-out of each `e_t` to the named block's image position
    /// (`Episode::target_xy`); 0 = off. With FiLM (`ModelSpec::encoder_film`) the embedding can
    /// know which block the instruction names; without it this read-out can only guess.
    #[serde(default)]
    pub frame_target_aux: f32,
    /// Masked MSE of a linear read-out of each `e_t` to the image position of the region the
    /// first subtask brings its block to (`Episode::dest_xy`: the bin or a zone); 0 = off. Which
    /// region depends on the instruction, so, like `frame_target_aux`, it is meant for FiLM.
    #[serde(default)]
    pub frame_dest_aux: f32,
    /// Masked MSE of a linear read-out of each `e_t` to the gripper centre's image position
    /// (`data::gripper_xy` of the measured joints); 0 = off. The joints read-out does not give it:
    /// the gripper is a non-linear function of the joints.
    #[serde(default)]
    pub frame_gripper_aux: f32,
    /// Masked MSE of a linear read-out of each `e_t` to how near the gripper is to the named
    /// block: `data::nearness` of `data::gripper_xy` and `Episode::target_xy`, 1 at the block and
    /// falling off over a few centimetres; 0 = off. Unlike the gripper's position it says nothing
    /// about where the arm is away from the block.
    #[serde(default)]
    pub frame_near_aux: f32,
    /// The score guard ([`crate::losses::score_guard_loss`]): keeps each window's score sum
    /// above `SCORE_FLOOR`, where eq. 2 is the weighted mean of the window's frames; 0 = off (what
    /// configurations written before it existed mean). Only the DynaMind variant with learned
    /// weighting has scores that matter.
    #[serde(default)]
    pub score_guard: f32,
}

impl LossWeights {
    /// Whether any auxiliary head is trained.
    pub fn has_aux(&self) -> bool {
        self.target_aux > 0.0 || self.frame_aux()
    }

    /// Whether a read-out of the frame embedding `e_t` is trained (what encoder pre-training
    /// trains on).
    pub fn frame_aux(&self) -> bool {
        self.blocks_aux > 0.0
            || self.joints_aux > 0.0
            || self.frame_target_aux > 0.0
            || self.frame_dest_aux > 0.0
            || self.frame_gripper_aux > 0.0
            || self.frame_near_aux > 0.0
    }
}

/// The hybrid goal assignment schedule: probability of the ground-truth goal per trained tick.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Hybrid {
    /// Probability at step 0.
    pub start_prob: f32,
    /// Probability from `decay_steps` on.
    pub end_prob: f32,
    /// Steps of the linear decay.
    pub decay_steps: usize,
}

impl Hybrid {
    /// Probability of the ground-truth goal at `step`.
    pub fn prob(&self, step: usize) -> f32 {
        if self.decay_steps == 0 || step >= self.decay_steps {
            return self.end_prob;
        }
        let f = step as f32 / self.decay_steps as f32;
        self.start_prob + (self.end_prob - self.start_prob) * f
    }
}

/// Everything that determines a training run (written to `config.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainConfig {
    /// The architecture.
    pub spec: ModelSpec,
    /// Optimiser steps.
    pub steps: usize,
    /// Segments per batch `B`.
    pub batch: usize,
    /// Frames per segment `T` (a multiple of `window`, at most `window · max_windows`).
    pub segment_frames: usize,
    /// Ticks per segment whose action is trained (0 = every tick).
    pub actor_ticks: usize,
    /// Probability a segment starts at its episode's first frame (else a random window boundary).
    pub start_prob: f32,
    /// Peak learning rate (AdamW).
    pub lr: f64,
    /// Linear warm-up steps.
    pub warmup_steps: usize,
    /// AdamW decoupled weight decay.
    pub weight_decay: f32,
    /// Gradient norm clip.
    pub grad_clip: f32,
    /// Seed for initialisation and sampling.
    pub seed: u64,
    /// Loss weights.
    pub loss_weights: LossWeights,
    /// How `D(H, q)` reduces a sequence.
    pub seq_reduce: SeqReduce,
    /// Detach `H` before the reasoner (paper §3.1) instead of training end to end (appendix C.1).
    pub detach_dynamics: bool,
    /// Hybrid goal assignment schedule.
    pub hybrid: Hybrid,
    /// Steps between checkpoints (0 = only at the end).
    pub checkpoint_every: usize,
    /// Probability that a trained tick sees an all-zero action history. Against the "copycat"
    /// failure of behaviour cloning with action inputs: with clean history the actor learns to
    /// extrapolate its own previous targets and ignores the images, which fails closed loop.
    #[serde(default)]
    pub action_dropout: f32,
    /// Standard deviation (rad) of Gaussian noise on the joint targets of the action history.
    #[serde(default)]
    pub action_noise_rad: f32,
    /// Factor on the gradient the policy losses (consistency, saliency, dynamics, action, target
    /// read-out) send into the image encoder: 1 = end to end, 0 = the encoder learns only from
    /// the frame read-outs (`blocks_aux`, `joints_aux`). The forward pass is unchanged.
    #[serde(default = "one")]
    pub encoder_grad_scale: f32,
    /// Steps of training the encoder alone on the frame read-outs before the policy, on single
    /// frames drawn from random episodes and ticks (0 = none). A fresh run does them first; they
    /// are not counted in `steps` and not logged in the loss CSV (`pretrain.csv`).
    #[serde(default)]
    pub encoder_pretrain_steps: usize,
    /// Frames per encoder pre-training step.
    #[serde(default = "default_pretrain_frames")]
    pub encoder_pretrain_frames: usize,
    /// Learning rate of the encoder pre-training (constant; its own AdamW). `None` (absent in
    /// configurations written before it existed) = `lr`, the policy's peak rate.
    #[serde(default)]
    pub encoder_pretrain_lr: Option<f64>,
    /// Weight of the action loss on ticks of an episode's first window (the ticks where only
    /// the instruction and the layout say where to go) relative to every other tick's 1.
    #[serde(default = "one")]
    pub first_window_action_weight: f32,
    /// Weight of the action loss on ticks within `grip_event_ticks` of a grasp or a release
    /// (a tick whose demonstrated gripper command differs from the tick before, in the same
    /// segment) relative to every other tick's 1: the ticks where the arm must stop on the
    /// block, hold while the fingers close, and only then carry. Where a tick is also in the
    /// first window the larger weight counts.
    #[serde(default = "one")]
    pub grip_event_action_weight: f32,
    /// How many ticks before and after a gripper switch `grip_event_action_weight` covers.
    #[serde(default = "default_grip_event_ticks")]
    pub grip_event_ticks: usize,
    /// The encoder stays as pre-training left it: the policy steps take every frame's embedding
    /// from a table computed once ([`Trainer::freeze_encoder`]: each frame of each episode with
    /// its instruction) instead of running the encoder forward and backward on every batch.
    /// The frame read-outs then train only in pre-training; `encoder_grad_scale` must be 0.
    #[serde(default)]
    pub encoder_frozen: bool,
}

fn one() -> f32 {
    1.0
}

fn default_pretrain_frames() -> usize {
    256
}

fn default_grip_event_ticks() -> usize {
    2
}

impl TrainConfig {
    /// The AdamW optimiser every phase of training uses (policy steps, encoder pre-training):
    /// this configuration's weight decay and gradient-norm clip, a fresh state.
    pub fn optimizer(&self) -> ModuleOptimizer {
        AdamWConfig::new()
            .with_weight_decay(self.weight_decay)
            .with_grad_clipping(Some(GradientClippingConfig::Norm(self.grad_clip)))
            .init()
    }

    /// The defaults for `spec` and a step budget.
    pub fn new(spec: ModelSpec, steps: usize, seed: u64) -> Self {
        let segment = usize::from(spec.window) * usize::from(spec.max_windows).min(8);
        TrainConfig {
            spec,
            steps,
            batch: 8,
            segment_frames: segment,
            actor_ticks: 16,
            start_prob: 0.5,
            lr: 1e-3,
            warmup_steps: 50.min(steps / 10),
            weight_decay: 1e-4,
            grad_clip: 1.0,
            seed,
            loss_weights: LossWeights {
                consistency: 1.0,
                saliency: 1.0,
                dynamics: 1.0,
                action: 1.0,
                target_aux: 0.0,
                blocks_aux: 0.0,
                joints_aux: 0.0,
                frame_target_aux: 0.0,
                frame_dest_aux: 0.0,
                frame_gripper_aux: 0.0,
                frame_near_aux: 0.0,
                score_guard: 1.0,
            },
            seq_reduce: SeqReduce::MeanCosine,
            detach_dynamics: false,
            hybrid: Hybrid {
                start_prob: 1.0,
                end_prob: 0.0,
                decay_steps: steps / 2,
            },
            checkpoint_every: 200,
            action_dropout: 0.5,
            action_noise_rad: 0.1,
            encoder_grad_scale: 1.0,
            encoder_pretrain_steps: 0,
            encoder_pretrain_frames: default_pretrain_frames(),
            encoder_pretrain_lr: None,
            first_window_action_weight: 1.0,
            grip_event_action_weight: 1.0,
            grip_event_ticks: default_grip_event_ticks(),
            encoder_frozen: false,
        }
    }

    /// The default recipe, what `dynamind-train fit` trains without `--config`: the demo spec
    /// (`ModelSpec::demo()`: FiLM encoder, keypoint head) and the training the lab log (README)
    /// found it needs: 1800 steps of encoder pre-training at a constant learning rate of 0.004
    /// (`runs/compare-plr4`) on the frame read-outs (block positions, measured joints, and at
    /// weight 8 each the named block and the destination region its first subtask brings it
    /// to), then the encoder frozen (its embeddings read from a table, so a policy step costs a
    /// seventh of an end-to-end one), the first window's ticks weighted 10 in the action loss,
    /// the score guard on, the hybrid goal reaching the predicted dynamics after a fifth of the
    /// steps, the policy's peak learning rate 0.002 (`runs/compare-polr2`; 0.001 before
    /// 2026-12-22), and segments as long as the dynamics ring, `window · max_windows` = 64
    /// frames (`runs/compare-seg64`; 32 before 2026-12-23), so a segment from an episode's start
    /// trains every tick before the ring wraps with the whole history inference reasons over
    /// there, and the action history dropped for a fifth of the trained ticks
    /// (`runs/compare-drop02`; half before 2026-12-24). `recipe(RECIPE_STEPS, 0)` is
    /// `runs/demo`'s configuration.
    pub fn recipe(steps: usize, seed: u64) -> Self {
        let mut c = Self::new(ModelSpec::demo(), steps, seed);
        c.loss_weights.target_aux = 1.0;
        c.loss_weights.blocks_aux = 1.0;
        c.loss_weights.joints_aux = 1.0;
        c.loss_weights.frame_target_aux = 8.0;
        c.loss_weights.frame_dest_aux = 8.0;
        c.hybrid.decay_steps = steps / 5;
        c.encoder_frozen = true;
        c.encoder_grad_scale = 0.0;
        c.encoder_pretrain_steps = 1800;
        c.encoder_pretrain_lr = Some(4e-3);
        c.first_window_action_weight = 10.0;
        c.lr = 2e-3;
        c.segment_frames = usize::from(c.spec.window) * usize::from(c.spec.max_windows);
        c.action_dropout = 0.2;
        c
    }

    /// Check the run can be executed; names the field that is wrong.
    pub fn validate(&self) -> Result<(), String> {
        self.spec.validate().map_err(|e| e.to_string())?;
        let c = usize::from(self.spec.window);
        let k = usize::from(self.spec.max_windows);
        if self.segment_frames == 0
            || !self.segment_frames.is_multiple_of(c)
            || self.segment_frames > c * k
        {
            return Err(format!(
                "segment_frames = {}: must be a positive multiple of window ({c}) and at most window × max_windows ({})",
                self.segment_frames,
                c * k
            ));
        }
        if self.batch == 0 || self.steps == 0 {
            return Err("batch and steps must be positive".into());
        }
        if !(self.lr > 0.0 && self.lr.is_finite()) {
            return Err(format!("lr = {}: must be positive and finite", self.lr));
        }
        if let Some(lr) = self.encoder_pretrain_lr
            && !(lr > 0.0 && lr.is_finite())
        {
            return Err(format!(
                "encoder_pretrain_lr = {lr}: must be positive and finite"
            ));
        }
        let lw = &self.loss_weights;
        for (name, x) in [
            ("loss_weights.consistency", lw.consistency),
            ("loss_weights.saliency", lw.saliency),
            ("loss_weights.dynamics", lw.dynamics),
            ("loss_weights.action", lw.action),
            ("loss_weights.target_aux", lw.target_aux),
            ("loss_weights.blocks_aux", lw.blocks_aux),
            ("loss_weights.joints_aux", lw.joints_aux),
            ("loss_weights.frame_target_aux", lw.frame_target_aux),
            ("loss_weights.frame_dest_aux", lw.frame_dest_aux),
            ("loss_weights.frame_gripper_aux", lw.frame_gripper_aux),
            ("loss_weights.frame_near_aux", lw.frame_near_aux),
            ("loss_weights.score_guard", lw.score_guard),
            ("encoder_grad_scale", self.encoder_grad_scale),
            (
                "first_window_action_weight",
                self.first_window_action_weight,
            ),
            ("grip_event_action_weight", self.grip_event_action_weight),
        ] {
            if !(x >= 0.0 && x.is_finite()) {
                return Err(format!("{name} = {x}: must be finite and ≥ 0"));
            }
        }
        for (name, p) in [
            ("start_prob", self.start_prob),
            ("hybrid.start_prob", self.hybrid.start_prob),
            ("hybrid.end_prob", self.hybrid.end_prob),
            ("action_dropout", self.action_dropout),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return Err(format!("{name} = {p}: must be in [0, 1]"));
            }
        }
        if self.encoder_pretrain_steps > 0 && !lw.frame_aux() {
            return Err(format!(
                "encoder_pretrain_steps = {}: pre-training trains the frame read-outs; \
                 set loss_weights.blocks_aux, joints_aux, frame_target_aux, frame_dest_aux, \
                 frame_gripper_aux or frame_near_aux above 0",
                self.encoder_pretrain_steps
            ));
        }
        if self.encoder_frozen && self.encoder_grad_scale != 0.0 {
            return Err(format!(
                "encoder_grad_scale = {}: a frozen encoder (encoder_frozen) takes no gradient; \
                 set it to 0",
                self.encoder_grad_scale
            ));
        }
        if self.encoder_pretrain_steps > 0 && self.encoder_pretrain_frames == 0 {
            return Err("encoder_pretrain_frames = 0: must be positive".into());
        }
        Ok(())
    }

    /// Learning rate of the encoder pre-training: `encoder_pretrain_lr`, else `lr`.
    pub fn pretrain_lr(&self) -> f64 {
        self.encoder_pretrain_lr.unwrap_or(self.lr)
    }

    /// Learning rate at `step`: linear warm-up, then cosine decay to a tenth.
    pub fn lr_at(&self, step: usize) -> f64 {
        if step < self.warmup_steps {
            return self.lr * (step + 1) as f64 / self.warmup_steps as f64;
        }
        let span = (self.steps - self.warmup_steps).max(1) as f64;
        let f = ((step - self.warmup_steps) as f64 / span).min(1.0);
        self.lr * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * f).cos()))
    }
}

/// The loss terms of one batch (the total is the differentiable one).
pub struct Losses {
    /// Weighted sum.
    pub total: Tensor<1>,
    /// `L_consistency`.
    pub consistency: f32,
    /// `L_saliency`.
    pub saliency: f32,
    /// Dynamics MSE.
    pub dynamics: f32,
    /// Joint-target MSE.
    pub action_mse: f32,
    /// Gripper BCE.
    pub action_bce: f32,
    /// Weighted sum of the auxiliary losses (0 when they are off).
    pub aux: f32,
    /// The score guard, unweighted (0 when no window is short of the floor, or it is off).
    pub score_guard: f32,
}

/// Image positions with `NaN` for "not visible" → (values with 0 there, mask of 1 per visible
/// `[x, y]` pair).
pub fn visible_xy(xy: &[f32]) -> (Vec<f32>, Vec<f32>) {
    visible(xy, 2)
}

/// [`visible_xy`] for rows of `width` values: (values with 0 where `NaN`, mask of 1 per row
/// whose values are all finite).
pub fn visible(v: &[f32], width: usize) -> (Vec<f32>, Vec<f32>) {
    let mask = v
        .chunks_exact(width)
        .map(|r| f32::from(u8::from(r.iter().all(|x| x.is_finite()))))
        .collect();
    let vals = v
        .iter()
        .map(|&x| if x.is_finite() { x } else { 0.0 })
        .collect();
    (vals, mask)
}

/// The loss of one batch. `step` sets the hybrid probability; `rng` draws the hybrid choices, the
/// actor ticks and the random weightings.
pub fn batch_losses(
    net: &TrainNet,
    batch: &Batch,
    cfg: &TrainConfig,
    step: usize,
    rng: &mut Rng,
    device: &Device,
) -> Losses {
    let model = &net.model;
    let s = &cfg.spec;
    let (d, c, l, a) = (
        usize::from(s.embed_dim),
        usize::from(s.window),
        usize::from(s.context),
        s.action_dim(),
    );
    let (b, t) = (batch.b, batch.t);
    let nw = t / c;
    let (hh, ww) = (usize::from(s.image_height), usize::from(s.image_width));

    // Frames → embeddings (a frozen encoder's come from its table).
    let e_raw = match &batch.embeddings {
        Some(e) => tensor(e.clone(), [b * t, d], device),
        None => model.encoder.forward(
            tensor(batch.pixels.clone(), [b * t, 3, hh, ww], device),
            tensor(per_frame(&batch.q, d, t), [b * t, d], device),
        ),
    }; // [B·T, D]
    // What the policy sees: the same values, its gradient into the encoder scaled.
    let e = scale_grad(e_raw.clone(), cfg.encoder_grad_scale);
    let win_valid: Vec<f32> = (0..b * nw)
        .map(|i| f32::from(u8::from(batch.valid[(i / nw) * t + (i % nw) * c + c - 1])))
        .collect();
    let win_mask = tensor(win_valid.clone(), [b, nw], device);
    let q = tensor(batch.q.clone(), [b, d], device);
    let zero = || Tensor::<1>::zeros([1], device);

    let (mut l_cons, mut l_sal, mut l_dyn, mut l_guard) = (zero(), zero(), zero(), zero());
    // The reasoner's predictions and the fused windows they are trained on (DynaMind only: the
    // baselines use neither, and a graph branch no loss reads would stay in memory, step after
    // step, slowing every later one).
    let mut dynamics = None;
    if s.variant == Variant::Dynamind {
        let w = match s.weighting {
            Weighting::Learned => model.scorer.forward(e.clone()),
            Weighting::Equal => Tensor::ones([b * t, 1], device),
            Weighting::Random => tensor(
                (0..b * t).map(|_| rng.uniform()).collect(),
                [b * t, 1],
                device,
            ),
            Weighting::RandomFrame => {
                let mut v = vec![0.0; b * t];
                for win in 0..b * nw {
                    v[win * c + rng.below(c)] = 1.0;
                }
                tensor(v, [b * t, 1], device)
            }
        };
        // Window fusion (eq. 2).
        let w = w.reshape([b, nw, c, 1]);
        let h = fuse(e.clone().reshape([b, nw, c, d]), w.clone()); // [B, W, D]
        if s.weighting == Weighting::Learned && cfg.loss_weights.score_guard > 0.0 {
            l_guard = score_guard_loss(w, win_mask.clone());
        }
        // Eqs. 4–5 on the fused sequence and the per-window highest-variance frames.
        l_cons = consistency_loss(h.clone(), q.clone(), win_mask.clone(), cfg.seq_reduce);
        let e_host = host(e.clone().detach());
        let best = highest_variance_index(&e_host, b * nw, c, d);
        let idx: Vec<usize> = best.iter().enumerate().map(|(wi, &k)| wi * c + k).collect();
        let v = e
            .clone()
            .select(0, index_tensor(&idx, device))
            .reshape([b, nw, d]);
        l_sal = saliency_loss(h.clone(), v, q.clone(), win_mask.clone(), cfg.seq_reduce);

        // Dynamic reasoning: token j predicts window j+1 (targets always detached).
        let reasoner = model
            .reasoner
            .as_ref()
            .expect("dynamind variant has a reasoner");
        let h_in = if cfg.detach_dynamics {
            h.clone().detach()
        } else {
            h.clone()
        };
        let p = reasoner.forward(q.clone(), h_in); // [B, W+1, D]
        // Token 0 (the instruction alone) predicts the first window only at an episode start.
        let dyn_mask: Vec<f32> = (0..b * nw)
            .map(|i| {
                if i % nw == 0 && !batch.at_start[i / nw] {
                    0.0
                } else {
                    win_valid[i]
                }
            })
            .collect();
        l_dyn = masked_mse(
            p.clone().slice([0..b, 0..nw]),
            h.clone().detach(),
            tensor(dyn_mask, [b, nw], device),
        );
        dynamics = Some((p, h));
    }

    // Actor ticks: every valid tick whose history in the segment is what inference would see,
    // and whose action is the expert's (a detour's decoy ticks are history only).
    let mut ticks = Vec::new();
    for bi in 0..b {
        let mut el: Vec<usize> = (0..t)
            .filter(|&tau| {
                let i = bi * t + tau;
                batch.valid[i] && batch.imitate[i] && (batch.at_start[bi] || tau + 1 >= l)
            })
            .collect();
        if cfg.actor_ticks > 0 && el.len() > cfg.actor_ticks {
            for i in 0..cfg.actor_ticks {
                let j = i + rng.below(el.len() - i);
                el.swap(i, j);
            }
            el.truncate(cfg.actor_ticks);
        }
        ticks.extend(el.into_iter().map(|tau| (bi, tau)));
    }
    let m = ticks.len();
    let mut frame_idx = Vec::with_capacity(m * l);
    let mut act_in = vec![0.0; m * l * a];
    let chunk = usize::from(s.action_chunk);
    let ka = chunk * a;
    let mut target = Vec::with_capacity(m * ka);
    let mut newest = Vec::with_capacity(m);
    let mut goal_idx = Vec::with_capacity(m);
    let p_gt = cfg.hybrid.prob(step);
    for (r, &(bi, tau)) in ticks.iter().enumerate() {
        let nf = (tau + 1).min(l);
        let st = tau + 1 - nf;
        let keep_history = rng.uniform() >= cfg.action_dropout;
        for slot in 0..l {
            // Slots past the newest frame are never seen (causal); any frame will do.
            frame_idx.push(bi * t + (st + slot).min(tau));
            if keep_history && slot + 1 < nf {
                let src = (bi * t + st + slot) * a;
                let dst = &mut act_in[(r * l + slot) * a..(r * l + slot + 1) * a];
                dst.copy_from_slice(&batch.actions[src..src + a]);
                if cfg.action_noise_rad > 0.0 {
                    for v in &mut dst[..a - 1] {
                        *v += cfg.action_noise_rad * rng.normal();
                    }
                }
            }
        }
        target.extend_from_slice(&batch.targets[(bi * t + tau) * ka..(bi * t + tau + 1) * ka]);
        newest.push(nf - 1);
        // Hybrid assignment: rows 0..B(W+1) are predictions, then B·W ground-truth windows.
        let nh = (tau + 1) / c;
        let gt_ok = nh < nw && win_valid[bi * nw + nh] > 0.0;
        goal_idx.push(if gt_ok && rng.uniform() < p_gt {
            b * (nw + 1) + bi * nw + nh
        } else {
            bi * (nw + 1) + nh
        });
    }
    let lw = &cfg.loss_weights;
    let mut l_aux = match &net.aux {
        // A frozen encoder's read-outs trained in pre-training; here they would learn nothing.
        Some(aux) if lw.frame_aux() && batch.embeddings.is_none() => {
            frame_aux_loss(aux, e_raw, batch.truth(), &batch.valid, lw, device)
        }
        _ => zero(),
    };
    let (l_mse, l_bce) = if m == 0 {
        (zero(), zero())
    } else {
        let goal = match (s.variant, dynamics) {
            (Variant::Dynamind, Some((p, h))) => Tensor::cat(
                vec![
                    p.reshape([b * (nw + 1), d]),
                    h.clone().detach().reshape([b * nw, d]),
                ],
                0,
            )
            .select(0, index_tensor(&goal_idx, device)),
            (Variant::LanguageGoal, _) => {
                let rows: Vec<usize> = ticks.iter().map(|&(bi, _)| bi).collect();
                q.clone().select(0, index_tensor(&rows, device))
            }
            _ => Tensor::zeros([m, d], device),
        };
        let frames = e
            .select(0, index_tensor(&frame_idx, device))
            .reshape([m, l, d]);
        let j = a - 1;
        let proprio_in = (s.proprio != Proprio::None).then(|| {
            let rows = ticks.iter().zip(&newest).map(|(&(bi, tau), &slot)| {
                let i = (bi * t + tau) * j;
                (slot, &batch.joints[i..i + j])
            });
            tensor(newest_slot_proprio(rows, l, j), [m, l, j], device)
        });
        let hidden = model.actor.hidden(
            goal,
            frames,
            tensor(act_in, [m, l, a], device),
            proprio_in.clone(),
        );
        let state = pick_per_row(hidden, &newest); // [M, D]
        if let (Some(aux), true) = (&net.aux, lw.target_aux > 0.0) {
            // The actor's state at the tick → where the named block is in the image.
            let xy: Vec<f32> = ticks
                .iter()
                .flat_map(|&(bi, tau)| {
                    let i = (bi * t + tau) * 2;
                    [batch.target_xy[i], batch.target_xy[i + 1]]
                })
                .collect();
            let (vals, mask) = visible_xy(&xy);
            l_aux = l_aux
                + masked_mse(
                    aux.target.forward(state.clone()).reshape([m, 1, 2]),
                    tensor(vals, [m, 1, 2], device),
                    tensor(mask, [m, 1], device),
                )
                .mul_scalar(lw.target_aux);
        }
        let pred = model
            .actor
            .act(state, proprio_in.map(|p| pick_per_row(p, &newest)));
        // A chunk's k actions are k rows of the loss, each weighted as its tick.
        let weights = action_tick_weights(&ticks, batch, c, cfg)
            .into_iter()
            .flat_map(|w| std::iter::repeat_n(w, chunk))
            .collect();
        action_losses(
            pred.reshape([m * chunk, a]),
            tensor(target, [m * chunk, a], device),
            tensor(weights, [m * chunk], device),
        )
    };

    let total = l_aux.clone()
        + l_cons.clone().mul_scalar(lw.consistency)
        + l_sal.clone().mul_scalar(lw.saliency)
        + l_dyn.clone().mul_scalar(lw.dynamics)
        + (l_mse.clone() + l_bce.clone()).mul_scalar(lw.action)
        + l_guard.clone().mul_scalar(lw.score_guard);
    Losses {
        total,
        consistency: scalar(&l_cons),
        saliency: scalar(&l_sal),
        dynamics: scalar(&l_dyn),
        action_mse: scalar(&l_mse),
        action_bce: scalar(&l_bce),
        aux: scalar(&l_aux),
        score_guard: scalar(&l_guard),
    }
}

/// The action loss weight of each trained tick `(segment, tick)`: `first_window_action_weight`
/// for a tick of an episode's first window (its segment starts at the episode start and the tick
/// is before `c`), `grip_event_action_weight` for a tick within `grip_event_ticks` of a gripper
/// switch of the demonstration in the same segment (valid ticks only), the larger of the two
/// where both apply, 1 for every other.
pub fn action_tick_weights(
    ticks: &[(usize, usize)],
    batch: &Batch,
    c: usize,
    cfg: &TrainConfig,
) -> Vec<f32> {
    let (t, a, r) = (batch.t, cfg.spec.action_dim(), cfg.grip_event_ticks);
    let ka = cfg.spec.act_output_dim();
    // Demonstrated gripper commands are 1.0 (close) or 0.0 (open); the tick's own is the first of
    // its chunk.
    let closes = |i: usize| dynamind_sim::gripper_closes(batch.targets[i * ka + a - 1]);
    let switch_at = |bi: usize, s: usize| {
        let i = bi * t + s;
        s > 0 && batch.valid[i] && batch.valid[i - 1] && closes(i) != closes(i - 1)
    };
    ticks
        .iter()
        .map(|&(bi, tau)| {
            let first = (batch.at_start[bi] && tau < c).then_some(cfg.first_window_action_weight);
            let event = (cfg.grip_event_action_weight != 1.0
                && (tau.saturating_sub(r)..(tau + r + 1).min(t)).any(|s| switch_at(bi, s)))
            .then_some(cfg.grip_event_action_weight);
            match (first, event) {
                (Some(x), Some(y)) => x.max(y),
                (Some(x), None) | (None, Some(x)) => x,
                (None, None) => 1.0,
            }
        })
        .collect()
}

/// `x` in the forward pass; its gradient times `s` in the backward pass (`s = 1`: `x` itself,
/// `s = 0`: detached).
pub fn scale_grad<const N: usize>(x: Tensor<N>, s: f32) -> Tensor<N> {
    if s == 1.0 {
        x
    } else if s == 0.0 {
        x.detach()
    } else {
        x.clone().mul_scalar(s) + x.detach().mul_scalar(1.0 - s)
    }
}

/// The weighted frame read-out losses on embeddings `e [N, D]`: every block's image position
/// (`truth.blocks_xy`, `NaN` = hidden), the joint positions (`truth.joints`), the named
/// block's position (`truth.target_xy`), its destination's (`truth.dest_xy`), the gripper's
/// (`data::gripper_xy` of `truth.joints`) and its nearness to the named block
/// (`data::nearness`), over the frames with `valid[i]`. A weight of 0 (or a missing head)
/// computes nothing.
pub fn frame_aux_loss(
    aux: &AuxHeads,
    e: Tensor<2>,
    truth: FrameTruth<'_>,
    valid: &[bool],
    lw: &LossWeights,
    device: &Device,
) -> Tensor<1> {
    let n = valid.len();
    let mut l = Tensor::<1>::zeros([1], device);
    let gripper_on = aux.frame_gripper.is_some() && lw.frame_gripper_aux > 0.0;
    let near_on = aux.frame_near.is_some() && lw.frame_near_aux > 0.0;
    let gripper = if gripper_on || near_on {
        gripper_xy(truth.joints, truth.joints.len() / n.max(1))
    } else {
        Vec::new()
    };
    let near = if near_on {
        nearness(&gripper, truth.target_xy)
    } else {
        Vec::new()
    };
    // One masked row per frame: `[x, y]` positions, and the nearness.
    for (head, weight, values, w) in [
        (&aux.frame_target, lw.frame_target_aux, truth.target_xy, 2),
        (&aux.frame_dest, lw.frame_dest_aux, truth.dest_xy, 2),
        (&aux.frame_gripper, lw.frame_gripper_aux, &gripper[..], 2),
        (&aux.frame_near, lw.frame_near_aux, &near[..], 1),
    ] {
        let Some(head) = head.as_ref().filter(|_| weight > 0.0) else {
            continue;
        };
        let (vals, mut mask) = visible(values, w);
        for (m, &v) in mask.iter_mut().zip(valid) {
            *m *= f32::from(u8::from(v));
        }
        l = l + masked_mse(
            head.forward(e.clone()).reshape([n, 1, w]),
            tensor(vals, [n, 1, w], device),
            tensor(mask, [n, 1], device),
        )
        .mul_scalar(weight);
    }
    if lw.blocks_aux > 0.0 {
        let (vals, mut mask) = visible_xy(truth.blocks_xy);
        let k = BLOCKS_XY / 2;
        for (i, m) in mask.iter_mut().enumerate() {
            *m *= f32::from(u8::from(valid[i / k]));
        }
        let pred = aux.blocks.forward(e.clone()).reshape([n, k, 2]);
        l = l + masked_mse(
            pred,
            tensor(vals, [n, k, 2], device),
            tensor(mask, [n, k], device),
        )
        .mul_scalar(lw.blocks_aux);
    }
    if let (Some(head), true) = (&aux.joints, lw.joints_aux > 0.0) {
        let j = truth.joints.len() / n.max(1);
        let mask: Vec<f32> = valid.iter().map(|&v| f32::from(u8::from(v))).collect();
        // One masked row per frame: the mean over its joints.
        let pred = head.forward(e).reshape([n, 1, j]);
        l = l + masked_mse(
            pred,
            tensor(truth.joints.to_vec(), [n, 1, j], device),
            tensor(mask, [n, 1], device),
        )
        .mul_scalar(lw.joints_aux);
    }
    l
}

/// One row of the loss log.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LogRow {
    /// Step index (0-based).
    pub step: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Hybrid ground-truth probability used.
    pub p_gt: f32,
    /// Weighted total.
    pub total: f32,
    /// `L_consistency`.
    pub consistency: f32,
    /// `L_saliency`.
    pub saliency: f32,
    /// Dynamics MSE.
    pub dynamics: f32,
    /// Joint MSE.
    pub action_mse: f32,
    /// Gripper BCE.
    pub action_bce: f32,
    /// Training throughput of this step: episode frames of its segments per second (padding
    /// past an episode's end not counted).
    pub frames_per_s: f32,
    /// Weighted auxiliary losses (`LossWeights::target_aux`, `blocks_aux`); 0 when off.
    pub aux: f32,
    /// The score guard, unweighted ([`crate::losses::score_guard_loss`]); 0 when no window's
    /// scores are short of the floor.
    pub score_guard: f32,
}

/// The recipe's policy steps, `fit`'s default `--steps`: 20 000 (about 45 min from scratch on
/// the 2-core build machine; the 10 000 of sessions 15–16 gave lower pick-and-place success over
/// three seeds, trainer README "20 000 policy steps").
pub const RECIPE_STEPS: usize = 20_000;

/// CSV header of the loss log.
pub const CSV_HEADER: &str = "step,lr,p_gt,total,consistency,saliency,dynamics,action_mse,action_bce,frames_per_s,aux,score_guard";

impl LogRow {
    /// The CSV line (no newline).
    pub fn csv(&self) -> String {
        format!(
            "{},{:.6e},{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.1},{:.6},{:.6}",
            self.step,
            self.lr,
            self.p_gt,
            self.total,
            self.consistency,
            self.saliency,
            self.dynamics,
            self.action_mse,
            self.action_bce,
            self.frames_per_s,
            self.aux,
            self.score_guard
        )
    }

    /// Parse a CSV line written by [`LogRow::csv`], or by the 10- and 11-column logs of runs
    /// made before the `aux` and `score_guard` columns (read as 0).
    pub fn parse(line: &str) -> Option<LogRow> {
        let f: Vec<&str> = line.trim().split(',').collect();
        if !(10..=12).contains(&f.len()) {
            return None;
        }
        let optional = |i: usize| f.get(i).map_or(Some(0.0), |v| v.parse().ok());
        Some(LogRow {
            step: f[0].parse().ok()?,
            lr: f[1].parse().ok()?,
            p_gt: f[2].parse().ok()?,
            total: f[3].parse().ok()?,
            consistency: f[4].parse().ok()?,
            saliency: f[5].parse().ok()?,
            dynamics: f[6].parse().ok()?,
            action_mse: f[7].parse().ok()?,
            action_bce: f[8].parse().ok()?,
            frames_per_s: f[9].parse().ok()?,
            aux: optional(10)?,
            score_guard: optional(11)?,
        })
    }
}

/// A model, its optimiser and the sampling state: everything a checkpoint holds.
pub struct Trainer {
    /// The model and any auxiliary heads (on the autodiff device); `None` only inside
    /// [`Trainer::step`].
    net: Option<TrainNet>,
    /// AdamW state.
    pub optim: ModuleOptimizer,
    /// Sampling RNG.
    pub rng: Rng,
    /// Next step to run.
    pub step: usize,
    /// The configuration.
    pub cfg: TrainConfig,
    /// Instruction embeddings, one per episode.
    pub qs: Vec<Vec<f32>>,
    /// With `encoder_frozen`: every frame's embedding, `[steps, D]` per episode, once built.
    frozen: Option<Vec<Vec<f32>>>,
    /// The autodiff device.
    pub device: Device,
    /// Episode frames (padding excluded) in the segments of the steps this process ran.
    pub frames_trained: u64,
}

impl Trainer {
    /// A fresh run: model initialised from `cfg.seed`.
    pub fn new(cfg: TrainConfig, episodes: &[Episode]) -> Self {
        let device = Device::flex().autodiff();
        let net = TrainNet {
            model: DynaMind::new(&cfg.spec, &device, cfg.seed),
            aux: cfg
                .loss_weights
                .has_aux()
                .then(|| AuxHeads::new(&cfg.spec, &cfg.loss_weights, &device)),
        };
        let optim = cfg.optimizer();
        let d = usize::from(cfg.spec.embed_dim);
        let qs = episodes
            .iter()
            .map(|e| embed_instruction(&e.instruction, d))
            .collect();
        Trainer {
            net: Some(net),
            optim,
            rng: Rng::new(cfg.seed.wrapping_add(1)),
            step: 0,
            cfg,
            qs,
            frozen: None,
            device,
            frames_trained: 0,
        }
    }

    /// The model being trained.
    pub fn model(&self) -> &DynaMind {
        &self.net().model
    }

    /// The model with its auxiliary heads.
    pub fn net(&self) -> &TrainNet {
        self.net.as_ref().expect("model present between steps")
    }

    /// Train the encoder and the frame read-outs alone (`TrainConfig::encoder_pretrain_steps`
    /// steps of `encoder_pretrain_frames` random single frames, constant
    /// [`TrainConfig::pretrain_lr`], its own AdamW and
    /// sampling stream so the policy steps that follow draw the same batches as without it).
    /// Calls `on_step(step, loss)` after each step. A fresh run calls this before its first step.
    pub fn pretrain_encoder(&mut self, episodes: &[Episode], mut on_step: impl FnMut(usize, f32)) {
        let cfg = &self.cfg;
        let (h, w) = (
            usize::from(cfg.spec.image_height),
            usize::from(cfg.spec.image_width),
        );
        let n = cfg.encoder_pretrain_frames;
        let d = usize::from(cfg.spec.embed_dim);
        let valid = vec![true; n];
        let mut optim = cfg.optimizer();
        let mut rng = Rng::new(cfg.seed.wrapping_add(2));
        for step in 0..cfg.encoder_pretrain_steps {
            let mut f = sample_frames(episodes, &self.qs, &cfg.spec, n, &mut rng);
            let net = self.net.take().expect("model present between steps");
            let aux = net
                .aux
                .as_ref()
                .expect("frame read-outs are on (validated)");
            let e = net.model.encoder.forward(
                tensor(std::mem::take(&mut f.pixels), [n, 3, h, w], &self.device),
                tensor(std::mem::take(&mut f.q), [n, d], &self.device),
            );
            let loss = frame_aux_loss(aux, e, f.truth(), &valid, &cfg.loss_weights, &self.device);
            let value = scalar(&loss);
            let grads = GradientsParams::from_grads(loss.backward(), &net);
            self.net = Some(optim.step(cfg.pretrain_lr(), net, grads));
            on_step(step, value);
        }
    }

    /// Save what encoder pre-training produced — the encoder and the read-out heads — with the
    /// key of everything that determined it (`dir/pretrained.bpk`, `dir/pretrained.json`), so
    /// other runs of the same seed and encoder can start from it ([`Trainer::load_pretrained`]).
    /// Call it right after [`Trainer::pretrain_encoder`]: it draws nothing (every encoder
    /// parameter has been used, the read-outs start from zeros).
    pub fn save_pretrained(&self, dir: &Path, key: &PretrainKey) -> Result<(), FileError> {
        let file = dir.join(PRETRAINED_FILE);
        let net = self.net();
        Pretrained {
            encoder: net.model.encoder.clone(),
            aux: net.aux.clone(),
        }
        .save_file(&file)
        .map_err(|x| err(&file.with_extension("bpk"), x))?;
        write_json(&dir.join(PRETRAINED_KEY_FILE), key)
    }

    /// Start a fresh run from another run's pre-trained encoder and read-outs (written by
    /// [`Trainer::save_pretrained`] in `dir`) instead of pre-training: the run then continues
    /// bit for bit as if it had pre-trained itself. Refused, naming the first differing field,
    /// unless `dir`'s key equals `key`.
    pub fn load_pretrained(&mut self, dir: &Path, key: &PretrainKey) -> Result<(), FileError> {
        let key_file = dir.join(PRETRAINED_KEY_FILE);
        let theirs: serde_json::Value = read_json(&key_file).map_err(|mut x| {
            if !key_file.is_file() {
                x.message.push_str(" (was the run pre-trained?)");
            }
            x
        })?;
        let ours = serde_json::to_value(key).expect("the key serialises");
        if let Some(field) = first_difference(&theirs, &ours) {
            // A field left out of a key (the destination read-out at weight 0) is "absent".
            let show = |k: &serde_json::Value| {
                k.get(&field)
                    .map_or_else(|| "absent".to_string(), ToString::to_string)
            };
            return Err(err(
                &key_file,
                format!(
                    "`{field}` is {} there but {} here: that pre-training is not this run's",
                    show(&theirs),
                    show(&ours)
                ),
            ));
        }
        let cfg = &self.cfg;
        let net = self.net.take().expect("model present between steps");
        // Draw every initial weight in the order pre-training does — the encoder's at its first
        // forward pass, the rest when its optimiser first visits the model — with a step that
        // changes nothing (learning rate 0), so the policy's weights are what they would have been.
        let emb = blank_frame_embedding(&net.model.encoder, &cfg.spec, &self.device);
        let grads = GradientsParams::from_grads(emb.sum().backward(), &net);
        let mut optim = cfg.optimizer();
        let mut net = optim.step(0.0, net, grads);
        let file = dir.join(PRETRAINED_FILE).with_extension("bpk");
        let loaded = Pretrained {
            encoder: net.model.encoder,
            aux: net.aux,
        }
        .try_load_file(&file);
        let loaded = loaded.map_err(|x| err(&file, x))?;
        net.model.encoder = loaded.encoder;
        net.aux = loaded.aux;
        self.net = Some(net);
        Ok(())
    }

    /// [`Trainer::load_pretrained`] from a pre-training on another data set, e.g. the
    /// demonstrations that a DAgger set extends: `key`'s data fields (`data`, `episodes`,
    /// `frames`) are taken from `dir`'s key, every other field must still match. Returns that
    /// key, which is what this run's pre-training now is.
    pub fn load_pretrained_on_other_data(
        &mut self,
        dir: &Path,
        key: &PretrainKey,
    ) -> Result<PretrainKey, FileError> {
        let key_file = dir.join(PRETRAINED_KEY_FILE);
        let theirs: PretrainKey = read_json(&key_file)?;
        let ours = PretrainKey {
            data: theirs.data,
            episodes: theirs.episodes,
            frames: theirs.frames,
            ..key.clone()
        };
        self.load_pretrained(dir, &ours)?;
        Ok(ours)
    }

    /// With `encoder_frozen`, build the embedding table of every frame of `episodes` (each with
    /// its episode's instruction) from the encoder as it is now; [`Trainer::step`] does this at
    /// its first call if it has not been done. Without it, does nothing.
    pub fn freeze_encoder(&mut self, episodes: &[Episode]) {
        if !self.cfg.encoder_frozen || self.frozen.is_some() {
            return;
        }
        let s = &self.cfg.spec;
        let (h, w, d) = (
            usize::from(s.image_height),
            usize::from(s.image_width),
            usize::from(s.embed_dim),
        );
        let px = 3 * h * w;
        // A fresh encoder draws its weights here, where an unfrozen one would at the first
        // batch, before the table copies them.
        let _ = blank_frame_embedding(&self.net().model.encoder, s, &self.device);
        let encoder = self.net().model.encoder.valid();
        let device = Device::flex();
        const CHUNK: usize = 256;
        let table = episodes
            .iter()
            .zip(&self.qs)
            .map(|(ep, q)| {
                let mut out = Vec::with_capacity(ep.steps * d);
                for lo in (0..ep.steps).step_by(CHUNK) {
                    let n = CHUNK.min(ep.steps - lo);
                    let pixels = ep.frames[lo * px..(lo + n) * px]
                        .iter()
                        .map(|&p| f32::from(p))
                        .collect();
                    let e = encoder.forward(
                        tensor(pixels, [n, 3, h, w], &device),
                        tensor(q.repeat(n), [n, d], &device),
                    );
                    out.extend(host(e));
                }
                out
            })
            .collect();
        self.frozen = Some(table);
    }

    /// Run one optimisation step; returns its log row.
    pub fn step(&mut self, episodes: &[Episode]) -> LogRow {
        self.freeze_encoder(episodes);
        let t0 = std::time::Instant::now();
        let cfg = &self.cfg;
        let mut batch = sample_batch(
            episodes,
            &self.qs,
            &cfg.spec,
            cfg.batch,
            cfg.segment_frames,
            cfg.start_prob,
            &mut self.rng,
        );
        if let Some(table) = &self.frozen {
            let d = usize::from(cfg.spec.embed_dim);
            let mut e = Vec::with_capacity(batch.origin.len() * d);
            for &(ei, i) in &batch.origin {
                e.extend_from_slice(&table[ei][i * d..(i + 1) * d]);
            }
            batch.embeddings = Some(e);
        }
        let frames = batch.valid.iter().filter(|&&v| v).count();
        let net = self.net.take().expect("model present between steps");
        let losses = batch_losses(&net, &batch, cfg, self.step, &mut self.rng, &self.device);
        let total = scalar(&losses.total);
        let grads = GradientsParams::from_grads(losses.total.backward(), &net);
        let lr = cfg.lr_at(self.step);
        self.net = Some(self.optim.step(lr, net, grads));
        let row = LogRow {
            step: self.step,
            lr,
            p_gt: cfg.hybrid.prob(self.step),
            total,
            consistency: losses.consistency,
            saliency: losses.saliency,
            dynamics: losses.dynamics,
            action_mse: losses.action_mse,
            action_bce: losses.action_bce,
            aux: losses.aux,
            score_guard: losses.score_guard,
            frames_per_s: frames as f32 / t0.elapsed().as_secs_f32().max(1e-6),
        };
        self.frames_trained += frames as u64;
        self.step += 1;
        row
    }
}

/// The encoder on one all-zero frame and instruction. Burn draws weights at their first use, so
/// this draws the encoder's (if they are not drawn yet) at a point of the caller's choosing.
fn blank_frame_embedding(encoder: &Encoder, spec: &ModelSpec, device: &Device) -> Tensor<2> {
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    encoder.forward(
        Tensor::zeros([1, 3, h, w], device),
        Tensor::zeros([1, usize::from(spec.embed_dim)], device),
    )
}

/// Checkpoint sub-directory of a run.
pub const CHECKPOINT_DIR: &str = "checkpoint";

/// What a checkpoint stores besides weights and optimiser state.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CheckpointState {
    step: usize,
    rng: Rng,
    config: TrainConfig,
}

impl Trainer {
    /// Write weights (burn record, keeps parameter ids so the optimiser state lines up), AdamW
    /// state and sampling state into `dir`.
    pub fn save_checkpoint(&self, dir: &Path) -> Result<(), FileError> {
        let e = |f: &str, m: String| FileError {
            file: dir.join(f),
            message: m,
        };
        std::fs::create_dir_all(dir).map_err(|x| e("", x.to_string()))?;
        self.net()
            .clone()
            .save_file(dir.join("model"))
            .map_err(|x| e("model", x.to_string()))?;
        self.optim
            .save(dir.join("optim"))
            .map_err(|x| e("optim", x.to_string()))?;
        let state = CheckpointState {
            step: self.step,
            rng: self.rng.clone(),
            config: self.cfg.clone(),
        };
        write_json(&dir.join("state.json"), &state)
    }

    /// Continue a run from the checkpoint in `dir`. The checkpoint's configuration must equal
    /// `cfg` except for `steps` (a run may be extended).
    pub fn resume(cfg: TrainConfig, episodes: &[Episode], dir: &Path) -> Result<Self, FileError> {
        let file = dir.join("state.json");
        let state: CheckpointState = read_json(&file)?;
        let mut old = state.config.clone();
        old.steps = cfg.steps;
        if old != cfg {
            return Err(err(
                &file,
                "the checkpoint was written with a different training configuration; \
                 use the same flags (only --steps may change) or a new --out",
            ));
        }
        let mut tr = Trainer::new(cfg, episodes);
        let net = tr
            .net()
            .clone()
            .try_load_file(dir.join("model"))
            .map_err(|x| err(&dir.join("model"), x))?;
        tr.net = Some(net);
        let optim = std::mem::replace(&mut tr.optim, AdamWConfig::new().init());
        tr.optim = optim
            .load(dir.join("optim"))
            .map_err(|x| err(&dir.join("optim"), x))?;
        tr.step = state.step;
        tr.rng = state.rng;
        Ok(tr)
    }
}

/// Encoder pre-training's output inside a run directory (`.bpk` added), and its key.
pub const PRETRAINED_FILE: &str = "pretrained";
/// The [`PretrainKey`] of [`PRETRAINED_FILE`].
pub const PRETRAINED_KEY_FILE: &str = "pretrained.json";

/// What pre-training trains ([`Trainer::save_pretrained`]).
#[derive(Module, Debug)]
struct Pretrained {
    encoder: crate::model::Encoder,
    aux: Option<AuxHeads>,
}

/// Everything that determines encoder pre-training's result: the data, the seed, the encoder's
/// and read-outs' shapes, and the pre-training settings. Runs that differ only in the policy
/// (variant, weighting, window, actor, policy losses) share a key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainKey {
    /// The data set as given to `fit --data`.
    pub data: String,
    /// Episodes used from it.
    pub episodes: usize,
    /// Frames in those episodes.
    pub frames: usize,
    /// Training seed (initial weights and the pre-training's sampling).
    pub seed: u64,
    /// `embed_dim`, image size, joints, conv stack, encoder head, FiLM, instruction encoder.
    pub encoder: serde_json::Value,
    /// `encoder_pretrain_steps`.
    pub steps: usize,
    /// `encoder_pretrain_frames` (frames per pre-training step).
    pub batch_frames: usize,
    /// Learning rate, weight decay, gradient clip.
    pub optimiser: [f64; 3],
    /// The frame read-outs' weights: blocks, joints, target.
    pub read_outs: [f32; 3],
    /// The destination read-out's weight; left out of the file at 0, so keys written before it
    /// existed still match.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub dest_read_out: f32,
    /// The gripper read-out's weight; left out at 0 like `dest_read_out`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub gripper_read_out: f32,
    /// The nearness read-out's weight; left out at 0 like `dest_read_out`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub near_read_out: f32,
}

fn is_zero(x: &f32) -> bool {
    *x == 0.0
}

impl PretrainKey {
    /// The key of `cfg`'s pre-training on `episodes` of data set `data`.
    pub fn new(cfg: &TrainConfig, data: &str, episodes: &[Episode]) -> Self {
        let s = &cfg.spec;
        let lw = &cfg.loss_weights;
        PretrainKey {
            data: data.to_string(),
            episodes: episodes.len(),
            frames: episodes.iter().map(|e| e.steps).sum(),
            seed: cfg.seed,
            encoder: serde_json::json!({
                "embed_dim": s.embed_dim,
                "image": [s.image_height, s.image_width],
                "joints": s.joints,
                "conv_channels": s.conv_channels,
                "conv_strides": s.conv_strides,
                "encoder_head": s.encoder_head,
                "encoder_film": s.encoder_film,
                "instruction_encoder": s.instruction_encoder,
            }),
            steps: cfg.encoder_pretrain_steps,
            batch_frames: cfg.encoder_pretrain_frames,
            optimiser: [
                cfg.pretrain_lr(),
                f64::from(cfg.weight_decay),
                f64::from(cfg.grad_clip),
            ],
            read_outs: [lw.blocks_aux, lw.joints_aux, lw.frame_target_aux],
            dest_read_out: lw.frame_dest_aux,
            gripper_read_out: lw.frame_gripper_aux,
            near_read_out: lw.frame_near_aux,
        }
    }
}

/// The first top-level field whose value differs between two JSON objects.
fn first_difference(a: &serde_json::Value, b: &serde_json::Value) -> Option<String> {
    let (Some(a), Some(b)) = (a.as_object(), b.as_object()) else {
        return Some("(the whole key)".into());
    };
    b.keys()
        .chain(a.keys())
        .find(|k| a.get(*k) != b.get(*k))
        .cloned()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::synthetic_episodes;
    use crate::model::tiny_spec;

    fn mean(v: &[f32]) -> f32 {
        v.iter().sum::<f32>() / v.len() as f32
    }

    /// The tiny spec on 8 synthetic episodes of 16 ticks, 4 × 8-frame batches, lr 3e-3.
    fn tiny_run(steps: usize) -> (TrainConfig, Vec<Episode>) {
        let spec = tiny_spec();
        let eps = synthetic_episodes(&spec, 8, 16, 1);
        let mut cfg = TrainConfig::new(spec, steps, 7);
        cfg.batch = 4;
        cfg.segment_frames = 8;
        cfg.lr = 3e-3;
        (cfg, eps)
    }

    #[test]
    fn hybrid_schedule_and_lr() {
        let _serial = crate::serial_test();
        let mut cfg = TrainConfig::new(tiny_spec(), 100, 0);
        cfg.hybrid = Hybrid {
            start_prob: 1.0,
            end_prob: 0.2,
            decay_steps: 40,
        };
        assert_eq!(cfg.hybrid.prob(0), 1.0);
        assert!((cfg.hybrid.prob(20) - 0.6).abs() < 1e-6);
        assert_eq!(cfg.hybrid.prob(40), 0.2);
        assert!(cfg.lr_at(99) < cfg.lr_at(50) && cfg.lr_at(50) <= cfg.lr);
        cfg.segment_frames = 7;
        assert!(cfg.validate().unwrap_err().contains("segment_frames"));
    }

    #[test]
    fn tiny_model_loss_falls() {
        let _serial = crate::serial_test();
        let (cfg, eps) = tiny_run(60);
        cfg.validate().unwrap();
        let mut tr = Trainer::new(cfg, &eps);
        let rows: Vec<LogRow> = (0..60).map(|_| tr.step(&eps)).collect();
        let act: Vec<f32> = rows.iter().map(|r| r.action_mse + r.action_bce).collect();
        let (first, last) = (mean(&act[..10]), mean(&act[50..]));
        assert!(last < 0.5 * first, "action loss {first} → {last}");
        let dynl: Vec<f32> = rows.iter().map(|r| r.dynamics).collect();
        assert!(dynl.iter().all(|v| v.is_finite()));
        assert!(
            rows.iter().all(|r| r.consistency.abs() <= 1.0 + 1e-5),
            "a negated cosine"
        );
        let cons: Vec<f32> = rows.iter().map(|r| r.consistency).collect();
        assert!(
            mean(&cons[50..]) < mean(&cons[..10]),
            "consistency loss must fall too"
        );
    }

    #[test]
    fn a_chunked_tiny_model_learns_every_action_of_its_chunk() {
        let _serial = crate::serial_test();
        // k = 3: the action loss is over all three actions of each trained tick's chunk, and it
        // falls on each of them, the later ones included.
        let (mut cfg, eps) = tiny_run(150);
        cfg.spec.action_chunk = 3;
        cfg.validate().unwrap();
        let (a, k) = (cfg.spec.action_dim(), 3);
        let mut tr = Trainer::new(cfg.clone(), &eps);
        let qs: Vec<Vec<f32>> = eps
            .iter()
            .map(|e| crate::data::embed_instruction(&e.instruction, 16))
            .collect();
        // Per chunk action o: the joint MSE of the head's output at every tick of the episodes,
        // teacher-forced through the inference stepper (the recorded history fed back), against
        // the chunk targets training cuts from the same episode.
        let err = |tr: &Trainer| -> Vec<f32> {
            let (dev, spec) = (Device::flex(), &cfg.spec);
            let starts: Vec<Vec<f32>> = eps.iter().map(|e| e.start_joints().to_vec()).collect();
            let mut st = crate::infer::Stepper::new(tr.model(), spec, &qs, &starts, &dev, 0);
            let targets: Vec<Vec<f32>> = (0..eps.len())
                .map(|i| {
                    let one = (std::slice::from_ref(&eps[i]), std::slice::from_ref(&qs[i]));
                    let steps = eps[i].steps;
                    sample_batch(one.0, one.1, spec, 1, steps, 1.0, &mut Rng::new(0)).targets
                })
                .collect();
            let (px, j) = (3 * 32 * 32, a - 1);
            let mut sums = vec![0.0; k];
            let mut count = 0.0;
            for t in 0..eps[0].steps {
                let images: Vec<u8> = eps
                    .iter()
                    .flat_map(|e| e.frames[t * px..(t + 1) * px].to_vec())
                    .collect();
                let joints: Vec<f32> = eps
                    .iter()
                    .flat_map(|e| e.joints[t * j..(t + 1) * j].to_vec())
                    .collect();
                for (i, r) in st.step(&images, &joints).iter().enumerate() {
                    let tgt = &targets[i][t * k * a..(t + 1) * k * a];
                    for (o, sum) in sums.iter_mut().enumerate() {
                        *sum += (0..j)
                            .map(|v| (r.chunk[o * a + v] - tgt[o * a + v]).powi(2))
                            .sum::<f32>();
                    }
                    count += 1.0;
                    let sent = &eps[i].actions[t * a..(t + 1) * a];
                    st.force_command(i, sent, &sent[..j]);
                }
            }
            sums.iter().map(|s| s / count).collect()
        };
        let before = err(&tr);
        let rows: Vec<LogRow> = (0..150).map(|_| tr.step(&eps)).collect();
        let after = err(&tr);
        let mse: Vec<f32> = rows.iter().map(|r| r.action_mse).collect();
        assert!(
            mean(&mse[140..]) < 0.5 * mean(&mse[..10]),
            "joint loss {mse:?}"
        );
        for o in 0..k {
            assert!(
                after[o] < 0.5 * before[o],
                "chunk action {o}: joint error {} → {}",
                before[o],
                after[o]
            );
        }
    }

    #[test]
    fn the_default_recipe_is_what_trained_the_committed_demo_model() {
        // runs/demo is the default demo model (runtime/bundles/SOURCE says which run the runtime's
        // bundles come from); its config.json was written by `fit`. Without --config, `fit`
        // trains exactly this.
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../runs/demo/config.json");
        let text = std::fs::read_to_string(&path).unwrap();
        let demo: TrainConfig = serde_json::from_str(&text).unwrap();
        assert_eq!(demo, TrainConfig::recipe(RECIPE_STEPS, 0));
        assert_eq!(demo.spec, ModelSpec::demo());
    }

    #[test]
    fn recipe_segments_from_an_episode_start_reach_until_the_dynamics_ring_wraps() {
        let c = TrainConfig::recipe(100, 0);
        c.validate().unwrap();
        let ring = usize::from(c.spec.window) * usize::from(c.spec.max_windows);
        let eps = synthetic_episodes(&c.spec, 1, ring + 5, 2);
        let qs = vec![vec![0.0; usize::from(c.spec.embed_dim)]];
        let b = sample_batch(
            &eps,
            &qs,
            &c.spec,
            1,
            c.segment_frames,
            1.0,
            &mut Rng::new(0),
        );
        let ticks: Vec<usize> = b.origin.iter().map(|&(_, i)| i).collect();
        assert_eq!(ticks, (0..ring).collect::<Vec<_>>());
        assert!(b.valid.iter().all(|&v| v));
    }

    #[test]
    fn throughput_counts_episode_frames_not_padding() {
        let _serial = crate::serial_test();
        let spec = tiny_spec();
        // 6-tick episodes in 8-frame segments from their start: 2 padded frames per segment.
        let eps = synthetic_episodes(&spec, 2, 6, 3);
        let mut cfg = TrainConfig::new(spec, 2, 3);
        cfg.batch = 2;
        cfg.segment_frames = 8;
        cfg.start_prob = 1.0;
        let mut tr = Trainer::new(cfg, &eps);
        let rows: Vec<LogRow> = (0..2).map(|_| tr.step(&eps)).collect();
        assert_eq!(tr.frames_trained, 2 * 2 * 6);
        assert!(rows.iter().all(|r| r.frames_per_s > 0.0));
    }

    #[test]
    fn resume_continues_exactly() {
        let _serial = crate::serial_test();
        let spec = tiny_spec();
        let eps = synthetic_episodes(&spec, 4, 8, 2);
        let mut cfg = TrainConfig::new(spec, 6, 3);
        cfg.batch = 2;
        cfg.segment_frames = 8;
        let mut straight = Trainer::new(cfg.clone(), &eps);
        let a: Vec<f32> = (0..6).map(|_| straight.step(&eps).total).collect();
        let dir = tempfile::tempdir().unwrap();
        let mut first = Trainer::new(cfg.clone(), &eps);
        (0..3).for_each(|_| {
            first.step(&eps);
        });
        first.save_checkpoint(dir.path()).unwrap();
        drop(first);
        let mut resumed = Trainer::resume(cfg.clone(), &eps, dir.path()).unwrap();
        assert_eq!(resumed.step, 3);
        let b: Vec<f32> = (0..3).map(|_| resumed.step(&eps).total).collect();
        assert_eq!(
            &a[3..],
            &b[..],
            "resumed losses must equal the uninterrupted run's"
        );
        let mut other = cfg;
        other.lr *= 2.0;
        let e = Trainer::resume(other, &eps, dir.path())
            .err()
            .expect("config mismatch refused");
        assert!(
            e.to_string().contains("different training configuration"),
            "{e}"
        );
    }

    #[test]
    fn target_aux_loss_falls_and_stays_out_of_the_policy() {
        let _serial = crate::serial_test();
        // The synthetic target is the corner the instruction names ((±0.7, ∓0.7)), so a read-out
        // that predicts their mean (0, 0) is stuck at 0.49: falling below half of the start means
        // the actor's state carries which corner is meant.
        let (mut cfg, eps) = tiny_run(150);
        let spec = cfg.spec.clone();
        let plain_cfg = cfg.clone();
        cfg.loss_weights.target_aux = 1.0;
        cfg.validate().unwrap();
        let mut plain = Trainer::new(plain_cfg, &eps);
        assert!(plain.net().aux.is_none());
        let plain_first = plain.step(&eps);
        // With the weight at 0 (the default) nothing is computed.
        assert_eq!(plain_first.aux, 0.0);
        let mut tr = Trainer::new(cfg.clone(), &eps);
        assert!(tr.net().aux.is_some());
        let rows: Vec<LogRow> = (0..150).map(|_| tr.step(&eps)).collect();
        // Adding the heads leaves the policy's initial weights as they were: the first step, on
        // the same batch, has the same policy losses to the bit.
        assert_eq!(
            (rows[0].action_mse, rows[0].dynamics),
            (plain_first.action_mse, plain_first.dynamics)
        );
        let aux: Vec<f32> = rows.iter().map(|r| r.aux).collect();
        let (first, last) = (mean(&aux[..10]), mean(&aux[140..]));
        assert!(first > 0.2, "start {first}");
        assert!(last < 0.5 * first, "target aux loss {first} → {last}");
        // model.safetensors holds the policy alone: it loads back into the spec's architecture.
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        crate::files::save_model(tr.model(), &path).unwrap();
        crate::files::load_model(&spec, &path, &Device::flex()).unwrap();
    }

    #[test]
    fn hidden_positions_are_masked_and_weights_validated() {
        let (v, m) = visible_xy(&[0.5, -0.25, f32::NAN, f32::NAN, 0.1, f32::NAN]);
        assert_eq!(v, vec![0.5, -0.25, 0.0, 0.0, 0.1, 0.0]);
        assert_eq!(m, vec![1.0, 0.0, 0.0]);
        let mut cfg = TrainConfig::new(tiny_spec(), 10, 0);
        cfg.loss_weights.blocks_aux = -1.0;
        assert!(
            cfg.validate()
                .unwrap_err()
                .contains("loss_weights.blocks_aux"),
            "negative weight refused by name"
        );
        cfg.loss_weights.blocks_aux = f32::NAN;
        assert!(cfg.validate().is_err());
        // Loss logs written before the aux column still parse, with aux 0.
        let old = "3,1.000000e-3,1.0000,0.5,-0.6,0.001,0.01,0.02,0.3,300.0";
        let row = LogRow::parse(old).expect("10-column row");
        assert_eq!((row.step, row.aux), (3, 0.0));
        let new = LogRow { aux: 0.25, ..row };
        assert_eq!(LogRow::parse(&new.csv()).unwrap().aux, 0.25);
        let newer = LogRow {
            score_guard: 0.5,
            ..new.clone()
        };
        assert_eq!(LogRow::parse(&newer.csv()).unwrap(), newer);
        let eleven = "3,1.000000e-3,1.0000,0.5,-0.6,0.001,0.01,0.02,0.3,300.0,0.25";
        assert_eq!(LogRow::parse(eleven).unwrap(), new);
        assert!(LogRow::parse("1,2,3").is_none());
    }

    /// The encoder's and the actor's outputs on a fixed input: which parts a step changed.
    fn probe(tr: &Trainer, eps: &[Episode]) -> (Vec<f32>, Vec<f32>) {
        let s = &tr.cfg.spec;
        let (d, l, a) = (
            usize::from(s.embed_dim),
            usize::from(s.context),
            s.action_dim(),
        );
        let (h, w) = (usize::from(s.image_height), usize::from(s.image_width));
        let dev = &tr.device;
        let px: Vec<f32> = eps[0].frames[..3 * h * w]
            .iter()
            .map(|&p| f32::from(p))
            .collect();
        let q = embed_instruction(&eps[0].instruction, d);
        let e = tr
            .model()
            .encoder
            .forward(tensor(px, [1, 3, h, w], dev), tensor(q, [1, d], dev));
        let act = tr.model().actor.forward(
            Tensor::ones([1, d], dev),
            Tensor::ones([1, l, d], dev),
            Tensor::zeros([1, l, a], dev),
            None,
        );
        (host(e), host(act))
    }

    /// Two segments of `t` ticks whose demonstrated gripper commands are `grips` (joints 0),
    /// `valid` as given, segment 0 starting at its episode's start.
    fn gripper_batch(grips: &[f32], valid: &[bool], t: usize, a: usize) -> Batch {
        let n = grips.len();
        Batch {
            b: n / t,
            t,
            pixels: Vec::new(),
            actions: vec![0.0; n * a],
            targets: grips
                .iter()
                .flat_map(|&g| std::iter::repeat_n(0.0, a - 1).chain([g]))
                .collect(),
            q: Vec::new(),
            valid: valid.to_vec(),
            at_start: vec![true, false],
            imitate: vec![true; n],
            target_xy: Vec::new(),
            blocks_xy: Vec::new(),
            dest_xy: Vec::new(),
            joints: Vec::new(),
            origin: Vec::new(),
            embeddings: None,
        }
    }

    #[test]
    fn first_window_and_gripper_switch_ticks_get_their_weights() {
        let mut cfg = TrainConfig::new(tiny_spec(), 10, 0);
        let a = cfg.spec.action_dim();
        // Segment 0 (from its episode's start) closes at tick 5; segment 1 opens at tick 2 and
        // its padded last tick repeats a closed command, which is no switch. C = 4.
        let grips = [
            0., 0., 0., 0., 0., 1., 1., 1., 1., 1., 0., 0., 0., 0., 0., 1.,
        ];
        let mut valid = vec![true; 16];
        valid[15] = false;
        let batch = gripper_batch(&grips, &valid, 8, a);
        let ticks = [
            (0, 0),
            (0, 3),
            (0, 4),
            (0, 6),
            (0, 7),
            (1, 0),
            (1, 1),
            (1, 3),
            (1, 4),
            (1, 6),
        ];
        // (first-window weight, grip-event weight, its radius) → each tick's weight.
        let cases: [(f32, f32, usize, [f32; 10]); 4] = [
            // Grip events off (weight 1) whatever the radius: only the first window counts.
            (5.0, 1.0, 3, [5., 5., 1., 1., 1., 1., 1., 1., 1., 1.]),
            (5.0, 3.0, 1, [5., 5., 3., 3., 1., 1., 3., 3., 1., 1.]),
            // Both apply at (0, 3) with a radius of 2: the larger weight counts.
            (2.0, 3.0, 2, [2., 3., 3., 3., 3., 3., 3., 3., 3., 1.]),
            // A weight below 1 lowers its ticks too.
            (
                0.0,
                0.5,
                2,
                [0., 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 0.5, 1.],
            ),
        ];
        for (first, event, radius, want) in cases {
            cfg.first_window_action_weight = first;
            cfg.grip_event_action_weight = event;
            cfg.grip_event_ticks = radius;
            let w = action_tick_weights(&ticks, &batch, 4, &cfg);
            assert_eq!(w, want, "first {first}, event {event} within {radius}");
        }
        // action_losses divides by the weights' sum: a weighted mean per tick.
        let dev = Device::flex();
        let pred = tensor(vec![1.0, 0.0, 3.0, 0.0], [2, 2], &dev);
        let target = tensor(vec![0.0, 0.0, 0.0, 0.0], [2, 2], &dev);
        let (mse, _) = action_losses(pred, target, tensor(vec![3.0, 1.0], [2], &dev));
        assert!((scalar(&mse) - (3.0 * 1.0 + 9.0) / 4.0).abs() < 1e-6);
        for field in ["first_window_action_weight", "grip_event_action_weight"] {
            let mut bad = TrainConfig::new(tiny_spec(), 10, 0);
            match field {
                "first_window_action_weight" => bad.first_window_action_weight = f32::INFINITY,
                _ => bad.grip_event_action_weight = -1.0,
            }
            assert!(bad.validate().unwrap_err().contains(field), "{field}");
        }
    }

    #[test]
    fn a_detours_decoy_ticks_are_history_never_targets() {
        let _serial = crate::serial_test();
        let (mut cfg, clean) = tiny_run(1);
        cfg.action_dropout = 1.0; // no history: a tick's loss sees only its own target
        let tr = Trainer::new(cfg.clone(), &clean);
        let net = tr.net.as_ref().unwrap();
        let a = cfg.spec.action_dim();
        // The same episodes with absurd actions in the first 3 ticks (a decoy's, say).
        let mut bad = clean.clone();
        for ep in &mut bad {
            ep.actions[..3 * a].fill(1e3);
        }
        let action_loss = |eps: &[Episode], from: usize| {
            let eps: Vec<Episode> = eps
                .iter()
                .cloned()
                .map(|mut e| {
                    e.imitate_from = from;
                    e
                })
                .collect();
            let mut rng = Rng::new(5);
            let batch = sample_batch(&eps, &tr.qs, &cfg.spec, 4, 8, 1.0, &mut rng);
            assert_eq!(batch.imitate.iter().filter(|&&i| !i).count(), 4 * from);
            let l = batch_losses(net, &batch, &cfg, 0, &mut rng, &tr.device);
            l.action_mse
        };
        let (masked_clean, masked_bad) = (action_loss(&clean, 3), action_loss(&bad, 3));
        assert_eq!(
            masked_clean, masked_bad,
            "decoy ticks reached the action loss"
        );
        let unmasked_bad = action_loss(&bad, 0);
        assert!(
            unmasked_bad > 1e3 * masked_clean,
            "{unmasked_bad} vs {masked_clean}"
        );
    }

    #[test]
    fn gradient_scale_is_exact() {
        let dev = Device::flex().autodiff();
        for (s, want) in [(1.0, 3.0), (0.25, 0.75), (0.0, 0.0)] {
            let x = Tensor::<1>::from_floats([1.0, -2.0], &dev).require_grad();
            let y = scale_grad(x.clone(), s);
            assert_eq!(
                host(y.clone()),
                vec![1.0, -2.0],
                "forward unchanged at s = {s}"
            );
            let g = x.grad(&y.mul_scalar(3.0).sum().backward());
            let g = g.map(|g| g.to_data().try_to_vec::<f32>().unwrap());
            assert_eq!(g.unwrap_or(vec![0.0, 0.0]), vec![want, want], "s = {s}");
        }
    }

    #[test]
    fn encoder_pretraining_learns_joints_and_leaves_the_policy_alone() {
        let _serial = crate::serial_test();
        let (mut cfg, eps) = tiny_run(10);
        cfg.encoder_pretrain_steps = 80;
        cfg.encoder_pretrain_frames = 32;
        assert!(
            cfg.validate()
                .unwrap_err()
                .contains("encoder_pretrain_steps"),
            "pre-training with no frame read-out is refused by name"
        );
        cfg.loss_weights.joints_aux = 1.0;
        cfg.validate().unwrap();
        let mut tr = Trainer::new(cfg, &eps);
        assert!(tr.net().aux.as_ref().unwrap().joints.is_some());
        let before = probe(&tr, &eps);
        let rng = tr.rng.clone();
        let mut losses = Vec::new();
        tr.pretrain_encoder(&eps, |step, l| {
            assert_eq!(step, losses.len());
            losses.push(l);
        });
        assert_eq!(losses.len(), 80);
        // The synthetic "joints" are the square's coordinates (0.3..0.85), so the zero-initialised
        // read-out starts near their mean square (≈ 0.3) and must learn them from the image.
        let (first, last) = (mean(&losses[..10]), mean(&losses[70..]));
        assert!(first > 0.1, "start {first}");
        assert!(last < 0.25 * first, "joints read-out {first} → {last}");
        let after = probe(&tr, &eps);
        assert_ne!(before.0, after.0, "the encoder trained");
        assert_eq!(before.1, after.1, "the actor is not touched");
        assert_eq!(tr.rng, rng, "the policy's sampling stream is not touched");
        assert_eq!(tr.step, 0, "pre-training steps are not policy steps");
    }

    #[test]
    fn encoder_pretraining_runs_at_its_own_rate_and_its_key_records_that_rate() {
        let _serial = crate::serial_test();
        let (mut cfg, eps) = tiny_run(1);
        cfg.encoder_pretrain_steps = 5;
        cfg.encoder_pretrain_frames = 16;
        cfg.loss_weights.joints_aux = 1.0;
        let pretrained = |lr: f64, pretrain_lr: Option<f64>| {
            let mut c = cfg.clone();
            c.lr = lr;
            c.encoder_pretrain_lr = pretrain_lr;
            c.validate().unwrap();
            let key = PretrainKey::new(&c, "synthetic", &eps);
            let mut tr = Trainer::new(c, &eps);
            tr.pretrain_encoder(&eps, |_, _| {});
            (probe(&tr, &eps).0, serde_json::to_value(key).unwrap())
        };
        // Unset, the pre-training follows `lr` (what configurations before the field meant).
        let follows = pretrained(1e-3, None);
        let own = pretrained(5e-3, Some(1e-3));
        let faster = pretrained(1e-3, Some(5e-3));
        assert_eq!(
            own, follows,
            "the policy's rate does not reach the pre-training"
        );
        assert_ne!(faster.0, follows.0, "the pre-training's rate does");
        assert_eq!(faster.1["optimiser"][0], 5e-3, "{}", faster.1);
        assert_ne!(faster.1, follows.1);
        for bad in [0.0, -1e-3, f64::NAN] {
            cfg.encoder_pretrain_lr = Some(bad);
            assert!(
                cfg.validate().unwrap_err().contains("encoder_pretrain_lr"),
                "{bad}"
            );
        }
    }

    #[test]
    fn a_run_started_from_a_shared_pretraining_continues_as_if_it_had_pretrained_itself() {
        let _serial = crate::serial_test();
        let (mut cfg, eps) = tiny_run(3);
        cfg.encoder_pretrain_steps = 20;
        cfg.encoder_pretrain_frames = 16;
        cfg.loss_weights.joints_aux = 1.0;
        let key = PretrainKey::new(&cfg, "synthetic", &eps);
        let dir = tempfile::tempdir().unwrap();
        let mut own = Trainer::new(cfg.clone(), &eps);
        own.pretrain_encoder(&eps, |_, _| {});
        own.save_pretrained(dir.path(), &key).unwrap();
        let want: Vec<LogRow> = (0..3).map(|_| own.step(&eps)).collect();

        let mut shared = Trainer::new(cfg.clone(), &eps);
        shared.load_pretrained(dir.path(), &key).unwrap();
        let got: Vec<LogRow> = (0..3).map(|_| shared.step(&eps)).collect();
        for (g, w) in got.iter().zip(&want) {
            assert_eq!((g.total, g.aux), (w.total, w.aux), "step {}", g.step);
        }
        assert_eq!(probe(&shared, &eps), probe(&own, &eps));

        // Another policy on the same encoder shares the key; another seed does not.
        let mut bc = cfg.clone();
        bc.spec.variant = Variant::Bc;
        assert_eq!(PretrainKey::new(&bc, "synthetic", &eps), key);
        let mut other = cfg.clone();
        other.seed += 1;
        let err = Trainer::new(other.clone(), &eps)
            .load_pretrained(dir.path(), &PretrainKey::new(&other, "synthetic", &eps))
            .unwrap_err();
        let msg = err.to_string();
        assert!(
            msg.contains(PRETRAINED_KEY_FILE) && msg.contains("`seed` is 7 there but 8 here"),
            "{msg}"
        );
        // A field the saved key leaves out (the destination read-out at 0) is named as absent.
        let mut dest = cfg.clone();
        dest.loss_weights.frame_dest_aux = 8.0;
        let msg = Trainer::new(dest.clone(), &eps)
            .load_pretrained(dir.path(), &PretrainKey::new(&dest, "synthetic", &eps))
            .unwrap_err()
            .to_string();
        assert!(
            msg.contains("`dest_read_out` is absent there but 8.0 here"),
            "{msg}"
        );
        let none = tempfile::tempdir().unwrap();
        let msg = Trainer::new(cfg.clone(), &eps)
            .load_pretrained(none.path(), &key)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("was the run pre-trained?"), "{msg}");

        // Another data set (a DAgger set extending these demonstrations, say) is refused by
        // the plain load and taken by the other-data load, which keeps the source's data fields;
        // the encoder it loads is the source's, and another seed is still refused.
        let more = synthetic_episodes(&cfg.spec, 9, 16, 1);
        let key9 = PretrainKey::new(&cfg, "synthetic,dagger", &more);
        let msg = Trainer::new(cfg.clone(), &more)
            .load_pretrained(dir.path(), &key9)
            .unwrap_err()
            .to_string();
        assert!(msg.contains("`data` is \"synthetic\" there"), "{msg}");
        let mut extended = Trainer::new(cfg.clone(), &more);
        let kept = extended
            .load_pretrained_on_other_data(dir.path(), &key9)
            .unwrap();
        assert_eq!(kept, key);
        let mut fresh = Trainer::new(cfg.clone(), &eps);
        fresh.load_pretrained(dir.path(), &key).unwrap();
        assert_eq!(probe(&extended, &eps), probe(&fresh, &eps));
        let msg = Trainer::new(other.clone(), &more)
            .load_pretrained_on_other_data(dir.path(), &PretrainKey::new(&other, "x", &more))
            .unwrap_err()
            .to_string();
        assert!(msg.contains("`seed` is 7 there but 8 here"), "{msg}");
    }

    #[test]
    fn with_film_the_frame_embedding_learns_the_named_target() {
        let _serial = crate::serial_test();
        // The synthetic target is the corner the instruction names; the image shows it only as
        // the square's drift from a random start. A frame read-out of `e_t` learns it when the
        // encoder reads the instruction (FiLM) and cannot when it does not.
        let pretrained = |film: bool| {
            let (mut cfg, eps) = tiny_run(1);
            cfg.spec.encoder_film = film;
            cfg.encoder_pretrain_steps = 100;
            cfg.encoder_pretrain_frames = 32;
            cfg.loss_weights.frame_target_aux = 1.0;
            let mut tr = Trainer::new(cfg, &eps);
            assert!(tr.net().aux.as_ref().unwrap().frame_target.is_some());
            let mut losses = Vec::new();
            tr.pretrain_encoder(&eps, |_, l| losses.push(l));
            mean(&losses[90..])
        };
        let (film, plain) = (pretrained(true), pretrained(false));
        // Measured: 0.0015 vs 0.064 (both start at 0.49).
        assert!(film < 0.2 * plain, "FiLM {film} vs plain {plain}");
    }

    #[test]
    fn the_destination_read_out_trains_only_when_weighted() {
        let _serial = crate::serial_test();
        // The synthetic destination is the corner the instruction names (`synthetic_episodes`),
        // learnable through FiLM as the target is. Its head exists and its loss falls when the
        // weight is on; with the weight off there is no head and pre-training's key is unchanged.
        let (mut cfg, eps) = tiny_run(1);
        cfg.spec.encoder_film = true;
        cfg.encoder_pretrain_steps = 60;
        cfg.encoder_pretrain_frames = 32;
        cfg.loss_weights.frame_dest_aux = 1.0;
        let key = PretrainKey::new(&cfg, "d", &eps);
        let mut tr = Trainer::new(cfg.clone(), &eps);
        let aux = tr.net().aux.as_ref().unwrap();
        assert!(aux.frame_dest.is_some() && aux.frame_target.is_none());
        let mut losses = Vec::new();
        tr.pretrain_encoder(&eps, |_, l| losses.push(l));
        let (first, last) = (mean(&losses[..5]), mean(&losses[50..]));
        assert!(last < 0.3 * first, "destination read-out {first} → {last}");
        cfg.loss_weights.frame_dest_aux = 0.0;
        cfg.loss_weights.frame_target_aux = 1.0;
        let off = PretrainKey::new(&cfg, "d", &eps);
        assert_ne!(key, off);
        let json = serde_json::to_value(&off).unwrap();
        assert!(json.get("dest_read_out").is_none(), "{json}");
        assert!(
            Trainer::new(cfg, &eps)
                .net()
                .aux
                .as_ref()
                .unwrap()
                .frame_dest
                .is_none()
        );
    }

    /// A frame read-out that only its own weight turns on: with `set(weights, 1)` its head
    /// (`head`) exists and pre-training's loss falls on the tiny run's episodes after `prepare`;
    /// the key names the weight as `key_field`, and at 0 leaves it out and has no head.
    fn read_out_trains_only_when_weighted(
        set: fn(&mut LossWeights, f32),
        head: fn(&crate::model::AuxHeads) -> bool,
        key_field: &str,
        prepare: fn(&mut [Episode]),
    ) {
        let (mut cfg, mut eps) = tiny_run(1);
        prepare(&mut eps);
        cfg.encoder_pretrain_steps = 60;
        cfg.encoder_pretrain_frames = 32;
        set(&mut cfg.loss_weights, 1.0);
        let key = serde_json::to_value(PretrainKey::new(&cfg, "d", &eps)).unwrap();
        assert_eq!(key.get(key_field), Some(&serde_json::json!(1.0)), "{key}");
        let mut tr = Trainer::new(cfg.clone(), &eps);
        let aux = tr.net().aux.as_ref().unwrap();
        assert!(head(aux) && aux.frame_dest.is_none());
        let mut losses = Vec::new();
        tr.pretrain_encoder(&eps, |_, l| losses.push(l));
        let (first, last) = (mean(&losses[..5]), mean(&losses[50..]));
        assert!(last < 0.3 * first, "{key_field} {first} → {last}");
        set(&mut cfg.loss_weights, 0.0);
        cfg.loss_weights.frame_target_aux = 1.0;
        let off = serde_json::to_value(PretrainKey::new(&cfg, "d", &eps)).unwrap();
        assert!(off.get(key_field).is_none(), "{off}");
        let tr = Trainer::new(cfg, &eps);
        assert!(!head(tr.net().aux.as_ref().unwrap()));
    }

    #[test]
    fn the_gripper_read_out_trains_only_when_weighted() {
        let _serial = crate::serial_test();
        // The synthetic joints follow the drawn square, so the gripper position (their forward
        // kinematics) is a smooth function of the image.
        read_out_trains_only_when_weighted(
            |w, x| w.frame_gripper_aux = x,
            |a| a.frame_gripper.is_some(),
            "gripper_read_out",
            |_| {},
        );
    }

    #[test]
    fn the_nearness_read_out_trains_only_when_weighted() {
        let _serial = crate::serial_test();
        read_out_trains_only_when_weighted(
            |w, x| w.frame_near_aux = x,
            |a| a.frame_near.is_some(),
            "near_read_out",
            // The synthetic named corner is nowhere near the gripper (nearness ≈ 0, nothing to
            // learn): put it under the gripper, so the read-out must learn nearness 1.
            |eps| {
                for ep in eps {
                    let j = ep.joints.len() / ep.steps;
                    let k = 2 * ep.named.expect("synthetic episodes name their block");
                    let g = gripper_xy(&ep.joints, j);
                    for t in 0..ep.steps {
                        let at = t * BLOCKS_XY + k;
                        ep.blocks_xy[at..at + 2].copy_from_slice(&g[2 * t..2 * t + 2]);
                    }
                }
            },
        );
    }

    #[test]
    fn a_frozen_encoder_trains_the_policy_exactly_as_a_detached_one_from_its_table() {
        let _serial = crate::serial_test();
        let mut spec = tiny_spec();
        spec.encoder_film = true; // the table must pair each frame with its own instruction
        let eps = synthetic_episodes(&spec, 6, 12, 4);
        assert_ne!(eps[0].instruction, eps[1].instruction);
        let mut cfg = TrainConfig::new(spec, 5, 3);
        cfg.batch = 3;
        cfg.segment_frames = 8;
        cfg.encoder_grad_scale = 0.0;
        // One trainer after the other: burn draws weights lazily from one seeded stream.
        let run = |cfg: &TrainConfig| {
            let mut tr = Trainer::new(cfg.clone(), &eps);
            let rows: Vec<LogRow> = (0..5).map(|_| tr.step(&eps)).collect();
            (probe(&tr, &eps), rows, tr)
        };
        let (want, want_rows, _) = run(&cfg);
        cfg.encoder_frozen = true;
        let (got, rows, tr) = run(&cfg);
        for (step, (a, b)) in want_rows.iter().zip(&rows).enumerate() {
            for (name, x, y) in [
                ("total", a.total, b.total),
                ("action_mse", a.action_mse, b.action_mse),
                ("dynamics", a.dynamics, b.dynamics),
                ("consistency", a.consistency, b.consistency),
            ] {
                assert!((x - y).abs() < 1e-5, "step {step} {name}: {x} vs {y}");
            }
        }
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(a, b)| (a - b).abs() < 1e-4);
        assert!(
            close(&got.0, &want.0) && close(&got.1, &want.1),
            "the same weights"
        );
        // The table holds what the encoder gives (episode 0, frame 0 is what `probe` encodes).
        let d = usize::from(cfg.spec.embed_dim);
        assert!(close(&tr.frozen.as_ref().unwrap()[0][..d], &got.0));
        // A frame read-out would move an unfrozen encoder; a frozen one it leaves alone.
        cfg.loss_weights.joints_aux = 1.0;
        let (got, rows, tr) = run(&cfg);
        assert!(
            rows.iter().all(|r| r.aux == 0.0),
            "no read-out trains in the policy steps"
        );
        assert!(
            close(&tr.frozen.as_ref().unwrap()[0][..d], &got.0),
            "encoder unchanged"
        );
        cfg.encoder_grad_scale = 0.1;
        let msg = cfg.validate().unwrap_err();
        assert!(msg.contains("encoder_grad_scale = 0.1") && msg.contains("encoder_frozen"));
    }

    #[test]
    fn encoder_grad_scale_zero_keeps_policy_losses_out_of_the_encoder() {
        let _serial = crate::serial_test();
        let spec = tiny_spec();
        let eps = synthetic_episodes(&spec, 4, 8, 2);
        let mut cfg = TrainConfig::new(spec, 4, 3);
        cfg.batch = 2;
        cfg.segment_frames = 8;
        for (scale, joints_aux, encoder_moves) in
            [(1.0, 0.0, true), (0.0, 0.0, false), (0.0, 1.0, true)]
        {
            let mut c = cfg.clone();
            c.encoder_grad_scale = scale;
            c.loss_weights.joints_aux = joints_aux;
            let mut tr = Trainer::new(c, &eps);
            let before = probe(&tr, &eps);
            let row = tr.step(&eps);
            let after = probe(&tr, &eps);
            let case = format!("scale {scale}, joints aux {joints_aux}");
            assert_eq!(before.0 != after.0, encoder_moves, "encoder, {case}");
            assert_ne!(before.1, after.1, "the actor always trains, {case}");
            assert_eq!(row.aux > 0.0, joints_aux > 0.0, "{case}");
        }
        cfg.encoder_grad_scale = -0.5;
        assert!(cfg.validate().unwrap_err().contains("encoder_grad_scale"));
        // A configuration written before these fields existed keeps its meaning.
        let old: TrainConfig =
            serde_json::from_str(include_str!("../../runs/lab/e17/config.json")).unwrap();
        assert_eq!(
            (
                old.encoder_grad_scale,
                old.encoder_pretrain_steps,
                old.loss_weights.joints_aux,
                old.first_window_action_weight,
                old.grip_event_action_weight,
                old.grip_event_ticks,
                old.loss_weights.frame_target_aux,
                old.spec.encoder_film,
                old.pretrain_lr()
            ),
            (1.0, 0, 0.0, 1.0, 1.0, 2, 0.0, false, old.lr)
        );
    }
}
