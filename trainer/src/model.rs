//! The DynaMind network (CONTRACTS §2): image encoder, FrameScorer, dynamic reasoner and action
//! transformer, written from burn `Linear`/`LayerNorm`/`Conv2d` and plain tensor ops so that every
//! tensor name and every formula is the one the exporter rebuilds in ONNX.

use burn::module::{Module, Param};
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::nn::{Initializer, LayerNorm, LayerNormConfig, Linear, LinearConfig, PaddingConfig2d};
use burn::tensor::activation::{relu, sigmoid, softmax};
use burn::tensor::{Device, Int, Tensor, TensorData};
use dynamind_firmware_config::model::{
    CONV_KERNEL, CONV_PADDING, EncoderHead, ModelSpec, Proprio, Variant, keypoint_grid,
};

/// Value added to attention logits that a token may not see (CONTRACTS §2).
pub const MASK_NEG: f32 = -1e9;
/// LayerNorm epsilon (CONTRACTS §2).
pub const LN_EPS: f64 = 1e-5;

fn linear(d_in: usize, d_out: usize, device: &Device) -> Linear {
    LinearConfig::new(d_in, d_out).init(device)
}

fn layer_norm(d: usize, device: &Device) -> LayerNorm {
    LayerNormConfig::new(d).with_epsilon(LN_EPS).init(device)
}

/// Φ_im: conv stack (kernel 4, padding 1, ReLU) then one linear layer to `D`, reading either the
/// flattened last conv output or its spatial-softmax keypoints (`EncoderHead`).
#[derive(Module, Debug)]
pub struct Encoder {
    /// Conv layers, named `encoder.convs.{i}`.
    pub convs: Vec<Conv2d>,
    /// Head input (`ModelSpec::encoder_fc_in`) → `D`, no activation.
    pub fc: Linear,
    /// FiLM layers `q → [γ_i, β_i]` (`D → 2·c_i`), one per conv layer, named
    /// `encoder.films.{i}`; empty unless `ModelSpec::encoder_film`.
    pub films: Vec<Linear>,
    #[module(skip)]
    head: EncoderHead,
}

impl Encoder {
    fn new(spec: &ModelSpec, device: &Device) -> Self {
        let mut c_in = 3usize;
        let mut convs = Vec::new();
        for (&c, &s) in spec.conv_channels.iter().zip(spec.conv_strides.iter()) {
            let c = usize::from(c);
            let s = usize::from(s);
            convs.push(
                Conv2dConfig::new([c_in, c], [CONV_KERNEL, CONV_KERNEL])
                    .with_stride([s, s])
                    .with_padding(PaddingConfig2d::Explicit(
                        CONV_PADDING,
                        CONV_PADDING,
                        CONV_PADDING,
                        CONV_PADDING,
                    ))
                    .init(device),
            );
            c_in = c;
        }
        let d = usize::from(spec.embed_dim);
        // Zero-initialised: FiLM starts as the identity, and zeros draw nothing from the seeded
        // RNG, so every other weight is the one the same seed gives without FiLM.
        let films = if spec.encoder_film {
            spec.conv_channels
                .iter()
                .map(|&c| {
                    LinearConfig::new(d, 2 * usize::from(c))
                        .with_initializer(Initializer::Zeros)
                        .init(device)
                })
                .collect()
        } else {
            Vec::new()
        };
        Encoder {
            convs,
            fc: linear(spec.encoder_fc_in(), d, device),
            films,
            head: spec.encoder_head,
        }
    }

    /// Raw pixel values `[N, 3, H, W]` (0..=255 as f32) and each image's instruction embedding
    /// `[N, D]` → embeddings `[N, D]`. The instruction is read only with FiLM
    /// (`ModelSpec::encoder_film`).
    pub fn forward(&self, pixels: Tensor<4>, instruction: Tensor<2>) -> Tensor<2> {
        // Normalisation lives inside the model so the frame graph takes the camera's u8 image.
        let mut x = pixels.div_scalar(127.5).sub_scalar(1.0);
        let n = x.dims()[0];
        let last = self.convs.len() - 1;
        for (i, conv) in self.convs.iter().enumerate() {
            x = conv.forward(x);
            if let Some(film) = self.films.get(i) {
                let c = x.dims()[1];
                let gb = film.forward(instruction.clone()); // [N, 2c] = [γ, β]
                let gamma = gb.clone().slice([0..n, 0..c]).reshape([n, c, 1, 1]);
                let beta = gb.slice([0..n, c..2 * c]).reshape([n, c, 1, 1]);
                x = x * (gamma + 1.0) + beta;
            }
            if i < last || self.head == EncoderHead::Flatten {
                x = relu(x);
            }
        }
        self.head_forward(x)
    }

