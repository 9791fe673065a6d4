//! Loading built graphs in tract, running golden cases through them and timing them.

use crate::ExportError;
use crate::golden::{Case, Value};
use dynamind_firmware_config::model::{GraphRole, ModelSpec, gripper_closes};
use std::sync::Arc;
use std::time::Instant;
use tract_onnx::prelude::*;

/// A graph optimised and ready to run.
pub type Plan = Arc<TypedRunnableModel>;

/// Lower-case role name.
pub fn role_name(role: GraphRole) -> &'static str {
    match role {
        GraphRole::Frame => "frame",
        GraphRole::Reason => "reason",
        GraphRole::Act => "act",
    }
}

fn terr(role: GraphRole) -> impl Fn(anyhow::Error) -> ExportError {
    move |e| ExportError::Tract {
        graph: role_name(role),
        message: format!("{e:#}"),
    }
}

/// Load ONNX bytes the way the runtime does: `model_for_read → into_optimized → into_runnable`.
pub fn load(role: GraphRole, onnx: &[u8]) -> Result<Plan, ExportError> {
    let mut r = onnx;
    let model = tract_onnx::onnx()
        .model_for_read(&mut r)
        .map_err(terr(role))?;
    model
        .into_optimized()
        .map_err(terr(role))?
        .into_runnable()
        .map_err(terr(role))
}

/// A case's inputs as tract values shaped per `expected_io`.
pub fn inputs(spec: &ModelSpec, role: GraphRole, case: &Case) -> Result<TVec<TValue>, ExportError> {
    let (infos, _) = spec.expected_io(role);
    infos
        .iter()
        .zip(&case.inputs)
        .map(|(info, v)| {
            let t = match v {
                Value::U8(d) => Tensor::from_shape(&info.shape, d),
                Value::F32(d) => Tensor::from_shape(&info.shape, d),
            };
            t.map(|t| t.into_tvalue()).map_err(terr(role))
        })
        .collect()
}

/// Run one case; outputs flat, in graph order.
pub fn run(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    case: &Case,
) -> Result<Vec<Vec<f32>>, ExportError> {
    let out = plan.run(inputs(spec, role, case)?).map_err(terr(role))?;
    out.iter()
        .map(|t| {
            t.to_plain_array_view::<f32>()
                .map(|v| v.iter().copied().collect())
                .map_err(terr(role))
        })
        .collect()
}

/// `|got − want|`, infinite where `got` is NaN or infinite, so that a bound compared with `>`
/// refuses it.
fn abs_error(got: f32, want: f32) -> f32 {
    if got.is_finite() {
        (got - want).abs()
    } else {
        f32::INFINITY
    }
}

/// Error statistics of one output over all cases.
#[derive(Debug, Clone, PartialEq)]
pub struct OutputError {
    /// Output name.
    pub name: String,
    /// Largest absolute difference.
    pub max_abs: f32,
    /// Mean absolute difference.
    pub mean_abs: f32,
}

/// What running all golden cases of one graph gave.
#[derive(Debug, Clone)]
pub struct Parity {
    /// Per output.
    pub outputs: Vec<OutputError>,
    /// For the act graph: fraction of gripper decisions (`logit > 0`) that match, one per case
    /// and action of its chunk (`ModelSpec::action_chunk`).
    pub gripper_agreement: Option<f32>,
}

/// Run every case and compare with its expected outputs.
pub fn parity(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    cases: &[Case],
) -> Result<Parity, ExportError> {
    let (_, outs) = spec.expected_io(role);
    let mut max = vec![0f32; outs.len()];
    let mut sum = vec![0f64; outs.len()];
    let mut count = vec![0usize; outs.len()];
    let (mut agree, mut decisions) = (0usize, 0usize);
    for case in cases {
        let got = run(plan, spec, role, case)?;
        for (o, (g, want)) in got.iter().zip(&case.outputs).enumerate() {
            for (a, b) in g.iter().zip(want) {
                // A NaN must fail the gate, so it counts as infinite error.
                let d = abs_error(*a, *b);
                max[o] = max[o].max(d);
                sum[o] += f64::from(d);
                count[o] += 1;
            }
        }
        if role == GraphRole::Act {
            // Every action's gripper logit (one per action of a chunk, the last of each).
            fn grippers(v: &[f32], a: usize) -> impl Iterator<Item = &f32> {
                v.iter().skip(a - 1).step_by(a)
            }
            let a = spec.action_dim();
            for (&g, &w) in grippers(&got[0], a).zip(grippers(&case.outputs[0], a)) {
                agree += usize::from(gripper_closes(g) == gripper_closes(w));
                decisions += 1;
            }
        }
    }
    Ok(Parity {
        outputs: outs
            .iter()
            .enumerate()
            .map(|(o, info)| OutputError {
                name: info.name.clone(),
                max_abs: max[o],
                mean_abs: (sum[o] / count[o].max(1) as f64) as f32,
            })
            .collect(),
        gripper_agreement: (role == GraphRole::Act).then(|| agree as f32 / decisions.max(1) as f32),
    })
}

