//! The golden file (CONTRACTS.md §3): per-graph input/output cases the exporter must reproduce.

use crate::ExportError;
use crate::weights::{f32_values, has_reasoner, parse};
use dynamind_firmware_config::model::{DType, GraphRole, ModelSpec, TensorInfo};
use safetensors::{Dtype, SafeTensors};
use std::collections::HashMap;
use std::path::{Path, PathBuf};

/// One input value of a case.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// u8 elements (the image).
    U8(Vec<u8>),
    /// f32 elements.
    F32(Vec<f32>),
}

/// One graph run: inputs in graph order, expected outputs in graph order.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    /// Inputs, shaped as `ModelSpec::expected_io` says.
    pub inputs: Vec<Value>,
    /// Expected outputs, flat.
    pub outputs: Vec<Vec<f32>>,
}

/// All cases of a golden file, per role.
#[derive(Debug, Clone)]
pub struct Golden {
    /// Number of episodes.
    pub episodes: usize,
    /// Cases per role (no reason cases for variants without a reasoner).
    pub cases: HashMap<GraphRole, Vec<Case>>,
}

/// The golden tensor name for an input/output of a role in episode `e`.
pub fn key(e: usize, role: GraphRole, name: &str) -> String {
    let r = match role {
        GraphRole::Frame => "frame",
        GraphRole::Reason => "reason",
        GraphRole::Act => "act",
    };
    format!("ep{e}.{r}.{name}")
}

/// The roles a spec has graphs for.
pub fn roles(spec: &ModelSpec) -> Vec<GraphRole> {
    if has_reasoner(spec) {
        vec![GraphRole::Frame, GraphRole::Reason, GraphRole::Act]
    } else {
        vec![GraphRole::Frame, GraphRole::Act]
    }
}

struct Reader<'a> {
    file: PathBuf,
    st: SafeTensors<'a>,
}

impl Reader<'_> {
    fn err(&self, message: String) -> ExportError {
        ExportError::Golden {
            file: self.file.clone(),
            message,
        }
    }

    /// Rows of tensor `name` whose per-row shape must be `info.shape[1..]`.
    fn rows(
        &self,
        name: &str,
        info: &TensorInfo,
        rows: Option<usize>,
    ) -> Result<(usize, Value), ExportError> {
        let view = self
            .st
            .tensor(name)
            .map_err(|_| self.err(format!("missing tensor `{name}`")))?;
        let want = match info.dtype {
            DType::U8 => Dtype::U8,
            DType::I8 => Dtype::I8,
            DType::F32 => Dtype::F32,
        };
        if view.dtype() != want {
            return Err(self.err(format!(
                "tensor `{name}` has dtype {:?}, expected {want:?}",
                view.dtype()
            )));
        }
        let shape = view.shape();
        let per_row = &info.shape[1..];
        if shape.is_empty() || &shape[1..] != per_row || rows.is_some_and(|r| r != shape[0]) {
            let n = rows.map_or("N".to_string(), |r| r.to_string());
            return Err(self.err(format!(
                "tensor `{name}` has shape {shape:?}, expected [{n}] + {per_row:?}"
            )));
        }
        let v = match want {
            Dtype::F32 => {
                let v = f32_values(view.data());
                if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                    return Err(self.err(format!("tensor `{name}` element {i} is not finite")));
                }
                Value::F32(v)
            }
            _ => Value::U8(view.data().to_vec()),
        };
        Ok((shape[0], v))
    }
}

fn split(v: &Value, n: usize) -> Vec<Value> {
    match v {
        Value::U8(d) => d
            .chunks_exact(d.len() / n.max(1))
            .map(|c| Value::U8(c.to_vec()))
            .collect(),
        Value::F32(d) => d
            .chunks_exact(d.len() / n.max(1))
            .map(|c| Value::F32(c.to_vec()))
            .collect(),
    }
}

/// Read `path` and collect the cases of every graph the spec has.
pub fn load(path: &Path, spec: &ModelSpec) -> Result<Golden, ExportError> {
    let bytes = std::fs::read(path).map_err(|e| ExportError::io(path, e))?;
    let st = parse(path, &bytes)?;
    let r = Reader {
        file: path.to_path_buf(),
        st,
    };
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| ExportError::Safetensors {
        file: path.to_path_buf(),
        message: e.to_string(),
    })?;
    let episodes = match meta.metadata().as_ref().and_then(|m| m.get("episodes")) {
        Some(s) => s
            .parse::<usize>()
            .map_err(|_| r.err(format!("metadata `episodes` = {s:?} is not a count")))?,
        None => (0..)
            .take_while(|&e| r.st.tensor(&key(e, GraphRole::Frame, "image")).is_ok())
            .count(),
    };
    if episodes == 0 {
        return Err(r.err("no episodes (metadata `episodes` and `ep0.frame.image` missing)".into()));
    }
    let mut cases: HashMap<GraphRole, Vec<Case>> = HashMap::new();
    for role in roles(spec) {
        let (ins, outs) = spec.expected_io(role);
        let list = cases.entry(role).or_default();
        for e in 0..episodes {
            let (n, first) = r.rows(&key(e, role, &ins[0].name), &ins[0], None)?;
            if n == 0 {
                // An episode without calls to this graph (e.g. zero ticks) has nothing to check.
                continue;
            }
            let mut cols = vec![split(&first, n)];
            for info in ins[1..].iter() {
                cols.push(split(
                    &r.rows(&key(e, role, &info.name), info, Some(n))?.1,
                    n,
                ));
            }
            let mut out_cols = Vec::new();
            for info in &outs {
                match r.rows(&key(e, role, &info.name), info, Some(n))?.1 {
                    Value::F32(v) => out_cols.push(
                        v.chunks_exact(v.len() / n.max(1))
                            .map(<[f32]>::to_vec)
                            .collect::<Vec<_>>(),
                    ),
                    Value::U8(_) => {
                        return Err(r.err(format!("output `{}` must be f32", info.name)));
                    }
                }
            }
            for t in 0..n {
                list.push(Case {
                    inputs: cols.iter().map(|c| c[t].clone()).collect(),
                    outputs: out_cols.iter().map(|c| c[t].clone()).collect(),
                });
            }
        }
        if list.is_empty() {
            return Err(r.err(format!("no {role:?} cases")));
        }
    }
    Ok(Golden { episodes, cases })
}
