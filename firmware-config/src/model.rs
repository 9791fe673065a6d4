//! The model specification and the bundle manifest: the contract between the trainer (which
//! writes the spec and the weights), the exporter (which writes the bundle) and the runtime (which
//! reads it).
//!
//! # Inference semantics (the trainer's `eval` and the runtime's `Engine::step` both do exactly this)
//!
//! Per control tick `t = 0, 1, 2, …` with camera image `o_t` (u8 RGB `[3, H, W]`):
//!
//! 1. **frame**: `(e_t, w_t) = frame(o_t)`, `e_t ∈ R^D`, `w_t ∈ [0, 1]` (the FrameScorer; the
//!    graph normalises pixels itself; with [`ModelSpec::encoder_film`] it also takes the
//!    instruction embedding `q`, constant over an episode). Push `e_t` into the frame ring
//!    (capacity `L`).
//! 2. **fusion** (eq. 2): `S_e += w_t·e_t`, `S_w += w_t`, `n += 1`. When `n == C` the window closes:
//!    `h = S_e / max(S_w, FUSION_EPS)` is pushed into the dynamics ring (capacity `K`, oldest
//!    dropped when full), and `S_e, S_w, n` reset to zero.
//! 3. **reason** runs at `t = 0` and whenever a window closed at this tick: inputs
//!    `instruction = q` (see [`crate::instruction`]), `dynamics [1, K, D]` left-aligned (oldest
//!    first, the `n_h` valid windows in slots `0..n_h`, zeros after), `dynamics_mask [1, K]`
//!    (1.0 for valid slots). The transformer runs causally over `[q, slot_0, …, slot_{K-1}]` and
//!    `next_dynamics` is its output at the last valid token (token `n_h`; token 0 = `q` when no
//!    window has closed yet). That output is the goal `g` until the next window closes.
//!    For [`Variant::Bc`] there is no reason graph and the goal is all zeros; for
//!    [`Variant::LanguageGoal`] the goal is `q` itself.
//! 4. **act**: inputs `goal [1, D]`, `frames [1, L, D]` (the last `min(t+1, L)` embeddings,
//!    left-aligned, oldest first, so the newest `e_t` is in slot `n_f - 1`), `actions [1, L, A]`
//!    (slot `i` holds the action taken after the frame in slot `i`; the newest frame's slot holds
//!    zeros), `mask [1, L]` (1.0 for valid slots). Tokens are `[g, e_0, a_0, e_1, a_1, …]` with a
//!    learned timestep embedding per slot, LayerNorm and a causal mask; `action [1, A]` is the
//!    head's output at the newest frame token. With [`ModelSpec::proprio`] the act graph also
//!    takes the arm's measured joint positions at this tick (see [`Proprio`]; the trainer's eval
//!    does this, the exporter and the runtime refuse such a spec for now). With
//!    [`ModelSpec::action_chunk`] `k > 1` the head predicts `k` actions at once and the graph's
//!    output is `action_chunk [1, k·A]` instead (action `o` is for the tick `o` later); the
//!    tick's action `[A]` is then [`ensemble`]'s mean of every chunk's prediction for this tick,
//!    over the chunks of the last `min(t + 1, k)` ticks, and everything below uses that mean.
//! 5. The action is `A = joints + 1` values: joint position targets in radians (absolute), then the
//!    gripper logit (`> 0` = close). The joint targets aim `H = action_horizon` ticks ahead: the
//!    tick's joint command is `c_t = c_{t−1} + (a_t − c_{t−1}) / H` ([`joint_command`]), with
//!    `c_{−1}` the measured joint positions at the episode's start; `H = 1` gives `c_t = a_t`.
//!    (Trained on the demonstrations' command `H − 1` ticks ahead, a policy moving at the expert's
//!    speed predicts `a_t = c_{t−1} + H·v`, so `c_t` steps by `v`; near a goal it slows down.)
//!    What is fed back into the ring is the command as sent — `c_t`, or what the runtime's
//!    safety filter let through of it (the runtime steps the next tick from the last command
//!    sent, which then replaces the slot's joints) — and the gripper as 1.0 (closed) or 0.0
//!    (open), the decision, not the logit. The history says where the arm was told to go.
//!
//! Episode start resets the rings and sums. Every graph has fixed shapes (`[1, …]`).

use serde::{Deserialize, Serialize};

/// Smallest score sum the fusion divides by.
pub const FUSION_EPS: f32 = 1e-6;

