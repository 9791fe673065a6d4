//! Can the image encoder learn where the blocks are, on its own? Trains a fresh encoder of the
//! default spec (or the keypoint head) plus the zero-initialised linear blocks read-out
//! (`AuxHeads::blocks`) on the blocks-position MSE alone, and prints the mean loss every 50 steps.
//! `frames` draws every batch's frames from random episodes and ticks; `segments` takes them as
//! training does (`data::sample_batch`: `BATCH` segments of consecutive frames), so the two show
//! what the batch layout alone does to learning the image → position map.
//!
//! `cargo run --release -p dynamind-trainer --example encoder_probe -- DATA flatten|keypoints frames|segments [STEPS] [BATCH SEGMENT]`

use burn::optim::{AdamWConfig, GradientsParams};
use burn::tensor::{Device, Tensor};
use dynamind_firmware_config::model::EncoderHead;
use dynamind_trainer::data::{FrameTruth, load_dataset, sample_batch, sample_frames};
use dynamind_trainer::losses::{scalar, tensor};
use dynamind_trainer::model::{AuxHeads, DynaMind, TrainNet, default_spec};
use dynamind_trainer::rng::Rng;
use dynamind_trainer::train::{LossWeights, frame_aux_loss};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    anyhow::ensure!(
        args.len() >= 3,
        "usage: DATA flatten|keypoints frames|segments [STEPS] [BATCH SEGMENT]"
    );
    let mut spec = default_spec();
    match args[1].as_str() {
        "flatten" => {}
        "keypoints" => {
            spec.encoder_head = EncoderHead::SpatialSoftmax;
            spec.conv_channels = heapless::Vec::from_slice(&[16, 32, 32]).expect("3 ≤ 8");
            spec.conv_strides = heapless::Vec::from_slice(&[2, 2, 1]).expect("3 ≤ 8");
        }
        other => anyhow::bail!("encoder `{other}`: flatten or keypoints"),
    }
    let segments = match args[2].as_str() {
        "frames" => false,
        "segments" => true,
        other => anyhow::bail!("batch layout `{other}`: frames or segments"),
    };
    let steps: usize = args.get(3).map_or(Ok(300), |s| s.parse())?;
    let b: usize = args.get(4).map_or(Ok(8), |s| s.parse())?;
    let t: usize = args.get(5).map_or(Ok(32), |s| s.parse())?;
    let eps = load_dataset(std::path::Path::new(&args[0]), &spec)?;
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let n = b * t;
    let dev = Device::flex().autodiff();
    // The blocks read-out alone, as training computes it.
    let blocks_only = LossWeights {
        consistency: 0.0,
        saliency: 0.0,
        dynamics: 0.0,
        action: 0.0,
        target_aux: 0.0,
        blocks_aux: 1.0,
        joints_aux: 0.0,
        frame_target_aux: 0.0,
        frame_dest_aux: 0.0,
        frame_gripper_aux: 0.0,
        frame_near_aux: 0.0,
        score_guard: 0.0,
    };
    let mut net = TrainNet {
        model: DynaMind::new(&spec, &dev, 0),
        aux: Some(AuxHeads::new(&spec, &blocks_only, &dev)),
    };
    let mut opt = AdamWConfig::new().init();
    let mut rng = Rng::new(1);
    let d = usize::from(spec.embed_dim);
    let qs = vec![vec![0.0; d]; eps.len()];
    let every_frame = vec![true; n];
    let mut acc = 0.0;
    for step in 0..steps {
        let (pixels, xy) = if segments {
            let batch = sample_batch(&eps, &qs, &spec, b, t, 0.5, &mut rng);
            (batch.pixels, batch.blocks_xy)
        } else {
            let f = sample_frames(&eps, &qs, &spec, n, &mut rng);
            (f.pixels, f.blocks_xy)
        };
        let e = net.model.encoder.forward(
            tensor(pixels, [n, 3, h, w], &dev),
            Tensor::zeros([n, d], &dev),
        );
        let heads = net.aux.as_ref().expect("built with heads");
        let truth = FrameTruth {
            blocks_xy: &xy,
            joints: &[],
            target_xy: &[],
            dest_xy: &[],
        };
        let loss = frame_aux_loss(heads, e, truth, &every_frame, &blocks_only, &dev);
        acc += scalar(&loss);
        let grads = GradientsParams::from_grads(loss.backward(), &net);
        net = opt.step(1e-3, net, grads);
        if (step + 1) % 50 == 0 {
            println!(
                "{} {} step {}: blocks MSE {:.4}",
                args[1],
                args[2],
                step + 1,
                acc / 50.0
            );
            acc = 0.0;
        }
    }
    Ok(())
}
