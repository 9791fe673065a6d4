//! Window fusion (eq. 2) and the training losses: semantic consistency (eq. 4), visual saliency
//! (eq. 5), the dynamics MSE and the action loss (MSE on joints, BCE on the gripper).
//!
//! Every loss returns a one-element tensor so the terms can be summed and logged separately.

use burn::tensor::{Device, Tensor, TensorData};
use dynamind_firmware_config::model::FUSION_EPS;
use serde::{Deserialize, Serialize};

/// How `D(H, q)` of eqs. 4–5 reduces a sequence of window features to one similarity.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SeqReduce {
    /// Mean over valid windows of `cos(h_n, q)` (the default: every window is pulled toward the
    /// instruction, so no single window can carry the whole alignment).
    MeanCosine,
    /// `cos(mean_n h_n, q)`: one similarity between the averaged sequence and the instruction.
    CosineOfMean,
}

/// Eq. 2: `h_n = Σ w_t e_t / max(Σ w_t, ε)` over each window. `e [B, W, C, D]`, `w [B, W, C, 1]`
/// → `[B, W, D]`.
pub fn fuse(e: Tensor<4>, w: Tensor<4>) -> Tensor<3> {
    let num = (e * w.clone()).sum_dim(2); // [B, W, 1, D]
    let den = w.sum_dim(2).clamp_min(FUSION_EPS); // [B, W, 1, 1]
    let h = num / den;
    let [b, n, _, d] = h.dims();
    h.reshape([b, n, d])
}

/// Cosine similarity along the last axis: `a, b [B, N, D]` → `[B, N]`; 0 where either is the
/// zero vector. Each squared norm is clamped to `1e-30` before its square root: `sqrt` has an
/// infinite gradient at 0, and a window whose scores all underflow to 0 fuses to `h = 0`
/// (eq. 2), which would turn the scorer's gradient to NaN. Above the clamp nothing changes.
pub fn cosine(a: Tensor<3>, b: Tensor<3>) -> Tensor<2> {
    let dot = (a.clone() * b.clone()).sum_dim(2);
    let na = a.square().sum_dim(2).clamp_min(1e-30).sqrt();
    let nb = b.square().sum_dim(2).clamp_min(1e-30).sqrt();
    let c = dot / (na * nb).clamp_min(1e-8);
    let [bb, n, _] = c.dims();
    c.reshape([bb, n])
}

/// `D(X, q)` per sequence: `x [B, W, D]`, `q [B, D]`, `mask [B, W]` (1 = valid window) → `[B]`.
/// A sequence with no valid window scores 0.
pub fn seq_similarity(x: Tensor<3>, q: Tensor<2>, mask: Tensor<2>, reduce: SeqReduce) -> Tensor<1> {
    let [b, n, d] = x.dims();
    let q3 = q.reshape([b, 1, d]);
    let count = mask.clone().sum_dim(1).clamp_min(1.0); // [B, 1]
    match reduce {
        SeqReduce::MeanCosine => {
            let c = cosine(x, q3.expand([b, n, d])) * mask;
            (c.sum_dim(1) / count).reshape([b])
        }
        SeqReduce::CosineOfMean => {
            let m = (x * mask.reshape([b, n, 1])).sum_dim(1) / count.reshape([b, 1, 1]);
            cosine(m, q3).reshape([b])
        }
    }
}

/// Eq. 4: `L_consistency = −(1/N) Σ_i D(H^i, q^i)` over sequences with at least one window.
pub fn consistency_loss(
    h: Tensor<3>,
    q: Tensor<2>,
    mask: Tensor<2>,
    reduce: SeqReduce,
) -> Tensor<1> {
    let has = mask.clone().max_dim(1).reshape([mask.dims()[0]]);
    let s = seq_similarity(h, q, mask, reduce) * has.clone();
    s.sum().neg() / has.sum().clamp_min(1.0)
}