/// Graph input/output names, fixed for every bundle.
pub mod io {
    /// frame graph input: u8 `[1, 3, H, W]`.
    pub const IMAGE: &str = "image";
    /// frame graph output: f32 `[1, D]`.
    pub const EMBEDDING: &str = "embedding";
    /// frame graph output: f32 `[1, 1]` in `[0, 1]`.
    pub const SCORE: &str = "score";
    /// reason graph input (and frame graph input with `ModelSpec::encoder_film`): f32 `[1, D]`.
    pub const INSTRUCTION: &str = "instruction";
    /// reason graph input: f32 `[1, K, D]`.
    pub const DYNAMICS: &str = "dynamics";
    /// reason graph input: f32 `[1, K]`.
    pub const DYNAMICS_MASK: &str = "dynamics_mask";
    /// reason graph output: f32 `[1, D]`.
    pub const NEXT_DYNAMICS: &str = "next_dynamics";
    /// act graph input: f32 `[1, D]`.
    pub const GOAL: &str = "goal";
    /// act graph input: f32 `[1, L, D]`.
    pub const FRAMES: &str = "frames";
    /// act graph input: f32 `[1, L, A]`.
    pub const ACTIONS: &str = "actions";
    /// act graph input: f32 `[1, L]`.
    pub const MASK: &str = "mask";
    /// act graph output: f32 `[1, A]` (`ModelSpec::action_chunk` 1).
    pub const ACTION: &str = "action";
    /// act graph output: f32 `[1, k·A]`, `k = ModelSpec::action_chunk > 1`: the next `k` actions.
    pub const ACTION_CHUNK: &str = "action_chunk";
}

/// Which model family a bundle holds (the paper's method and its baselines).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Variant {
    /// DynaMind: the goal is the predicted next dynamics.
    Dynamind,
    /// Vanilla behaviour cloning: no dynamics, the goal token is zeros.
    Bc,
    /// Language-guided: the goal token is the instruction embedding.
    LanguageGoal,
}

/// How frames are weighted inside a window (the paper's Fig. 6 ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weighting {
    /// The learned FrameScorer.
    Learned,
    /// Every frame weight 1.
    Equal,
    /// Uniform random weights (training and eval only; the runtime refuses it).
    Random,
    /// One random frame per window (training and eval only; the runtime refuses it).
    RandomFrame,
}

/// The instruction encoder a model was trained with.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InstructionEncoder {
    /// [`crate::instruction::encode`], into `D` buckets.
    HashV1,
}

/// What the image encoder's linear layer reads from the last conv layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EncoderHead {
    /// Every conv layer ReLU; the flattened `[C, h, w]` output (CHW order). Bundles and runs
    /// written before this field existed have this head, so a spec without it means this.
    #[default]
    Flatten,
    /// Spatial softmax (keypoints): the last conv layer has no ReLU; per channel `c` a softmax
    /// over its `h·w` logits gives the expected position `(x_c, y_c)` on the pixel-centre grid
    /// `x_j = (2j + 1)/w − 1`, `y_i = (2i + 1)/h − 1`, and `m_c` is the channel's largest logit
    /// (is the feature there at all). The linear layer reads `[x_0, y_0, …, x_{C−1}, y_{C−1},
    /// m_0, …, m_{C−1}]` (`3C` values).
    SpatialSoftmax,
}

/// What the action transformer knows of the arm's measured joint positions `p_t` (the joint
/// feedback read at the tick of the newest frame, rad). Specs written before the field existed
/// have [`Proprio::None`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Proprio {
    /// Nothing: the arm's posture is known only from the images and the action history.
    #[default]
    None,
    /// The newest frame token also gets `p_t·P` (tensor `actor.proprio`, `J → D`, no bias);
    /// older frame tokens get nothing, so the actor cannot extrapolate a measured velocity.
    Input,
    /// [`Proprio::Input`], and the head's joint outputs are offsets: the act graph's joint
    /// outputs are `p_t + head`, so the head predicts the step from where the arm is.
    Residual,
}

/// The spatial-softmax grid of an `h × w` plane (`EncoderHead::SpatialSoftmax`), row-major: pixel
/// `(i, j)` gives its centre `[x_j, y_i]` in `[-1, 1]`, `x_j = (2j + 1)/w − 1`, `y_i = (2i + 1)/h − 1`.
pub fn keypoint_grid(h: usize, w: usize) -> impl Iterator<Item = [f32; 2]> {
    let coord = |index: usize, n: usize| (2 * index + 1) as f32 / n as f32 - 1.0;
    (0..h).flat_map(move |i| (0..w).map(move |j| [coord(j, w), coord(i, h)]))
}

