//! Int8 forms per layer kind and the weight quantisers (see the crate docs for the measurements
//! behind the choice).

use dynamind_firmware_config::model::Precision;

/// Zero point of every u8 weight: symmetric ±127 around 128, so a u8×u8 integer kernel with
/// scalar zero points serves per-channel scales (tract 0.23.10 refuses mixed u8/s8 convs).
pub const WEIGHT_ZERO_POINT: u8 = 128;

/// How a linear layer is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LinearForm {
    /// f32 MatMul.
    Float,
    /// DynamicQuantizeLinear on the activation + MatMulInteger with u8 per-column weights.
    DynamicInt8,
    /// u8 weights + DequantizeLinear + f32 MatMul: int8 storage only (tract folds the
    /// dequantisation at load, so it computes in f32). For the layers the int8 bundle keeps in
    /// f32 compute ([`Forms::INT8`]).
    WeightOnly,
}

/// How the conv stack is computed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvForm {
    /// f32 Conv + Relu.
    Float,
    /// QLinearConv chain on u8 activations with calibrated static scales.
    QLinear,
    /// ConvInteger chain: each conv's i32 sums dequantised in f32 (bias, FiLM, ReLU in f32),
    /// then u8 with one calibrated scale per layer into the next conv.
    Integer,
}

/// How a conv layer's weights are stored and computed in the [`ConvForm::Integer`] chain. The
/// input is the previous layer's u8 map (or the u8 image) in every form.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConvWeights {
    /// u8 weights per output channel, one `ConvInteger`.
    U8,
    /// u8 weights plus their u8 rounding residual ([`per_row_u8_residual`]), a `ConvInteger`
    /// each on the same input, the dequantised sums added: about 15 bits of weight for 2 bytes,
    /// twice the integer conv's time.
    U8Residual,
    /// The same two u8 tensors, dequantised and added into f32 weights (constants: tract folds
    /// them at load), an f32 `Conv` on the dequantised input: the residual's precision in 2
    /// bytes, f32 compute.
    U8ResidualWeightOnly,
    /// f32 weights (4 bytes), an f32 `Conv` on the dequantised input.
    Float,
}

/// The form of each layer kind in a bundle.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Forms {
    /// Image encoder convs.
    pub conv: ConvForm,
    /// Weights of the conv layers in the `Integer` chain, but the last of a spatial-softmax head.
    pub conv_weights: ConvWeights,
    /// Weights of a spatial-softmax head's last conv (its output is the keypoint logits, where a
    /// small error moves a keypoint) in the `Integer` chain.
    pub keypoint_conv: ConvWeights,
    /// Image encoder fully connected layer after a flatten head (its input is the last conv's
    /// feature map).
    pub encoder_fc: LinearForm,
    /// Image encoder fully connected layer after a spatial-softmax head (its input is the
    /// keypoint coordinates, `2·c` values).
    pub keypoint_fc: LinearForm,
    /// FrameScorer MLP.
    pub scorer: LinearForm,
    /// Attention projections (q, k, v, o, cross v/o).
    pub attention: LinearForm,
    /// Feed-forward layers.
    pub feed_forward: LinearForm,
    /// The reasoner's D×D instruction projection and head.
    pub projections: LinearForm,
    /// The actor's D×D goal and frame projections (their inputs carry outlier features).
    pub actor_proj: LinearForm,
    /// The layers on the action vector (`actor.action_proj` `[A, D]`, `actor.head` `[D, A]`).
    pub action_io: LinearForm,
    /// A FiLM encoder's γ and β layers (`encoder.films.{i}`, `[D, c]` each, on the instruction).
    pub film: LinearForm,
}

impl Forms {
    /// Every layer in f32.
    pub const FP32: Forms = Forms {
        conv: ConvForm::Float,
        conv_weights: ConvWeights::Float,
        keypoint_conv: ConvWeights::Float,
        encoder_fc: LinearForm::Float,
        keypoint_fc: LinearForm::Float,
        scorer: LinearForm::Float,
        attention: LinearForm::Float,
        feed_forward: LinearForm::Float,
        projections: LinearForm::Float,
        actor_proj: LinearForm::Float,
        action_io: LinearForm::Float,
        film: LinearForm::Float,
    };

