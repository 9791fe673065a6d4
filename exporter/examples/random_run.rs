//! Write a random-weight run directory (weights, spec, golden) for measurements before a trained
//! run exists: `cargo run -p dynamind-exporter --example random_run -- runs/random [demo|tiny] [seed]`.

use anyhow::Context;
use dynamind_exporter::fixture::{demo_spec, random_run, tiny_spec};

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let dir = args
        .next()
        .context("usage: random_run DIR [demo|tiny] [seed]")?;
    let spec = match args.next().as_deref() {
        None | Some("demo") => demo_spec(),
        Some("tiny") => tiny_spec(),
        Some(other) => anyhow::bail!("unknown spec {other:?}: use demo or tiny"),
    };
    let seed = args
        .next()
        .map(|s| s.parse::<u64>())
        .transpose()
        .context("seed must be a number")?
        .unwrap_or(1);
    random_run(std::path::Path::new(&dir), &spec, seed)?;
    println!("wrote {dir}");
    Ok(())
}