/// Median wall time of `iters` runs of one case on a reused state, in microseconds.
pub fn median_latency_us(
    plan: &Plan,
    spec: &ModelSpec,
    role: GraphRole,
    case: &Case,
    iters: usize,
) -> Result<f64, ExportError> {
    let mut state = TypedSimpleState::new(plan).map_err(terr(role))?;
    let inp = inputs(spec, role, case)?;
    for _ in 0..3 {
        state.run(inp.clone()).map_err(terr(role))?;
    }
    let mut times = Vec::with_capacity(iters);
    for _ in 0..iters.max(1) {
        let t0 = Instant::now();
        state.run(inp.clone()).map_err(terr(role))?;
        times.push(t0.elapsed().as_secs_f64() * 1e6);
    }
    times.sort_by(f64::total_cmp);
    Ok(times[times.len() / 2])
}

/// How far a gripper switch of a bundle run end to end may sit from the golden's (ticks; a tick is
/// 50 ms at the demo arm's 20 Hz).
///
/// The arm sees the gripper logit only through its sign (the runtime's safety filter closes fully
/// at `> 0` and opens fully otherwise), and the logit swings through its whole range within a tick
/// or two at a grasp or a release, so a switch one tick early or late is a logit error of that
/// whole swing at one tick while every command but that one is the same. End to end the
/// gripper is therefore held to its switch timing at the switches and to the logit's value
/// everywhere else: see [`EndToEnd`].
pub const MAX_GRIPPER_SWITCH_SHIFT_TICKS: usize = 1;

/// The gripper logit's magnitude up to which [`EndToEnd`] compares its value on steady ticks:
/// both logits are clamped to `±GRIPPER_LOGIT_MARGIN` first (σ(4) = 0.982).
///
/// The value matters to the arm only as the margin to a switch, and beyond 4 it is a sure
/// decision: there, end to end, the int8 bundles' logit errors are at random (every int8 bundle
/// measured in session 27, at a window's close where the goal changes and the logit sits at
/// 12–14: 0.39 / 0.54 for session 24's demo model under two calibrations whose u8 clips are
/// 4–10 % apart, 0.52 / 0.74 for the 64-frame model, every other tick ≤ 0.3). Clamped, a
/// margin worn down from beyond 4 still counts (golden 13, bundle 1: an error of 3), a logit
/// error at 13 does not.
pub const GRIPPER_LOGIT_MARGIN: f32 = 4.0;

/// On many episodes against a reference bundle ([`EndToEnd::failures_against_reference`]): a
/// tick where the two gripper decisions differ is a flicker the reference itself was on the edge
/// of when its logit is within this of 0, and a disagreement otherwise. Measured on 400 recorded
/// demonstrations against the fp32 bundle (session 28): every differing tick of the int8 bundle
/// with residual conv weights had the fp32 logit within 0.33 of 0 (15 of 16 within 0.13); with
/// u8 conv weights two had it at −0.63 and −1.96 (a push grasped two ticks early).
pub const UNDECIDED_LOGIT: f32 = 0.5;