    /// Every conv and linear layer in int8 compute.
    pub const ALL_INT8: Forms = Forms {
        conv: ConvForm::Integer,
        conv_weights: ConvWeights::U8,
        keypoint_conv: ConvWeights::U8,
        encoder_fc: LinearForm::DynamicInt8,
        keypoint_fc: LinearForm::DynamicInt8,
        scorer: LinearForm::DynamicInt8,
        attention: LinearForm::DynamicInt8,
        feed_forward: LinearForm::DynamicInt8,
        projections: LinearForm::DynamicInt8,
        actor_proj: LinearForm::DynamicInt8,
        action_io: LinearForm::DynamicInt8,
        film: LinearForm::DynamicInt8,
    };

    /// The int8 bundle's forms, chosen by measurement (crate docs): the convs as a
    /// `ConvInteger` chain (exact i32 sums dequantised in f32 before FiLM, where the
    /// `QLinearConv` chain rounded each conv's output to u8 first), every linear layer in int8
    /// compute except the FrameScorer and the layers on the action vector (tiny: 1.3% and
    /// 0.4% of the weights, more quantiser cost and error than saving), the actor's goal/frame
    /// projections (alone they gave 6.7e-2 of the trained demo's action error), FiLM's γ/β
    /// (on the instruction, which needs no int8 compute) and the attention projections (their
    /// per-tensor dynamic activation scale gave the lr-0.002 policy 0.334 act error against
    /// 0.074 in f32 compute, and at 17 tokens the quantiser ops cost more time than the int8
    /// kernels save). Those compute in f32, and all but the action layers store their weights
    /// in u8 (weight-only): in f32 they made a FiLM keypoint model's int8 bundle only 2.6×
    /// smaller than its fp32 one, the weights being a third of it.
    /// The keypoint head's fc stays f32 outright (`[2·c, D]`, 32 KB for the demo model): each
    /// frame embedding is a weighted sum of 64 image coordinates, and u8 weights on them (even
    /// weight-only) moved the frozen-encoder demo model's gripper logit across 0 near a grasp.
    /// The conv weights carry their u8 rounding residual (2 bytes a weight): u8 alone moved the
    /// 64-frame demo model's grasps and releases against its fp32 bundle on 400 recorded
    /// demonstrations (11 episodes with a switch more or fewer, one two ticks early), almost all
    /// of it the convs' weights, most of that the last conv's (the keypoint logits). Layers
    /// before the last stay integer convs, two `ConvInteger`s each; the keypoint conv computes
    /// in f32 from its two u8 tensors (tract's f32 conv is faster there than two integer ones,
    /// and the integer form gives the same numbers): 5 episodes, every switch within a tick,
    /// tick p50 17.9 → 15.6 ms, bundle 3.30× → 3.15× smaller than fp32 (crate docs).
    pub const INT8: Forms = Forms {
        conv_weights: ConvWeights::U8Residual,
        keypoint_conv: ConvWeights::U8ResidualWeightOnly,
        keypoint_fc: LinearForm::Float,
        scorer: LinearForm::WeightOnly,
        action_io: LinearForm::Float,
        actor_proj: LinearForm::WeightOnly,
        film: LinearForm::WeightOnly,
        attention: LinearForm::WeightOnly,
        ..Forms::ALL_INT8
    };

    /// The forms a precision uses.
    pub fn for_precision(p: Precision) -> Forms {
        match p {
            Precision::Fp32 => Forms::FP32,
            Precision::Int8 => Forms::INT8,
        }
    }
}

fn quantise_group(values: &[f32]) -> (f32, impl Fn(f32) -> u8) {
    let max = values.iter().fold(0f32, |m, v| m.max(v.abs()));
    let scale = if max > 0.0 { max / 127.0 } else { 1.0 };
    (scale, move |v: f32| {
        ((v / scale).round().clamp(-127.0, 127.0) as i32 + i32::from(WEIGHT_ZERO_POINT)) as u8
    })
}

/// Quantise `w [rows, cols]` per column (a linear layer's output channel) to u8 around 128.
pub fn per_column_u8(w: &[f32], rows: usize, cols: usize) -> (Vec<u8>, Vec<f32>) {
    let mut out = vec![0u8; rows * cols];
    let mut scales = Vec::with_capacity(cols);
    for c in 0..cols {
        let col: Vec<f32> = (0..rows).map(|r| w[r * cols + c]).collect();
        let (s, q) = quantise_group(&col);
        for r in 0..rows {
            out[r * cols + c] = q(col[r]);
        }
        scales.push(s);
    }
    (out, scales)
}

