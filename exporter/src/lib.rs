//! DynaMind exporter: trained weights (`runs/NAME/`: `model.safetensors`, `spec.json`,
//! `golden.safetensors`, CONTRACTS.md §2–§3) → a checked ONNX bundle for tract (`manifest.json`
//! + `frame.onnx`, `reason.onnx`, `act.onnx`), in fp32 or int8.
//!
//! Before anything is written every graph is loaded in tract exactly as the runtime loads it,
//! run on every golden input and compared with the golden outputs: fp32 must match within
//! [`FP32_MAX_ABS_ERROR`] on every output; int8 reports max/mean error per output and the gripper
//! agreement and refuses above [`ExportOptions::int8_max_abs_error`]. The bundle is written into
//! a temporary directory next to the destination and renamed into place, so a failed or
//! interrupted export never leaves a partial bundle.
//!
//! Graphs: `frame` (u8 image → embedding, score), `reason` (dynamind variant only) and `act`.
//! The instruction encoder (`hash_v1`) has no weights, so it gets no graph: the runtime computes
//! it with `dynamind_firmware_config::instruction::encode`. A killed export can leave a hidden
//! `.NAME.tmp-PID` directory beside the destination, never a partial `NAME`.
//!
//! Two independent checks back the graphs: [`mod@reference`] (plain Rust) reproduces the trainer's
//! own golden within 1e-4 (`tests/trained.rs`), and ONNX Runtime 1.32 runs every fp32 and int8
//! graph to the same errors as tract (`scripts/ort_check.py`; tiny trained fp32 ≤ 1.9e-6).
//!
//! # Int8: forms per layer, and why
//!
//! tract 0.23.10 runs int8 only through QOperator ops; QDQ pairs around Conv/MatMul are folded
//! back to float, DQ→Softmax→Q is folded into a wrong lookup table, Microsoft ops do not load and
//! mixed u8/s8 convs fail. So:
//!
//! | layer | int8 form | why |
//! |---|---|---|
//! | conv stack | `ConvInteger` chain: u8 activations × u8 weights (per output channel around 128) into exact i32 sums, dequantised per channel in f32 (input scale × weight scale, + bias), then (FiLM and) the ReLU in f32 and `QuantizeLinear` back to u8 for the next conv (zero point 0, one static scale per layer calibrated on data-set frames — [`CALIBRATION_FRAMES`] spread evenly over each of the first [`CALIBRATION_EPISODES`] episodes; where one channel's range would starve the rest, two channel groups, each with its own scale and its own `ConvInteger` over those input channels, the dequantised sums added: [`quant::activation_groups`]) | int8 kernels; the u8 image is itself the first quantised input. Before (session 17) a `QLinearConv` chain, which rounds each conv's output to u8 inside the op: with FiLM that output is only an intermediate (FiLM and the ReLU come after it), and the extra rounding cost the 20 000-step frozen-encoder model 0.583 max output error end to end through the rings (`examples/end_to_end.rs`, 2 golden episodes; bound 0.5) against **0.279** as `ConvInteger` (convs in f32: 0.181), and session 16's 10 000-step `runs/demo` 0.277 → 0.136. tract also keeps its lazy im2col for `ConvInteger` (`QLinearConv` materialises the patches: docs/benchmarks.md), so the frame graph got faster, not slower (numbers in docs/benchmarks.md). `ConvForm::QLinear` stays for measurement (`examples/export_forms.rs … conv=qlinear`). Since session 28 each conv's weights carry their u8 rounding residual ([`quant::ConvWeights`], `….weight_residual`, ≈ 15 bits in 2 bytes): the layers before a keypoint head's last conv as two `ConvInteger`s on the same u8 map (`U8Residual`), the keypoint conv, whose output is the spatial softmax's logits, as an f32 `Conv` on weights dequantised from its two u8 tensors (`U8ResidualWeightOnly`, folded at load; the same numbers as two `ConvInteger`s, tract's f32 conv being the faster there): u8 weights alone moved the 64-frame demo model's grasps and releases against its fp32 bundle on 400 recorded demonstrations (11 episodes with a switch more or fewer, one grasp two ticks early; the last conv's weights most of it); with the residuals 5 episodes, each at an fp32 logit within 0.04 of 0, every switch within a tick, tick p50 17.9 → 15.6 ms here, 3.30× → 3.15× smaller than fp32 (trainer README) |
//! | FiLM (`spec.encoder_film`) | on each conv's dequantised f32 output: `x·(1+γ)+β` in f32 → ReLU → `QuantizeLinear` (u8, zero point 0, calibrated after FiLM with each frame's instruction) into the next conv; γ, β = `q·W + b` in f32 compute, `W` stored in u8 (weight-only: `DequantizeLinear` of a constant, which tract folds at load) | γ and β depend on the graph input `q`, so they cannot fold into the conv's static scales; the f32 pass is elementwise over one feature map. With the `QLinearConv` chain each conv output had one calibrated u8 scale per channel before FiLM (a shared one starved the small channels: e49's embedding error 0.146 → 0.088, end to end 0.439 → 0.320); the `ConvInteger` chain needs no scale there at all. Per-channel scales after FiLM (folded into the next conv's weights) were worse end to end, so that one stays per layer, split into two channel groups only where that cuts the map's rounding noise (Σ scale² over channels) at least 2×: the lr-0.004 pre-trained encoder of `runs/demo` since session 23 (`runs/compare-plr4/dynamind-s0`) has one channel of its second FiLM output at 8.6 and the other 31 at most 3.0, and one shared scale cost its frame graph 0.266 max score error (bound 0.25) and 0.703 gripper logit error end to end through the rings; with the outlier in a group of its own 0.100 and 0.262 (the previous `runs/demo`, sessions 17–22: 0.279). That previous model's layers gain at most 1.73× from a split and stay one group: its bundle came out byte for byte as before |
//! | encoder fc | `MatMulInteger` on the last conv's u8 output (static scale), per-column u8 weights | no requantisation step at all |
//! | encoder fc after a spatial-softmax head (`keypoint_fc`, `[2·c, D]`) | f32 | the embedding is a weighted sum of the keypoint coordinates, and u8 weights on them cost the frozen-encoder demo model (`runs/demo` since 2026-12-18) 0.118 max embedding error in int8 compute and 0.062 weight-only, against 0.026 in f32; end to end through the rings (`examples/end_to_end.rs`, 2 golden episodes) the gripper logit then crossed 0 a tick early near a grasp (max output error 7.04 / 7.18), and 0.277 with this fc in f32; swapping in the fp32 frame graph alone gave 0.110, the fp32 reason or act graph did not help (7.04, 7.55) (`examples/export_forms.rs` + `end_to_end … frame=FP32_BUNDLE`). 32 KB of f32 weights: the bundle goes 527 → 562 KB, 3.29× smaller than fp32 |
//! | feed-forward, reasoner instr_proj + head | `DynamicQuantizeLinear` (u8, per tensor, per run) + `MatMulInteger`, per-column u8 weights around 128 | int8 kernels, no calibration needed for transformer activations |
//! | attention q/k/v/o + cross v/o | f32 compute, u8 weights (weight-only) since 2026-12-22 (before: as the feed-forward) | one per-tensor dynamic scale over 17 tokens starved the attention inputs of the policy trained at lr 0.002 (`runs/compare-polr2/dynamind-s0`): act error 0.334 (gate 0.25) in int8 compute, 0.074 in f32 compute (feed-forward in f32 instead: 0.307); the lr-0.001 demo model 0.165 → 0.078, reason errors level (0.029 / 0.032). Same bytes (u8 weights either way), and on the AVX2 build host faster: one `dynamind bench` run beside two trainings, the same model's int8 bundle before and after (after also with the exact `Softmax`, which if anything costs time), tick p50 26.9 → 22.8 ms, reason 9.1 → 4.8 ms, act 8.4 → 3.8 ms, tract allocations per tick 456 → 307 (the quantiser ops on 17 rows cost more than the int8 kernels save) |
//! | actor goal/frame projections | f32 compute, u8 weights (weight-only) | in int8 compute alone they gave 6.7e-2 of the trained demo's action error (their per-tensor activation scale is set by outlier features); f32 compute drops the act error 6.5e-2 → 1.6e-2 |
//! | FrameScorer | f32 compute, u8 weights (weight-only) | quantiser ops cost more than int8 compute saves at this size |
//! | actor action_proj/head (0.4% of the weights) | f32 | they add 1.7e-2 error straight onto the action |
//! | LayerNorm, Softmax, attention scores, residual adds, mask selection | f32 | Softmax/LayerNorm must never sit between Q/DQ in tract 0.23.10 |
//!
//! Weight-only storage for the f32-compute layers came with the FiLM keypoint demo model: with
//! those weights in f32 its int8 bundle was 2.63× smaller than fp32 (702 KB, a third of it f32
//! weights); weight-only makes it 3.51× (526 KB) for 0.146 instead of 0.123 max embedding error
//! and 0.038 instead of 0.032 act error (e49, 213 golden cases). Its closed loop through the
//! runtime, 20 reach episodes: 8/20 against 9/20 (`dynamind demo --bundle B --episodes 20
//! --families reach`).
//!
//! Weights are u8 with zero point 128 (symmetric ±127) and one f32 scale per output channel;
//! both operands of every integer op are u8 with scalar zero points, the combination tract
//! 0.23.10 accepts for ConvInteger, QLinearConv and MatMulInteger (mixed u8/s8 convs fail to load).
//!
//! ## Measured (2026-12-13, this 2-core x86 build machine shared with four other builds, load
//! 2–9, single-threaded tract, dev profile = dependencies at opt-level 2)
//!
//! Per layer kind, on the first trained demo model (then `runs/demo`; D = 128, 64×64, flatten
//! head, convs 16/32/64/64, K = 16, L = 8, 800 steps): tract median of 300 runs and max abs error vs the trainer's golden, one layer kind
//! switched to int8 at a time (`cargo run -p dynamind-exporter --example forms -- runs/demo 300`;
//! calibration on the golden frames; timings vary ±20% with the machine's load):
//!
//! | forms | frame µs | reason µs | act µs | frame err (emb) | reason err | act err | KB |
//! |---|---|---|---|---|---|---|---|
//! | fp32 | 607 | 337 | 506 | 7.5e-8 | 4.5e-7 | 3.3e-6 | 2551 |
//! | **int8 default** ([`quant::Forms::INT8`]) | 1178 | 683 | 675 | 1.7e-3 | 1.7e-2 | 1.6e-2 | 816 |
//! | all int8 | 1250 | 679 | 799 | 1.7e-3 | 1.7e-2 | 6.5e-2 | 697 |
//! | conv QLinearConv + fc static MatMulInteger | 1124 | 271 | 315 | 1.7e-3 | 4.5e-7 | 3.3e-6 | 1855 |
//! | conv QLinearConv, fc f32 | 1138 | 278 | 316 | 1.8e-3 | 4.5e-7 | 3.3e-6 | 2238 |
//! | encoder fc dynamic int8 only | 589 | 275 | 313 | 6.0e-4 | 4.5e-7 | 3.3e-6 | 2168 |
//! | scorer dynamic int8 only | 618 | 284 | 333 | 7.5e-8 | 4.5e-7 | 3.3e-6 | 2528 |
//! | attention dynamic int8 only | 563 | 489 | 528 | 7.5e-8 | 4.2e-3 | 2.1e-2 | 1986 |
//! | feed-forward dynamic int8 only | 577 | 386 | 446 | 7.5e-8 | 2.9e-3 | 7.4e-3 | 2171 |
//! | reasoner instr_proj + head dynamic int8 only | 618 | 327 | 318 | 7.5e-8 | 1.6e-2 | 3.3e-6 | 2457 |
//! | actor goal/frame proj dynamic int8 only | 557 | 277 | 390 | 7.5e-8 | 4.5e-7 | 6.7e-2 | 2457 |
//! | action_proj + actor head dynamic int8 only | 587 | 283 | 397 | 7.5e-8 | 4.5e-7 | 1.7e-2 | 2549 |
//! | all linears weight-only (u8 + DequantizeLinear, f32 compute) | 594 | 277 | 315 | 5.2e-4 | 6.4e-3 | 1.1e-2 | 1007 |
//!
//! The bundles, fp32 vs int8 (`dynamind-export --run R --out B --precision P [--calibration D]
//! --latency-runs 200`, max abs error vs the trainer's golden over all its cases):
//!
//! | run | graph | fp32 err | int8 err | fp32 µs | int8 µs | fp32 KB | int8 KB |
//! |---|---|---|---|---|---|---|---|
//! | the first demo model (above), 158 cases, int8 calibrated on `data/demo` | frame | 7.5e-8 | 1.9e-3 | 607 | 1185 | 966 | 270 |
//! | | reason | 4.5e-7 | 1.7e-2 | 300 | 670 | 791 | 224 |
//! | | act | 3.3e-6 | 1.6e-2 (gripper 100%) | 349 | 735 | 793 | 321 |
//! | | total | | | | | 2551 | 816 (3.13×) |
//! | `runs/demo` on 2026-12-18 until e53 (e49: FiLM, keypoint head, convs 16/32/32; debug build beside two trainings, so no timings), 213 cases, int8 calibrated on `data/big3200`; int8 with the weight-only layers (before: in f32) | frame | 2.9e-6 | 1.5e-1 (1.2e-1) | | | 267 | 77 (159) |
//! | | reason | 2.4e-6 | 2.7e-2 (2.7e-2) | | | 789 | 223 (223) |
//! | | act | 6.7e-6 | 3.8e-2 (3.2e-2; gripper 100%) | | | 792 | 225 (320) |
//! | | total | | | | | 1848 | 526, 3.51× (702, 2.63×) |
//! | `runs/demo` since (e53: e49's recipe + the destination read-out; debug build beside a training, so no timings), 213 cases, int8 calibrated on `data/big3200`: per-channel scales before FiLM, 256 spread frames (before: one scale per layer, 64 first frames) | frame | 1.7e-6 | 1.2e-1 (1.1e-1; score 7.8e-2 vs 2.0e-1, means 1.6e-2 vs 1.8e-2) | | | 267 | 78 |
//! | | reason | 1.9e-6 | 2.1e-2 | | | 789 | 223 |
//! | | act | 6.7e-6 | 5.8e-2 (gripper 100%) | | | 792 | 225 |
//! | | total | | | | | 1848 | 527, 3.51× |
//! | `runs/demo` since 2026-12-18 (the frozen-encoder recipe, same spec; debug build beside two trainings), 213 cases, int8 calibrated on `data/big3200`, keypoint fc in f32 | frame | 1.8e-6 | 2.6e-2 (score 8.1e-2) | 920 | 1684 | 267 | 113 |
//! | | reason | 1.1e-6 | 2.4e-2 | 234 | 550 | 789 | 223 |
//! | | act | 5.7e-6 | 8.8e-2 (gripper 100%) | 276 | 560 | 792 | 225 |
//! | | total | | | | | 1848 | 562, 3.29× |
//! | `runs/demo` since session 17 (the same recipe, 20 000 policy steps; debug build beside three trainings, so no timings), 213 cases, int8 calibrated on `data/big3200`, `ConvInteger` chain (before: `QLinearConv`) | frame | 2.0e-6 | 2.8e-2 (3.7e-2) | | | 267 | 112 (113) |
//! | | reason | 9.5e-7 | 4.0e-2 | | | 789 | 223 |
//! | | act | 1.0e-5 | 1.7e-1 (gripper 100%) | | | 792 | 225 |
//! | | total | | | | | 1848 | 561, 3.29× |
//! | `runs/demo` since session 23 (the recipe with the encoder pre-trained at lr 0.004; debug build beside two trainings, so no timings), 213 cases, int8 calibrated on `data/big3200`, the second FiLM output in two u8 channel groups (before: one, which failed the gate at score 0.266) | frame | 5.4e-7 | 4.4e-2 (score 1.0e-1) | | | 267 | 113 |
//! | | reason | 5.7e-7 | 3.0e-2 | | | 789 | 223 |
//! | | act | 9.3e-6 | 1.6e-1 (gripper 100%) | | | 792 | 225 |
//! | | total | | | | | 1848 | 562, 3.29× |
//! | `runs/demo` since session 24 (the recipe with the policy at lr 0.002; debug build beside two trainings, so no timings), 213 cases, int8 calibrated on `data/big3200`, attention projections weight-only and tract's exact `Softmax` (before: dynamic int8 attention, act 3.3e-1, refused; and the score-capped softmax, reason 4.2e-2 off in fp32 too) | frame | 5.4e-7 | 4.4e-2 (score 9.3e-2) | | | 267 | 113 |
//! | | reason | 3.6e-7 | 2.9e-2 | | | 789 | 222 |
//! | | act | 1.7e-5 | 7.4e-2 (gripper 100%) | | | 791 | 224 |
//! | | total | | | | | 1848 | 560, 3.30× |
//! | `runs/demo` since session 27 (the recipe on 64-frame segments, same encoder; release build beside a test build), 213 cases, int8 calibrated on `data/big3200`, forms as session 24's | frame | 5.4e-7 | 4.4e-2 (score 1.0e-1) | 561 | 14061 | 267 | 113 |
//! | | reason | 6.0e-7 | 2.9e-2 | 230 | 3893 | 789 | 222 |
//! | | act | 1.1e-5 | 1.3e-1 (gripper 99%) | 282 | 3855 | 791 | 224 |
//! | | total | | | | | 1848 | 560, 3.30× |
//! | the same since session 28, conv weights with their u8 residual (`quant::ConvWeights`; release build beside a closed-loop demo) | frame | 5.4e-7 | 4.9e-2 (score 6.9e-2) | | 12218 | 267 | 140 |
//! | | reason | 6.0e-7 | 2.9e-2 | | 4123 | 789 | 222 |
//! | | act | 1.1e-5 | 1.3e-1 (gripper 99%) | | 3461 | 791 | 224 |
//! | | total | | | | | 1848 | 587, 3.15× |
//! | `tests/data/tiny-trained` (D = 32), 187 cases, calibrated on `tests/data/tiny-data` (1 episode) | frame | 3.6e-7 | 2.1e-2 | 69 | 221 | 141 | 38 |
//! | | reason | 2.6e-7 | 1.5e-2 | 92 | 460 | 55 | 25 |
//! | | act | 1.9e-6 | 1.6e-2 (gripper 100%) | 125 | 481 | 58 | 32 |
//!
//! End to end (each bundle run tick by tick over the golden episodes, its own embeddings,
//! dynamics and actions fed back through the rings as the runtime does; `cargo run -p
//! dynamind-exporter --example end_to_end -- runs/demo BUNDLE`, 2 episodes, 70 ticks, first demo
//! model): fp32 7.9e-6 rad max joint-target error; int8 0.226 rad (the earlier all-but-scorer
//! forms: 0.372 rad, the runtime's committed `demo-int8` measured the same); gripper agreement
//! 100% for all. The FiLM demo model (2 episodes, 94 ticks): fp32 1.6e-6 rad, int8 0.125 rad
//! (0.105 with its f32-compute layers' weights in f32), gripper 100%.
//! No single graph dominates: swapping one int8 graph for its fp32 one gives 0.194 (frame),
//! 0.194 (reason), 0.136 rad (act). The 64-frame demo model of session 27: joints 0.056 rad, the
//! gripper's one switch a tick early, its logit 0.275 off on the steady ticks when both are
//! clamped to ±4 ([`check::GRIPPER_LOGIT_MARGIN`]; unclamped 0.515, at a window close where both
//! are ≈ 12.7). On 100 recorded demonstrations against the fp32 bundle (`end_to_end --against
//! runtime/bundles/demo-fp32 runtime/bundles/demo-int8 data/big3200 3000 100`): joints 0.115 rad,
//! steady logit 0.442, 109 switches, 6 a tick off, 4 episodes with one more or fewer, each a
//! single tick where the fp32 logit is within 0.51 of 0 (session 24's bundle: 0.070, 0.679, 3);
//! on 400 (`… 2800 400`) 0.145 / 0.970 / 11 and one grasp two ticks early (session 24's: 0.096 /
//! 0.871 / 5). With the residual conv weights (session 28): golden joints 0.061 rad, steady logit
//! 0.106; on the 400 0.104 / 0.440 / 5, every switch within a tick, the 16 ticks deciding
//! differently all at fp32 logits within 0.33 of 0. The runtime's `tests/demo_bundle.rs` holds the
//! int8 bundle to the fp32 one on 100 sim-expert episodes
//! ([`check::EndToEnd::int8_failures_against_reference`]).
//! Tried and not adopted: the u8 maps after each ReLU clipped where their calibrated squared
//! error (rounding plus clipping) is least instead of at the maximum (4–10 % lower clips): on the
//! golden better for this model (joints 0.029 rad, steady logit 0.151), on the 100
//! demonstrations worse for both models (0.118 / 0.541 / 5 and 0.098 / 0.854 / 5; trainer
//! README).
//!
//! criterion
//! (`cargo bench -p dynamind-exporter --bench graphs --profile dev`, random-weight demo-sized
//! model, heavier load): frame 1.12 ms fp32 / 2.17 ms int8, reason 646 µs / 1.01 ms, act
//! 598 µs / 1.45 ms.
//!
//! Reading: on x86 at batch 1 every int8 form is slower than tract's fp32 (the QLinearConv
//! chain doubles the frame graph; dynamic quantisation adds 100–250 µs per transformer), as the
//! design notes predicted; the weight-only form keeps fp32 speed but computes in f32, so it is
//! not what `--precision int8` means. On x86 the fp32 bundle is the faster one and the int8
//! bundle the small one; int8 speed on the ARM box (NEON int8 kernels) must be measured there —
//! emulated timings mean nothing.
#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod check;
mod error;
pub mod fixture;
pub mod golden;
pub mod graphs;
pub mod onnx;
pub mod quant;
pub mod reference;
pub mod rings;
pub mod weights;