/// A bundle's actions on whole golden episodes, tick by tick, against the golden's (the bundle's
/// own outputs fed back through the rings, as the runtime runs it), split into what the arm
/// acts on:
/// - joint targets: the largest absolute error over every tick;
/// - gripper switches (where the decision `logit > 0` changes, from open before the first tick):
///   the bundle must switch as often as the golden in every episode, each switch at most
///   [`MAX_GRIPPER_SWITCH_SHIFT_TICKS`] from the golden's matching one;
/// - the gripper logit: the largest absolute error over the *steady* ticks, those with no switch
///   of either sequence within one tick (at a switch the timing bound above applies instead),
///   both logits clamped to ±[`GRIPPER_LOGIT_MARGIN`];
/// - gripper agreement: the fraction of ticks whose decision matches.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EndToEnd {
    /// Episodes compared.
    pub episodes: usize,
    /// Ticks compared.
    pub ticks: usize,
    /// Largest joint-target error (rad), with its (episode, tick).
    pub joint_max_abs: (f32, usize, usize),
    /// Largest gripper-logit error at a steady tick, both clamped to ±[`GRIPPER_LOGIT_MARGIN`],
    /// with its (episode, tick).
    pub steady_logit_max_abs: (f32, usize, usize),
    /// Largest gripper-logit error at any tick (switches included), with its (episode, tick).
    pub logit_max_abs: (f32, usize, usize),
    /// Ticks whose gripper decision matches the golden's.
    pub agreeing_ticks: usize,
    /// Golden gripper switches, over all episodes.
    pub switches: usize,
    /// Matched switches at a different tick than the golden's: (episode, golden tick, bundle tick).
    pub moved_switches: Vec<(usize, usize, usize)>,
    /// Largest distance (ticks) between a golden switch and the bundle's matching one.
    pub max_switch_shift: usize,
    /// Episodes whose switch counts differ: (episode, golden switches, bundle switches).
    pub unmatched: Vec<(usize, usize, usize)>,
    /// Bundle outputs that were NaN or infinite (the runtime holds the arm on one), any tick.
    pub non_finite: usize,
    /// Ticks whose gripper decision differs from the golden's: (episode, tick, golden logit,
    /// bundle logit).
    pub differing: Vec<(usize, usize, f32, f32)>,
}

/// Ticks at which the gripper decision (`logit > 0`) changes, starting open.
fn gripper_switches(logits: impl Iterator<Item = f32>) -> Vec<usize> {
    let mut closed = false;
    let mut at = Vec::new();
    for (t, l) in logits.enumerate() {
        if gripper_closes(l) != closed {
            closed = !closed;
            at.push(t);
        }
    }
    at
}

impl EndToEnd {
    /// Adds one episode: `golden` and `got` are its actions, tick-major, `action_dim` values per
    /// tick (joint targets, then the gripper logit). A non-finite output counts as infinite error.
    pub fn add_episode(&mut self, golden: &[f32], got: &[f32], action_dim: usize) {
        let e = self.episodes;
        let a = action_dim.max(1);
        let ticks = golden.len().min(got.len()) / a;
        let logit = |v: &[f32], t: usize| v[t * a + a - 1];
        let (sw_g, sw_b) = (
            gripper_switches((0..ticks).map(|t| logit(golden, t))),
            gripper_switches((0..ticks).map(|t| logit(got, t))),
        );
        let near_switch = |t: usize| sw_g.iter().chain(&sw_b).any(|&s| s.abs_diff(t) <= 1);
        let worse = |slot: &mut (f32, usize, usize), err: f32, t: usize| {
            if err > slot.0 {
                *slot = (err, e, t);
            }
        };
        for t in 0..ticks {
            for j in 0..a {
                let (g, b) = (golden[t * a + j], got[t * a + j]);
                self.non_finite += usize::from(!b.is_finite());
                let err = abs_error(b, g);
                if j + 1 < a {
                    worse(&mut self.joint_max_abs, err, t);
                } else {
                    worse(&mut self.logit_max_abs, err, t);
                    if !near_switch(t) {
                        let m = GRIPPER_LOGIT_MARGIN;
                        let clamped = abs_error(b.clamp(-m, m), g.clamp(-m, m));
                        worse(&mut self.steady_logit_max_abs, clamped, t);
                    }
                    if gripper_closes(b) == gripper_closes(g) {
                        self.agreeing_ticks += 1;
                    } else {
                        self.differing.push((e, t, g, b));
                    }
                }
            }
        }
        self.switches += sw_g.len();
        if sw_g.len() == sw_b.len() {
            for (g, b) in sw_g.iter().zip(&sw_b) {
                let d = g.abs_diff(*b);
                if d > 0 {
                    self.moved_switches.push((e, *g, *b));
                }
                self.max_switch_shift = self.max_switch_shift.max(d);
            }
        } else {
            self.unmatched.push((e, sw_g.len(), sw_b.len()));
        }
        self.episodes += 1;
        self.ticks += ticks;
    }

