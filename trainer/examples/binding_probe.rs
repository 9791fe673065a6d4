//! Can the instruction pick the named block out of one frame? Trains a fresh keypoint encoder
//! plus a 3-layer MLP on `[e_t, q]` (late fusion, as the actor receives them) to give the named
//! block's image position, from random frames among the first `FIRST` ticks of each episode (the
//! arm has hardly moved, so only the instruction tells which block), and every 50 steps prints
//! the training MSE and the MSE on the same ticks of another data set's layouts (`HELDOUT`), each
//! with its mean-position baseline. `blind` zeroes `q` (the floor without the instruction), so
//! the gap between the two is how much of the colour → block binding this fusion learns. `film`
//! also conditions the encoder on `q` (the model's FiLM, `ModelSpec::encoder_film`: every conv
//! layer's output `x` becomes `x·(1 + γ(q)) + β(q)`, per channel), so its keypoints can follow
//! the named block.
//!
//! `cargo run --release -p dynamind-trainer --example binding_probe -- DATA HELDOUT instructed|blind|film [STEPS] [FRAMES] [FIRST]`

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor};
use dynamind_firmware_config::model::EncoderHead;
use dynamind_trainer::data::{embed_instruction, load_dataset};
use dynamind_trainer::losses::{scalar, tensor};
use dynamind_trainer::model::{DynaMind, Encoder, default_spec};
use dynamind_trainer::rng::Rng;

#[derive(Module, Debug)]
struct Probe {
    enc: Encoder,
    l1: Linear,
    l2: Linear,
    l3: Linear,
}

fn main() -> anyhow::Result<()> {
    let mut args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 3,
        "usage: DATA HELDOUT instructed|blind [STEPS] [FRAMES] [FIRST]"
    );
    let held_dir = args.remove(1);
    let (use_q, film) = match args[1].as_str() {
        "instructed" => (1.0, false),
        "blind" => (0.0, false),
        "film" => (1.0, true),
        other => anyhow::bail!("`{other}`: instructed, blind or film"),
    };
    let steps: usize = args.get(2).map_or(Ok(400), |s| s.parse())?;
    let n: usize = args.get(3).map_or(Ok(128), |s| s.parse())?;
    let first: usize = args.get(4).map_or(Ok(4), |s| s.parse())?;
    let mut spec = default_spec();
    spec.encoder_film = film;
    spec.encoder_head = EncoderHead::SpatialSoftmax;
    spec.conv_channels = heapless::Vec::from_slice(&[16, 32, 32]).expect("3 ≤ 8");
    spec.conv_strides = heapless::Vec::from_slice(&[2, 2, 1]).expect("3 ≤ 8");
    let eps = load_dataset(std::path::Path::new(&args[0]), &spec)?;
    let held = load_dataset(std::path::Path::new(&held_dir), &spec)?;
    let d = usize::from(spec.embed_dim);
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let px = 3 * h * w;
    // `n` frames among the first ticks: pixels, q (zeroed if blind), named-block xy, and the
    // mean-position MSE of the batch.
    let sample = |set: &[dynamind_trainer::data::Episode], rng: &mut Rng| {
        let (mut pixels, mut q, mut xy) = (Vec::new(), Vec::new(), Vec::new());
        while xy.len() < 2 * n {
            let ep = &set[rng.below(set.len())];
            let i = rng.below(first.min(ep.steps));
            let t = ep.target_xy(i);
            if !t[0].is_finite() {
                continue;
            }
            pixels.extend(
                ep.frames[i * px..(i + 1) * px]
                    .iter()
                    .map(|&p| f32::from(p)),
            );
            q.extend(
                embed_instruction(&ep.instruction, d)
                    .iter()
                    .map(|v| v * use_q),
            );
            xy.extend_from_slice(&t);
        }
        let mean = [0, 1].map(|k| xy.iter().skip(k).step_by(2).sum::<f32>() / n as f32);
        let base = xy
            .chunks_exact(2)
            .map(|p| (p[0] - mean[0]).powi(2) + (p[1] - mean[1]).powi(2))
            .sum::<f32>()
            / (2 * n) as f32;
        (pixels, q, xy, base)
    };
    let dev = Device::flex().autodiff();
    let mut net = Probe {
        enc: DynaMind::new(&spec, &dev, 0).encoder,
        l1: LinearConfig::new(2 * d, 256).init(&dev),
        l2: LinearConfig::new(256, 256).init(&dev),
        l3: LinearConfig::new(256, 2).init(&dev),
    };
    let mut opt = AdamWConfig::new().init();
    let mut rng = Rng::new(1);
    let (mut acc, mut base) = (0.0, 0.0);
    let forward = |net: &Probe, pixels: Vec<f32>, q: Vec<f32>, xy: Vec<f32>| {
        let q = tensor(q, [n, d], &dev);
        let pixels = tensor(pixels, [n, 3, h, w], &dev);
        let e = net.enc.forward(pixels, q.clone());
        let x = Tensor::cat(vec![e, q], 1);
        let out = net
            .l3
            .forward(relu(net.l2.forward(relu(net.l1.forward(x)))));
        let diff = out - tensor(xy, [n, 2], &dev);
        (diff.clone() * diff).mean().reshape([1])
    };
    for step in 0..steps {
        let (pixels, q, xy, b) = sample(&eps, &mut rng);
        base += b;
        let loss = forward(&net, pixels, q, xy);
        acc += scalar(&loss);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = opt.step(1e-3, net, grads);
        if (step + 1) % 50 == 0 {
            let mut held_rng = Rng::new(7);
            let (mut hl, mut hb) = (0.0, 0.0);
            for _ in 0..4 {
                let (pixels, q, xy, b) = sample(&held, &mut held_rng);
                hl += scalar(&forward(&net, pixels, q, xy));
                hb += b;
            }
            println!(
                "{} step {}: named-block MSE train {:.4} (baseline {:.4}), held-out layouts {:.4} (baseline {:.4})",
                args[1],
                step + 1,
                acc / 50.0,
                base / 50.0,
                hl / 4.0,
                hb / 4.0
            );
            (acc, base) = (0.0, 0.0);
        }
    }
    Ok(())
}
