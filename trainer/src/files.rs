//! The run directory's files (CONTRACTS §2–§3): `model.safetensors`, `spec.json`, `config.json`,
//! `golden.safetensors`.

use crate::infer::TickRecord;
use crate::model::DynaMind;
use crate::train::TrainConfig;
use burn::module::Module;
use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;
use dynamind_firmware_config::model::{ModelSpec, Variant};
use safetensors::{Dtype, tensor::TensorView};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// Weights file name inside a run directory.
pub const MODEL_FILE: &str = "model.safetensors";
/// Spec file name inside a run directory.
pub const SPEC_FILE: &str = "spec.json";
/// Training configuration file name inside a run directory.
pub const CONFIG_FILE: &str = "config.json";
/// Golden file name inside a run directory.
pub const GOLDEN_FILE: &str = "golden.safetensors";

/// A run-directory file that could not be written or read.
#[derive(Debug, thiserror::Error)]
#[error("{}: {message}", file.display())]
pub struct FileError {
    /// The file.
    pub file: PathBuf,
    /// What went wrong.
    pub message: String,
}

/// A [`FileError`] naming `file`.
pub(crate) fn err(file: &Path, message: impl ToString) -> FileError {
    FileError {
        file: file.to_path_buf(),
        message: message.to_string(),
    }
}

/// A trained run directory's model: its `spec.json` ([`read_spec`]) and its weights
/// ([`load_model`]) on `device`.
pub fn load_run(run: &Path, device: &Device) -> Result<(ModelSpec, DynaMind), FileError> {
    let spec = read_spec(&run.join(SPEC_FILE))?;
    let model = load_model(&spec, &run.join(MODEL_FILE), device)?;
    Ok((spec, model))
}

/// Write the model's weights (f32, field-path names, no metadata so the bytes are reproducible).
pub fn save_model(model: &DynaMind, path: &Path) -> Result<(), FileError> {
    let mut store = SafetensorsStore::from_file(path)
        .clear_metadata()
        .overwrite(true);
    model
        .valid()
        .save_into(&mut store)
        .map_err(|e| err(path, e))
}

/// Read weights for `spec` into a model on `device`; every tensor of the architecture must be
/// present with its shape.
pub fn load_model(spec: &ModelSpec, path: &Path, device: &Device) -> Result<DynaMind, FileError> {
    if !path.is_file() {
        return Err(err(path, "no such weights file"));
    }
    // The initial values are overwritten; the seed only keeps init off the shared RNG stream.
    let mut model = DynaMind::new(spec, device, 0);
    let mut store = SafetensorsStore::from_file(path)
        .allow_partial(false)
        .validate(true);
    let res = model.load_from(&mut store).map_err(|e| err(path, e))?;
    if !res.errors.is_empty() || !res.missing.is_empty() || !res.unused.is_empty() {
        return Err(err(
            path,
            format!(
                "does not match the model spec: missing {:?}, unexpected {:?}, errors {:?}",
                res.missing, res.unused, res.errors
            ),
        ));
    }
    Ok(model)
}

/// Read a JSON file into `T`; a file that cannot be read or does not parse is named, with the
/// line and column where it breaks.
pub fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, FileError> {
    let text = std::fs::read_to_string(path).map_err(|e| err(path, format!("cannot read: {e}")))?;
    serde_json::from_str(&text).map_err(|e| {
        err(
            path,
            format!("line {}, column {}: {e}", e.line(), e.column()),
        )
    })
}

/// Read and validate a `spec.json`.
pub fn read_spec(path: &Path) -> Result<ModelSpec, FileError> {
    let spec: ModelSpec = read_json(path)?;
    spec.validate().map_err(|e| err(path, e))?;
    Ok(spec)
}

/// Read a training configuration (a run's `config.json`, or a `fit --config` file).
pub fn read_config(path: &Path) -> Result<TrainConfig, FileError> {
    read_json(path)
}

/// Write `value` as pretty JSON with a trailing newline.
pub fn write_json<T: serde::Serialize>(path: &Path, value: &T) -> Result<(), FileError> {
    let text = serde_json::to_string_pretty(value).map_err(|e| err(path, e))?;
    std::fs::write(path, text + "\n").map_err(|e| err(path, e))
}

/// One recorded episode for the golden file.
pub struct GoldenEpisode {
    /// The instruction text.
    pub instruction: String,
    /// Measured joint positions at the first tick (where the commands step from, model docs
    /// step 5).
    pub start_joints: Vec<f32>,
    /// One record per tick.
    pub ticks: Vec<TickRecord>,
}