    /// [`Self::failures`] at the end-to-end bounds of an int8 bundle exported with `opts`: values
    /// within twice the per-graph gate (the error compounds through the rings), agreement within
    /// the per-graph gate. The runtime's `tests/demo_bundle.rs` holds the demo bundle to these.
    pub fn int8_failures(&self, opts: &crate::ExportOptions) -> Vec<String> {
        let (max_abs, min_agreement) = int8_bounds(opts);
        self.failures(max_abs, min_agreement)
    }

    /// [`Self::failures_against_reference`] at the int8 end-to-end bounds of
    /// [`Self::int8_failures`]. The runtime's `tests/demo_bundle.rs` holds the demo int8 bundle to
    /// these against the fp32 one on the sim expert's episodes.
    pub fn int8_failures_against_reference(&self, opts: &crate::ExportOptions) -> Vec<String> {
        let (max_abs, min_agreement) = int8_bounds(opts);
        self.failures_against_reference(max_abs, min_agreement)
    }

    /// Fraction of ticks whose gripper decision matches the golden's.
    pub fn gripper_agreement(&self) -> f32 {
        self.agreeing_ticks as f32 / self.ticks.max(1) as f32
    }

    /// Every failed bound, in words (empty: within all of them): no NaN or infinite output, joint
    /// targets and the steady gripper logit within `max_abs`, agreement at least
    /// `min_agreement`, every golden switch matched within [`MAX_GRIPPER_SWITCH_SHIFT_TICKS`].
    pub fn failures(&self, max_abs: f32, min_agreement: f32) -> Vec<String> {
        let mut out = Vec::new();
        // Written so that a NaN error fails too.
        let over = |v: f32| v.is_nan() || v > max_abs;
        if self.non_finite > 0 {
            out.push(format!("{} NaN or infinite outputs", self.non_finite));
        }
        let (j, je, jt) = self.joint_max_abs;
        if over(j) {
            out.push(format!(
                "joint-target error {j} rad at episode {je} tick {jt} (bound {max_abs})"
            ));
        }
        let (l, le, lt) = self.steady_logit_max_abs;
        if over(l) {
            out.push(format!(
                "gripper logit error {l} at episode {le} tick {lt}, no switch within a tick, both clamped to ±{GRIPPER_LOGIT_MARGIN} (bound {max_abs})"
            ));
        }
        if self.gripper_agreement() < min_agreement {
            out.push(format!(
                "gripper agreement {} (bound {min_agreement})",
                self.gripper_agreement()
            ));
        }
        for (e, g, b) in &self.unmatched {
            out.push(format!(
                "episode {e}: the golden switches the gripper {g} times, the bundle {b} times"
            ));
        }
        if self.max_switch_shift > MAX_GRIPPER_SWITCH_SHIFT_TICKS {
            out.push(format!(
                "a gripper switch moved {} ticks (bound {MAX_GRIPPER_SWITCH_SHIFT_TICKS})",
                self.max_switch_shift
            ));
        }
        out
    }

    /// [`Self::failures`] for many recorded episodes with a reference bundle's actions as the
    /// golden: an episode with a switch more or fewer fails only where some tick deciding
    /// differently is not a flicker at the reference's edge (its logit within
    /// [`UNDECIDED_LOGIT`] of 0); such a tick fails wherever it is. Every other bound as there.
    pub fn failures_against_reference(&self, max_abs: f32, min_agreement: f32) -> Vec<String> {
        // A NaN reference logit decides nothing it could be excused by.
        let sure = |g: f32| g.is_nan() || g.abs() > UNDECIDED_LOGIT;
        let decided = |e: usize| {
            self.differing
                .iter()
                .any(|&(de, _, g, _)| de == e && sure(g))
        };
        let strict = EndToEnd {
            unmatched: self
                .unmatched
                .iter()
                .copied()
                .filter(|&(e, _, _)| decided(e))
                .collect(),
            ..self.clone()
        };
        let mut out = strict.failures(max_abs, min_agreement);
        for &(e, t, g, b) in &self.differing {
            if sure(g) {
                out.push(format!(
                    "episode {e} tick {t}: the reference's gripper logit {g} decides, the bundle's {b} decides otherwise (undecided only within ±{UNDECIDED_LOGIT})"
                ));
            }
        }
        out
    }
}

