//! How precisely does a pre-trained frame embedding say where the gripper is, relative to the
//! named block? Loads a run's encoder pre-training (`pretrained.bpk`, checked against its key like
//! `fit --pretrained-from`), embeds every `EVERY`-th frame of the pick-and-place episodes with
//! their instruction, and fits ridge-regularised linear read-outs (least squares, on the even
//! episodes; measured on the odd ones) of: the named block's position, the gripper centre's
//! position (forward kinematics of the measured joints), the vector from the gripper to the
//! block, and its length. Prints the held-out RMS error in centimetres on the table, over all
//! probed frames and over those where the gripper is within 8 cm of the block (where the grasp
//! is decided). The grasp radius is 4 cm.
//!
//! `cargo run --release -p dynamind-trainer --example ee_probe -- RUN DATA [EPISODES] [EVERY]`

use anyhow::{Context, bail};
use dynamind_trainer::data::{embed_instruction, gripper_xy, load_dataset};
use dynamind_trainer::files::{CONFIG_FILE, read_config};
use dynamind_trainer::losses::{host, tensor};
use dynamind_trainer::train::{PretrainKey, Trainer};
use std::path::PathBuf;

/// Metres of table per unit of image coordinate (the image spans −1..1 over the 1 m table).
const M_PER_UNIT: f64 = 0.5;
/// Targets per frame: block x, y; gripper x, y; block − gripper x, y; distance.
const TARGETS: usize = 7;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        bail!("usage: ee_probe RUN DATA [EPISODES] [EVERY]");
    }
    let (run, data) = (PathBuf::from(&args[0]), PathBuf::from(&args[1]));
    let limit: usize = args
        .get(2)
        .map_or(Ok(800), |n| n.parse())
        .context("EPISODES")?;
    let every: usize = args.get(3).map_or(Ok(3), |n| n.parse()).context("EVERY")?;
    let cfg = read_config(&run.join(CONFIG_FILE))?;
    let eps = load_dataset(&data, &cfg.spec)?;
    let key = PretrainKey::new(&cfg, &data.to_string_lossy(), &eps);
    let mut tr = Trainer::new(cfg, &eps);
    tr.load_pretrained(&run, &key)?;
    let spec = tr.cfg.spec.clone();
    let (d, h, w, j) = (
        usize::from(spec.embed_dim),
        usize::from(spec.image_height),
        usize::from(spec.image_width),
        usize::from(spec.joints),
    );
    // Rows: (odd episode, embedding, targets).
    let mut rows: Vec<(bool, Vec<f32>, [f64; TARGETS])> = Vec::new();
    // The check on the coordinates: gripper–block distance at each demonstration's first close.
    let mut at_close = Vec::new();
    let picks = eps.iter().filter(|e| e.family.starts_with("pick_place"));
    for (k, ep) in picks.take(limit).enumerate() {
        let q = embed_instruction(&ep.instruction, d);
        let a = ep.actions.len() / ep.steps;
        let grip = gripper_xy(&ep.joints, j);
        if let Some(i) =
            (0..ep.steps).find(|&i| dynamind_sim::gripper_closes(ep.actions[i * a + a - 1]))
        {
            let [bx, by] = ep.target_xy(i);
            let (ex, ey) = (grip[2 * i], grip[2 * i + 1]);
            let dist = f64::from(((bx - ex).powi(2) + (by - ey).powi(2)).sqrt()) * M_PER_UNIT;
            if dist.is_finite() {
                at_close.push(dist);
            }
        }
        let ticks: Vec<usize> = (0..ep.steps).step_by(every.max(1)).collect();
        let mut px = Vec::with_capacity(ticks.len() * 3 * h * w);
        let mut keep = Vec::new();
        for &i in &ticks {
            let [bx, by] = ep.target_xy(i);
            if !(bx.is_finite() && by.is_finite()) {
                continue;
            }
            let (ex, ey) = (grip[2 * i], grip[2 * i + 1]);
            let (rx, ry) = (bx - ex, by - ey);
            let t = [bx, by, ex, ey, rx, ry, (rx * rx + ry * ry).sqrt()].map(f64::from);
            keep.push(t);
            px.extend(
                ep.frames[i * 3 * h * w..(i + 1) * 3 * h * w]
                    .iter()
                    .map(|&p| f32::from(p)),
            );
        }
        if keep.is_empty() {
            continue;
        }
        let n = keep.len();
        let e = host(tr.model().encoder.forward(
            tensor(px, [n, 3, h, w], &tr.device),
            tensor(q.repeat(n), [n, d], &tr.device),
        ));
        for (r, t) in keep.into_iter().enumerate() {
            rows.push((k % 2 == 1, e[r * d..(r + 1) * d].to_vec(), t));
        }
    }
    at_close.sort_by(f64::total_cmp);
    println!(
        "gripper–block distance at the demonstrations' first close: median {:.2} cm ({} episodes)",
        100.0
            * at_close
                .get(at_close.len() / 2)
                .copied()
                .unwrap_or(f64::NAN),
        at_close.len()
    );
    let fit_rows: Vec<_> = rows.iter().filter(|r| !r.0).collect();
    let test_rows: Vec<_> = rows.iter().filter(|r| r.0).collect();
    println!(
        "{} probed frames ({} fit, {} measured), one tick in {every} of pick-and-place episodes",
        rows.len(),
        fit_rows.len(),
        test_rows.len()
    );
    // Ridge least squares with a bias column: (XᵀX + λI) β = Xᵀy, all targets at once.
    let p = d + 1;
    let feat = |e: &[f32]| -> Vec<f64> {
        let mut x: Vec<f64> = e.iter().map(|&v| f64::from(v)).collect();
        x.push(1.0);
        x
    };
    let mut a = vec![0.0f64; p * p];
    let mut b = vec![0.0f64; p * TARGETS];
    for (_, e, t) in &fit_rows {
        let x = feat(e);
        for r in 0..p {
            for c in 0..p {
                a[r * p + c] += x[r] * x[c];
            }
            for (k, tk) in t.iter().enumerate() {
                b[r * TARGETS + k] += x[r] * tk;
            }
        }
    }
    let lambda = 1e-3 * fit_rows.len() as f64;
    for r in 0..d {
        a[r * p + r] += lambda;
    }
    let beta = solve(a, b, p, TARGETS).context("singular normal equations")?;
    let names = [
        "named block position",
        "gripper position",
        "gripper → block vector",
        "gripper–block distance",
    ];
    let cols: [&[usize]; 4] = [&[0, 1], &[2, 3], &[4, 5], &[6]];
    // [all, near] × target group: (sum of squares, frames)
    let mut acc = [[(0.0f64, 0usize); 4]; 2];
    for (_, e, t) in &test_rows {
        let x = feat(e);
        let pred: Vec<f64> = (0..TARGETS)
            .map(|k| (0..p).map(|r| x[r] * beta[r * TARGETS + k]).sum())
            .collect();
        let near = t[6] * M_PER_UNIT < 0.08;
        for (g, c) in cols.iter().enumerate() {
            let se: f64 = c.iter().map(|&k| (pred[k] - t[k]).powi(2)).sum();
            for (set, on) in [(0, true), (1, near)] {
                if on {
                    acc[set][g].0 += se;
                    acc[set][g].1 += 1;
                }
            }
        }
    }
    println!("| read-out | RMS error, all frames (cm) | within 8 cm of the block (cm) |");
    println!("|---|---|---|");
    for (g, name) in names.iter().enumerate() {
        let rms = |(s, n): (f64, usize)| 100.0 * M_PER_UNIT * (s / n.max(1) as f64).sqrt();
        println!(
            "| {name} | {:.2} | {:.2} ({} frames) |",
            rms(acc[0][g]),
            rms(acc[1][g]),
            acc[1][g].1
        );
    }
    Ok(())
}