/// Eq. 5: `L_saliency = (1/N) Σ_i max(0, D(V_var^i, q^i) − D(H^i, q^i))`.
pub fn saliency_loss(
    h: Tensor<3>,
    v: Tensor<3>,
    q: Tensor<2>,
    mask: Tensor<2>,
    reduce: SeqReduce,
) -> Tensor<1> {
    let has = mask.clone().max_dim(1).reshape([mask.dims()[0]]);
    let dh = seq_similarity(h, q.clone(), mask.clone(), reduce);
    let dv = seq_similarity(v, q, mask, reduce);
    ((dv - dh).clamp_min(0.0) * has.clone()).sum() / has.sum().clamp_min(1.0)
}

/// Index (within its window) of the frame whose feature has the highest variance over `D`, for
/// `e` given row-major as `[B·W, C, D]` values. Used to build `V_var` of eq. 5; computed on
/// detached values because the choice is a selection, not a differentiable quantity.
pub fn highest_variance_index(e: &[f32], windows: usize, c: usize, d: usize) -> Vec<usize> {
    (0..windows)
        .map(|wi| {
            let mut best = (0usize, f32::NEG_INFINITY);
            for t in 0..c {
                let f = &e[(wi * c + t) * d..(wi * c + t + 1) * d];
                let mean = f.iter().sum::<f32>() / d as f32;
                let var = f.iter().map(|x| (x - mean) * (x - mean)).sum::<f32>() / d as f32;
                if var > best.1 {
                    best = (t, var);
                }
            }
            best.0
        })
        .collect()
}

/// `Σ mask · mean_d (p − t)² / max(Σ mask, 1)`: `pred, target [B, N, D]`, `mask [B, N]`.
pub fn masked_mse(pred: Tensor<3>, target: Tensor<3>, mask: Tensor<2>) -> Tensor<1> {
    let [b, n, _] = pred.dims();
    let per = (pred - target).square().mean_dim(2).reshape([b, n]);
    (per * mask.clone()).sum() / mask.sum().clamp_min(1.0)
}

/// The action loss on `M` predictions `[M, A]` against targets `[M, A]` with weights `mask [M]`:
/// `(MSE over the joint targets, BCE-with-logits on the gripper)`.
pub fn action_losses(
    pred: Tensor<2>,
    target: Tensor<2>,
    mask: Tensor<1>,
) -> (Tensor<1>, Tensor<1>) {
    let [m, a] = pred.dims();
    let j = a - 1;
    let count = mask.clone().sum().clamp_min(1.0);
    let pj = pred.clone().slice([0..m, 0..j]);
    let tj = target.clone().slice([0..m, 0..j]);
    let mse = ((pj - tj).square().mean_dim(1).reshape([m]) * mask.clone()).sum() / count.clone();
    let x = pred.slice([0..m, j..a]).reshape([m]);
    let y = target.slice([0..m, j..a]).reshape([m]);
    // Stable BCE with logits: max(x, 0) − x·y + log(1 + e^{−|x|}).
    let bce = x.clone().clamp_min(0.0) - x.clone() * y + x.abs().neg().exp().log1p();
    (mse, (bce * mask).sum() / count)
}

/// The smallest score sum `Σ w_t` of a window the score guard leaves alone: a hundred times
/// eq. 2's guard `FUSION_EPS`, below which `h_n` is no longer the weighted mean of its frames
/// but shrinks toward 0 with the scores.
pub const SCORE_FLOOR: f32 = 100.0 * FUSION_EPS;

/// The score guard (not in the paper): mean over valid windows of
/// `max(0, ln SCORE_FLOOR − ln Σ_t w_t)`, `w [B, W, C, 1]`, `mask [B, W]`. Eq. 2 is the weighted
/// mean only while `Σ w_t ≥ FUSION_EPS`; below it every `h_n` shrinks toward 0, and the
/// dynamics MSE (whose targets are the `h_n` themselves) and the consistency loss (0 on the zero
/// vector) both fall, so a scorer the encoder cannot help drives every score to 0 and the
/// dynamics to nothing. The guard is 0 above the floor and pushes the sum back up in log space
/// (a finite pull even for scores of 1e-30) below it.
pub fn score_guard_loss(w: Tensor<4>, mask: Tensor<2>) -> Tensor<1> {
    let [b, n, _, _] = w.dims();
    let sum = w.sum_dim(2).reshape([b, n]).clamp_min(f32::MIN_POSITIVE);
    let short = (sum.log().neg() + SCORE_FLOOR.ln()).clamp_min(0.0);
    let count = mask.clone().sum().clamp_min(1.0);
    (short * mask).sum() / count
}

