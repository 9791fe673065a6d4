//! Open-loop check on recorded demonstrations: at every tick the policy sees the recorded frame and
//! the *demonstration's* action history (teacher forcing), and its joint step `c_t − c_{t−1}` is
//! compared with the expert's. If the direction is right here but closed-loop fails, errors
//! compound; if it is wrong here too, the image → direction map is not learned.
//!
//! With `no-history` the action ring holds zeros (training's action dropout): the step then has
//! to come from the frames alone, not from extrapolating the demonstration's straight lines.
//!
//! `cargo run --release -p dynamind-trainer --example open_loop -- RUN DATA FAMILY [EPISODES] [no-history]`

use burn::tensor::Device;
use dynamind_trainer::data::{embed_instruction, load_dataset};
use dynamind_trainer::files::load_run;
use dynamind_trainer::infer::Stepper;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 3, "usage: RUN DATA FAMILY [EPISODES]");
    let run = PathBuf::from(&args[0]);
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let n: usize = args.get(3).map_or(Ok(50), |s| s.parse())?;
    let no_history = args.get(4).is_some_and(|s| s == "no-history");
    let eps: Vec<_> = load_dataset(std::path::Path::new(&args[1]), &spec)?
        .into_iter()
        .filter(|e| e.family == args[2])
        .take(n)
        .collect();
    let a = spec.action_dim();
    let j = a - 1;
    let px = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
    // Ticks where the expert moves (step norm above 0.02 rad), per tenth of the episode.
    let (mut cos_sum, mut cos_n) = ([0.0f64; 10], [0usize; 10]);
    let (mut err2, mut moving, mut copy2) = (0.0f64, 0usize, 0.0f64);
    let zeros = vec![0.0; a];
    for ep in &eps {
        let q = embed_instruction(&ep.instruction, usize::from(spec.embed_dim));
        let mut st = Stepper::new(
            &model,
            &spec,
            std::slice::from_ref(&q),
            &[ep.start_joints().to_vec()],
            &dev,
            0,
        );
        let mut prev = ep.start_joints().to_vec();
        for t in 0..ep.steps {
            let rec = st
                .step(
                    &ep.frames[t * px..(t + 1) * px],
                    &ep.joints[t * j..(t + 1) * j],
                )
                .remove(0);
            let want = &ep.actions[t * a..(t + 1) * a];
            let d_exp: Vec<f32> = (0..j).map(|k| want[k] - prev[k]).collect();
            let d_pol: Vec<f32> = (0..j).map(|k| rec.command[k] - prev[k]).collect();
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            if norm(&d_exp) > 0.02 {
                let dot: f32 = d_exp.iter().zip(&d_pol).map(|(x, y)| x * y).sum();
                let c = dot / (norm(&d_exp) * norm(&d_pol)).max(1e-9);
                let b = (10 * t / ep.steps).min(9);
                cos_sum[b] += f64::from(c);
                cos_n[b] += 1;
                moving += 1;
                err2 += f64::from(
                    norm(
                        &d_exp
                            .iter()
                            .zip(&d_pol)
                            .map(|(x, y)| x - y)
                            .collect::<Vec<_>>(),
                    )
                    .powi(2),
                );
                copy2 += f64::from(norm(&d_exp).powi(2));
            }
            st.force_command(0, if no_history { &zeros } else { want }, &want[..j]);
            prev.copy_from_slice(&want[..j]);
        }
    }
    println!(
        "{} episodes of {}: {moving} moving ticks; step error RMS {:.4} rad vs {:.4} for copying the last command",
        eps.len(),
        args[2],
        (err2 / moving.max(1) as f64).sqrt(),
        (copy2 / moving.max(1) as f64).sqrt()
    );
    let per: Vec<String> = (0..10)
        .map(|b| format!("{:+.2}", cos_sum[b] / cos_n[b].max(1) as f64))
        .collect();
    println!(
        "cosine(policy step, expert step) by tenth of the episode: {}",
        per.join(" ")
    );
    Ok(())
}
