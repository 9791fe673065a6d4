//! Measure tract latency and error vs golden of each int8 form per layer kind, on one run
//! directory: `cargo run -p dynamind-exporter --example forms -- runs/NAME [runs]`. The numbers
//! in the crate docs come from this.

use anyhow::Context;
use dynamind_exporter::quant::{ConvForm, ConvWeights, Forms, LinearForm};
use dynamind_exporter::{CalibrationSource, ExportOptions, export};
use dynamind_firmware_config::model::Precision;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let run = std::path::PathBuf::from(args.next().context("usage: forms RUN_DIR [runs]")?);
    let runs: usize = args.next().map(|s| s.parse()).transpose()?.unwrap_or(300);
    let f = Forms::FP32;
    let d = LinearForm::DynamicInt8;
    let variants: Vec<(&str, Forms)> = vec![
        ("fp32", f),
        ("int8 default", Forms::INT8),
        ("all int8", Forms::ALL_INT8),
        (
            "conv ConvInteger + fc static MMI",
            Forms {
                conv: ConvForm::Integer,
                conv_weights: ConvWeights::U8,
                keypoint_conv: ConvWeights::U8,
                encoder_fc: d,
                ..f
            },
        ),
        (
            "conv QLinearConv + fc static MMI",
            Forms {
                conv: ConvForm::QLinear,
                encoder_fc: d,
                ..f
            },
        ),
        (
            "conv QLinearConv, fc f32",
            Forms {
                conv: ConvForm::QLinear,
                ..f
            },
        ),
        (
            "encoder fc dynamic int8 only",
            Forms {
                encoder_fc: d,
                keypoint_fc: d,
                ..f
            },
        ),
        ("scorer dynamic int8 only", Forms { scorer: d, ..f }),
        ("attention dynamic int8 only", Forms { attention: d, ..f }),
        (
            "feed-forward dynamic int8 only",
            Forms {
                feed_forward: d,
                ..f
            },
        ),
        (
            "reasoner instr_proj + head dynamic int8 only",
            Forms {
                projections: d,
                ..f
            },
        ),
        (
            "actor goal/frame proj dynamic int8 only",
            Forms { actor_proj: d, ..f },
        ),
        (
            "int8 default but actor goal/frame proj int8",
            Forms {
                actor_proj: d,
                ..Forms::INT8
            },
        ),
        (
            "action_proj + actor head dynamic int8 only",
            Forms { action_io: d, ..f },
        ),
        (
            "all linears weight-only (f32 compute)",
            Forms {
                conv: ConvForm::Float,
                conv_weights: ConvWeights::Float,
                keypoint_conv: ConvWeights::Float,
                encoder_fc: LinearForm::WeightOnly,
                keypoint_fc: LinearForm::WeightOnly,
                scorer: LinearForm::WeightOnly,
                attention: LinearForm::WeightOnly,
                feed_forward: LinearForm::WeightOnly,
                projections: LinearForm::WeightOnly,
                actor_proj: LinearForm::WeightOnly,
                action_io: LinearForm::WeightOnly,
                film: LinearForm::WeightOnly,
            },
        ),
    ];
    let tmp = std::env::temp_dir().join(format!("dm-forms-{}", std::process::id()));
    println!(
        "| forms | frame µs | reason µs | act µs | frame err (emb) | reason err | act err | KB |"
    );
    println!("|---|---|---|---|---|---|---|---|");
    for (name, forms) in variants {
        let opts = ExportOptions {
            precision: if forms == Forms::FP32 {
                Precision::Fp32
            } else {
                Precision::Int8
            },
            calibration: Some(CalibrationSource::GoldenFrames),
            int8_max_abs_error: 10.0,
            int8_min_gripper_agreement: 0.0,
            latency_runs: runs,
            progress: false,
            forms: Some(forms),
        };
        let r = export(&run, &tmp, &opts).with_context(|| name.to_string())?;
        let lat = |i: usize| {
            r.graphs
                .get(i)
                .and_then(|g| g.latency_us)
                .map_or("-".into(), |v| format!("{v:.0}"))
        };
        let err = |i: usize| {
            r.graphs.get(i).map_or("-".into(), |g| {
                format!("{:.1e}", g.parity.outputs[0].max_abs)
            })
        };
        println!(
            "| {name} | {} | {} | {} | {} | {} | {} | {} |",
            lat(0),
            lat(1),
            lat(2),
            err(0),
            err(1),
            err(2),
            r.total_bytes() / 1024
        );
    }
    let _ = std::fs::remove_dir_all(&tmp);
    Ok(())
}