/// The architecture and window sizes of a trained model.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSpec {
    /// Model family.
    pub variant: Variant,
    /// Frame weighting inside windows.
    pub weighting: Weighting,
    /// Embedding width `D`.
    pub embed_dim: u16,
    /// Frames per window `C`.
    pub window: u16,
    /// Windows the reasoner sees `K`.
    pub max_windows: u16,
    /// Frames the action transformer sees `L`.
    pub context: u16,
    /// Camera image height `H` (pixels).
    pub image_height: u16,
    /// Camera image width `W` (pixels).
    pub image_width: u16,
    /// Number of arm joints; the action is `joints` targets + 1 gripper logit.
    pub joints: u8,
    /// Attention heads (both transformers).
    pub heads: u8,
    /// Transformer layers (both transformers).
    pub layers: u8,
    /// Feed-forward width in the transformers.
    pub ff_dim: u16,
    /// Hidden width of the FrameScorer MLP.
    pub scorer_hidden: u16,
    /// Output channels of each conv layer of the image encoder (kernel 4, padding 1, ReLU).
    pub conv_channels: heapless::Vec<u16, 8>,
    /// Stride of each conv layer.
    pub conv_strides: heapless::Vec<u8, 8>,
    /// What the encoder's linear layer reads from the last conv layer.
    #[serde(default)]
    pub encoder_head: EncoderHead,
    /// FiLM conditioning of the image encoder on the instruction: every conv layer `i`'s output
    /// `x` (before its ReLU) becomes `x·(1 + γ_i) + β_i` per channel, with `[γ_i, β_i] = q·W_i +
    /// b_i` (tensor `encoder.films.{i}`, `D → 2·c_i`). The frame graph then also takes the
    /// instruction embedding `q`. Specs written before the field existed have no FiLM.
    #[serde(default)]
    pub encoder_film: bool,
    /// What the action transformer knows of the measured joint positions ([`Proprio`]).
    #[serde(default)]
    pub proprio: Proprio,
    /// Ticks ahead the act graph's joint outputs aim `H` (step 5 of the module docs): 1 means the
    /// outputs are this tick's joint targets, the meaning of every spec written before the field
    /// existed.
    #[serde(default = "one_tick")]
    pub action_horizon: u8,
    /// Ticks of actions the act graph predicts at once `k` (action chunking with temporal
    /// ensembling, as in ACT): the head's output at a frame token is `k` actions `[k, A]`, the
    /// first for this tick and action `o` for the tick `o` later. The action a tick uses is the
    /// mean, per value (the gripper as its logit), of every prediction made for it: at tick `t`,
    /// action `o` of the chunks predicted at ticks `t − o`, `0 ≤ o < k`, `o ≤ t`. `k = 1` is one
    /// action per tick, the meaning of every spec written before the field existed. With
    /// `k > 1` the act graph's output is [`io::ACTION_CHUNK`] and the tick acts on [`ensemble`].
    #[serde(default = "one_tick")]
    pub action_chunk: u8,
    /// Instruction encoder.
    pub instruction_encoder: InstructionEncoder,
}

/// Why a model spec is unusable.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecError {
    /// The field.
    pub field: &'static str,
    /// What is allowed.
    pub allowed: &'static str,
}

impl core::fmt::Display for SpecError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        write!(
            f,
            "model spec field `{}`: allowed {}",
            self.field, self.allowed
        )
    }
}

impl core::error::Error for SpecError {}

fn one_tick() -> u8 {
    1
}

/// The joint command of a tick (step 5 of the module docs): `c = last + (a − last) / H` per joint,
/// where `a` is the act graph's joint output, `last` the joint command before it (at an episode's
/// first tick, the measured joint positions) and `H` the spec's `action_horizon`. With `H = 1` this
/// is `a` itself. `out`, `action` and `last` have at least `joints` values.
pub fn joint_command(action: &[f32], last: &[f32], horizon: u8, out: &mut [f32]) {
    let h = f32::from(horizon.max(1));
    for ((o, &a), &l) in out.iter_mut().zip(action).zip(last) {
        *o = if horizon <= 1 { a } else { l + (a - l) / h };
    }
}

/// The gripper decision of an action's last value, the logit (step 5 of the module docs): `> 0`
/// closes, anything else opens (0 and NaN too). The one place it is written: the runtime's
/// safety filter and engine, the trainer's inference and the exporter's checks all call it.
pub fn gripper_closes(logit: f32) -> bool {
    logit > 0.0
}

/// The gripper as it is fed back into the action ring (step 5): the decision, 1.0 closed or 0.0
/// open, not the logit.
pub fn gripper_fed_back(logit: f32) -> f32 {
    if gripper_closes(logit) { 1.0 } else { 0.0 }
}