pub use error::ExportError;

use dynamind_firmware_config::model::{
    GraphEntry, GraphRole, MANIFEST_FORMAT, Manifest, ModelSpec, Precision,
};
use graphs::Calibration;
use quant::Forms;
use safetensors::SafeTensors;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};

/// The fp32 parity gate: max abs error vs golden on every output.
pub const FP32_MAX_ABS_ERROR: f32 = 1e-4;
/// Frames sampled from a calibration data set.
pub const CALIBRATION_FRAMES: usize = 256;
/// Episodes they are sampled from (the data set's first ones; each gives frames spread evenly over
/// its length, so the arm is seen moving, grasping and placing, not only at its start pose).
pub const CALIBRATION_EPISODES: usize = 64;

/// Where int8 activation scales are calibrated from.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CalibrationSource {
    /// A demonstration data set directory (CONTRACTS.md §1): frames of its episodes.
    Dataset(PathBuf),
    /// The golden file's frame images (for tests without a data set).
    GoldenFrames,
}

/// What to export and how strictly to check it.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// fp32 or int8.
    pub precision: Precision,
    /// Calibration frames for int8 (required for int8).
    pub calibration: Option<CalibrationSource>,
    /// Largest max-abs error vs golden an int8 output may have.
    pub int8_max_abs_error: f32,
    /// Smallest fraction of golden ticks whose int8 gripper decision must match.
    pub int8_min_gripper_agreement: f32,
    /// Runs per graph for the median latency in the report (0 = skip timing).
    pub latency_runs: usize,
    /// Print progress lines to stderr.
    pub progress: bool,
    /// Override the per-layer int8 forms (for measurements); `None` = the chosen default.
    pub forms: Option<Forms>,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            precision: Precision::Fp32,
            calibration: None,
            int8_max_abs_error: 0.25,
            int8_min_gripper_agreement: 0.9,
            latency_runs: 50,
            progress: false,
            forms: None,
        }
    }
}

