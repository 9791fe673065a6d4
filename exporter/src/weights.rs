//! Reading a run directory: `spec.json` and `model.safetensors`, checked tensor by tensor against
//! what the spec implies (CONTRACTS.md §2).

use crate::ExportError;
use dynamind_firmware_config::model::{ModelSpec, Variant};
use safetensors::{Dtype, SafeTensors};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The weights file inside a run directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// The spec file inside a run directory.
pub const SPEC_FILE: &str = "spec.json";
/// The golden file inside a run directory.
pub const GOLDEN_FILE: &str = "golden.safetensors";

/// A dense row-major f32 array.
#[derive(Debug, Clone, PartialEq)]
pub struct Arr {
    /// Shape.
    pub shape: Vec<usize>,
    /// Row-major values.
    pub data: Vec<f32>,
}

impl Arr {
    /// A new array; `data.len()` must equal the shape's product.
    pub fn new(shape: Vec<usize>, data: Vec<f32>) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Arr { shape, data }
    }
}

/// The checked weights of one model.
#[derive(Debug, Clone)]
pub struct Weights {
    /// Tensors by name.
    pub tensors: BTreeMap<String, Arr>,
}

impl Weights {
    /// The tensor `name`; the set of names was checked at load time.
    pub fn get(&self, name: &str) -> &Arr {
        // Every name the graph builders and the reference use comes from `expected_tensors`,
        // which `load` checked; a miss here is a bug in this crate, not bad input.
        self.tensors
            .get(name)
            .unwrap_or_else(|| panic!("internal: tensor `{name}` not loaded"))
    }

    /// Total number of parameters whose name starts with `prefix`.
    pub fn parameters(&self, prefix: &str) -> u64 {
        self.tensors
            .iter()
            .filter(|(n, _)| n.starts_with(prefix))
            .map(|(_, a)| a.data.len() as u64)
            .sum()
    }
}

/// Whether the spec's variant has a reasoner (and so a reason graph).
pub fn has_reasoner(spec: &ModelSpec) -> bool {
    spec.variant == Variant::Dynamind
}

fn block_tensors(out: &mut Vec<(String, Vec<usize>)>, prefix: &str, d: usize, f: usize) {
    for ln in ["ln1", "ln2", "ln3"] {
        out.push((format!("{prefix}.{ln}.gamma"), vec![d]));
        out.push((format!("{prefix}.{ln}.beta"), vec![d]));
    }
    for attn in ["self_attn", "cross_attn"] {
        for p in ["q", "k", "v", "o"] {
            out.push((format!("{prefix}.{attn}.{p}.weight"), vec![d, d]));
            out.push((format!("{prefix}.{attn}.{p}.bias"), vec![d]));
        }
    }
    out.push((format!("{prefix}.ff1.weight"), vec![d, f]));
    out.push((format!("{prefix}.ff1.bias"), vec![f]));
    out.push((format!("{prefix}.ff2.weight"), vec![f, d]));
    out.push((format!("{prefix}.ff2.bias"), vec![d]));
}

/// Every tensor name and shape the spec implies, in a stable order.
pub fn expected_tensors(spec: &ModelSpec) -> Vec<(String, Vec<usize>)> {
    let d = usize::from(spec.embed_dim);
    let f = usize::from(spec.ff_dim);
    let k = usize::from(spec.max_windows);
    let l = usize::from(spec.context);
    let a = spec.action_dim();
    let hs = usize::from(spec.scorer_hidden);
    let mut out = Vec::new();
    let mut c_in = 3usize;
    for (i, &c) in spec.conv_channels.iter().enumerate() {
        let c = usize::from(c);
        out.push((format!("encoder.convs.{i}.weight"), vec![c, c_in, 4, 4]));
        out.push((format!("encoder.convs.{i}.bias"), vec![c]));
        c_in = c;
    }
    if spec.encoder_film {
        for (i, &c) in spec.conv_channels.iter().enumerate() {
            let c = usize::from(c);
            out.push((format!("encoder.films.{i}.weight"), vec![d, 2 * c]));
            out.push((format!("encoder.films.{i}.bias"), vec![2 * c]));
        }
    }
    out.push(("encoder.fc.weight".into(), vec![spec.encoder_fc_in(), d]));
    out.push(("encoder.fc.bias".into(), vec![d]));
    out.push(("scorer.fc1.weight".into(), vec![d, hs]));
    out.push(("scorer.fc1.bias".into(), vec![hs]));
    out.push(("scorer.fc2.weight".into(), vec![hs, 1]));
    out.push(("scorer.fc2.bias".into(), vec![1]));
    if has_reasoner(spec) {
        out.push(("reasoner.instr_proj.weight".into(), vec![d, d]));
        out.push(("reasoner.instr_proj.bias".into(), vec![d]));
        out.push(("reasoner.pos".into(), vec![k + 1, d]));
        for b in 0..usize::from(spec.layers) {
            block_tensors(&mut out, &format!("reasoner.blocks.{b}"), d, f);
        }
        out.push(("reasoner.ln_f.gamma".into(), vec![d]));
        out.push(("reasoner.ln_f.beta".into(), vec![d]));
        out.push(("reasoner.head.weight".into(), vec![d, d]));
        out.push(("reasoner.head.bias".into(), vec![d]));
    }
    for (name, din) in [("goal_proj", d), ("frame_proj", d), ("action_proj", a)] {
        out.push((format!("actor.{name}.weight"), vec![din, d]));
        out.push((format!("actor.{name}.bias"), vec![d]));
    }
    out.push(("actor.timestep".into(), vec![l, d]));
    out.push(("actor.ln_in.gamma".into(), vec![d]));
    out.push(("actor.ln_in.beta".into(), vec![d]));
    for b in 0..usize::from(spec.layers) {
        block_tensors(&mut out, &format!("actor.blocks.{b}"), d, f);
    }
    out.push(("actor.ln_f.gamma".into(), vec![d]));
    out.push(("actor.ln_f.beta".into(), vec![d]));
    // With action_chunk k > 1 the head predicts k actions.
    let ka = spec.act_output_dim();
    out.push(("actor.head.weight".into(), vec![d, ka]));
    out.push(("actor.head.bias".into(), vec![ka]));
    out
}

