//! Closed-loop success on the worlds a data set was recorded in (the training layouts), next to
//! what `dynamind-train eval` measures on fresh layouts: a policy that memorised its training
//! episodes succeeds here and fails there; one that learned nothing fails on both.
//!
//! `cargo run --release -p dynamind-trainer --example train_worlds -- RUN DATA FAMILY [EPISODES]`

use burn::tensor::Device;
use dynamind_sim::dataset::Dataset;
use dynamind_sim::env::Env;
use dynamind_sim::rng::{Rng as SimRng, derive_seed};
use dynamind_sim::tasks::{Task, TaskFamily};
use dynamind_trainer::data::embed_instruction;
use dynamind_trainer::eval::{camera_for, run_episodes};
use dynamind_trainer::files::load_run;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: RUN DATA FAMILY [EPISODES]");
    let run = PathBuf::from(&args[0]);
    let data = Dataset::open(std::path::Path::new(&args[1]))?;
    let fam: TaskFamily = args[2].parse()?;
    let n: usize = args.get(3).map_or(Ok(100), |s| s.parse())?;
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let cfg = dynamind_sim::default_config();
    let camera = camera_for(&spec);
    let (mut envs, mut qs, mut checked) = (Vec::new(), Vec::new(), Vec::new());
    for e in data
        .episodes()
        .iter()
        .filter(|e| e.family == fam.name())
        .take(n)
    {
        // The recorder's derivation (sim::dataset::episode_plan, record_episode).
        let task = Task::sample(fam, &mut SimRng::new(derive_seed(e.seed, 1)));
        anyhow::ensure!(
            task.id() == e.task,
            "{}: task {} ≠ {}",
            e.file,
            task.id(),
            e.task
        );
        qs.push(embed_instruction(
            &e.instruction,
            usize::from(spec.embed_dim),
        ));
        envs.push(Env::new(&cfg, &task, derive_seed(e.seed, 2), camera));
        checked.push(e.file.clone());
    }
    // The replayed world must show the camera exactly what the recording saw at tick 0.
    let mut img = vec![0u8; camera.frame_len()];
    for (env, file) in envs.iter().zip(&checked).take(5) {
        env.observe(&mut img);
        let idx = data.episodes().iter().position(|e| &e.file == file);
        let rec = data.load(idx.unwrap_or(0))?;
        anyhow::ensure!(
            rec.frames[..img.len()] == img[..],
            "{file}: the replayed first frame differs from the recorded one"
        );
    }
    run_episodes(
        &model,
        &spec,
        &mut envs,
        &qs,
        &dev,
        0,
        |_, _| {},
        |_, _, _| false,
    )
    .map_err(anyhow::Error::msg)?;
    let ok = envs.iter().filter(|e| e.success()).count();
    println!(
        "{}: {ok}/{} successes on the training worlds of {}",
        fam.name(),
        envs.len(),
        args[1]
    );
    Ok(())
}