/// One graph of a finished export.
#[derive(Debug, Clone)]
pub struct GraphReport {
    /// Its stage.
    pub role: GraphRole,
    /// File name in the bundle.
    pub file: String,
    /// Weight parameters.
    pub parameters: u64,
    /// File size in bytes.
    pub bytes: u64,
    /// Errors vs golden.
    pub parity: check::Parity,
    /// Golden cases checked.
    pub cases: usize,
    /// tract median latency (µs), if timed.
    pub latency_us: Option<f64>,
}

/// What an export wrote and measured.
#[derive(Debug, Clone)]
pub struct Report {
    /// The bundle directory.
    pub out_dir: PathBuf,
    /// The manifest written.
    pub manifest: Manifest,
    /// Per graph.
    pub graphs: Vec<GraphReport>,
}

impl Report {
    /// Total size of the graph files in bytes.
    pub fn total_bytes(&self) -> u64 {
        self.graphs.iter().map(|g| g.bytes).sum()
    }

    /// The closing table: graph, parameters, file size, error vs golden, tract median latency.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<7} {:>10} {:>11} {:<44} {:>12}\n",
            "graph", "params", "size", "max abs err / mean vs golden", "tract median"
        );
        for g in &self.graphs {
            let errs: Vec<String> = g
                .parity
                .outputs
                .iter()
                .map(|o| format!("{} {:.2e}/{:.2e}", o.name, o.max_abs, o.mean_abs))
                .collect();
            let mut e = errs.join(", ");
            if let Some(a) = g.parity.gripper_agreement {
                e += &format!(" grip {:.0}%", a * 100.0);
            }
            let lat = g
                .latency_us
                .map_or("-".to_string(), |us| format!("{us:.0} µs"));
            s += &format!(
                "{:<7} {:>10} {:>9} KB {:<44} {:>12}\n",
                check::role_name(g.role),
                g.parameters,
                g.bytes / 1024,
                e,
                lat
            );
        }
        s += &format!(
            "{:?} bundle, {} KB in graph files, {} golden cases\n",
            self.manifest.precision,
            self.total_bytes() / 1024,
            self.graphs.iter().map(|g| g.cases).sum::<usize>()
        );
        s
    }
}