/// Temporal ensembling (`ModelSpec::action_chunk`, step 4 of the module docs): writes into `out`
/// (`A` values) the mean, per value, of action `o` of the chunk predicted `o` ticks ago, for every
/// chunk given. `newest_first` yields the kept chunks (`k·A` values each, at most `k`), the one
/// predicted this tick first. With one chunk, `out` is its first action, bit for bit. The one
/// place it is written: the trainer's inference, the exporter's reference rings and the runtime's
/// tick all call it.
pub fn ensemble<'a>(newest_first: impl IntoIterator<Item = &'a [f32]>, out: &mut [f32]) {
    let a = out.len();
    let mut n = 0usize;
    for (age, chunk) in newest_first.into_iter().enumerate() {
        let action = &chunk[age * a..(age + 1) * a];
        if age == 0 {
            out.copy_from_slice(action);
        } else {
            out.iter_mut().zip(action).for_each(|(o, v)| *o += v);
        }
        n += 1;
    }
    if n > 1 {
        let n = n as f32;
        out.iter_mut().for_each(|v| *v /= n);
    }
}

/// Conv kernel size of the image encoder.
pub const CONV_KERNEL: usize = 4;
/// Conv padding of the image encoder.
pub const CONV_PADDING: usize = 1;

impl ModelSpec {
    /// The default demo model: D = 128, C = 4, K = 16, L = 8, 64×64 images, 3 joints, 4 heads,
    /// 1 layer, feed-forward 256, scorer hidden 64; an encoder of convs [16, 32, 32] with strides
    /// [2, 2, 1], conditioned on the instruction (FiLM after every conv) and read out as
    /// keypoints (spatial softmax). This is the spec of the trainer's default recipe, the one its
    /// README's results table measures best (FiLM is what lets the encoder find the named block).
    /// `C = 4` with `K = 16` is the interval sweep's best of C ∈ {2, 4, 8, 16} at the same 64
    /// frames (`runs/compare-interval`). The act graph predicts chunks of `k = 8` actions
    /// (`action_chunk`; `runs/compare-chunk8`, three seeds: bin 82 % and zone 78 % against 59 % and
    /// 51 % with `k = 1`).
    pub fn demo() -> Self {
        let mut conv_channels = heapless::Vec::new();
        let mut conv_strides = heapless::Vec::new();
        for (c, s) in [(16, 2), (32, 2), (32, 1)] {
            // Capacity 8 ≥ 3 layers.
            let _ = conv_channels.push(c);
            let _ = conv_strides.push(s);
        }
        Self {
            variant: Variant::Dynamind,
            weighting: Weighting::Learned,
            embed_dim: 128,
            window: 4,
            max_windows: 16,
            context: 8,
            image_height: 64,
            image_width: 64,
            joints: 3,
            heads: 4,
            layers: 1,
            ff_dim: 256,
            scorer_hidden: 64,
            conv_channels,
            conv_strides,
            encoder_head: EncoderHead::SpatialSoftmax,
            encoder_film: true,
            proprio: Proprio::None,
            action_horizon: 1,
            action_chunk: 8,
            instruction_encoder: InstructionEncoder::HashV1,
        }
    }

    /// Why the exporter and the runtime cannot deploy this spec, if they cannot: the field and
    /// the reason (the trainer trains and evaluates every spec that [`ModelSpec::validate`]
    /// accepts). Both name the field in their error, the exporter with the spec file, the runtime
    /// as `spec.{field}`.
    pub fn not_deployable(&self) -> Option<SpecError> {
        let e = |field, allowed| Some(SpecError { field, allowed });
        if matches!(self.weighting, Weighting::Random | Weighting::RandomFrame) {
            return e(
                "weighting",
                "learned or equal (random and random_frame are training/eval ablations; retrain to deploy)",
            );
        }
        if self.proprio != Proprio::None {
            return e(
                "proprio",
                "none (no act graph takes the measured joints yet; train without proprio to deploy)",
            );
        }
        None
    }

    /// Width of the action vector `A`.
    pub fn action_dim(&self) -> usize {
        usize::from(self.joints) + 1
    }

    /// Width of the act head's output, `k·A` (`k = action_chunk`): the act graph's one output
    /// and the chunk a tick keeps.
    pub fn act_output_dim(&self) -> usize {
        self.action_dim() * usize::from(self.action_chunk.max(1))
    }

    /// Spatial size `(h, w)` after the conv stack.
    pub fn conv_output_hw(&self) -> (usize, usize) {
        let mut h = usize::from(self.image_height);
        let mut w = usize::from(self.image_width);
        for &s in &self.conv_strides {
            let s = usize::from(s.max(1));
            h = (h + 2 * CONV_PADDING).saturating_sub(CONV_KERNEL) / s + 1;
            w = (w + 2 * CONV_PADDING).saturating_sub(CONV_KERNEL) / s + 1;
        }
        (h, w)
    }

    /// Length of the flattened conv output (`C·h·w`).
    pub fn conv_flat_dim(&self) -> usize {
        let (h, w) = self.conv_output_hw();
        h * w * self.last_conv_channels()
    }