    /// The head alone: the last conv layer's output `[N, C, h, w]` (after its ReLU when the head
    /// is `Flatten`) → embeddings `[N, D]`.
    pub fn head_forward(&self, x: Tensor<4>) -> Tensor<2> {
        let [n, c, h, w] = x.dims();
        match self.head {
            EncoderHead::Flatten => self.fc.forward(x.reshape([n, c * h * w])),
            EncoderHead::SpatialSoftmax => {
                let logits = x.reshape([n * c, h * w]);
                let peak = logits.clone().max_dim(1).reshape([n, c]);
                let grid = Tensor::<2>::from_data(
                    TensorData::new(
                        keypoint_grid(h, w).flatten().collect::<Vec<f32>>(),
                        [h * w, 2],
                    ),
                    &logits.device(),
                );
                let xy = softmax(logits, 1).matmul(grid).reshape([n, 2 * c]);
                self.fc.forward(Tensor::cat(vec![xy, peak], 1))
            }
        }
    }
}

/// The FrameScorer (eq. 1): `w = sigmoid(fc2(relu(fc1(e))))`.
#[derive(Module, Debug)]
pub struct Scorer {
    /// `[D, Hs]`.
    pub fc1: Linear,
    /// `[Hs, 1]`.
    pub fc2: Linear,
}

impl Scorer {
    /// Embeddings `[N, D]` → scores `[N, 1]` in `[0, 1]`.
    pub fn forward(&self, e: Tensor<2>) -> Tensor<2> {
        sigmoid(self.fc2.forward(relu(self.fc1.forward(e))))
    }
}

/// Multi-head attention with separate `q, k, v, o` projections.
#[derive(Module, Debug)]
pub struct Attention {
    /// Query projection.
    pub q: Linear,
    /// Key projection.
    pub k: Linear,
    /// Value projection.
    pub v: Linear,
    /// Output projection.
    pub o: Linear,
    heads: usize,
}

impl Attention {
    fn new(d: usize, heads: usize, device: &Device) -> Self {
        Attention {
            q: linear(d, d, device),
            k: linear(d, d, device),
            v: linear(d, d, device),
            o: linear(d, d, device),
            heads,
        }
    }

    /// `x [B, N, D]` attends to `mem [B, M, D]`; `mask [N, M]` is added to the logits.
    pub fn forward(&self, x: Tensor<3>, mem: Tensor<3>, mask: Option<Tensor<2>>) -> Tensor<3> {
        let [b, n, d] = x.dims();
        let m = mem.dims()[1];
        let h = self.heads;
        let dh = d / h;
        let split = |t: Tensor<3>, len: usize| t.reshape([b, len, h, dh]).swap_dims(1, 2);
        let q = split(self.q.forward(x), n);
        let k = split(self.k.forward(mem.clone()), m);
        let v = split(self.v.forward(mem), m);
        let mut logits = q.matmul(k.swap_dims(2, 3)).div_scalar((dh as f32).sqrt());
        if let Some(mask) = mask {
            logits = logits + mask.unsqueeze::<4>();
        }
        let att = softmax(logits, 3).matmul(v);
        self.o.forward(att.swap_dims(1, 2).reshape([b, n, d]))
    }
}

/// Pre-norm block: causal self-attention, cross-attention to the memory token, ReLU feed-forward.
#[derive(Module, Debug)]
pub struct Block {
    /// Norm before self-attention.
    pub ln1: LayerNorm,
    /// Norm before cross-attention.
    pub ln2: LayerNorm,
    /// Norm before the feed-forward.
    pub ln3: LayerNorm,
    /// Causal self-attention.
    pub self_attn: Attention,
    /// Cross-attention to the memory.
    pub cross_attn: Attention,
    /// `[D, F]`.
    pub ff1: Linear,
    /// `[F, D]`.
    pub ff2: Linear,
}

impl Block {
    fn new(spec: &ModelSpec, device: &Device) -> Self {
        let d = usize::from(spec.embed_dim);
        let f = usize::from(spec.ff_dim);
        let h = usize::from(spec.heads);
        Block {
            ln1: layer_norm(d, device),
            ln2: layer_norm(d, device),
            ln3: layer_norm(d, device),
            self_attn: Attention::new(d, h, device),
            cross_attn: Attention::new(d, h, device),
            ff1: linear(d, f, device),
            ff2: linear(f, d, device),
        }
    }

