//! Per-node profile of a bundle's graphs in tract, loaded exactly as the engine loads them: each
//! node's `eval` is timed over `runs` runs, its median taken (robust to the preemptions of a
//! shared machine) and the medians summed per op kind, so the table shows which ops the
//! tract/ORT gap comes from.
//!
//! `cargo run --release -p dynamind-benches --example profile -- BUNDLE [runs]`
//!
//! Given a single `.onnx` file instead of a bundle (fixed-shape f32 inputs), it profiles that
//! graph alone — for trying an op form before proposing it to the exporter.

use anyhow::{Context as _, bail};
use dynamind_firmware_config::model::{DType, GraphRole, Manifest};
use std::collections::BTreeMap;
use std::path::Path;
use std::time::Instant;
use tract_onnx::prelude::*;
use tract_onnx::tract_core::plan::eval;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(bundle) = args.next() else {
        bail!("usage: profile BUNDLE [runs]");
    };
    let runs: usize = args
        .next()
        .map(|s| s.parse())
        .transpose()
        .context("runs must be a number")?
        .unwrap_or(200);
    let bundle = Path::new(&bundle);
    if bundle.extension().is_some_and(|e| e == "onnx") {
        return profile_file(bundle, runs);
    }
    let manifest = Manifest::read(bundle).with_context(|| bundle.display().to_string())?;
    println!(
        "bundle {} ({:?}), {runs} runs per graph",
        bundle.display(),
        manifest.precision
    );
    for role in [GraphRole::Frame, GraphRole::Reason, GraphRole::Act] {
        let Some(entry) = manifest.graph(role) else {
            continue;
        };
        let mut model = tract_onnx::onnx().model_for_path(bundle.join(&entry.file))?;
        let mut inputs = TVec::new();
        for (i, info) in entry.inputs.iter().enumerate() {
            let n: usize = info.shape.iter().product();
            let t = match info.dtype {
                DType::U8 => Tensor::from_shape(&info.shape, &vec![128u8; n])?,
                DType::I8 => Tensor::zero::<i8>(&info.shape)?,
                DType::F32 => {
                    let v: Vec<f32> = if info.name.contains("mask") {
                        vec![1.0; n]
                    } else {
                        (0..n).map(|k| ((k % 97) as f32 / 97.0) - 0.5).collect()
                    };
                    Tensor::from_shape(&info.shape, &v)?
                }
            };
            model = model.with_input_fact(
                i,
                InferenceFact::dt_shape(t.datum_type(), info.shape.iter().copied()),
            )?;
            inputs.push(t.into_tvalue());
        }
        profile(&entry.file, model, inputs, runs)?;
    }
    Ok(())
}

/// One stand-alone graph with f32 inputs of the shapes it declares.
fn profile_file(file: &Path, runs: usize) -> anyhow::Result<()> {
    let model = tract_onnx::onnx().model_for_path(file)?;
    let mut inputs = TVec::new();
    for i in 0..model.inputs.len() {
        let fact = model.input_fact(i)?;
        let shape: Vec<usize> = fact
            .shape
            .as_concrete_finite()?
            .context("input shape must be fixed")?
            .to_vec();
        let n: usize = shape.iter().product();
        let v: Vec<f32> = (0..n).map(|k| ((k % 97) as f32 / 9.7) - 5.0).collect();
        inputs.push(Tensor::from_shape(&shape, &v)?.into_tvalue());
    }
    profile(&file.display().to_string(), model, inputs, runs)
}

/// Times every node of `model` over `runs` runs and prints the per-op and top-node tables.
fn profile(
    name: &str,
    model: InferenceModel,
    inputs: TVec<TValue>,
    runs: usize,
) -> anyhow::Result<()> {
    {
        let plan = model.into_optimized()?.into_runnable()?;
        let mut state = TypedSimpleState::new(&plan)?;
        // Warm-up, then time every node's eval.
        for _ in 0..10 {
            state.run(inputs.clone())?;
        }
        let mut per_node: BTreeMap<(usize, String, String), Vec<f64>> = BTreeMap::new();
        let t_all = Instant::now();
        for _ in 0..runs {
            state.run_plan_with_eval(inputs.clone(), |ctx, st, node, inp| {
                let t0 = Instant::now();
                let r = eval(ctx, st, node, inp);
                let dt = t0.elapsed().as_secs_f64() * 1e6;
                per_node
                    .entry((node.id, node.name.clone(), node.op().name().to_string()))
                    .or_default()
                    .push(dt);
                r
            })?;
        }
        let wall = t_all.elapsed().as_secs_f64() * 1e6 / runs as f64;
        let median = |v: &mut Vec<f64>| {
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let nodes: Vec<(String, String, f64)> = per_node
            .into_iter()
            .map(|((_, name, op), mut v)| (name, op, median(&mut v)))
            .collect();
        let mut per_op: BTreeMap<&str, (f64, usize)> = BTreeMap::new();
        for (_, op, us) in &nodes {
            let e = per_op.entry(op).or_default();
            e.0 += us;
            e.1 += 1;
        }
        let total: f64 = nodes.iter().map(|n| n.2).sum();
        println!(
            "\n{} graph: {:.0} µs per run (mean wall), {:.0} µs = sum of node medians, {} nodes",
            name,
            wall,
            total,
            plan.model().nodes().len()
        );
        let mut ops: Vec<_> = per_op.into_iter().collect();
        ops.sort_by(|a, b| b.1.0.total_cmp(&a.1.0));
        println!(
            "  {:<28} {:>9} {:>7} {:>6}",
            "op", "µs/run", "share", "nodes"
        );
        for (op, (us, n)) in ops {
            println!(
                "  {:<28} {:>9.1} {:>6.1}% {:>6}",
                op,
                us,
                100.0 * us / total,
                n
            );
        }
        let mut nodes = nodes;
        nodes.sort_by(|a, b| b.2.total_cmp(&a.2));
        println!("  top nodes (median µs):");
        for (name, op, us) in nodes.into_iter().take(8) {
            println!(
                "    {:<60} {:>8.1} µs {:>5.1}%",
                format!("{name} ({op})"),
                us,
                100.0 * us / total
            );
            // What tract chose for the node (for OptMatMul: the kernel and its packing).
            let node = plan.model().node_by_name(&name)?;
            for line in node.op().info()?.iter().take(3) {
                println!("        {line}");
            }
        }
    }
    Ok(())
}
