//! Record expert demonstrations with the sim's library API (`dynamind_sim::dataset::record`):
//! `cargo run -p dynamind-trainer --example record_demo -- DIR EPISODES SEED [FAMILY,…]`.
//! A stand-in for `dynamind-sim record` with the same arguments, used by
//! `scripts/make-demo-model.sh` when that binary is not available.

use anyhow::Context;
use dynamind_sim::camera::Camera;
use dynamind_sim::dataset::{Split, record};
use dynamind_sim::tasks::TaskFamily;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 3,
        "usage: record_demo DIR EPISODES SEED [FAMILY,...]"
    );
    let dir = std::path::PathBuf::from(&args[0]);
    let n: usize = args[1].parse().context("EPISODES must be an integer")?;
    let seed: u64 = args[2].parse().context("SEED must be an integer")?;
    let families: Vec<TaskFamily> = match args.get(3) {
        Some(list) => list
            .split(',')
            .map(|f| f.parse().map_err(|e| anyhow::anyhow!("family {f:?}: {e}")))
            .collect::<anyhow::Result<_>>()?,
        None => TaskFamily::ALL.to_vec(),
    };
    let cfg = dynamind_sim::default_config();
    let index = record(
        &dir,
        &cfg,
        &families,
        n,
        seed,
        Camera::new(64, 64),
        Split::Train,
    )?;
    let ok = index.episodes.iter().filter(|e| e.success).count();
    let frames: usize = index.episodes.iter().map(|e| e.steps).sum();
    eprintln!(
        "{} episodes ({ok} successful), {frames} frames → {}",
        index.episodes.len(),
        dir.display()
    );
    Ok(())
}
