//! Teacher-forced losses of a trained run on any data set: the training loss of
//! `train::batch_losses` (recorded frames and action history, the reasoner's predicted goals as
//! at the end of training), on segments that start at episode starts, without a weight update.
//! It tells a generalisation gap (training data vs fresh layouts) apart from closed-loop
//! compounding, and with `[FIRST]` = 4 it looks only at the first window of every episode, where
//! the arm has not moved yet and only the image and the instruction say where to go.
//!
//! Reads the run's `checkpoint/` (it holds the auxiliary heads, which `model.safetensors` does
//! not). `target read-out` is the unweighted MSE of the target head alone (the frame read-outs
//! are left out), `frame target read-out` that of the frame target head (`frame_target_aux`; 0
//! without it); `baseline` is the MSE of always answering the mean position.
//!
//! `cargo run --release -p dynamind-trainer --example teacher_forced -- RUN DATA [FIRST] [BATCHES]`

use dynamind_trainer::data::{embed_instruction, load_dataset, sample_batch};
use dynamind_trainer::files::{CONFIG_FILE, read_config};
use dynamind_trainer::rng::Rng;
use dynamind_trainer::train::{CHECKPOINT_DIR, Trainer, batch_losses};
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 2, "usage: RUN DATA [FIRST] [BATCHES]");
    let run = PathBuf::from(&args[0]);
    let file = run.join(CONFIG_FILE);
    let cfg = read_config(&file)?;
    let seg: usize = args.get(2).map_or(Ok(cfg.segment_frames), |s| s.parse())?;
    let batches: usize = args.get(3).map_or(Ok(40), |s| s.parse())?;
    let mut check = cfg.clone();
    check.segment_frames = seg;
    check
        .validate()
        .map_err(|e| anyhow::anyhow!("FIRST = {seg}: {e}"))?;
    let eps = load_dataset(std::path::Path::new(&args[1]), &cfg.spec)?;
    let tr = Trainer::resume(cfg.clone(), &eps, &run.join(CHECKPOINT_DIR))?;
    let d = usize::from(cfg.spec.embed_dim);
    let qs: Vec<Vec<f32>> = eps
        .iter()
        .map(|e| embed_instruction(&e.instruction, d))
        .collect();
    // Only the target read-out, unweighted, goes into `aux`; then, in a second pass, only the
    // frame target read-out.
    let mut probe = cfg.clone();
    let lw = &mut probe.loss_weights;
    lw.target_aux = f32::from(u8::from(lw.target_aux > 0.0));
    (lw.blocks_aux, lw.joints_aux, lw.frame_target_aux) = (0.0, 0.0, 0.0);
    let mut frame_probe = probe.clone();
    let lw = &mut frame_probe.loss_weights;
    lw.target_aux = 0.0;
    lw.frame_target_aux = f32::from(u8::from(cfg.loss_weights.frame_target_aux > 0.0));
    let mut rng = Rng::new(99);
    let (mut mse, mut aux, mut frame_aux, mut xy) = (0.0f64, 0.0f64, 0.0f64, Vec::new());
    for _ in 0..batches {
        let b = sample_batch(&eps, &qs, &cfg.spec, cfg.batch, seg, 1.0, &mut rng);
        let mut again = rng.clone();
        let l = batch_losses(tr.net(), &b, &probe, cfg.steps, &mut rng, &tr.device);
        mse += f64::from(l.action_mse);
        aux += f64::from(l.aux);
        let l = batch_losses(
            tr.net(),
            &b,
            &frame_probe,
            cfg.steps,
            &mut again,
            &tr.device,
        );
        frame_aux += f64::from(l.aux);
        xy.extend(
            b.target_xy
                .chunks_exact(2)
                .zip(&b.valid)
                .filter(|(p, v)| **v && p[0].is_finite())
                .map(|(p, _)| [f64::from(p[0]), f64::from(p[1])]),
        );
    }
    let n = xy.len().max(1) as f64;
    let mean = [0, 1].map(|k| xy.iter().map(|p| p[k]).sum::<f64>() / n);
    let baseline = xy
        .iter()
        .map(|p| ((p[0] - mean[0]).powi(2) + (p[1] - mean[1]).powi(2)) / 2.0)
        .sum::<f64>()
        / n;
    let k = batches as f64;
    println!(
        "{} on {}, first {seg} ticks of each episode: action MSE {:.4} rad², target read-out \
         MSE {:.4}, frame target read-out MSE {:.4} (baseline {:.4})",
        run.display(),
        args[1],
        mse / k,
        aux / k,
        frame_aux / k,
        baseline
    );
    Ok(())
}