    /// `x [B, N, D]`, `mem [B, 1, D]`, `causal [N, N]`.
    pub fn forward(&self, x: Tensor<3>, mem: Tensor<3>, causal: Tensor<2>) -> Tensor<3> {
        let a = self.ln1.forward(x.clone());
        let x = x + self.self_attn.forward(a.clone(), a, Some(causal));
        let x = x.clone() + self.cross_attn.forward(self.ln2.forward(x), mem, None);
        let f = self
            .ff2
            .forward(relu(self.ff1.forward(self.ln3.forward(x.clone()))));
        x + f
    }
}

/// `[n, n]` additive causal mask: 0 on and below the diagonal, [`MASK_NEG`] above.
pub fn causal_mask(n: usize, device: &Device) -> Tensor<2> {
    let mut v = vec![0.0f32; n * n];
    for i in 0..n {
        for j in i + 1..n {
            v[i * n + j] = MASK_NEG;
        }
    }
    Tensor::from_data(TensorData::new(v, [n, n]), device)
}

/// Dynamic reasoning transformer over `[q', h_1..h_n] + pos`.
#[derive(Module, Debug)]
pub struct Reasoner {
    /// `q' = q·W + b`.
    pub instr_proj: Linear,
    /// Learned positions `[K+1, D]`.
    pub pos: Param<Tensor<2>>,
    /// Transformer blocks (memory token `q'`).
    pub blocks: Vec<Block>,
    /// Final norm.
    pub ln_f: LayerNorm,
    /// `[D, D]` prediction head.
    pub head: Linear,
}

impl Reasoner {
    fn new(spec: &ModelSpec, device: &Device) -> Self {
        let d = usize::from(spec.embed_dim);
        let k = usize::from(spec.max_windows);
        Reasoner {
            instr_proj: linear(d, d, device),
            pos: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([k + 1, d], device),
            blocks: (0..spec.layers).map(|_| Block::new(spec, device)).collect(),
            ln_f: layer_norm(d, device),
            head: linear(d, d, device),
        }
    }

    /// `q [B, D]`, `h [B, n, D]` with `n ≤ K` → predictions `[B, n+1, D]`; token `j` predicts
    /// `h_{j+1}`.
    pub fn forward(&self, q: Tensor<2>, h: Tensor<3>) -> Tensor<3> {
        let [b, n, d] = h.dims();
        let device = h.device();
        let qp = self.instr_proj.forward(q).reshape([b, 1, d]);
        let pos = self.pos.val().slice_dim(0, 0..n + 1).unsqueeze::<3>();
        let mut x = Tensor::cat(vec![qp.clone(), h], 1) + pos;
        let causal = causal_mask(n + 1, &device);
        for block in &self.blocks {
            x = block.forward(x, qp.clone(), causal.clone());
        }
        self.head.forward(self.ln_f.forward(x))
    }
}

/// Dynamic-guided action transformer over `[g', f_0, u_0, …, f_{L-1}, u_{L-1}]`.
#[derive(Module, Debug)]
pub struct Actor {
    /// `g' = g·W + b`.
    pub goal_proj: Linear,
    /// `f_i = e_i·W + b + timestep_i`.
    pub frame_proj: Linear,
    /// `u_i = a_i·W + b + timestep_i`.
    pub action_proj: Linear,
    /// `p_i·P` added to frame token `i` (`J → D`, no bias; `ModelSpec::proprio`, absent without).
    pub proprio: Option<Linear>,
    /// `Proprio::Residual`: the head's joint outputs are offsets from the proprio input.
    #[module(skip)]
    pub residual: bool,
    /// Learned timestep embedding per slot `[L, D]`.
    pub timestep: Param<Tensor<2>>,
    /// Input LayerNorm over the whole token sequence.
    pub ln_in: LayerNorm,
    /// Transformer blocks (memory token `g'`).
    pub blocks: Vec<Block>,
    /// Final norm.
    pub ln_f: LayerNorm,
    /// `[D, k·A]` action head (`k = ModelSpec::action_chunk`: chunk action `o` is outputs
    /// `o·A..(o + 1)·A`).
    pub head: Linear,
}

impl Actor {
    fn new(spec: &ModelSpec, device: &Device) -> Self {
        let d = usize::from(spec.embed_dim);
        let l = usize::from(spec.context);
        Actor {
            goal_proj: linear(d, d, device),
            frame_proj: linear(d, d, device),
            action_proj: linear(spec.action_dim(), d, device),
            proprio: (spec.proprio != Proprio::None).then(|| {
                LinearConfig::new(usize::from(spec.joints), d)
                    .with_bias(false)
                    .init(device)
            }),
            residual: spec.proprio == Proprio::Residual,
            timestep: Initializer::Normal {
                mean: 0.0,
                std: 0.02,
            }
            .init([l, d], device),
            ln_in: layer_norm(d, device),
            blocks: (0..spec.layers).map(|_| Block::new(spec, device)).collect(),
            ln_f: layer_norm(d, device),
            head: linear(d, spec.act_output_dim(), device),
        }
    }

