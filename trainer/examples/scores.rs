//! The FrameScorer on demonstrations (the paper's Fig. 5): the score `w_t` of every frame of the
//! first `N` demonstrations per family of a data set, with the key events — the ticks where the
//! demonstrator's gripper command closes (grasp) or opens (release). Prints each episode's scores
//! and, per family, the mean score within ±2 ticks of an event against the mean elsewhere, and
//! writes `OUT.png`: one row per episode, the score from 0 (bottom) to 1 (top) over the episode's
//! ticks, with red columns at the events.
//!
//! The score depends on the frame (and, with FiLM, the instruction) only, so the demonstration
//! frames are scored in one batch per episode, exactly as the step-by-step inference scores them.
//!
//! `cargo run --release -p dynamind-trainer --example scores -- RUN DATA [N] [OUT]`

use burn::tensor::Device;
use dynamind_trainer::data::{embed_instruction, load_dataset};
use dynamind_trainer::files::load_run;
use dynamind_trainer::losses::{host, tensor};
use std::path::{Path, PathBuf};

const ROW_H: usize = 60;
const W: usize = 600;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(args.len() >= 2, "usage: RUN DATA [N] [OUT]");
    let run = PathBuf::from(&args[0]);
    let n: usize = args.get(2).map_or(Ok(3), |s| s.parse())?;
    let out = PathBuf::from(args.get(3).map_or("scores", String::as_str));
    let dev = Device::flex();
    let (spec, model) = load_run(&run, &dev)?;
    let eps = load_dataset(Path::new(&args[1]), &spec)?;
    let (d, a) = (usize::from(spec.embed_dim), spec.action_dim());
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let mut families: Vec<&str> = eps.iter().map(|e| e.family.as_str()).collect();
    families.dedup();
    families.sort_unstable();
    families.dedup();
    let mut rows: Vec<(Vec<f32>, Vec<usize>)> = Vec::new();
    for fam in families {
        let (mut near, mut far) = ((0.0f64, 0usize), (0.0f64, 0usize));
        for ep in eps.iter().filter(|e| e.family == fam).take(n) {
            let t = ep.steps;
            let pixels = tensor(
                ep.frames.iter().map(|&p| f32::from(p)).collect(),
                [t, 3, h, w],
                &dev,
            );
            let q = embed_instruction(&ep.instruction, d);
            let qs = tensor(q.repeat(t), [t, d], &dev);
            let e = model.encoder.forward(pixels, qs);
            let score = host(model.scorer.forward(e));
            let grip: Vec<f32> = (0..t).map(|i| ep.actions[i * a + a - 1]).collect();
            let events: Vec<usize> = (1..t).filter(|&i| grip[i] != grip[i - 1]).collect();
            for (i, &s) in score.iter().enumerate() {
                let acc = if events.iter().any(|&k| i.abs_diff(k) <= 2) {
                    &mut near
                } else {
                    &mut far
                };
                acc.0 += f64::from(s);
                acc.1 += 1;
            }
            println!(
                "{fam} \"{}\" ({t} ticks, events at {events:?}): {}",
                ep.instruction,
                score
                    .iter()
                    .map(|s| format!("{s:.2e}"))
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            rows.push((score, events));
        }
        let mean = |(s, k): (f64, usize)| if k == 0 { f64::NAN } else { s / k as f64 };
        println!(
            "{fam}: mean score within ±2 ticks of a grasp/release {:.3} ({} ticks), elsewhere {:.3} ({} ticks)",
            mean(near),
            near.1,
            mean(far),
            far.1
        );
    }
    write_png(&rows, &out.with_extension("png"))?;
    println!("wrote {}", out.with_extension("png").display());
    Ok(())
}

fn write_png(rows: &[(Vec<f32>, Vec<usize>)], path: &Path) -> anyhow::Result<()> {
    let hgt = ROW_H * rows.len().max(1);
    let mut img = vec![255u8; W * hgt * 3];
    let mut put = |x: usize, y: usize, c: [u8; 3]| {
        let p = (y * W + x) * 3;
        img[p..p + 3].copy_from_slice(&c);
    };
    for (r, (score, events)) in rows.iter().enumerate() {
        let (top, t) = (r * ROW_H, score.len().max(2));
        let x_of = |i: usize| 4 + i * (W - 8) / (t - 1);
        let y_of = |s: f32| top + 4 + ((1.0 - s.clamp(0.0, 1.0)) * (ROW_H - 9) as f32) as usize;
        for x in 0..W {
            put(x, top + ROW_H - 1, [200; 3]);
        }
        for &k in events {
            for y in top + 2..top + ROW_H - 2 {
                put(x_of(k), y, [220, 40, 40]);
            }
        }
        for i in 1..score.len() {
            let (x0, x1) = (x_of(i - 1), x_of(i));
            let (y0, y1) = (y_of(score[i - 1]), y_of(score[i]));
            for x in x0..=x1 {
                let y =
                    y0 as f32 + (y1 as f32 - y0 as f32) * (x - x0) as f32 / (x1 - x0).max(1) as f32;
                put(x, y as usize, [20, 20, 20]);
            }
        }
    }
    dynamind_trainer::plot::write_rgb(path, W, hgt, &img)?;
    Ok(())
}