/// The int8 end-to-end bounds `(max_abs, min_agreement)` of an export with `opts`: values within
/// twice the per-graph gate (the error compounds through the rings), agreement the per-graph gate.
fn int8_bounds(opts: &crate::ExportOptions) -> (f32, f32) {
    (
        2.0 * opts.int8_max_abs_error,
        opts.int8_min_gripper_agreement,
    )
}

impl std::fmt::Display for EndToEnd {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (j, je, jt) = self.joint_max_abs;
        let (s, se, st) = self.steady_logit_max_abs;
        let (l, le, lt) = self.logit_max_abs;
        write!(
            f,
            "{} episodes, {} ticks: joint-target error {j:.3e} rad (episode {je} tick {jt}); \
             gripper logit error {s:.3} at steady ticks within ±{GRIPPER_LOGIT_MARGIN} (episode \
             {se} tick {st}), {l:.3} at any, unclamped \
             (episode {le} tick {lt}); agreement {:.1}%; {} golden switches, moved (episode, \
             golden tick, bundle tick) {:?}, {} episode(s) with a missing or extra switch, {} \
             non-finite outputs",
            self.episodes,
            self.ticks,
            100.0 * self.gripper_agreement(),
            self.switches,
            self.moved_switches,
            self.unmatched.len(),
            self.non_finite
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Actions with two joints (held at 0.1, 0.2 rad) and the given gripper logits.
    fn actions(logits: &[f32]) -> Vec<f32> {
        logits.iter().flat_map(|&l| [0.1, 0.2, l]).collect()
    }

    const GOLDEN: [f32; 10] = [-6.0, -2.0, -5.0, -3.0, 3.0, 6.0, 6.0, 6.0, -3.0, -6.0];

    #[test]
    fn switches_are_counted_from_an_open_gripper() {
        assert_eq!(gripper_switches(GOLDEN.into_iter()), vec![4, 8]);
        assert_eq!(gripper_switches([1.0, 1.0, -1.0].into_iter()), vec![0, 2]);
        assert!(
            gripper_switches([0.0, -1.0].into_iter()).is_empty(),
            "0 is open"
        );
    }

    #[test]
    fn identical_actions_are_within_every_bound() {
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&GOLDEN), 3);
        assert_eq!((e.ticks, e.switches, e.moved_switches.len()), (10, 2, 0));
        assert_eq!(e.gripper_agreement(), 1.0);
        assert!(e.failures(0.5, 0.9).is_empty());
    }

    /// The bundle closes one tick late: a logit error of 5 at the golden's switch tick, which the
    /// timing bound covers; the steady ticks' error (0.4 at tick 1) is what the value bound sees.
    #[test]
    fn a_switch_one_tick_late_is_bounded_by_timing_not_by_its_logit_error() {
        let mut got = GOLDEN;
        got[4] = -2.0;
        got[1] = -1.6;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(
            (e.moved_switches.clone(), e.max_switch_shift),
            (vec![(0, 4, 5)], 1)
        );
        assert_eq!(e.logit_max_abs, (5.0, 0, 4));
        assert!((e.steady_logit_max_abs.0 - 0.4).abs() < 1e-6);
        assert_eq!(e.steady_logit_max_abs.2, 1);
        assert_eq!(e.agreeing_ticks, 9);
        assert!(
            e.failures(0.5, 0.9).is_empty(),
            "{:?}",
            e.failures(0.5, 0.9)
        );
        // The same error on a steady tick fails the value bound.
        assert_eq!(e.failures(0.3, 0.9).len(), 1);
    }

    /// Steady values are compared within ±4: an error between two sure decisions (6 and 5.2)
    /// is none, a margin worn down from 6 to 1 is 3, one from −2 to −0.5 is 1.5.
    #[test]
    fn steady_logits_are_compared_up_to_the_margin() {
        let mut got = GOLDEN;
        got[6] = 5.2;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(e.steady_logit_max_abs.0, 0.0, "{e}");
        assert!(
            (e.logit_max_abs.0 - 0.8).abs() < 1e-6,
            "unclamped at any tick"
        );
        got[6] = 1.0;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(e.steady_logit_max_abs, (3.0, 0, 6));
        assert_eq!(e.failures(0.5, 0.9).len(), 1);
        let mut got = GOLDEN;
        got[1] = -0.5;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(e.steady_logit_max_abs, (1.5, 0, 1));
    }

    #[test]
    fn a_switch_two_ticks_late_fails() {
        let mut got = GOLDEN;
        (got[4], got[5]) = (-2.0, -1.0);
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(e.max_switch_shift, 2);
        let f = e.failures(0.5, 0.0);
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(f[0].contains("moved 2 ticks"), "{f:?}");
    }

    /// A brief flip and back (a release and re-grasp the golden never makes) is two extra switches,
    /// whatever its timing.
    #[test]
    fn a_spurious_flip_is_an_extra_switch() {
        let mut got = GOLDEN;
        got[6] = -0.1;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert_eq!(e.unmatched, vec![(0, 2, 4)]);
        assert_eq!(e.failures(10.0, 0.0).len(), 1);
        // A missing release likewise.
        let mut held = GOLDEN;
        (held[8], held[9]) = (6.0, 6.0);
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&held), 3);
        assert_eq!(e.unmatched, vec![(0, 2, 1)], "{e}");
    }

    /// Against a reference bundle, a lone flip where the reference's logit is within
    /// `UNDECIDED_LOGIT` of 0 passes; the same flip where it is sure fails, and so does a switch
    /// two ticks off however undecided the reference was there.
    #[test]
    fn against_a_reference_only_flickers_at_its_edge_pass() {
        let reference = [-6.0, -2.0, -0.2, -3.0, 3.0, 6.0, 6.0, 6.0, -3.0, -6.0];
        let mut got = reference;
        got[2] = 0.1;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&reference), &actions(&got), 3);
        assert_eq!(e.unmatched, vec![(0, 2, 4)]);
        assert_eq!(e.differing, vec![(0, 2, -0.2, 0.1)]);
        assert_eq!(e.failures(10.0, 0.0).len(), 1);
        assert!(e.failures_against_reference(10.0, 0.0).is_empty(), "{e}");
        let mut sure = reference;
        sure[1] = 0.1;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&reference), &actions(&sure), 3);
        let f = e.failures_against_reference(10.0, 0.0);
        assert_eq!(f.len(), 2, "{f:?}");
        assert!(
            f[0].contains("episode 0: the golden switches the gripper 2 times"),
            "{f:?}"
        );
        assert!(
            f[1].contains("tick 1: the reference's gripper logit -2 decides"),
            "{f:?}"
        );
        // The grasp two ticks late, at reference logits of 0.3 and 0.4.
        let edge = [-6.0, -2.0, 0.3, 0.4, 3.0, 6.0, 6.0, 6.0, -3.0, -6.0];
        let mut late = edge;
        (late[2], late[3]) = (-0.1, -0.1);
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&edge), &actions(&late), 3);
        let f = e.failures_against_reference(10.0, 0.0);
        assert_eq!(f.len(), 1, "{f:?}");
        assert!(f[0].contains("moved 2 ticks"), "{f:?}");
    }

    #[test]
    fn joint_errors_and_nans_fail_the_value_bound() {
        let mut got = actions(&GOLDEN);
        got[3 * 7] += 0.6;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &got, 3);
        assert_eq!((e.joint_max_abs.1, e.joint_max_abs.2), (0, 7));
        assert_eq!(e.failures(0.5, 0.9).len(), 1);
        got[3 * 7] = f32::NAN;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &got, 3);
        assert_eq!(e.joint_max_abs.0, f32::INFINITY);
        assert_eq!(e.failures(0.5, 0.9).len(), 2, "{e}");
    }

    /// A NaN logit beside a switch decides "open" like the golden there and is off the steady
    /// ticks, yet it fails: the runtime would hold the arm on it.
    #[test]
    fn a_nan_logit_at_a_switch_fails() {
        let mut got = GOLDEN;
        got[3] = f32::NAN;
        let mut e = EndToEnd::default();
        e.add_episode(&actions(&GOLDEN), &actions(&got), 3);
        assert!(e.unmatched.is_empty() && e.moved_switches.is_empty(), "{e}");
        assert_eq!(e.steady_logit_max_abs.0, 0.0);
        let f = e.failures(0.5, 0.9);
        assert_eq!(f, vec!["1 NaN or infinite outputs".to_string()]);
    }
}
