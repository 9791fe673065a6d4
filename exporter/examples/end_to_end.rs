//! Run a bundle tick by tick over a run's golden episodes (images + instruction text), feeding its
//! own outputs back through the rings as the runtime does, and report the action error vs the
//! golden `act.action`: `cargo run -p dynamind-exporter --example end_to_end -- RUN BUNDLE
//! [frame=B2] [reason=B2] [act=B2]` (an override takes that role's graph from bundle B2, e.g. an
//! fp32 graph inside an int8 bundle, to see which graph the error comes from).
//! Per-graph gates see golden inputs; this shows how int8 error compounds through the rings.
//! `… --example end_to_end -- --against REF_BUNDLE BUNDLE DATA_DIR FIRST COUNT [overrides]` does
//! the same on recorded demonstrations with another bundle's actions (fp32) in place of the
//! golden, held to the bounds the runtime's test holds the demo int8 bundle to against fp32.

use anyhow::{Context, bail};
use dynamind_exporter::check;
use dynamind_exporter::golden::{Case, Value};
use dynamind_exporter::rings::Rings;
use dynamind_firmware_config::instruction;
use dynamind_firmware_config::model::{
    GraphEntry, GraphRole, Manifest, ModelSpec, Variant, gripper_closes,
};
use safetensors::SafeTensors;
use std::collections::HashMap;
use std::path::Path;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.first().map(String::as_str) == Some("--against") {
        return against(&args[1..]);
    }
    if args.len() < 2 {
        bail!("usage: end_to_end RUN_DIR BUNDLE_DIR [frame=DIR] [reason=DIR] [act=DIR]");
    }
    let (run, bundle) = (Path::new(&args[0]), Path::new(&args[1]));
    let m = Manifest::read(bundle)?;
    let spec = m.spec.clone();
    let mut plans = plans_of(bundle, &m)?;
    apply_overrides(&mut plans, &args[2..])?;
    let bytes = std::fs::read(run.join("golden.safetensors"))?;
    let st = SafeTensors::deserialize(&bytes)?;
    let (_, meta) = SafeTensors::read_metadata(&bytes)?;
    let meta = meta.metadata().clone().context("golden has no metadata")?;
    let episodes: usize = meta.get("episodes").context("episodes")?.parse()?;
    let (d, a) = (usize::from(spec.embed_dim), spec.action_dim());
    let mut e2e = check::EndToEnd::default();
    for e in 0..episodes {
        let text = meta
            .get(&format!("ep{e}.instruction"))
            .context("instruction")?;
        let mut q = vec![0f32; d];
        instruction::encode(text, &mut q);
        let images = st.tensor(&format!("ep{e}.frame.image"))?;
        let want =
            dynamind_exporter::weights::f32_values(st.tensor(&format!("ep{e}.act.action"))?.data());
        let start = dynamind_exporter::weights::f32_values(
            st.tensor(&format!("ep{e}.start_joints"))?.data(),
        );
        let got = run_episode(&plans, &spec, &q, &start, images.data())?;
        e2e.add_episode(&want, &got, a);
    }
    let failures = e2e.int8_failures(&dynamind_exporter::ExportOptions::default());
    println!("{:?} bundle: {e2e}", m.precision);
    for f in &failures {
        println!("outside the runtime's int8 bounds: {f}");
    }
    Ok(())
}

/// One episode through `plans` as the runtime runs it: `images` (`[T, 3, H, W]` u8) with the
/// instruction embedding `q`, each tick's embedding, dynamics, goal and action fed back through
/// the rings; returns the actions, tick-major.
fn run_episode(
    plans: &HashMap<GraphRole, check::Plan>,
    spec: &ModelSpec,
    q: &[f32],
    start_joints: &[f32],
    images: &[u8],
) -> anyhow::Result<Vec<f32>> {
    let px = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
    let t_n = images.len() / px;
    let mut got = Vec::with_capacity(t_n * spec.action_dim());
    let mut rings = Rings::new(spec, start_joints);
    let mut goal = match spec.variant {
        Variant::LanguageGoal => q.to_vec(),
        _ => vec![0f32; usize::from(spec.embed_dim)],
    };
    for img in images.chunks_exact(px) {
        let mut inputs = vec![Value::U8(img.to_vec())];
        if spec.encoder_film {
            // A FiLM encoder's frame graph reads the instruction too.
            inputs.push(Value::F32(q.to_vec()));
        }
        let fc = Case {
            inputs,
            outputs: vec![],
        };
        let out = check::run(&plans[&GraphRole::Frame], spec, GraphRole::Frame, &fc)?;
        if rings.push_frame(&out[0], out[1][0]) {
            let (dy, mk) = rings.reason_inputs();
            let rc = Case {
                inputs: vec![Value::F32(q.to_vec()), Value::F32(dy), Value::F32(mk)],
                outputs: vec![],
            };
            goal = check::run(&plans[&GraphRole::Reason], spec, GraphRole::Reason, &rc)?.remove(0);
        }
        let (fr, ac, mk) = rings.act_inputs();
        let ac_case = Case {
            inputs: vec![
                Value::F32(goal.clone()),
                Value::F32(fr),
                Value::F32(ac),
                Value::F32(mk),
            ],
            outputs: vec![],
        };
        let chunk = check::run(&plans[&GraphRole::Act], spec, GraphRole::Act, &ac_case)?.remove(0);
        let action = rings.act_output(&chunk);
        got.extend_from_slice(&action);
        rings.feed_back(&action);
    }
    Ok(got)
}