/// Write `golden.safetensors` (CONTRACTS §3) from recorded step-by-step inference.
pub fn write_golden(
    path: &Path,
    spec: &ModelSpec,
    episodes: &[GoldenEpisode],
) -> Result<(), FileError> {
    let d = usize::from(spec.embed_dim);
    let k = usize::from(spec.max_windows);
    let l = usize::from(spec.context);
    let a = spec.action_dim();
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let mut tensors: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    let f32s = |v: &mut Vec<u8>, x: &[f32]| v.extend(x.iter().flat_map(|f| f.to_le_bytes()));
    for (e, ep) in episodes.iter().enumerate() {
        let t = ep.ticks.len();
        let cat = |f: &dyn Fn(&TickRecord) -> &[f32]| {
            let mut v = Vec::new();
            ep.ticks.iter().for_each(|r| f32s(&mut v, f(r)));
            v
        };
        let mut push = |name: &str, dtype, shape: Vec<usize>, bytes: Vec<u8>| {
            tensors.push((format!("ep{e}.{name}"), dtype, shape, bytes));
        };
        push(
            "frame.image",
            Dtype::U8,
            vec![t, 3, h, w],
            ep.ticks.iter().flat_map(|r| r.image.clone()).collect(),
        );
        if spec.encoder_film {
            // The FiLM frame graph's second input: the episode's q on every tick.
            let q = crate::data::embed_instruction(&ep.instruction, d);
            let mut v = Vec::with_capacity(t * d * 4);
            (0..t).for_each(|_| f32s(&mut v, &q));
            push("frame.instruction", Dtype::F32, vec![t, d], v);
        }
        push(
            "frame.embedding",
            Dtype::F32,
            vec![t, d],
            cat(&|r| &r.embedding),
        );
        push(
            "frame.score",
            Dtype::F32,
            vec![t, 1],
            cat(&|r| std::slice::from_ref(&r.score)),
        );
        push("act.goal", Dtype::F32, vec![t, d], cat(&|r| &r.goal));
        push("act.frames", Dtype::F32, vec![t, l, d], cat(&|r| &r.frames));
        push(
            "act.actions",
            Dtype::F32,
            vec![t, l, a],
            cat(&|r| &r.actions),
        );
        push("act.mask", Dtype::F32, vec![t, l], cat(&|r| &r.mask));
        push("act.action", Dtype::F32, vec![t, a], cat(&|r| &r.action));
        if spec.action_chunk > 1 {
            // The act graph's own output (`io::ACTION_CHUNK`); `act.action` is the tick's mean.
            let k = usize::from(spec.action_chunk);
            push(
                "act.action_chunk",
                Dtype::F32,
                vec![t, k * a],
                cat(&|r| &r.chunk),
            );
        }
        let mut start = Vec::new();
        f32s(&mut start, &ep.start_joints);
        push("start_joints", Dtype::F32, vec![a - 1], start);
        if spec.variant == Variant::Dynamind {
            let calls: Vec<_> = ep.ticks.iter().filter_map(|r| r.reason.as_ref()).collect();
            let r = calls.len();
            let get = |f: &dyn Fn(&crate::infer::ReasonRecord) -> &[f32]| {
                let mut v = Vec::new();
                calls.iter().for_each(|c| f32s(&mut v, f(c)));
                v
            };
            let (i, dy, m, nd) = (
                get(&|c| &c.instruction),
                get(&|c| &c.dynamics),
                get(&|c| &c.dynamics_mask),
                get(&|c| &c.next_dynamics),
            );
            push("reason.instruction", Dtype::F32, vec![r, d], i);
            push("reason.dynamics", Dtype::F32, vec![r, k, d], dy);
            push("reason.dynamics_mask", Dtype::F32, vec![r, k], m);
            push("reason.next_dynamics", Dtype::F32, vec![r, d], nd);
        }
    }
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .map(|(n, dt, s, b)| TensorView::new(*dt, s.clone(), b).map(|v| (n.clone(), v)))
        .collect::<Result<_, _>>()
        .map_err(|e| err(path, e))?;
    let mut meta = HashMap::new();
    meta.insert("episodes".to_string(), episodes.len().to_string());
    for (e, ep) in episodes.iter().enumerate() {
        meta.insert(format!("ep{e}.instruction"), ep.instruction.clone());
    }
    meta.insert(
        "spec".to_string(),
        serde_json::to_string(spec).map_err(|e| err(path, e))?,
    );
    safetensors::serialize_to_file(views, Some(meta), path).map_err(|e| err(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn read_config_round_trips_and_names_where_a_file_breaks() {
        let dir = tempfile::tempdir().unwrap();
        let good = dir.path().join(CONFIG_FILE);
        let cfg = TrainConfig::recipe(700, 3);
        write_json(&good, &cfg).unwrap();
        assert_eq!(read_config(&good).unwrap(), cfg);
        let bad = dir.path().join("bad.json");
        std::fs::write(&bad, "{\n  \"steps\": \"many\"\n}\n").unwrap();
        let e = read_config(&bad).unwrap_err().to_string();
        assert!(e.starts_with(&bad.display().to_string()), "{e}");
        assert!(e.contains("line 2, column"), "{e}");
        let missing = read_config(&dir.path().join("none.json")).unwrap_err();
        assert!(missing.to_string().contains("cannot read"), "{missing}");
    }
}
