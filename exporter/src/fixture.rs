//! Random-weight run directories in the trainer's layout, with goldens computed by
//! [`crate::reference`] following the inference semantics of `firmware-config`'s `model` module
//! tick by tick. For tests (here and in the runtime) before a trained run exists.

use crate::ExportError;
use crate::golden::key;
use crate::reference::Reference;
use crate::rings::Rings;
use crate::weights::{
    Arr, GOLDEN_FILE, MODEL_FILE, SPEC_FILE, Weights, expected_tensors, has_reasoner,
};
use dynamind_firmware_config::instruction;
use dynamind_firmware_config::model::{GraphRole, ModelSpec, Variant};
use safetensors::{Dtype, tensor::TensorView};
use std::collections::{BTreeMap, HashMap};
use std::path::Path;

/// Episodes in a fixture golden.
pub const FIXTURE_EPISODES: usize = 2;
/// Ticks per fixture episode.
pub const FIXTURE_TICKS: usize = 12;
/// The instruction of fixture episode `e`.
pub fn fixture_instruction(e: usize) -> String {
    [
        "put the red block in the bin",
        "pick up the blue cube, then place it on the left",
    ][e % 2]
        .to_string()
}

/// SplitMix64: deterministic, dependency-free.
pub struct Rng(u64);