/// Quantise `w [rows, per_row]` per row (a conv's output channel) to u8 around 128.
pub fn per_row_u8(w: &[f32], rows: usize, per_row: usize) -> (Vec<u8>, Vec<f32>) {
    let mut out = Vec::with_capacity(rows * per_row);
    let mut scales = Vec::with_capacity(rows);
    for row in w.chunks_exact(per_row).take(rows) {
        let (s, q) = quantise_group(row);
        out.extend(row.iter().map(|&v| q(v)));
        scales.push(s);
    }
    (out, scales)
}

/// The rounding residual of [`per_row_u8`]'s `(q, scales)` for `w`, quantised per row to u8
/// around 128 the same way: `w ≈ s·(q − 128) + r·(q_r − 128)` with `r ≈ s/254`, so a weight is
/// within `r/2` instead of `s/2`. Rows whose residual is all zero get scale 1 (and 128s).
pub fn per_row_u8_residual(
    w: &[f32],
    per_row: usize,
    q: &[u8],
    scales: &[f32],
) -> (Vec<u8>, Vec<f32>) {
    let residual: Vec<f32> = w
        .iter()
        .zip(q)
        .enumerate()
        .map(|(n, (&v, &b))| {
            v - scales[n / per_row] * (f32::from(b) - f32::from(WEIGHT_ZERO_POINT))
        })
        .collect();
    per_row_u8(&residual, scales.len(), per_row)
}

/// How much a split must cut a u8 map's rounding noise before [`activation_groups`] makes it.
pub const ACTIVATION_SPLIT_GAIN: f32 = 2.0;