    /// `goal [B, D]`, `frames [B, L, D]`, `actions [B, L, A]` and, with `ModelSpec::proprio`,
    /// `proprio [B, L, J]` → the action at every frame token `[B, L, k·A]` (slot `i` is the action
    /// after frame `i`; causal, so it never sees `actions[i..]`). `proprio` slot `i` holds the
    /// measured joints at frame `i`; training and inference fill only the newest frame's slot
    /// (zeros elsewhere, so older tokens get nothing).
    pub fn forward(
        &self,
        goal: Tensor<2>,
        frames: Tensor<3>,
        actions: Tensor<3>,
        proprio: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let h = self.hidden(goal, frames, actions, proprio.clone());
        self.act(h, proprio)
    }

    /// The head on a state from [`Actor::hidden`] (`[.., D]` → `[.., k·A]`), plus, with
    /// `Proprio::Residual`, the proprio input on every chunk action's joint outputs (`[.., J]`,
    /// the gripper logits untouched).
    pub fn act<const N: usize>(&self, state: Tensor<N>, proprio: Option<Tensor<N>>) -> Tensor<N> {
        let out = self.head.forward(state);
        match proprio {
            Some(p) if self.residual => {
                let mut dims = p.dims();
                let k = out.dims()[N - 1] / (dims[N - 1] + 1);
                dims[N - 1] = 1;
                let gripper = Tensor::zeros(dims, &p.device());
                let one = Tensor::cat(vec![p, gripper], N - 1);
                out + Tensor::cat(vec![one; k], N - 1)
            }
            _ => out,
        }
    }

    /// The final-LayerNorm state at each frame token, `[B, L, D]`: what [`Actor::forward`] feeds
    /// its head (the head acts per token, so reading it here is the same computation).
    pub fn hidden(
        &self,
        goal: Tensor<2>,
        frames: Tensor<3>,
        actions: Tensor<3>,
        proprio: Option<Tensor<3>>,
    ) -> Tensor<3> {
        let [b, l, d] = frames.dims();
        let device = frames.device();
        let gp = self.goal_proj.forward(goal).reshape([b, 1, d]);
        let ts = self.timestep.val().slice_dim(0, 0..l).unsqueeze::<3>();
        let mut f = self.frame_proj.forward(frames) + ts.clone();
        if let (Some(pp), Some(p)) = (&self.proprio, proprio) {
            f = f + pp.forward(p);
        }
        let u = self.action_proj.forward(actions) + ts;
        // Interleave: stack on a new axis 2 → [B, L, 2, D] → [B, 2L, D] = f_0, u_0, f_1, u_1, …
        let fu = Tensor::stack::<4>(vec![f, u], 2).reshape([b, 2 * l, d]);
        let mut x = self.ln_in.forward(Tensor::cat(vec![gp.clone(), fu], 1));
        let causal = causal_mask(2 * l + 1, &device);
        for block in &self.blocks {
            x = block.forward(x, gp.clone(), causal.clone());
        }
        let y = self.ln_f.forward(x); // [B, 2L+1, D]
        // Frame tokens sit at positions 1, 3, 5, …: drop the goal token and take every other one.
        y.slice([0..b, 1..2 * l + 1])
            .reshape([b, l, 2, d])
            .slice([0..b, 0..l, 0..1, 0..d])
            .reshape([b, l, d])
    }
}

/// The whole DynaMind model. Field names are the tensor-name prefixes of CONTRACTS §2.
#[derive(Module, Debug)]
pub struct DynaMind {
    /// Φ_im.
    pub encoder: Encoder,
    /// FrameScorer.
    pub scorer: Scorer,
    /// Dynamic reasoner; absent for the `bc` and `language_goal` variants.
    pub reasoner: Option<Reasoner>,
    /// Action transformer.
    pub actor: Actor,
}

impl DynaMind {
    /// A model for `spec` initialised from `seed` alone: the same seed gives bit-identical weights.
    pub fn new(spec: &ModelSpec, device: &Device, seed: u64) -> Self {
        // Burn's seed is process-global, so seeding and initialising must not interleave with
        // another thread doing the same (parallel tests, several runs in one process).
        let _guard = INIT_LOCK.lock().unwrap_or_else(|p| p.into_inner());
        device.seed(seed);
        let d = usize::from(spec.embed_dim);
        let model = DynaMind {
            encoder: Encoder::new(spec, device),
            scorer: Scorer {
                fc1: linear(d, usize::from(spec.scorer_hidden), device),
                fc2: linear(usize::from(spec.scorer_hidden), 1, device),
            },
            reasoner: match spec.variant {
                Variant::Dynamind => Some(Reasoner::new(spec, device)),
                Variant::Bc | Variant::LanguageGoal => None,
            },
            actor: Actor::new(spec, device),
        };
        // Burn draws parameters lazily, at their first use, from the device RNG seeded above
        // (`materialize` only merges reparameterisations, it draws nothing). Nothing else draws
        // from that RNG before the first forward pass, so a seed gives the same weights; the lock
        // serialises the seeding, not the draws, which is why tests that build models run serially.
        model
    }
}