impl Rng {
    /// A generator from a seed.
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x9E37_79B9_7F4A_7C15)
    }

    /// Next 64 random bits.
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[-1, 1)`.
    pub fn uniform(&mut self) -> f32 {
        ((self.next_u64() >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    }
}

/// Random weights for `spec`: fan-in scaled uniform matrices, LayerNorm gamma near 1.
pub fn random_weights(spec: &ModelSpec, seed: u64) -> Weights {
    let mut rng = Rng::new(seed);
    let mut tensors = BTreeMap::new();
    for (name, shape) in expected_tensors(spec) {
        let n: usize = shape.iter().product();
        let fan_in = match shape.len() {
            4 => shape[1] * shape[2] * shape[3],
            2 if name.ends_with(".weight") => shape[0],
            _ => 1,
        };
        let data: Vec<f32> = if name.ends_with(".gamma") {
            (0..n).map(|_| 1.0 + 0.1 * rng.uniform()).collect()
        } else if name.ends_with(".beta") || name.ends_with(".bias") {
            (0..n).map(|_| 0.05 * rng.uniform()).collect()
        } else if fan_in > 1 {
            let a = (3.0 / fan_in as f32).sqrt();
            (0..n).map(|_| a * rng.uniform()).collect()
        } else {
            (0..n).map(|_| 0.1 * rng.uniform()).collect()
        };
        tensors.insert(name, Arr::new(shape, data));
    }
    Weights { tensors }
}

fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Serialise named tensors (f32 or u8) with metadata to `path`.
pub fn write_safetensors(
    path: &Path,
    tensors: &[(String, Dtype, Vec<usize>, Vec<u8>)],
    metadata: Option<HashMap<String, String>>,
) -> Result<(), ExportError> {
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, dt, shape, bytes)| {
            // Shapes and byte lengths are built together by this module.
            (
                n.clone(),
                TensorView::new(*dt, shape.clone(), bytes).expect("consistent fixture tensor"),
            )
        })
        .collect();
    let bytes = safetensors::serialize(views, metadata).map_err(|e| ExportError::Safetensors {
        file: path.to_path_buf(),
        message: e.to_string(),
    })?;
    std::fs::write(path, bytes).map_err(|e| ExportError::io(path, e))
}

/// Write `weights` as `model.safetensors` at `path`.
pub fn write_weights(path: &Path, weights: &Weights) -> Result<(), ExportError> {
    let t: Vec<_> = weights
        .tensors
        .iter()
        .map(|(n, a)| (n.clone(), Dtype::F32, a.shape.clone(), f32_bytes(&a.data)))
        .collect();
    write_safetensors(path, &t, None)
}

/// Write a random-weight run directory for `spec` into `dir`: `model.safetensors`, `spec.json`,
/// `config.json` and a `golden.safetensors` computed by the reference.
pub fn random_run(dir: &Path, spec: &ModelSpec, seed: u64) -> Result<(), ExportError> {
    run_with_weights(dir, spec, &random_weights(spec, seed), seed)
}

/// [`random_run`] with given weights (e.g. random ones edited into a case under test); `seed`
/// draws the golden episodes' images.
pub fn run_with_weights(
    dir: &Path,
    spec: &ModelSpec,
    weights: &Weights,
    seed: u64,
) -> Result<(), ExportError> {
    spec.validate().map_err(|e| ExportError::Spec {
        file: dir.join(SPEC_FILE),
        message: e.to_string(),
    })?;
    std::fs::create_dir_all(dir).map_err(|e| ExportError::io(dir, e))?;
    write_weights(&dir.join(MODEL_FILE), weights)?;
    let spec_json =
        serde_json::to_string_pretty(spec).map_err(|e| ExportError::Options(e.to_string()))?;
    std::fs::write(dir.join(SPEC_FILE), spec_json + "\n")
        .map_err(|e| ExportError::io(dir.join(SPEC_FILE), e))?;
    let config = format!("{{\"fixture\": true, \"seed\": {seed}}}\n");
    std::fs::write(dir.join("config.json"), config)
        .map_err(|e| ExportError::io(dir.join("config.json"), e))?;
    let golden = golden_tensors(spec, weights, seed)?;
    let mut meta = HashMap::new();
    meta.insert("episodes".to_string(), FIXTURE_EPISODES.to_string());
    meta.insert(
        "spec".to_string(),
        serde_json::to_string(spec).unwrap_or_default(),
    );
    for e in 0..FIXTURE_EPISODES {
        meta.insert(format!("ep{e}.instruction"), fixture_instruction(e));
    }
    write_safetensors(&dir.join(GOLDEN_FILE), &golden, Some(meta))
}

type Named = (String, Dtype, Vec<usize>, Vec<u8>);

/// Run the inference semantics with the reference over random images.
fn golden_tensors(spec: &ModelSpec, w: &Weights, seed: u64) -> Result<Vec<Named>, ExportError> {
    let r = Reference::new(spec, w);
    let d = usize::from(spec.embed_dim);
    let (k, l) = (usize::from(spec.max_windows), usize::from(spec.context));
    let a = spec.action_dim();
    let (h, wd) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let t_n = FIXTURE_TICKS;
    let mut rng = Rng::new(seed.wrapping_add(1));
    let mut out = Vec::new();
    for e in 0..FIXTURE_EPISODES {
        let mut q = vec![0f32; d];
        instruction::encode(&fixture_instruction(e), &mut q);
        let mut goal = vec![0f32; d];
        // Where the arm "stands" at tick 0: the commands of step 5 start here.
        let start: Vec<f32> = (0..a - 1).map(|j| 0.1 * (j as f32 + 1.0)).collect();
        let mut rings = Rings::new(spec, &start);
        let mut col: BTreeMap<&str, (Vec<f32>, usize)> = BTreeMap::new();
        let mut images = Vec::with_capacity(t_n * 3 * h * wd);
        let mut push = |name: &'static str, v: &[f32]| {
            let ent = col.entry(name).or_insert((Vec::new(), 0));
            ent.0.extend_from_slice(v);
            ent.1 += 1;
        };
        for _ in 0..t_n {
            // Smooth-ish random images: a random base colour plus noise, like a camera frame.
            let base: Vec<f32> = (0..3).map(|_| 128.0 + 100.0 * rng.uniform()).collect();
            let img: Vec<u8> = (0..3 * h * wd)
                .map(|i| (base[i / (h * wd)] + 25.0 * rng.uniform()).clamp(0.0, 255.0) as u8)
                .collect();
            let (emb, score) = r.frame(&img, &q);
            images.extend_from_slice(&img);
            if spec.encoder_film {
                push("frame.instruction", &q);
            }
            push("frame.embedding", &emb);
            push("frame.score", &[score]);
            let reason = rings.push_frame(&emb, score);
            match spec.variant {
                Variant::Dynamind if reason => {
                    let (dy, m) = rings.reason_inputs();
                    goal = r.reason(&q, &dy, &m);
                    push("reason.instruction", &q);
                    push("reason.dynamics", &dy);
                    push("reason.dynamics_mask", &m);
                    push("reason.next_dynamics", &goal);
                }
                Variant::Dynamind | Variant::Bc => {}
                Variant::LanguageGoal => goal = q.clone(),
            }
            let (fr, ac, m) = rings.act_inputs();
            let chunk = r.act(&goal, &fr, &ac, &m);
            let action = rings.act_output(&chunk);
            push("act.goal", &goal);
            push("act.frames", &fr);
            push("act.actions", &ac);
            push("act.mask", &m);
            push("act.action", &action);
            if spec.action_chunk > 1 {
                push("act.action_chunk", &chunk);
            }
            rings.feed_back(&action);
        }
        out.push((
            format!("ep{e}.start_joints"),
            Dtype::F32,
            vec![a - 1],
            f32_bytes(&start),
        ));
        out.push((
            key(e, GraphRole::Frame, "image"),
            Dtype::U8,
            vec![t_n, 3, h, wd],
            images,
        ));
        for (name, (data, rows)) in col {
            let (role, field) = name.split_once('.').expect("role.field");
            let per = data.len() / rows;
            let shape: Vec<usize> = match field {
                "dynamics" => vec![rows, k, d],
                "frames" => vec![rows, l, d],
                "actions" => vec![rows, l, a],
                _ => vec![rows, per],
            };
            let role = match role {
                "frame" => GraphRole::Frame,
                "reason" => GraphRole::Reason,
                _ => GraphRole::Act,
            };
            out.push((key(e, role, field), Dtype::F32, shape, f32_bytes(&data)));
        }
    }
    debug_assert!(has_reasoner(spec) || out.iter().all(|t| !t.0.contains(".reason.")));
    Ok(out)
}

/// A tiny spec for tests: D = 32, 32×32 images, 2 conv layers, C = 2, K = 4, L = 4.
pub fn tiny_spec() -> ModelSpec {
    use dynamind_firmware_config::model::{InstructionEncoder, Weighting};
    ModelSpec {
        variant: Variant::Dynamind,
        weighting: Weighting::Learned,
        embed_dim: 32,
        window: 2,
        max_windows: 4,
        context: 4,
        image_height: 32,
        image_width: 32,
        joints: 3,
        heads: 2,
        layers: 1,
        ff_dim: 64,
        scorer_hidden: 16,
        conv_channels: heapless::Vec::from_slice(&[8, 16]).expect("2 ≤ 8"),
        conv_strides: heapless::Vec::from_slice(&[2, 2]).expect("2 ≤ 8"),
        encoder_head: dynamind_firmware_config::model::EncoderHead::Flatten,
        encoder_film: false,
        proprio: dynamind_firmware_config::model::Proprio::None,
        action_horizon: 1,
        action_chunk: 1,
        instruction_encoder: InstructionEncoder::HashV1,
    }
}

/// The demo spec (`ModelSpec::demo()` of firmware-config, the single definition).
pub fn demo_spec() -> ModelSpec {
    ModelSpec::demo()
}
