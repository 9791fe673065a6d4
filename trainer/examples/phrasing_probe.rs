//! Does a pre-trained FiLM encoder still find the named block when the instruction is worded in a
//! held-out phrasing? Loads a run's encoder pre-training (`pretrained.bpk`, checked against its
//! key like `fit --pretrained-from`) and, on the first frame of each episode of the data set
//! (the arm has hardly moved, so only the instruction says which block), reads the named block's
//! image position out of the frame embedding with the pre-training's own `frame_target` read-out,
//! once with the episode's training phrasing and once with each held-out phrasing of the same
//! task. Prints the read-out MSE per family and phrasing set, and the share of episodes whose
//! read-out lands nearer another block than the named one.
//!
//! `cargo run --release -p dynamind-trainer --example phrasing_probe -- RUN DATA [EPISODES]`
//! (RUN holds `config.json`, `pretrained.bpk`, `pretrained.json`; DATA the data set it was
//! pre-trained on).

use anyhow::{Context, bail};
use dynamind_sim::dataset::Dataset;
use dynamind_sim::tasks::{HELD_OUT_FROM, PHRASINGS, Task};
use dynamind_trainer::data::{BLOCKS_XY, embed_instruction, load_dataset};
use dynamind_trainer::files::{CONFIG_FILE, read_config};
use dynamind_trainer::losses::{host, tensor};
use dynamind_trainer::train::{PretrainKey, Trainer};
use std::collections::BTreeMap;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: phrasing_probe RUN DATA [EPISODES]");
    }
    let (run, data) = (PathBuf::from(&args[0]), PathBuf::from(&args[1]));
    let limit: usize = match args.get(2) {
        Some(n) => n.parse().context("EPISODES")?,
        None => usize::MAX,
    };
    let cfg = read_config(&run.join(CONFIG_FILE))?;
    let eps = load_dataset(&data, &cfg.spec)?;
    // The data set's own index (the reader load_dataset opens), in the same episode order.
    let index = Dataset::open(&data).map_err(|e| anyhow::anyhow!("{}: {e}", data.display()))?;
    let tasks: Vec<&str> = index.episodes().iter().map(|e| e.task.as_str()).collect();
    let key = PretrainKey::new(&cfg, &data.to_string_lossy(), &eps);
    let mut tr = Trainer::new(cfg, &eps);
    tr.load_pretrained(&run, &key)?;
    let spec = &tr.cfg.spec;
    let aux = tr.net().aux.as_ref();
    let head = aux
        .and_then(|a| a.frame_target.clone())
        .context("the run has no frame_target read-out")?;
    let (d, h, w) = (
        usize::from(spec.embed_dim),
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    // family → (training, held-out) → (squared-error sum, frames, nearer another block)
    let mut acc: BTreeMap<String, [(f64, usize, usize); 2]> = BTreeMap::new();
    for (ep, id) in eps.iter().zip(&tasks).take(limit) {
        let (Some(named), [tx, ty]) = (ep.named, ep.target_xy(0)) else {
            continue;
        };
        if !(tx.is_finite() && ty.is_finite()) {
            continue;
        }
        let task = Task::from_id(id).map_err(|e| anyhow::anyhow!("{id}: {e}"))?;
        let px: Vec<f32> = ep.frames[..3 * h * w]
            .iter()
            .map(|&p| f32::from(p))
            .collect();
        let mut phrasings = vec![(0, ep.instruction.clone())];
        phrasings.extend((HELD_OUT_FROM..PHRASINGS).map(|p| (1, task.instruction(p))));
        for (set, text) in phrasings {
            let q = embed_instruction(&text, d);
            let e = tr.model().encoder.forward(
                tensor(px.clone(), [1, 3, h, w], &tr.device),
                tensor(q, [1, d], &tr.device),
            );
            let xy = host(head.forward(e));
            let dist = |bx: f32, by: f32| (xy[0] - bx).powi(2) + (xy[1] - by).powi(2);
            let own = dist(tx, ty);
            let nearer_other = (0..BLOCKS_XY / 2).filter(|&b| b != named).any(|b| {
                let (bx, by) = (ep.blocks_xy[2 * b], ep.blocks_xy[2 * b + 1]);
                bx.is_finite() && by.is_finite() && dist(bx, by) < own
            });
            let cell = &mut acc.entry(ep.family.clone()).or_default()[set];
            cell.0 += f64::from(own) / 2.0;
            cell.1 += 1;
            cell.2 += usize::from(nearer_other);
        }
    }
    println!("| family | phrasings | frames | read-out MSE | nearer another block |");
    println!("|---|---|---|---|---|");
    for (family, sets) in &acc {
        for (name, (sum, n, other)) in ["training", "held-out"].iter().zip(sets) {
            let n1 = (*n).max(1) as f64;
            println!(
                "| {family} | {name} | {n} | {:.4} | {:.1} % |",
                sum / n1,
                100.0 * *other as f64 / n1
            );
        }
    }
    Ok(())
}
