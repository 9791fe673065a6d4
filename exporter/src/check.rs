//! Loading built graphs in tract, running golden cases through them and timing them.

use crate::ExportError;
use crate::golden::{Case, Value};
use dynamind_firmware_config::model::{GraphRole, ModelSpec};
use std::sync::Arc;
use std::time::Instant;
use tract_onnx::prelude::*;

/// A graph optimised and ready to run.
pub type Plan = Arc<TypedRunnableModel>;

/// Lower-case role name.
pub fn role_name(role: GraphRole) -> &'static str {
    match role {
        GraphRole::Frame => "frame",
        GraphRole::Reason => "reason",
        GraphRole::Act => "act",
    }
}

fn terr(role: GraphRole) -> impl Fn(anyhow::Error) -> ExportError {
    move |e| ExportError::Tract {
        graph: role_name(role),
        message: format!("{e:#}"),
    }
}

/// Load ONNX bytes the way the runtime does: `model_for_read → into_optimized → into_runnable`.
pub fn load(role: GraphRole, onnx: &[u8]) -> Result<Plan, ExportError> {
    let mut r = onnx;
    let model = tract_onnx::onnx()
        .model_for_read(&mut r)
        .map_err(terr(role))?;
    model
        .into_optimized()
        .map_err(terr(role))?
        .into_runnable()
        .map_err(terr(role))
}

/// A case's inputs as tract values shaped per `expected_io`.
pub fn inputs(spec: &ModelSpec, role: GraphRole, case: &Case) -> Result<TVec<TValue>, ExportError> {
    let (infos, _) = spec.expected_io(role);
    infos
        .iter()
        .zip(&case.inputs)
        .map(|(info, v)| {
            let t = match v {
                Value::U8(d) => Tensor::from_shape(&info.shape, d),
                Value::F32(d) => Tensor::from_shape(&info.shape, d),
            };
            t.map(|t| t.into_tvalue()).map_err(terr(role))
        })
        .collect()
}

/// Run one case; outputs flat, in graph order.
pub fn run(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    case: &Case,
) -> Result<Vec<Vec<f32>>, ExportError> {
    let out = plan.run(inputs(spec, role, case)?).map_err(terr(role))?;
    out.iter()
        .map(|t| {
            t.to_plain_array_view::<f32>()
                .map(|v| v.iter().copied().collect())
                .map_err(terr(role))
        })
        .collect()
}

/// Error statistics of one output over all cases.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputError {
    /// Output name.
    pub name: String,
    /// Largest absolute difference.
    pub max_abs: f32,
    /// Mean absolute difference.
    pub mean_abs: f32,
}

/// What running all golden cases of one graph gave.
#[derive(Debug, Clone)]
pub struct Parity {
    /// Per output.
    pub outputs: Vec<OutputError>,
    /// For the act graph: fraction of cases whose gripper decision (`logit > 0`) matches.
    pub gripper_agreement: Option<f32>,
}

/// Run every case and compare with its expected outputs.
pub fn parity(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    cases: &[Case],
) -> Result<Parity, ExportError> {
    let (_, outs) = spec.expected_io(role);
    let mut max = vec![0f32; outs.len()];
    let mut sum = vec![0f64; outs.len()];
    let mut count = vec![0usize; outs.len()];
    let mut agree = 0usize;
    for case in cases {
        let got = run(plan, spec, role, case)?;
        for (o, (g, want)) in got.iter().zip(&case.outputs).enumerate() {
            for (a, b) in g.iter().zip(want) {
                // A NaN must fail the gate, so it counts as infinite error.
                let d = if a.is_finite() {
                    (a - b).abs()
                } else {
                    f32::INFINITY
                };
                max[o] = max[o].max(d);
                sum[o] += f64::from(d);
                count[o] += 1;
            }
        }
        if role == GraphRole::Act {
            let (g, w) = (
                got[0].last().copied().unwrap_or(0.0),
                case.outputs[0].last().copied().unwrap_or(0.0),
            );
            agree += usize::from((g > 0.0) == (w > 0.0));
        }
    }
    Ok(Parity {
        outputs: outs
            .iter()
            .enumerate()
            .map(|(o, info)| OutputError {
                name: info.name.clone(),
                max_abs: max[o],
                mean_abs: (sum[o] / count[o].max(1) as f64) as f32,
            })
            .collect(),
        gripper_agreement: (role == GraphRole::Act)
            .then(|| agree as f32 / cases.len().max(1) as f32),
    })
}

/// Median wall time of `iters` runs of one case on a reused state, in microseconds.
pub fn median_latency_us(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    case: &Case,
    iters: usize,
) -> Result<f64, ExportError> {
    let mut state = TypedSimpleState::new(plan).map_err(terr(role))?;
    let inp = inputs(spec, role, case)?;
    for _ in 0..3 {
        state.run(inp.clone()).map_err(terr(role))?;
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        state.run(inp.clone()).map_err(terr(role))?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}
