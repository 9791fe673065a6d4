//! DynaMind training crate: the model of paper §3 written in burn (CPU, `flex` backend), its
//! losses, the training loop, step-by-step inference (shared by `eval` and the golden file) and
//! the `dynamind-train` binary.
//!
//! # Choices where the paper is ambiguous
//!
//! - **`D(H, q)`** (eqs. 4–5) reduces a window sequence to one similarity as the mean of the
//!   per-window cosines ([`losses::SeqReduce::MeanCosine`]); `cosine_of_mean` is the flag for the
//!   other reading.
//! - **Detaching `H`**: §3.1 says later modules take the dynamics "as fixed inputs", appendix C.1
//!   says the FrameScorer is also trained by the action loss. By default `H` is *not* detached
//!   before the reasoner (end-to-end, C.1) but is always detached as the reasoner's *target*, so
//!   the dynamics MSE cannot be lowered by collapsing `H`; `detach_dynamics = true` is §3.1.
//! - **`V_var`**: the frame of each window whose embedding has the largest variance over its `D`
//!   values.
//! - **Hybrid assignment**: at tick `t` with `n_h` closed windows the predicted goal is the
//!   reasoner's output at token `n_h` (its guess of window `n_h + 1`); the ground-truth alternative
//!   is that window's actual fused feature `h_{n_h+1}`. The probability of the ground truth decays
//!   linearly from `hybrid.start_prob` to `hybrid.end_prob` over `hybrid.decay_steps`.
//! - **Action history** (not in the paper): behaviour cloning with past actions as input learns to
//!   extrapolate them and ignore the camera ("copycat"); our first demo model did exactly that and
//!   failed closed loop. Training therefore zeroes a tick's whole action history with probability
//!   `action_dropout` (0.5 in [`TrainConfig::new`], 0.2 in the recipe since 2026-12-24) and adds
//!   `action_noise_rad` (0.1 rad) Gaussian noise otherwise.
//! - **Eq. 2's denominator** is `max(Σ w_t, FUSION_EPS)` (the runtime's too), so a window whose
//!   scores all underflow fuses to `h = 0`, not NaN. That guard is also a way out for training:
//!   below it `h_n` shrinks with the scores, and the dynamics MSE (its targets are the `h_n`) and
//!   the consistency loss (0 on the zero vector) both fall. With the encoder frozen the scorer took
//!   it within 500 steps (every score ≈ 1e-27, dynamics MSE ≈ 1e-4: the reasoner predicted
//!   nothing). The score guard ([`losses::score_guard_loss`], weight `loss_weights.score_guard`,
//!   1 by default) is 0 while every window's `Σ w_t ≥ 100·FUSION_EPS` and pulls the sum back up in
//!   log space below it, so `h_n` stays the weighted mean of eq. 2.
//! - **Frozen encoder** (not in the paper, which trains `Φ_im` end to end): the recipe pre-trains
//!   the encoder on frame read-outs (block, target and destination positions, joints) and then
//!   freezes it (`encoder_frozen`), so the policy steps read every frame's embedding from a table
//!   computed once. A step then costs about a seventh, and 20 000 steps fit the budget where
//!   2500 end-to-end ones did (trainer README, sessions 15–17).
//! - **Masks**: both transformers are causal and their inputs left-aligned, so the padding masks of
//!   the graphs only select which output to read; padded slots never reach a valid output.
#![deny(unsafe_code)]

pub mod data;
pub mod eval;
pub mod files;
pub mod infer;
pub mod losses;
pub mod model;
pub mod plot;
pub mod rng;
pub mod train;

/// Serialises this crate's tests that run burn: run concurrently in one process, a resumed
/// training run's losses came out different from the uninterrupted run's (the suspect is burn's
/// process-global state; production runs one training or eval per process). Taken by every test.
#[cfg(test)]
pub(crate) fn serial_test() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|p| p.into_inner())
}