/// Serialises every seeded initialisation in the process (see [`DynaMind::new`]).
static INIT_LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// Training-only read-outs (`LossWeights::target_aux`, `LossWeights::blocks_aux`): linear heads
/// that give the network a direct, every-tick signal for where things are in the image. They are
/// not part of the policy: not in `model.safetensors`, not exported, not run at inference.
#[derive(Module, Debug)]
pub struct AuxHeads {
    /// Actor frame-token state (`Actor::hidden`) → the named block's image position `[x, y]`.
    pub target: Linear,
    /// Frame embedding `e_t` → every block's image position (`data::BLOCKS_XY` values).
    pub blocks: Linear,
    /// Frame embedding `e_t` → the arm's measured joint positions (`J` values); present only
    /// when `LossWeights::joints_aux` is on, so checkpoints written before it existed still load.
    pub joints: Option<Linear>,
    /// Frame embedding `e_t` → the named block's image position `[x, y]`; present only when
    /// `LossWeights::frame_target_aux` is on.
    pub frame_target: Option<Linear>,
    /// Frame embedding `e_t` → the destination region's image position `[x, y]`; present only
    /// when `LossWeights::frame_dest_aux` is on.
    pub frame_dest: Option<Linear>,
    /// Frame embedding `e_t` → the gripper centre's image position `[x, y]`; present only when
    /// `LossWeights::frame_gripper_aux` is on.
    pub frame_gripper: Option<Linear>,
    /// Frame embedding `e_t` → the gripper's nearness to the named block (one value); present
    /// only when `LossWeights::frame_near_aux` is on.
    pub frame_near: Option<Linear>,
}

impl AuxHeads {
    /// Zero-initialised heads for `spec`, the optional ones where `weights` turn them on. Burn
    /// draws parameters lazily, at their first use, from the device RNG that [`DynaMind::new`]
    /// seeded; zeros draw nothing, so adding the heads leaves the policy's initial weights
    /// exactly as without them (a linear read-out learns from zero: its weight gradient is the
    /// input times the error).
    pub fn new(spec: &ModelSpec, weights: &crate::train::LossWeights, device: &Device) -> Self {
        let d = usize::from(spec.embed_dim);
        let zeros = |n| {
            LinearConfig::new(d, n)
                .with_initializer(Initializer::Zeros)
                .init(device)
        };
        AuxHeads {
            target: zeros(2),
            blocks: zeros(crate::data::BLOCKS_XY),
            joints: (weights.joints_aux > 0.0).then(|| zeros(spec.action_dim() - 1)),
            frame_target: (weights.frame_target_aux > 0.0).then(|| zeros(2)),
            frame_dest: (weights.frame_dest_aux > 0.0).then(|| zeros(2)),
            frame_gripper: (weights.frame_gripper_aux > 0.0).then(|| zeros(2)),
            frame_near: (weights.frame_near_aux > 0.0).then(|| zeros(1)),
        }
    }
}

/// What the optimiser trains: the policy and, when an auxiliary loss is on, its heads.
#[derive(Module, Debug)]
pub struct TrainNet {
    /// The policy (CONTRACTS §2).
    pub model: DynaMind,
    /// Present when an auxiliary loss weight is positive (`LossWeights::has_aux`).
    pub aux: Option<AuxHeads>,
}

/// A 1-D index tensor.
pub fn index_tensor(idx: &[usize], device: &Device) -> Tensor<1, Int> {
    let v: Vec<i64> = idx.iter().map(|&i| i as i64).collect();
    Tensor::from_data(TensorData::new(v, [idx.len()]), device)
}

/// Rows `rows[i]` of `x [N, ...]` flattened over the first two axes: picks `x[i, pos[i]]`.
pub fn pick_per_row(x: Tensor<3>, pos: &[usize]) -> Tensor<2> {
    let [b, n, d] = x.dims();
    let idx: Vec<usize> = pos.iter().enumerate().map(|(i, &p)| i * n + p).collect();
    let device = x.device();
    x.reshape([b * n, d]).select(0, index_tensor(&idx, &device))
}