    /// Output channels of the last conv layer.
    pub fn last_conv_channels(&self) -> usize {
        usize::from(*self.conv_channels.last().unwrap_or(&3))
    }

    /// Width of the vector the encoder's linear layer reads (see [`EncoderHead`]).
    pub fn encoder_fc_in(&self) -> usize {
        match self.encoder_head {
            EncoderHead::Flatten => self.conv_flat_dim(),
            EncoderHead::SpatialSoftmax => 3 * self.last_conv_channels(),
        }
    }

    /// Check the spec is internally consistent.
    pub fn validate(&self) -> Result<(), SpecError> {
        let e = |field, allowed| Err(SpecError { field, allowed });
        if self.embed_dim == 0 || self.embed_dim > 1024 {
            return e("embed_dim", "1 to 1024");
        }
        if self.heads == 0 || !self.embed_dim.is_multiple_of(u16::from(self.heads)) {
            return e("heads", "a divisor of embed_dim");
        }
        if self.window == 0 || self.window > 64 {
            return e("window", "1 to 64");
        }
        if self.max_windows == 0 || self.max_windows > 64 {
            return e("max_windows", "1 to 64");
        }
        if self.context == 0 || self.context > 64 {
            return e("context", "1 to 64");
        }
        if self.image_height < 16
            || self.image_width < 16
            || self.image_height > 256
            || self.image_width > 256
        {
            return e("image_height", "16 to 256 (and image_width)");
        }
        if self.joints == 0 || usize::from(self.joints) > crate::MAX_JOINTS {
            return e("joints", "1 to 8");
        }
        if self.layers == 0 || self.layers > 8 {
            return e("layers", "1 to 8");
        }
        if self.ff_dim == 0 || self.scorer_hidden == 0 {
            return e("ff_dim", "positive (and scorer_hidden)");
        }
        if self.conv_channels.is_empty() || self.conv_channels.len() != self.conv_strides.len() {
            return e(
                "conv_strides",
                "one stride per conv channel entry, at least one layer",
            );
        }
        if self.conv_strides.iter().any(|&s| s == 0 || s > 4) || self.conv_channels.contains(&0) {
            return e("conv_strides", "strides 1 to 4 and positive channel counts");
        }
        let (h, w) = self.conv_output_hw();
        if h == 0 || w == 0 {
            return e("conv_strides", "a stack that leaves at least 1x1 pixels");
        }
        if self.action_horizon == 0 || self.action_horizon > 64 {
            return e("action_horizon", "1 to 64");
        }
        if self.action_chunk == 0 || self.action_chunk > 64 {
            return e("action_chunk", "1 to 64");
        }
        Ok(())
    }
}

#[cfg(feature = "std")]
pub use manifest::*;

#[cfg(feature = "std")]
mod manifest {
    use super::ModelSpec;
    use serde::{Deserialize, Serialize};
    use std::path::{Path, PathBuf};

    /// The manifest format this build writes and reads.
    pub const MANIFEST_FORMAT: u32 = 1;
    /// The manifest's file name inside a bundle directory.
    pub const MANIFEST_FILE: &str = "manifest.json";

    /// Numeric precision of a bundle's graphs.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "snake_case")]
    pub enum Precision {
        /// Float32 throughout.
        Fp32,
        /// Int8 weights and int8 compute where the manifest's quantisation says so.
        Int8,
    }

    /// Element type of a graph input or output.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(rename_all = "snake_case")]
    pub enum DType {
        /// Unsigned 8-bit.
        U8,
        /// Signed 8-bit.
        I8,
        /// 32-bit float.
        F32,
    }

    /// Which inference stage a graph implements.
    #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
    #[serde(rename_all = "snake_case")]
    pub enum GraphRole {
        /// Image → embedding + score, every frame.
        Frame,
        /// Instruction + dynamics → next dynamics, when a window closes.
        Reason,
        /// Goal + history → action, every frame.
        Act,
    }