/// The channel groups of a u8 activation map that feeds a `ConvInteger`, from each channel's
/// calibrated maximum: each group gets one scale (its largest maximum / 255) and a conv of its
/// own over those input channels, whose dequantised sums are added. One group (every channel, in
/// order) unless the channels split at some maximum into a low and a high group whose summed
/// rounding noise (Σ over channels of its group's scale²) is at most 1/[`ACTIVATION_SPLIT_GAIN`]
/// of one shared scale's; then the two groups, each in channel order, low first. Made for the
/// one-channel outlier: a trained encoder whose layer has one channel at 8.6 and the other 31 at
/// most 3.0 loses two thirds of their steps under one shared scale.
pub fn activation_groups(maxima: &[f32]) -> Vec<Vec<usize>> {
    let n = maxima.len();
    let all: Vec<usize> = (0..n).collect();
    let mut order = all.clone();
    order.sort_by(|&a, &b| maxima[a].total_cmp(&maxima[b]).then(a.cmp(&b)));
    let Some(&top) = order.last() else {
        return vec![all];
    };
    let top = maxima[top];
    let shared = n as f32 * top * top;
    // Channels order[..k] form the low group, scale maxima[order[k - 1]].
    let best = (1..n)
        .map(|k| {
            let low = maxima[order[k - 1]];
            (k, k as f32 * low * low + (n - k) as f32 * top * top)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1));
    match best {
        Some((k, noise)) if noise * ACTIVATION_SPLIT_GAIN <= shared => {
            let mut low = order[..k].to_vec();
            let mut high = order[k..].to_vec();
            low.sort_unstable();
            high.sort_unstable();
            vec![low, high]
        }
        _ => vec![all],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn per_column_round_trip_is_within_half_a_step() {
        let w = [0.5f32, -1.0, 0.25, 0.1, -0.5, 2.0];
        let (q, s) = per_column_u8(&w, 3, 2);
        assert_eq!(s.len(), 2);
        assert!(
            (s[1] - 2.0 / 127.0).abs() < 1e-9,
            "column max 2.0 → scale 2/127"
        );
        for r in 0..3 {
            for c in 0..2 {
                let back = (f32::from(q[r * 2 + c]) - 128.0) * s[c];
                assert!((back - w[r * 2 + c]).abs() <= s[c] / 2.0 + 1e-7);
            }
        }
    }

    #[test]
    fn the_residual_part_brings_each_weight_within_half_its_own_step() {
        // Row 0 max 1.0: step 1/127; 0.3 → 38 steps = 0.29921 (7.9e-4 off), −0.77 → −98 steps
        // (1.7e-3 off), 0.001 → 0 (1e-3 off). Row 1 all zero: residual 0, scale 1, all 128.
        let w = [1.0f32, 0.3, -0.77, 0.001, 0.0, 0.0, 0.0, 0.0];
        let (q, s) = per_row_u8(&w, 2, 4);
        let (qr, sr) = per_row_u8_residual(&w, 4, &q, &s);
        assert_eq!(sr[1], 1.0);
        assert!(qr[4..].iter().all(|&v| v == 128));
        assert!(sr[0] <= s[0] / 2.0 / 127.0 + 1e-9, "{} vs {}", sr[0], s[0]);
        let back = |n: usize| {
            let r = n / 4;
            (f32::from(q[n]) - 128.0) * s[r] + (f32::from(qr[n]) - 128.0) * sr[r]
        };
        for n in 0..8 {
            let one = ((f32::from(q[n]) - 128.0) * s[n / 4] - w[n]).abs();
            let two = (back(n) - w[n]).abs();
            assert!(two <= sr[n / 4].min(s[n / 4]) / 2.0 + 1e-7, "{n}: {two}");
            assert!(two <= one, "{n}: {two} > {one}");
        }
        assert!((back(1) - 0.3).abs() < 1e-5 && (back(3) - 0.001).abs() < 1e-5);
    }

    #[test]
    fn all_zero_rows_do_not_divide_by_zero() {
        let (q, s) = per_row_u8(&[0.0; 8], 2, 4);
        assert_eq!(s, vec![1.0, 1.0]);
        assert!(q.iter().all(|&v| v == 128));
    }

    #[test]
    fn one_outlier_channel_gets_a_group_of_its_own() {
        // 31 channels at 2.0 and one at 8.6: 31·2² + 8.6² = 198 against 32·8.6² = 2367.
        let mut m = vec![2.0f32; 32];
        m[17] = 8.6;
        let g = activation_groups(&m);
        assert_eq!(g.len(), 2);
        assert_eq!(g[1], vec![17]);
        assert_eq!(g[0], (0..32).filter(|&c| c != 17).collect::<Vec<_>>());
    }

    #[test]
    #[allow(clippy::approx_constant)] // 3.14 is a measured maximum, not π
    fn even_ranges_keep_one_group() {
        // The second conv layer after FiLM of sessions 17–22's runs/demo, as calibrated on
        // data/big3200: its best split (20 channels up to 2.32 and 12 up to 3.7) cuts the
        // noise 1.73×.
        let m = [
            0.78f32, 0.9, 0.93, 1.09, 1.11, 1.12, 1.34, 1.34, 1.41, 1.49, 1.49, 1.54, 1.55, 1.75,
            1.85, 1.9, 2.06, 2.06, 2.1, 2.11, 2.32, 2.55, 2.63, 2.71, 2.72, 2.8, 2.97, 3.04, 3.14,
            3.21, 3.41, 3.7,
        ];
        assert_eq!(activation_groups(&m), vec![(0..32).collect::<Vec<_>>()]);
        assert_eq!(activation_groups(&[1.0]), vec![vec![0]]);
        assert_eq!(activation_groups(&[]), vec![Vec::<usize>::new()]);
    }

    #[test]
    fn the_split_is_made_where_it_cuts_the_noise_most() {
        // Maxima 1, 4, 1, 10, 4, 1: low = the three 1s costs 3·1 + 3·100 = 303, low = the
        // five up to 4 costs 5·16 + 100 = 180, one shared scale 6·100 = 600: the five and {3}.
        let m = [1.0f32, 4.0, 1.0, 10.0, 4.0, 1.0];
        assert_eq!(activation_groups(&m), vec![vec![0, 1, 2, 4, 5], vec![3]]);
        // 2, 2, 2, 3: the best split (3·4 + 9 = 21 against 36) cuts the noise 1.7×, not 2×.
        assert_eq!(
            activation_groups(&[2.0, 2.0, 2.0, 3.0]),
            vec![vec![0, 1, 2, 3]]
        );
    }
}