/// The actor's `proprio [M, L, J]` input (`ModelSpec::proprio`, model docs step 4): for each row
/// `(newest, joints)`, the `J` measured joints in slot `newest` (its newest frame's), zeros in every
/// other slot. Training and inference both build it here.
pub fn newest_slot_proprio<'a>(
    rows: impl IntoIterator<Item = (usize, &'a [f32])>,
    l: usize,
    j: usize,
) -> Vec<f32> {
    let mut out = Vec::new();
    for (newest, joints) in rows {
        let row = out.len();
        out.resize(row + l * j, 0.0);
        out[row + newest * j..row + (newest + 1) * j].copy_from_slice(&joints[..j]);
    }
    out
}

/// The default demo spec (`ModelSpec::demo()` of firmware-config, the single definition).
pub fn default_spec() -> ModelSpec {
    ModelSpec::demo()
}

/// A tiny spec for tests (D = 16, 32×32 images, C = 2, K = 4, L = 4, 2 joints).
pub fn tiny_spec() -> ModelSpec {
    let mut s = default_spec();
    s.embed_dim = 16;
    s.window = 2;
    s.max_windows = 4;
    s.context = 4;
    s.image_height = 32;
    s.image_width = 32;
    s.joints = 2;
    s.heads = 2;
    s.ff_dim = 32;
    s.scorer_hidden = 8;
    s.conv_channels = heapless::Vec::from_slice(&[8, 8]).expect("2 ≤ 8");
    s.conv_strides = heapless::Vec::from_slice(&[2, 2]).expect("2 ≤ 8");
    s.encoder_head = EncoderHead::Flatten;
    s.encoder_film = false;
    s.action_chunk = 1;
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::losses::{host, tensor};

    #[test]
    fn causal_mask_by_hand() {
        let _serial = crate::serial_test();
        let m = host(causal_mask(3, &Device::flex()));
        assert_eq!(
            m,
            vec![0., MASK_NEG, MASK_NEG, 0., 0., MASK_NEG, 0., 0., 0.]
        );
    }

    #[test]
    fn attention_with_one_memory_token_is_its_projected_value() {
        let _serial = crate::serial_test();
        // With a single memory token softmax is exactly 1, so every query gets o(v(mem)).
        let dev = Device::flex();
        let att = {
            let _guard = INIT_LOCK.lock().unwrap_or_else(|p| p.into_inner());
            dev.seed(3);
            Attention::new(8, 2, &dev).materialize()
        };
        let mem = tensor((0..8).map(|i| i as f32 * 0.1).collect(), [1, 1, 8], &dev);
        let x = tensor((0..24).map(|i| (i as f32).sin()).collect(), [1, 3, 8], &dev);
        let out = host(att.forward(x, mem.clone(), None));
        let want = host(att.o.forward(att.v.forward(mem)));
        for r in 0..3 {
            for (a, b) in out[r * 8..(r + 1) * 8].iter().zip(&want) {
                assert!((a - b).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn later_slots_never_change_earlier_outputs() {
        let _serial = crate::serial_test();
        // The causal masks: the actor's output at frame slot i and the reasoner's at token j must
        // not depend on anything after them, which is what makes left-aligned padding harmless.
        let spec = tiny_spec();
        let dev = Device::flex();
        let m = DynaMind::new(&spec, &dev, 5);
        let (d, l, a) = (16, 4, 3);
        let g = tensor(vec![0.3; d], [1, d], &dev);
        let f1: Vec<f32> = (0..l * d).map(|i| (i as f32 * 0.37).sin()).collect();
        let u1: Vec<f32> = (0..l * a).map(|i| (i as f32 * 0.11).cos()).collect();
        let (mut f2, mut u2) = (f1.clone(), u1.clone());
        for v in &mut f2[2 * d..] {
            *v += 5.0; // frames in slots 2, 3
        }
        for v in &mut u2[a..] {
            *v -= 3.0; // actions in slots 1.. (action 1 comes after frame 1)
        }
        let run = |f: &[f32], u: &[f32]| {
            host(m.actor.forward(
                g.clone(),
                tensor(f.to_vec(), [1, l, d], &dev),
                tensor(u.to_vec(), [1, l, a], &dev),
                None,
            ))
        };
        let (o1, o2) = (run(&f1, &u1), run(&f2, &u2));
        for i in 0..2 * a {
            assert!((o1[i] - o2[i]).abs() < 1e-5, "slot {} changed", i / a);
        }
        assert!(
            (2 * a..l * a).any(|i| (o1[i] - o2[i]).abs() > 1e-3),
            "later slots must react"
        );

        let r = m.reasoner.as_ref().unwrap();
        let q = tensor(vec![0.1; d], [1, d], &dev);
        let h1: Vec<f32> = (0..4 * d).map(|i| (i as f32 * 0.21).cos()).collect();
        let mut h2 = h1.clone();
        h2[3 * d..].iter_mut().for_each(|v| *v = 0.0); // pad the last window with zeros
        let p1 = host(r.forward(q.clone(), tensor(h1, [1, 4, d], &dev)));
        let p2 = host(r.forward(q, tensor(h2, [1, 4, d], &dev)));
        assert_eq!(p1.len(), 5 * d);
        for i in 0..3 * d {
            assert!((p1[i] - p2[i]).abs() < 1e-5, "token {} changed", i / d);
        }
    }

    #[test]
    fn film_starts_as_the_plain_encoder_then_modulates_each_row_by_its_instruction() {
        let _serial = crate::serial_test();
        let dev = Device::flex();
        let plain = tiny_spec();
        let film = ModelSpec {
            encoder_film: true,
            ..plain.clone()
        };
        let (n, d, c) = (2, 16, 8);
        let px: Vec<f32> = (0..n * 3 * 32 * 32)
            .map(|i| ((i * 37) % 256) as f32)
            .collect();
        let pixels = || tensor(px.clone(), [n, 3, 32, 32], &dev);
        let mut q = vec![0.0; n * d];
        q[0] = 0.25; // row 0: q_0 = 0.25, row 1: q_0 = -0.75
        q[d] = -0.75;
        let q = || tensor(q.clone(), [n, d], &dev);
        // Zero-initialised FiLM is the identity, and it draws nothing: the same seed gives the
        // plain model's weights and embeddings.
        // (Burn draws a parameter at its first use, so each model runs before the next is built.)
        let m = DynaMind::new(&film, &dev, 4);
        assert_eq!(m.encoder.films.len(), 2);
        let a = host(m.encoder.forward(pixels(), q()));
        let p = DynaMind::new(&plain, &dev, 4);
        assert_eq!(a, host(p.encoder.forward(pixels(), q())));
        // Last layer: γ = −1 (bias) silences the conv; β_ch = q_0 + 0.5 (weight row 0, bias). So
        // the flattened head sees relu(q_0 + 0.5) everywhere: 0.75 for row 0, 0 for row 1.
        let mut enc = m.encoder;
        let mut w = vec![0.0; d * 2 * c];
        let mut bias = vec![-1.0; 2 * c];
        for ch in 0..c {
            w[c + ch] = 1.0; // input 0 → β_ch
            bias[c + ch] = 0.5;
        }
        enc.films[1].weight = Param::from_tensor(tensor(w, [d, 2 * c], &dev));
        enc.films[1].bias = Some(Param::from_tensor(tensor(bias, [2 * c], &dev)));
        let got = host(enc.forward(pixels(), q()));
        let flat = film.conv_flat_dim();
        let mut head_in = vec![0.75; flat];
        head_in.extend(vec![0.0; flat]);
        let want = host(enc.fc.forward(tensor(head_in, [n, flat], &dev)));
        for (g, w) in got.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{g} vs {w}");
        }
    }

    #[test]
    fn proprio_reaches_only_the_newest_token_and_residual_outputs_are_offsets_from_it() {
        let _serial = crate::serial_test();
        let dev = Device::flex();
        let base = tiny_spec();
        let (d, l, a) = (16, 4, 3);
        let j = a - 1;
        let goal = || tensor(vec![0.3; d], [1, d], &dev);
        let frames = || {
            tensor(
                (0..l * d).map(|i| (i as f32 * 0.37).sin()).collect(),
                [1, l, d],
                &dev,
            )
        };
        let actions = || tensor(vec![0.1; l * a], [1, l, a], &dev);
        // Measured joints in slot 2 (the newest of three frames).
        let joints = |p: [f32; 2]| {
            let mut v = vec![0.0; l * j];
            v[2 * j..3 * j].copy_from_slice(&p);
            tensor(v, [1, l, j], &dev)
        };
        let input = DynaMind::new(
            &ModelSpec {
                proprio: Proprio::Input,
                ..base.clone()
            },
            &dev,
            5,
        );
        let run = |m: &DynaMind, p: Option<Tensor<3>>| {
            host(m.actor.forward(goal(), frames(), actions(), p))
        };
        // No bias: an all-zero input is no input.
        let none = run(&input, None);
        assert_eq!(run(&input, Some(joints([0.0, 0.0]))), none);
        let moved = run(&input, Some(joints([0.8, -0.4])));
        assert_eq!(moved[..2 * a], none[..2 * a], "slots 0, 1 never see slot 2");
        let change: f32 = (2 * a..3 * a).map(|i| (moved[i] - none[i]).abs()).sum();
        assert!(
            change > 1e-3,
            "the newest slot's action depends on p ({change})"
        );

        // Residual: with P silenced the state ignores p, so the joint outputs move by exactly p.
        let mut res = DynaMind::new(
            &ModelSpec {
                proprio: Proprio::Residual,
                ..base
            },
            &dev,
            5,
        );
        let pp = res.actor.proprio.as_mut().unwrap();
        pp.weight = Param::from_tensor(Tensor::zeros([j, d], &dev));
        let at0 = run(&res, Some(joints([0.0, 0.0])));
        let at = run(&res, Some(joints([0.8, -0.4])));
        for (i, want) in [(2 * a, 0.8), (2 * a + 1, -0.4), (2 * a + 2, 0.0)] {
            assert!(
                (at[i] - at0[i] - want).abs() < 1e-5,
                "output {i}: {} − {} ≠ {want}",
                at[i],
                at0[i]
            );
        }
    }

    #[test]
    fn tensor_names_and_shapes_are_the_contract() {
        let _serial = crate::serial_test();
        let spec = default_spec();
        let dev = Device::flex();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("model.safetensors");
        crate::files::save_model(&DynaMind::new(&spec, &dev, 0), &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let mut got: Vec<(String, Vec<usize>)> = st
            .tensors()
            .into_iter()
            .map(|(n, v)| {
                assert_eq!(v.dtype(), safetensors::Dtype::F32, "{n}");
                (n, v.shape().to_vec())
            })
            .collect();
        got.sort();
        let mut want: Vec<(String, Vec<usize>)> = Vec::new();
        let mut add = |n: &str, s: &[usize]| want.push((n.to_string(), s.to_vec()));
        for (i, (c_in, c_out)) in [(3, 16), (16, 32), (32, 32)].into_iter().enumerate() {
            add(&format!("encoder.convs.{i}.weight"), &[c_out, c_in, 4, 4]);
            add(&format!("encoder.convs.{i}.bias"), &[c_out]);
            // FiLM: γ and β of every channel, linear in q.
            add(&format!("encoder.films.{i}.weight"), &[128, 2 * c_out]);
            add(&format!("encoder.films.{i}.bias"), &[2 * c_out]);
        }
        // Keypoint head: x, y and the peak logit of every channel of the last conv.
        add("encoder.fc.weight", &[3 * 32, 128]);
        add("encoder.fc.bias", &[128]);
        add("scorer.fc1.weight", &[128, 64]);
        add("scorer.fc1.bias", &[64]);
        add("scorer.fc2.weight", &[64, 1]);
        add("scorer.fc2.bias", &[1]);
        let lin = |add: &mut dyn FnMut(&str, &[usize]), n: &str, i: usize, o: usize| {
            add(&format!("{n}.weight"), &[i, o]);
            add(&format!("{n}.bias"), &[o]);
        };
        let ln = |add: &mut dyn FnMut(&str, &[usize]), n: &str| {
            add(&format!("{n}.gamma"), &[128]);
            add(&format!("{n}.beta"), &[128]);
        };
        for m in ["reasoner", "actor"] {
            let b = format!("{m}.blocks.0");
            for n in ["ln1", "ln2", "ln3"] {
                ln(&mut add, &format!("{b}.{n}"));
            }
            for att in ["self_attn", "cross_attn"] {
                for p in ["q", "k", "v", "o"] {
                    lin(&mut add, &format!("{b}.{att}.{p}"), 128, 128);
                }
            }
            lin(&mut add, &format!("{b}.ff1"), 128, 256);
            lin(&mut add, &format!("{b}.ff2"), 256, 128);
            ln(&mut add, &format!("{m}.ln_f"));
        }
        lin(&mut add, "reasoner.instr_proj", 128, 128);
        add("reasoner.pos", &[17, 128]);
        lin(&mut add, "reasoner.head", 128, 128);
        lin(&mut add, "actor.goal_proj", 128, 128);
        lin(&mut add, "actor.frame_proj", 128, 128);
        lin(&mut add, "actor.action_proj", 4, 128);
        add("actor.timestep", &[8, 128]);
        ln(&mut add, "actor.ln_in");
        // The default's chunks of 8 actions of 4 values.
        lin(&mut add, "actor.head", 128, 8 * 4);
        want.sort();
        assert_eq!(got, want);
        // And they load back into the same architecture, refusing a different one.
        load_back(&spec, &path);
        let mut bc = spec.clone();
        bc.variant = Variant::Bc;
        let e = crate::files::load_model(&bc, &path, &dev).unwrap_err();
        assert!(e.to_string().contains("reasoner"), "{e}");
    }

    fn load_back(spec: &ModelSpec, path: &std::path::Path) {
        crate::files::load_model(spec, path, &Device::flex()).unwrap();
    }
}