    /// Name, element type and fixed shape of a graph input or output.
    #[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct TensorInfo {
        /// ONNX value name.
        pub name: String,
        /// Element type.
        pub dtype: DType,
        /// Fixed shape.
        pub shape: Vec<usize>,
    }

    /// Quantisation parameters of one quantised tensor.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct QuantParam {
        /// Name of the tensor (weight or activation) in the graph.
        pub tensor: String,
        /// Scale(s): one per tensor, or one per output channel.
        pub scale: Vec<f32>,
        /// Zero point(s), same length as `scale`.
        pub zero_point: Vec<i32>,
        /// Channel axis for per-channel parameters.
        #[serde(default, skip_serializing_if = "Option::is_none")]
        pub axis: Option<usize>,
    }

    /// One ONNX file of a bundle.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct GraphEntry {
        /// The stage it implements.
        pub role: GraphRole,
        /// File name inside the bundle directory.
        pub file: String,
        /// Lower-case hex SHA-256 of the file.
        pub sha256: String,
        /// Inputs, in graph order.
        pub inputs: Vec<TensorInfo>,
        /// Outputs, in graph order.
        pub outputs: Vec<TensorInfo>,
        /// Number of weight parameters.
        pub parameters: u64,
        /// Quantisation parameters (empty for fp32).
        #[serde(default)]
        pub quantisation: Vec<QuantParam>,
    }

    /// The bundle's `manifest.json`.
    #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
    #[serde(deny_unknown_fields)]
    pub struct Manifest {
        /// Manifest format version ([`MANIFEST_FORMAT`]).
        pub format: u32,
        /// Version of the exporter that wrote it.
        pub exporter_version: String,
        /// Precision of the graphs.
        pub precision: Precision,
        /// The model spec.
        pub spec: ModelSpec,
        /// One entry per graph.
        pub graphs: Vec<GraphEntry>,
        /// Where the weights came from (run directory name).
        pub source: String,
    }

    /// Why a manifest could not be read.
    #[derive(Debug)]
    pub struct ManifestError {
        /// The manifest file.
        pub file: PathBuf,
        /// What was wrong.
        pub message: String,
    }

    impl std::fmt::Display for ManifestError {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "{}: {}", self.file.display(), self.message)
        }
    }

    impl std::error::Error for ManifestError {}

    impl Manifest {
        /// Read and check `dir/manifest.json` (format, spec, one graph per role at most).
        pub fn read(dir: &Path) -> Result<Self, ManifestError> {
            let file = dir.join(MANIFEST_FILE);
            let text = std::fs::read_to_string(&file).map_err(|e| ManifestError {
                file: file.clone(),
                message: format!("cannot read: {e}"),
            })?;
            Self::parse(&text, &file)
        }

        /// Parse and check a manifest's JSON `text`; errors name `file` (also for a bundle
        /// embedded in a binary, which has no file on disk).
        pub fn parse(text: &str, file: &Path) -> Result<Self, ManifestError> {
            let err = |message: String| ManifestError {
                file: file.to_path_buf(),
                message,
            };
            let m: Manifest = serde_json::from_str(text)
                .map_err(|e| err(format!("line {}, column {}: {e}", e.line(), e.column())))?;
            if m.format != MANIFEST_FORMAT {
                return Err(err(format!(
                    "manifest format {} is not supported (this build reads {MANIFEST_FORMAT}); re-export the bundle",
                    m.format
                )));
            }
            m.spec.validate().map_err(|e| err(e.to_string()))?;
            for (i, g) in m.graphs.iter().enumerate() {
                if m.graphs[..i].iter().any(|o| o.role == g.role) {
                    return Err(err(format!("graphs[{i}]: a second {:?} graph", g.role)));
                }
                if g.file.contains('/') || g.file.contains('\\') || g.file.starts_with('.') {
                    return Err(err(format!(
                        "graphs[{i}].file {:?}: must be a plain file name inside the bundle",
                        g.file
                    )));
                }
                if g.sha256.len() != 64 || !g.sha256.bytes().all(|b| b.is_ascii_hexdigit()) {
                    return Err(err(format!("graphs[{i}].sha256: must be 64 hex digits")));
                }
            }
            Ok(m)
        }

        /// Write `dir/manifest.json` (pretty JSON, stable field order).
        pub fn write(&self, dir: &Path) -> std::io::Result<()> {
            let text = serde_json::to_string_pretty(self).map_err(std::io::Error::other)?;
            std::fs::write(dir.join(MANIFEST_FILE), text + "\n")
        }

        /// The graph for a role, if the bundle has one.
        pub fn graph(&self, role: GraphRole) -> Option<&GraphEntry> {
            self.graphs.iter().find(|g| g.role == role)
        }
    }

    impl ModelSpec {
        /// The inputs and outputs every bundle's graph for `role` must have, in order.
        pub fn expected_io(&self, role: GraphRole) -> (Vec<TensorInfo>, Vec<TensorInfo>) {
            use super::io::*;
            let d = usize::from(self.embed_dim);
            let k = usize::from(self.max_windows);
            let l = usize::from(self.context);
            let a = self.action_dim();
            let t = |name: &str, dtype, shape: &[usize]| TensorInfo {
                name: name.to_string(),
                dtype,
                shape: shape.to_vec(),
            };
            let (h, w) = (
                usize::from(self.image_height),
                usize::from(self.image_width),
            );
            match role {
                GraphRole::Frame => (
                    if self.encoder_film {
                        vec![
                            t(IMAGE, DType::U8, &[1, 3, h, w]),
                            t(INSTRUCTION, DType::F32, &[1, d]),
                        ]
                    } else {
                        vec![t(IMAGE, DType::U8, &[1, 3, h, w])]
                    },
                    vec![
                        t(EMBEDDING, DType::F32, &[1, d]),
                        t(SCORE, DType::F32, &[1, 1]),
                    ],
                ),
                GraphRole::Reason => (
                    vec![
                        t(INSTRUCTION, DType::F32, &[1, d]),
                        t(DYNAMICS, DType::F32, &[1, k, d]),
                        t(DYNAMICS_MASK, DType::F32, &[1, k]),
                    ],
                    vec![t(NEXT_DYNAMICS, DType::F32, &[1, d])],
                ),
                GraphRole::Act => (
                    vec![
                        t(GOAL, DType::F32, &[1, d]),
                        t(FRAMES, DType::F32, &[1, l, d]),
                        t(ACTIONS, DType::F32, &[1, l, a]),
                        t(MASK, DType::F32, &[1, l]),
                    ],
                    if self.action_chunk > 1 {
                        vec![t(ACTION_CHUNK, DType::F32, &[1, self.act_output_dim()])]
                    } else {
                        vec![t(ACTION, DType::F32, &[1, a])]
                    },
                ),
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The default demo spec.
    pub fn spec() -> ModelSpec {
        ModelSpec::demo()
    }

    #[test]
    fn conv_geometry() {
        let s = spec();
        s.validate().unwrap();
        assert_eq!(s.conv_output_hw(), (15, 15), "64→32→16→15");
        assert_eq!(s.conv_flat_dim(), 32 * 15 * 15);
        let mut four = s.clone();
        four.conv_channels = heapless::Vec::from_slice(&[16, 32, 64, 64]).unwrap();
        four.conv_strides = heapless::Vec::from_slice(&[2, 2, 2, 2]).unwrap();
        assert_eq!(four.conv_output_hw(), (4, 4), "64→32→16→8→4");
        assert_eq!(four.conv_flat_dim(), 1024);
        let mut lorel = s.clone();
        lorel.conv_channels =
            heapless::Vec::from_slice(&[32, 32, 64, 64, 128, 128, 256, 256]).unwrap();
        lorel.conv_strides = heapless::Vec::from_slice(&[2, 1, 2, 1, 2, 1, 2, 1]).unwrap();
        assert_eq!(lorel.conv_output_hw(), (2, 2), "64→32→31→15→14→7→6→3→2");
    }

    #[test]
    fn inconsistent_specs_are_refused() {
        let mut s = spec();
        s.heads = 3;
        assert_eq!(s.validate().unwrap_err().field, "heads");
        let mut s = spec();
        let _ = s.conv_strides.pop();
        assert_eq!(s.validate().unwrap_err().field, "conv_strides");
    }

    #[test]
    fn only_what_the_graphs_can_run_is_deployable() {
        assert_eq!(spec().not_deployable(), None);
        let mut s = spec();
        s.weighting = Weighting::Equal;
        assert_eq!(s.not_deployable(), None, "equal weighting runs");
        assert!(s.encoder_film, "the demo model is FiLM");
        assert_eq!(s.not_deployable(), None, "a FiLM encoder runs");
        let names = |s: &ModelSpec| -> Vec<String> {
            s.expected_io(GraphRole::Frame)
                .0
                .into_iter()
                .map(|t| t.name)
                .collect()
        };
        assert_eq!(
            names(&s),
            [io::IMAGE, io::INSTRUCTION],
            "and its frame graph takes q"
        );
        let plain = ModelSpec {
            encoder_film: false,
            ..spec()
        };
        assert_eq!(names(&plain), [io::IMAGE], "without FiLM it does not");
        for (field, s) in [
            (
                "weighting",
                ModelSpec {
                    weighting: Weighting::RandomFrame,
                    ..spec()
                },
            ),
            (
                "proprio",
                ModelSpec {
                    proprio: Proprio::Residual,
                    ..spec()
                },
            ),
        ] {
            s.validate().unwrap();
            assert_eq!(s.not_deployable().map(|e| e.field), Some(field));
        }
    }

    #[test]
    fn a_chunk_ensemble_is_the_mean_of_every_prediction_for_the_tick() {
        // By hand, A = 2, k = 3: the newest chunk's action 0, the previous tick's chunk's action
        // 1 and the chunk of two ticks ago's action 2.
        let newest = [1.0, 2.0, 10.0, 20.0, 100.0, 200.0];
        let prev = [3.0, 4.0, 5.0, 6.0, 300.0, 400.0];
        let oldest = [7.0, 8.0, 9.0, 10.0, 11.0, -3.0];
        let mut out = [f32::NAN; 2];
        ensemble([&newest[..], &prev, &oldest], &mut out);
        assert_eq!(out, [(1.0 + 5.0 + 11.0) / 3.0, (2.0 + 6.0 - 3.0) / 3.0]);
        // One chunk (the first tick, or k = 1): its first action exactly, -0.0 included.
        ensemble([&[-0.0f32, 0.1, 9.0, 9.0][..]], &mut out);
        assert_eq!(
            out.map(f32::to_bits),
            [(-0.0f32).to_bits(), 0.1f32.to_bits()]
        );
        // A chunked spec is deployable, and its act graph outputs the whole chunk.
        let s = ModelSpec {
            action_chunk: 4,
            ..spec()
        };
        assert_eq!(s.not_deployable(), None);
        #[cfg(feature = "std")]
        {
            let (_, out) = s.expected_io(GraphRole::Act);
            assert_eq!(out[0].name, io::ACTION_CHUNK);
            assert_eq!(out[0].shape, [1, 16]);
            let one = ModelSpec {
                action_chunk: 1,
                ..spec()
            };
            let (_, out) = one.expected_io(GraphRole::Act);
            assert_eq!(out[0].name, io::ACTION);
            assert_eq!(out[0].shape, [1, 4]);
        }
    }

    #[test]
    fn joint_command_steps_one_h_th_of_the_way() {
        let mut out = [0.0; 2];
        joint_command(&[1.0, -2.0, 9.0], &[0.2, 0.0], 4, &mut out);
        assert_eq!(
            out,
            [0.2 + 0.8 / 4.0, -0.5],
            "gripper (third value) untouched"
        );
        joint_command(&[1.0, -2.0], &[0.2, 0.0], 1, &mut out);
        assert_eq!(out, [1.0, -2.0], "H = 1: the output itself");
        let mut s = spec();
        s.action_horizon = 0;
        assert_eq!(s.validate().unwrap_err().field, "action_horizon");
        let mut s = spec();
        s.action_chunk = 0;
        assert_eq!(s.validate().unwrap_err().field, "action_chunk");
        s.action_chunk = 65;
        assert_eq!(s.validate().unwrap_err().field, "action_chunk");
    }

    #[test]
    fn only_a_positive_logit_closes_the_gripper() {
        assert!(gripper_closes(1e-6) && gripper_closes(12.7));
        assert!(!gripper_closes(0.0) && !gripper_closes(-0.0) && !gripper_closes(-3.0));
        assert!(!gripper_closes(f32::NAN), "NaN opens");
        assert_eq!(gripper_fed_back(0.3), 1.0);
        assert_eq!(gripper_fed_back(0.0), 0.0);
        assert_eq!(gripper_fed_back(-5.0), 0.0);
    }

    #[cfg(feature = "std")]
    #[test]
    fn a_spec_written_before_the_newer_fields_keeps_its_meaning() {
        let mut v = serde_json::to_value(spec()).unwrap();
        let o = v.as_object_mut().unwrap();
        for field in [
            "encoder_head",
            "encoder_film",
            "proprio",
            "action_horizon",
            "action_chunk",
        ] {
            assert!(o.remove(field).is_some(), "{field}");
        }
        let old: ModelSpec = serde_json::from_value(v).unwrap();
        assert_eq!(old.encoder_head, EncoderHead::Flatten);
        assert!(!old.encoder_film);
        assert_eq!(old.proprio, Proprio::None);
        assert_eq!(old.action_horizon, 1);
        assert_eq!(old.action_chunk, 1);
    }

    #[test]
    fn manifest_json_round_trip_and_checks() {
        let dir = std::env::temp_dir().join(format!("dm-manifest-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let s = spec();
        let (inputs, outputs) = s.expected_io(GraphRole::Act);
        assert_eq!(inputs[2].shape, vec![1, 8, 4]);
        let m = Manifest {
            format: MANIFEST_FORMAT,
            exporter_version: "0.1.0".into(),
            precision: Precision::Fp32,
            spec: s,
            graphs: vec![GraphEntry {
                role: GraphRole::Act,
                file: "act.onnx".into(),
                sha256: "0".repeat(64),
                inputs,
                outputs,
                parameters: 10,
                quantisation: vec![],
            }],
            source: "runs/demo".into(),
        };
        m.write(&dir).unwrap();
        assert_eq!(Manifest::read(&dir).unwrap(), m);
        let mut bad = m.clone();
        bad.graphs[0].file = "../escape.onnx".into();
        bad.write(&dir).unwrap();
        let e = Manifest::read(&dir).unwrap_err();
        assert!(e.to_string().contains("graphs[0].file"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