/// Solves `A X = B` (`A` `p × p` symmetric positive definite, `B` `p × m`) by Gaussian
/// elimination with partial pivoting; `None` if `A` is singular.
fn solve(mut a: Vec<f64>, mut b: Vec<f64>, p: usize, m: usize) -> Option<Vec<f64>> {
    for col in 0..p {
        let piv =
            (col..p).max_by(|&x, &y| a[x * p + col].abs().total_cmp(&a[y * p + col].abs()))?;
        if a[piv * p + col].abs() < 1e-12 {
            return None;
        }
        for c in 0..p {
            a.swap(col * p + c, piv * p + c);
        }
        for c in 0..m {
            b.swap(col * m + c, piv * m + c);
        }
        for r in col + 1..p {
            let f = a[r * p + col] / a[col * p + col];
            for c in col..p {
                a[r * p + c] -= f * a[col * p + c];
            }
            for c in 0..m {
                b[r * m + c] -= f * b[col * m + c];
            }
        }
    }
    let mut x = vec![0.0; p * m];
    for r in (0..p).rev() {
        for c in 0..m {
            let s: f64 = (r + 1..p).map(|k| a[r * p + k] * x[k * m + c]).sum();
            x[r * m + c] = (b[r * m + c] - s) / a[r * p + r];
        }
    }
    Some(x)
}