fn load(dir: &Path, g: &GraphEntry) -> anyhow::Result<check::Plan> {
    Ok(check::load(g.role, &std::fs::read(dir.join(&g.file))?)?)
}

fn plans_of(dir: &Path, m: &Manifest) -> anyhow::Result<HashMap<GraphRole, check::Plan>> {
    m.graphs
        .iter()
        .map(|g| Ok((g.role, load(dir, g)?)))
        .collect()
}

/// `ROLE=BUNDLE_DIR` arguments: that role's graph taken from another bundle.
fn apply_overrides(
    plans: &mut HashMap<GraphRole, check::Plan>,
    overrides: &[String],
) -> anyhow::Result<()> {
    for o in overrides {
        let (role, dir) = o.split_once('=').context("override: ROLE=BUNDLE_DIR")?;
        let role = match role {
            "frame" => GraphRole::Frame,
            "reason" => GraphRole::Reason,
            "act" => GraphRole::Act,
            _ => bail!("override {o}: the role is frame, reason or act"),
        };
        let other = Manifest::read(Path::new(dir))?;
        let g = other
            .graphs
            .iter()
            .find(|g| g.role == role)
            .with_context(|| format!("{dir} has no {role:?} graph"))?;
        plans.insert(role, load(Path::new(dir), g)?);
        println!("{role:?} graph from {dir} ({:?})", other.precision);
    }
    Ok(())
}

/// `--against REF BUNDLE DATA FIRST COUNT`: the data set's episodes `FIRST..FIRST + COUNT`
/// (frames and instruction of each recorded demonstration) through both bundles, REF's actions
/// standing in for the golden (an fp32 bundle, within 1e-4 of the trainer's golden per tick):
/// the end-to-end measure on more episodes and switches than the golden holds.
fn against(args: &[String]) -> anyhow::Result<()> {
    let [r, b, data, first, count, overrides @ ..] = args else {
        bail!(
            "usage: end_to_end --against REF_BUNDLE BUNDLE DATA_DIR FIRST COUNT [frame=DIR] [reason=DIR] [act=DIR]"
        );
    };
    let (rm, m) = (Manifest::read(Path::new(r))?, Manifest::read(Path::new(b))?);
    anyhow::ensure!(rm.spec == m.spec, "{r} and {b} hold different specs");
    let (ref_plans, mut plans) = (plans_of(Path::new(r), &rm)?, plans_of(Path::new(b), &m)?);
    apply_overrides(&mut plans, overrides)?;
    let spec = m.spec.clone();
    let (d, a) = (usize::from(spec.embed_dim), spec.action_dim());
    let (first, count): (usize, usize) = (first.parse()?, count.parse()?);
    let dir = Path::new(data);
    let index: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("index.json"))?)?;
    let files: Vec<&str> = index["episodes"]
        .as_array()
        .context("index.json: no `episodes` list")?
        .iter()
        .filter_map(|e| e["file"].as_str())
        .collect();
    let mut e2e = check::EndToEnd::default();
    for f in files.iter().skip(first).take(count) {
        let bytes = std::fs::read(dir.join(f))?;
        let st = SafeTensors::deserialize(&bytes)?;
        let (_, header) = SafeTensors::read_metadata(&bytes)?;
        let text = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get("instruction"))
            .with_context(|| format!("{f}: no instruction"))?;
        let mut q = vec![0f32; d];
        instruction::encode(text, &mut q);
        let frames = st.tensor("frames")?;
        // The measured joint positions at the first tick, where the commands start.
        let joints = dynamind_exporter::weights::f32_values(st.tensor("joint_positions")?.data());
        let start = &joints[..a - 1];
        let want = run_episode(&ref_plans, &spec, &q, start, frames.data())?;
        let got = run_episode(&plans, &spec, &q, start, frames.data())?;
        let before = e2e.clone();
        e2e.add_episode(&want, &got, a);
        if e2e.unmatched.len() > before.unmatched.len()
            || e2e.moved_switches.len() > before.moved_switches.len()
        {
            // Where the two decide differently: tick, reference logit, bundle logit.
            let differ: Vec<(usize, f32, f32)> = (0..want.len() / a)
                .map(|t| (t, want[t * a + a - 1], got[t * a + a - 1]))
                .filter(|&(_, w, g)| gripper_closes(w) != gripper_closes(g))
                .collect();
            println!(
                "episode {} ({f}, {text:?}): decisions differ at (tick, ref, bundle) {differ:.2?}",
                e2e.episodes - 1
            );
        }
    }
    println!(
        "{:?} bundle against {r} on {data} episodes {first}..: {e2e}",
        m.precision
    );
    // The runtime's test against the fp32 bundle: a switch more or fewer passes where the
    // reference itself is undecided.
    for f in e2e.int8_failures_against_reference(&dynamind_exporter::ExportOptions::default()) {
        println!("outside the runtime's int8 bounds: {f}");
    }
    Ok(())
}