fn progress(opts: &ExportOptions, msg: &str) {
    if opts.progress {
        eprintln!("{msg}");
    }
}

/// One frame to calibrate on: the u8 image `[3, H, W]` and its episode's instruction embedding
/// (what a FiLM encoder reads).
struct CalibrationFrame {
    image: Vec<u8>,
    instruction: Vec<f32>,
}

/// Frames to calibrate on.
fn calibration_frames(
    source: &CalibrationSource,
    spec: &ModelSpec,
    golden: &golden::Golden,
) -> Result<Vec<CalibrationFrame>, ExportError> {
    let d = usize::from(spec.embed_dim);
    match source {
        CalibrationSource::GoldenFrames => Ok(golden.cases[&GraphRole::Frame]
            .iter()
            .filter_map(|c| match (&c.inputs[0], c.inputs.get(1)) {
                (golden::Value::U8(image), q) => Some(CalibrationFrame {
                    image: image.clone(),
                    instruction: match q {
                        Some(golden::Value::F32(q)) => q.clone(),
                        _ => vec![0.0; d],
                    },
                }),
                (golden::Value::F32(_), _) => None,
            })
            .collect()),
        CalibrationSource::Dataset(dir) => {
            let err = |message: String| ExportError::Calibration {
                dir: dir.clone(),
                message,
            };
            let index_path = dir.join("index.json");
            let text = std::fs::read_to_string(&index_path)
                .map_err(|e| ExportError::io(&index_path, e))?;
            let index: serde_json::Value = serde_json::from_str(&text)
                .map_err(|e| err(format!("index.json line {}: {e}", e.line())))?;
            let (h, w) = (
                usize::from(spec.image_height),
                usize::from(spec.image_width),
            );
            let files: Vec<String> = index["episodes"]
                .as_array()
                .ok_or_else(|| err("index.json: `episodes` is not a list".into()))?
                .iter()
                .filter_map(|e| e["file"].as_str().map(str::to_string))
                .collect();
            if files.is_empty() {
                return Err(err("index.json lists no episodes".into()));
            }
            let episodes = files.len().min(CALIBRATION_EPISODES);
            let per_file = CALIBRATION_FRAMES.div_ceil(episodes);
            let mut frames = Vec::new();
            for f in files.iter().take(episodes) {
                if f.contains('/') || f.contains("..") {
                    return Err(err(format!(
                        "index.json: episode file {f:?} must be a plain name"
                    )));
                }
                let path = dir.join(f);
                let bytes = std::fs::read(&path).map_err(|e| ExportError::io(&path, e))?;
                let st = weights::parse(&path, &bytes)?;
                let mut instruction = vec![0f32; d];
                if spec.encoder_film {
                    let (_, header) = SafeTensors::read_metadata(&bytes).map_err(|e| {
                        ExportError::Safetensors {
                            file: path.clone(),
                            message: e.to_string(),
                        }
                    })?;
                    let text = header
                        .metadata()
                        .as_ref()
                        .and_then(|m| m.get("instruction"))
                        .ok_or_else(|| {
                            err(format!(
                                "{f}: no `instruction` in its metadata (a FiLM encoder is calibrated with each frame's instruction)"
                            ))
                        })?;
                    dynamind_firmware_config::instruction::encode(text, &mut instruction);
                }
                let v = st
                    .tensor("frames")
                    .map_err(|_| err(format!("{f}: no `frames` tensor")))?;
                let shape = v.shape();
                if v.dtype() != safetensors::Dtype::U8
                    || shape.len() != 4
                    || shape[1..] != [3, h, w]
                {
                    return Err(err(format!(
                        "{f}: `frames` is {:?} {shape:?}, the spec needs U8 [T, 3, {h}, {w}]",
                        v.dtype()
                    )));
                }
                let t = shape[0];
                let n = per_file.min(t);
                for i in (0..n).map(|k| k * t / n) {
                    frames.push(CalibrationFrame {
                        image: v.data()[i * 3 * h * w..(i + 1) * 3 * h * w].to_vec(),
                        instruction: instruction.clone(),
                    });
                }
            }
            if frames.is_empty() {
                return Err(err("no frames in the data set".into()));
            }
            Ok(frames)
        }
    }
}