/// A float tensor from host values.
pub fn tensor<const N: usize>(v: Vec<f32>, shape: [usize; N], device: &Device) -> Tensor<N> {
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// The values of a float tensor, row-major.
pub fn host<const N: usize>(t: Tensor<N>) -> Vec<f32> {
    // Every float tensor of this crate is f32, so the conversion cannot fail.
    t.into_data().try_to_vec::<f32>().expect("f32 tensor")
}

/// The single value of a one-element tensor.
pub fn scalar(t: &Tensor<1>) -> f32 {
    host(t.clone()).first().copied().unwrap_or(f32::NAN)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev() -> Device {
        Device::flex()
    }
    fn close(a: f32, b: f32) {
        assert!((a - b).abs() < 1e-5, "{a} != {b}");
    }
    fn vals<const N: usize>(t: Tensor<N>) -> Vec<f32> {
        host(t)
    }

    #[test]
    fn fusion_is_the_score_weighted_mean_per_window() {
        let _serial = crate::serial_test();
        // One sequence, 2 windows of C = 2 frames, D = 2.
        // window 1: e = (1, 0) w 0.25, (0, 1) w 0.75 → (0.25, 0.75)
        // window 2: e = (2, 2) w 0.5, (4, 0) w 0.5 → (3, 1)
        let e = tensor(vec![1., 0., 0., 1., 2., 2., 4., 0.], [1, 2, 2, 2], &dev());
        let w = tensor(vec![0.25, 0.75, 0.5, 0.5], [1, 2, 2, 1], &dev());
        assert_eq!(vals(fuse(e, w)), vec![0.25, 0.75, 3.0, 1.0]);
        // All-zero weights divide by FUSION_EPS instead of 0: h = 0, not NaN.
        let e = tensor(vec![1., 1., 1., 1.], [1, 1, 2, 2], &dev());
        let w = tensor(vec![0., 0.], [1, 1, 2, 1], &dev());
        assert_eq!(vals(fuse(e, w)), vec![0.0, 0.0]);
    }

    #[test]
    fn an_all_zero_window_has_a_finite_gradient() {
        let _serial = crate::serial_test();
        // Scores that underflowed to 0 fuse to h = 0; the consistency loss on it must give the
        // scores a finite gradient (a NaN here once stopped a run at step 617, lab log e26).
        let ad = Device::flex().autodiff();
        let e = tensor(vec![1., 2., 3., 4.], [1, 1, 2, 2], &ad);
        let w = tensor(vec![0., 0.], [1, 1, 2, 1], &ad).require_grad();
        let q = tensor(vec![1., 0.], [1, 2], &ad);
        let m = tensor(vec![1.], [1, 1], &ad);
        let l = consistency_loss(fuse(e, w.clone()), q, m, SeqReduce::MeanCosine);
        assert_eq!(scalar(&l), 0.0, "cosine with the zero vector is 0");
        let g = w.grad(&l.backward()).expect("scores get a gradient");
        let g = g.to_data().try_to_vec::<f32>().unwrap();
        assert!(g.iter().all(|v| v.is_finite()), "gradient {g:?}");
    }

    #[test]
    fn score_guard_by_hand() {
        let _serial = crate::serial_test();
        // 3 windows of C = 2: sums 2e-5 (below the floor 1e-4: ln 5), 0.5 (above: 0), and 1e-9
        // masked out. Mean over the two valid windows = ln 5 / 2.
        let ad = Device::flex().autodiff();
        let w = tensor(vec![1e-5, 1e-5, 0.2, 0.3, 1e-9, 0.0], [1, 3, 2, 1], &ad).require_grad();
        let m = tensor(vec![1., 1., 0.], [1, 3], &ad);
        let l = score_guard_loss(w.clone(), m);
        close(scalar(&l), 5f32.ln() / 2.0);
        // d/dw of −ln(Σw)/2 = −1/(2·2e-5) for both frames of window 1; nothing elsewhere.
        let g = w
            .grad(&l.backward())
            .unwrap()
            .to_data()
            .try_to_vec::<f32>()
            .unwrap();
        for v in &g[..2] {
            assert!((v / -25000.0 - 1.0).abs() < 1e-3, "{g:?}");
        }
        assert_eq!(&g[2..], &[0.0; 4]);
    }

    #[test]
    fn consistency_loss_by_hand() {
        let _serial = crate::serial_test();
        // q = (1, 0). Seq 0: h1 = (1, 0) cos 1, h2 = (0, 3) cos 0 → D = 0.5 (mean of cosines);
        // seq 1: h1 = (1, 1) cos 1/√2, h2 masked out → D = 0.7071068. L = −(0.5 + 0.7071068)/2.
        let h = tensor(vec![1., 0., 0., 3., 1., 1., 9., 9.], [2, 2, 2], &dev());
        let q = tensor(vec![1., 0., 1., 0.], [2, 2], &dev());
        let m = tensor(vec![1., 1., 1., 0.], [2, 2], &dev());
        let l = consistency_loss(h.clone(), q.clone(), m.clone(), SeqReduce::MeanCosine);
        close(scalar(&l), -(0.5 + std::f32::consts::FRAC_1_SQRT_2) / 2.0);
        // Cosine of the mean: seq 0 mean (0.5, 1.5) → cos = 0.5/√2.5; seq 1 mean (1, 1) → 1/√2.
        let l = consistency_loss(h, q, m, SeqReduce::CosineOfMean);
        close(
            scalar(&l),
            -(0.5 / 2.5f32.sqrt() + std::f32::consts::FRAC_1_SQRT_2) / 2.0,
        );
    }

    #[test]
    fn saliency_loss_is_a_hinge_by_hand() {
        let _serial = crate::serial_test();
        // q = (1, 0). Seq 0: D(H) = cos((0,1), q) = 0, D(V) = cos((1,0), q) = 1 → max(0, 1 − 0) = 1.
        // Seq 1: D(H) = 1, D(V) = cos((1,1), q) = 0.7071 → max(0, −0.29) = 0. Mean = 0.5.
        let h = tensor(vec![0., 1., 1., 0.], [2, 1, 2], &dev());
        let v = tensor(vec![1., 0., 1., 1.], [2, 1, 2], &dev());
        let q = tensor(vec![1., 0., 1., 0.], [2, 2], &dev());
        let m = tensor(vec![1., 1.], [2, 1], &dev());
        close(
            scalar(&saliency_loss(h, v, q, m, SeqReduce::MeanCosine)),
            0.5,
        );
    }

    #[test]
    fn highest_variance_frame_per_window() {
        let _serial = crate::serial_test();
        // 2 windows × C = 3 × D = 2: variances (0, 1, 0.25) and (4, 0, 0).
        let e = [
            0., 0., -1., 1., 0.5, 0., /* w2 */ 2., -2., 5., 5., 3., 3.,
        ];
        assert_eq!(highest_variance_index(&e, 2, 3, 2), vec![1, 0]);
    }

    #[test]
    fn masked_mse_and_action_losses_by_hand() {
        let _serial = crate::serial_test();
        let p = tensor(vec![1., 1., 0., 0.], [1, 2, 2], &dev());
        let t = tensor(vec![0., 3., 5., 5.], [1, 2, 2], &dev());
        // Row 0: ((1)² + (2)²)/2 = 2.5; row 1 masked.
        close(
            scalar(&masked_mse(p, t, tensor(vec![1., 0.], [1, 2], &dev()))),
            2.5,
        );
        // Two predictions, A = 3 (2 joints + gripper logit).
        // Row 0: joints err (1, −1) → 1; logit 0, y = 1 → ln 2. Row 1: joints err (2, 0) → 2;
        // logit 2, y = 0 → 2 + ln(1 + e^−2). Means over both rows.
        let p = tensor(vec![1., 0., 0., 2., 2., 2.], [2, 3], &dev());
        let t = tensor(vec![0., 1., 1., 0., 2., 0.], [2, 3], &dev());
        let (mse, bce) = action_losses(p, t, tensor(vec![1., 1.], [2], &dev()));
        close(scalar(&mse), 1.5);
        let want = (2f32.ln() + 2.0 + (1.0 + (-2f32).exp()).ln()) / 2.0;
        close(scalar(&bce), want);
    }
}
