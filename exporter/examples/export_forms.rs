//! Export an int8 bundle with some layer kinds in another form than the default
//! ([`Forms::INT8`]), gates off, to measure what each contributes end to end (with the
//! `end_to_end` example): `cargo run -p dynamind-exporter --example export_forms -- RUN OUT DATA
//! [layer=form ...]`, layer one of conv, encoder_fc, keypoint_fc, scorer, attention, feed_forward,
//! projections, actor_proj, action_io, film, conv_weights, keypoint_conv; form one of float,
//! dynamic, weight_only (conv: float, qlinear, integer; conv_weights and keypoint_conv: u8,
//! residual, residual_weight_only, float). DATA is the calibration data set.

use anyhow::{Context, bail};
use dynamind_exporter::quant::{ConvForm, ConvWeights, Forms, LinearForm};
use dynamind_exporter::{CalibrationSource, ExportOptions, export};
use dynamind_firmware_config::model::Precision;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 3 {
        bail!("usage: export_forms RUN OUT DATA [layer=form ...]");
    }
    let mut f = Forms::INT8;
    for o in &args[3..] {
        let (layer, form) = o.split_once('=').context("override: layer=form")?;
        if layer == "conv" {
            f.conv = match form {
                "float" => ConvForm::Float,
                "qlinear" => ConvForm::QLinear,
                "integer" => ConvForm::Integer,
                _ => bail!("{o}: conv form is float, qlinear or integer"),
            };
            continue;
        }
        if layer == "conv_weights" || layer == "keypoint_conv" {
            let w = match form {
                "u8" => ConvWeights::U8,
                "residual" => ConvWeights::U8Residual,
                "residual_weight_only" => ConvWeights::U8ResidualWeightOnly,
                "float" => ConvWeights::Float,
                _ => bail!("{o}: conv weights are u8, residual, residual_weight_only or float"),
            };
            match layer {
                "conv_weights" => f.conv_weights = w,
                _ => f.keypoint_conv = w,
            }
            continue;
        }
        let form = match form {
            "float" => LinearForm::Float,
            "dynamic" => LinearForm::DynamicInt8,
            "weight_only" => LinearForm::WeightOnly,
            _ => bail!("{o}: form is float, dynamic or weight_only"),
        };
        let slot = match layer {
            "encoder_fc" => &mut f.encoder_fc,
            "keypoint_fc" => &mut f.keypoint_fc,
            "scorer" => &mut f.scorer,
            "attention" => &mut f.attention,
            "feed_forward" => &mut f.feed_forward,
            "projections" => &mut f.projections,
            "actor_proj" => &mut f.actor_proj,
            "action_io" => &mut f.action_io,
            "film" => &mut f.film,
            _ => bail!("{o}: unknown layer kind"),
        };
        *slot = form;
    }
    let opts = ExportOptions {
        precision: Precision::Int8,
        calibration: Some(CalibrationSource::Dataset(PathBuf::from(&args[2]))),
        int8_max_abs_error: 1e9,
        int8_min_gripper_agreement: 0.0,
        latency_runs: 0,
        progress: false,
        forms: Some(f),
    };
    let r = export(&PathBuf::from(&args[0]), &PathBuf::from(&args[1]), &opts)?;
    for g in &r.graphs {
        let outputs: Vec<String> = g
            .parity
            .outputs
            .iter()
            .map(|o| format!("{} {:.3e}", o.name, o.max_abs))
            .collect();
        println!(
            "{:?}: max abs error vs golden {} ({} KB)",
            g.role,
            outputs.join(", "),
            g.bytes / 1024
        );
    }
    Ok(())
}