fn read(path: &Path) -> Result<Vec<u8>, ExportError> {
    std::fs::read(path).map_err(|e| ExportError::io(path, e))
}

/// Read and check `run/spec.json`.
pub fn load_spec(run: &Path) -> Result<ModelSpec, ExportError> {
    let file = run.join(SPEC_FILE);
    let text = std::fs::read_to_string(&file).map_err(|e| ExportError::io(&file, e))?;
    let spec: ModelSpec = serde_json::from_str(&text).map_err(|e| ExportError::Spec {
        file: file.clone(),
        message: format!("line {}, column {}: {e}", e.line(), e.column()),
    })?;
    spec.validate().map_err(|e| ExportError::Spec {
        file: file.clone(),
        message: e.to_string(),
    })?;
    if let Some(e) = spec.not_deployable() {
        return Err(ExportError::Spec {
            file,
            message: format!("{}: cannot be deployed; allowed: {}", e.field, e.allowed),
        });
    }
    Ok(spec)
}

/// Parse safetensors bytes, naming the file on failure.
pub fn parse<'a>(file: &Path, bytes: &'a [u8]) -> Result<SafeTensors<'a>, ExportError> {
    SafeTensors::deserialize(bytes).map_err(|e| ExportError::Safetensors {
        file: file.to_path_buf(),
        message: e.to_string(),
    })
}

/// Little-endian f32 values of a view that was checked to be F32.
pub fn f32_values(bytes: &[u8]) -> Vec<f32> {
    bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect()
}

/// Read `run/model.safetensors` and check it holds exactly the tensors the spec implies, as
/// finite f32 with the right shapes.
pub fn load_weights(run: &Path, spec: &ModelSpec) -> Result<Weights, ExportError> {
    let file: PathBuf = run.join(MODEL_FILE);
    let bytes = read(&file)?;
    let st = parse(&file, &bytes)?;
    let expected = expected_tensors(spec);
    let mut tensors = BTreeMap::new();
    for (name, shape) in &expected {
        let view = st.tensor(name).map_err(|_| ExportError::MissingTensor {
            file: file.clone(),
            name: name.clone(),
            expected: shape.clone(),
        })?;
        if view.dtype() != Dtype::F32 {
            return Err(ExportError::Dtype {
                file: file.clone(),
                name: name.clone(),
                expected: "F32",
                found: format!("{:?}", view.dtype()),
            });
        }
        if view.shape() != shape.as_slice() {
            return Err(ExportError::Shape {
                file: file.clone(),
                name: name.clone(),
                expected: shape.clone(),
                found: view.shape().to_vec(),
            });
        }
        let data = f32_values(view.data());
        if let Some((index, &value)) = data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(ExportError::NonFinite {
                file: file.clone(),
                name: name.clone(),
                index,
                value,
            });
        }
        tensors.insert(name.clone(), Arr::new(shape.clone(), data));
    }
    let mut extra: Vec<&str> = st
        .names()
        .into_iter()
        .filter(|n| !tensors.contains_key(*n))
        .collect();
    extra.sort_unstable();
    if let Some(name) = extra.first() {
        return Err(ExportError::ExtraTensor {
            file,
            name: name.to_string(),
        });
    }
    Ok(Weights { tensors })
}