fn calibrate(spec: &ModelSpec, w: &weights::Weights, frames: &[CalibrationFrame]) -> Calibration {
    let r = reference::Reference::new(spec, w);
    let per_channel: Vec<Vec<f32>> = spec
        .conv_channels
        .iter()
        .map(|&c| vec![0f32; usize::from(c)])
        .collect();
    let mut cal = Calibration {
        conv_max: per_channel.clone(),
        film_max: if spec.encoder_film {
            per_channel
        } else {
            Vec::new()
        },
    };
    let widen = |acc: &mut Vec<Vec<f32>>, frame: Vec<Vec<f32>>| {
        for (layer, seen) in acc.iter_mut().zip(frame) {
            for (a, b) in layer.iter_mut().zip(seen) {
                *a = a.max(b);
            }
        }
    };
    for f in frames {
        let (_, _, m) = r.frame_trace(&f.image, &f.instruction);
        widen(&mut cal.conv_max, m.conv);
        widen(&mut cal.film_max, m.film);
    }
    cal
}

/// Export `run_dir` to the bundle directory `out_dir` (see the crate docs).
pub fn export(run_dir: &Path, out_dir: &Path, opts: &ExportOptions) -> Result<Report, ExportError> {
    let spec = weights::load_spec(run_dir)?;
    progress(
        opts,
        &format!(
            "spec: {:?}, D={}, {} conv layers",
            spec.variant,
            spec.embed_dim,
            spec.conv_channels.len()
        ),
    );
    let w = weights::load_weights(run_dir, &spec)?;
    progress(
        opts,
        &format!(
            "weights: {} tensors, {} parameters",
            w.tensors.len(),
            w.parameters("")
        ),
    );
    let golden = golden::load(&run_dir.join(weights::GOLDEN_FILE), &spec)?;
    let forms = opts
        .forms
        .unwrap_or_else(|| Forms::for_precision(opts.precision));
    let cal = if forms.conv != quant::ConvForm::Float {
        let source = opts.calibration.as_ref().ok_or_else(|| {
            ExportError::Options(
                "int8 export needs calibration frames (--calibration DATA_DIR)".into(),
            )
        })?;
        let frames = calibration_frames(source, &spec, &golden)?;
        let cal = calibrate(&spec, &w, &frames);
        progress(
            opts,
            &format!(
                "calibration: {} frames, conv activation maxima {:?}{}",
                frames.len(),
                Calibration::layer_maxima(&cal.conv_max),
                if spec.encoder_film {
                    format!(
                        ", after FiLM {:?}",
                        Calibration::layer_maxima(&cal.film_max)
                    )
                } else {
                    String::new()
                }
            ),
        );
        cal
    } else {
        Calibration::default()
    };
    let precision_name = match opts.precision {
        Precision::Fp32 => "fp32",
        Precision::Int8 => "int8",
    };
    let mut built = Vec::new();
    let mut reports = Vec::new();
    for role in golden::roles(&spec) {
        let name = check::role_name(role);
        let b = match role {
            GraphRole::Frame => graphs::frame(&spec, &w, forms, &cal),
            GraphRole::Reason => graphs::reason(&spec, &w, forms),
            GraphRole::Act => graphs::act(&spec, &w, forms),
        };
        let plan = check::load(role, &b.onnx)?;
        let cases = &golden.cases[&role];
        let parity = check::parity(&plan, &spec, role, cases)?;
        let bound = match opts.precision {
            Precision::Fp32 => FP32_MAX_ABS_ERROR,
            Precision::Int8 => opts.int8_max_abs_error,
        };
        for o in &parity.outputs {
            // NaN errors must be refused too, hence not `o.max_abs > bound`.
            if o.max_abs.is_nan() || o.max_abs > bound {
                return Err(ExportError::Parity {
                    graph: name,
                    output: o.name.clone(),
                    max_abs_err: o.max_abs,
                    bound,
                    precision: precision_name,
                });
            }
        }
        if opts.precision == Precision::Int8
            && let Some(a) = parity.gripper_agreement
            && a < opts.int8_min_gripper_agreement
        {
            return Err(ExportError::Parity {
                graph: name,
                output: format!("action (gripper agreement {:.0}%)", a * 100.0),
                max_abs_err: 1.0 - a,
                bound: 1.0 - opts.int8_min_gripper_agreement,
                precision: precision_name,
            });
        }
        let latency_us = match opts.latency_runs {
            0 => None,
            n => Some(check::median_latency_us(&plan, &spec, role, &cases[0], n)?),
        };
        progress(
            opts,
            &format!(
                "{name}: {} cases, max abs err {}, median {:.0} µs",
                cases.len(),
                parity
                    .outputs
                    .iter()
                    .map(|o| format!("{} {:.2e}", o.name, o.max_abs))
                    .collect::<Vec<_>>()
                    .join(", "),
                latency_us.unwrap_or(f64::NAN)
            ),
        );
        reports.push(GraphReport {
            role,
            file: format!("{name}.onnx"),
            parameters: b.parameters,
            bytes: b.onnx.len() as u64,
            parity,
            cases: cases.len(),
            latency_us,
        });
        built.push((role, b));
    }
    let manifest = Manifest {
        format: MANIFEST_FORMAT,
        exporter_version: env!("CARGO_PKG_VERSION").to_string(),
        precision: opts.precision,
        spec: spec.clone(),
        graphs: built
            .iter()
            .map(|(role, b)| {
                let (inputs, outputs) = spec.expected_io(*role);
                GraphEntry {
                    role: *role,
                    file: format!("{}.onnx", check::role_name(*role)),
                    sha256: hex(&Sha256::digest(&b.onnx)),
                    inputs,
                    outputs,
                    parameters: b.parameters,
                    quantisation: b.quantisation.clone(),
                }
            })
            .collect(),
        source: run_dir.file_name().map_or_else(
            || run_dir.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        ),
    };
    write_atomically(out_dir, &manifest, &built)?;
    progress(opts, &format!("wrote {}", out_dir.display()));
    Ok(Report {
        out_dir: out_dir.to_path_buf(),
        manifest,
        graphs: reports,
    })
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Write the bundle into a sibling temporary directory, then rename it over `out_dir`.
fn write_atomically(
    out_dir: &Path,
    manifest: &Manifest,
    built: &[(GraphRole, graphs::Built)],
) -> Result<(), ExportError> {
    let name = out_dir
        .file_name()
        .ok_or_else(|| {
            ExportError::Options(format!("{}: not a directory name", out_dir.display()))
        })?
        .to_string_lossy()
        .into_owned();
    let parent = match out_dir.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    std::fs::create_dir_all(&parent).map_err(|e| ExportError::io(&parent, e))?;
    if out_dir.exists()
        && !out_dir
            .join(dynamind_firmware_config::model::MANIFEST_FILE)
            .is_file()
    {
        let empty = std::fs::read_dir(out_dir)
            .map(|mut d| d.next().is_none())
            .unwrap_or(false);
        if !empty {
            return Err(ExportError::Options(format!(
                "{}: exists and is not a bundle (no manifest.json); refusing to replace it",
                out_dir.display()
            )));
        }
    }
    let tmp = parent.join(format!(".{name}.tmp-{}", std::process::id()));
    let result = (|| {
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| ExportError::io(&tmp, e))?;
        }
        std::fs::create_dir(&tmp).map_err(|e| ExportError::io(&tmp, e))?;
        for (role, b) in built {
            let p = tmp.join(format!("{}.onnx", check::role_name(*role)));
            std::fs::write(&p, &b.onnx).map_err(|e| ExportError::io(&p, e))?;
        }
        manifest
            .write(&tmp)
            .map_err(|e| ExportError::io(tmp.join("manifest.json"), e))?;
        // Replace an older bundle: move it aside first so the rename below cannot fail on a
        // non-empty directory, and remove it only once the new bundle is in place.
        let old = parent.join(format!(".{name}.old-{}", std::process::id()));
        let had_old = out_dir.exists();
        if had_old {
            std::fs::rename(out_dir, &old).map_err(|e| ExportError::io(out_dir, e))?;
        }
        std::fs::rename(&tmp, out_dir).map_err(|e| ExportError::io(out_dir, e))?;
        if had_old {
            std::fs::remove_dir_all(&old).map_err(|e| ExportError::io(&old, e))?;
        }
        Ok(())
    })();
    if result.is_err() {
        let _ = std::fs::remove_dir_all(&tmp);
    }
    result
}
