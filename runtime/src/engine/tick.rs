//! The tick of `dynamind_firmware_config::model` (module docs, steps 1–5), written once for every
//! backend: the rings, the running fusion sums, when the reason graph runs, the ensemble of action
//! chunks and what is fed back.
//! A backend ([`Graphs`]: tract in [`super::Engine`], ONNX Runtime in the peer) only moves the
//! rings into its input tensors and runs a graph, so the two engines cannot drift apart.
//!
//! Everything is sized at construction; [`TickState::step`] allocates nothing.

use super::Ring;
use dynamind_firmware_config::model::{
    FUSION_EPS, ModelSpec, Variant, Weighting, ensemble, gripper_fed_back, joint_command,
};
use dynamind_firmware_config::{MAX_JOINTS, instruction};
use std::time::Instant;

/// The bundle's three graphs as one backend runs them. Each call writes its inputs from the
/// arguments (rings left-aligned with [`Ring::copy_left_aligned`], masks with [`fill_mask`]) and
/// its outputs into the given buffers.
pub trait Graphs {
    /// The backend's error.
    type Error;
    /// Takes the instruction embedding `q` (the reason graph's constant input for an episode).
    fn set_instruction(&mut self, q: &[f32]) -> Result<(), Self::Error>;
    /// frame: `image` (u8 RGB `[3, H, W]`) → `embedding` (`D`); returns the FrameScorer's `w_t`.
    fn frame(&mut self, image: &[u8], embedding: &mut [f32]) -> Result<f32, Self::Error>;
    /// reason: the dynamics ring (and its mask) → `goal` (`D`).
    fn reason(&mut self, dynamics: &Ring, goal: &mut [f32]) -> Result<(), Self::Error>;
    /// act: goal, frame and action rings (and the frames' mask) → `chunk`, the graph's one output
    /// (`k·A`, `k = ModelSpec::action_chunk`: `action`, or `action_chunk` when `k > 1`).
    fn act(
        &mut self,
        goal: &[f32],
        frames: &Ring,
        actions: &Ring,
        chunk: &mut [f32],
    ) -> Result<(), Self::Error>;
}

/// Where the goal token of the current tick came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GoalSource {
    /// The reason graph ran this tick.
    Reasoned,
    /// The goal predicted at an earlier tick (no window closed).
    Held,
    /// The instruction embedding (language-goal variant).
    Instruction,
    /// Zeros (behaviour-cloning variant).
    Zeros,
}

impl GoalSource {
    /// Lower-case name for traces.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Reasoned => "reasoned",
            Self::Held => "held",
            Self::Instruction => "instruction",
            Self::Zeros => "zeros",
        }
    }
}

/// What one [`TickState::step`] did (times in µs, f64 for sub-µs resolution).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct TickReport {
    /// Tick index since the last reset.
    pub tick: u64,
    /// The weight fused for this frame (1.0 under equal weighting).
    pub score: f32,
    /// True if a fusion window closed at this tick.
    pub window_closed: bool,
    /// Windows held in the dynamics ring.
    pub windows: usize,
    /// Where the goal came from (`None` before the first step).
    pub goal_source: Option<GoalSource>,
    /// Time in the frame graph.
    pub frame_us: f64,
    /// Time in the reason graph (0 if it did not run).
    pub reason_us: f64,
    /// Time in the act graph.
    pub act_us: f64,
}

/// The inference state carried from tick to tick for one episode.
pub struct TickState {
    variant: Variant,
    equal_weighting: bool,
    window: usize,
    /// Instruction embedding `q`.
    instruction: Box<[f32]>,
    frames: Ring,
    actions: Ring,
    dynamics: Ring,
    /// Running fusion sums: Σ w·e, Σ w, frames in the open window.
    sum_e: Box<[f32]>,
    sum_w: f32,
    in_window: usize,
    goal: Box<[f32]>,
    /// The act graph's outputs of the last `min(t, k)` ticks (`k·A` each, `k = action_chunk`).
    chunks: Ring,
    /// This tick's action: [`ensemble`] of `chunks` (with `k = 1` the act graph's output).
    action: Box<[f32]>,
    /// The joint command of `action` (step 5), then the gripper logit.
    command: Box<[f32]>,
    horizon: u8,
    tick: u64,
}

impl TickState {
    /// Rings and sums sized for `spec` (the only allocations the tick ever makes).
    pub fn new(spec: &ModelSpec) -> Self {
        let d = usize::from(spec.embed_dim);
        let a = spec.action_dim();
        let l = usize::from(spec.context);
        let k = usize::from(spec.action_chunk.max(1));
        Self {
            variant: spec.variant,
            equal_weighting: spec.weighting == Weighting::Equal,
            window: usize::from(spec.window),
            instruction: vec![0.0; d].into_boxed_slice(),
            frames: Ring::new(l, d),
            actions: Ring::new(l, a),
            dynamics: Ring::new(usize::from(spec.max_windows), d),
            sum_e: vec![0.0; d].into_boxed_slice(),
            sum_w: 0.0,
            in_window: 0,
            goal: vec![0.0; d].into_boxed_slice(),
            chunks: Ring::new(k, spec.act_output_dim()),
            action: vec![0.0; a].into_boxed_slice(),
            command: vec![0.0; a].into_boxed_slice(),
            horizon: spec.action_horizon,
            tick: 0,
        }
    }

    /// Starts an episode: clears the rings and sums and hands `q = encode(text)` to the backend.
    pub fn reset<G: Graphs>(&mut self, graphs: &mut G, text: &str) -> Result<(), G::Error> {
        instruction::encode(text, &mut self.instruction);
        self.frames.clear();
        self.actions.clear();
        self.dynamics.clear();
        self.chunks.clear();
        self.sum_e.fill(0.0);
        self.sum_w = 0.0;
        self.in_window = 0;
        self.goal.fill(0.0);
        self.tick = 0;
        graphs.set_instruction(&self.instruction)
    }

    /// The goal token the last act ran on.
    pub fn goal(&self) -> &[f32] {
        &self.goal
    }

    /// The action of the last step (zeros before the first): the act graph's output, or with
    /// `action_chunk > 1` the mean of every chunk's prediction for the tick ([`ensemble`]).
    pub fn action(&self) -> &[f32] {
        &self.action
    }

    /// The command of the last step (zeros before the first): joint commands (rad), then the
    /// gripper logit.
    pub fn command(&self) -> &[f32] {
        &self.command
    }

    /// The spec's `action_horizon`.
    pub fn horizon(&self) -> u8 {
        self.horizon
    }

    /// Whether `last` can be stepped from: one finite value per joint.
    pub fn fits_last(&self, last: &[f32]) -> bool {
        last.len() + 1 == self.command.len() && last.iter().all(|v| v.is_finite())
    }

    /// The joint command to step from when the caller gives none: this state's own previous
    /// command, copied into `out`, returning the joint count. `None` at an episode's first tick of
    /// an `action_horizon > 1` model, which needs the arm's measured position instead.
    pub fn own_last(&self, out: &mut [f32; MAX_JOINTS]) -> Option<usize> {
        if self.horizon > 1 && self.tick == 0 {
            return None;
        }
        let j = (self.command.len() - 1).min(MAX_JOINTS);
        out[..j].copy_from_slice(&self.command[..j]);
        Some(j)
    }

    /// One control tick on `image`, stepping from `last`: the joint command sent before this tick
    /// (at an episode's first tick the measured joint positions). After the first tick it is
    /// also the previous action slot's joints, so a command the safety filter clamped enters the
    /// history as sent; with `action_horizon > 1` the command steps from it. Returns the command:
    /// joint commands in rad, then the gripper logit.
    pub fn step<G: Graphs>(
        &mut self,
        graphs: &mut G,
        image: &[u8],
        last: &[f32],
        report: &mut TickReport,
    ) -> Result<&[f32], G::Error> {
        *report = TickReport {
            tick: self.tick,
            ..TickReport::default()
        };

        // 0. The previous tick's action slot holds what was sent, `last`: the safety filter may
        // have clamped this state's own command (with nothing in between they are equal).
        let g = self.command.len() - 1;
        if self.tick > 0
            && let Some(slot) = self.actions.newest_mut()
        {
            slot[..g].copy_from_slice(last);
        }

        // 1. frame → e_t, w_t, straight into a new slot of the frame ring.
        let t0 = Instant::now();
        let score = graphs.frame(image, self.frames.push())?;
        report.frame_us = us(t0);
        // The action slot of the newest frame holds zeros until the act graph decides it.
        self.actions.push();
        let w = if self.equal_weighting { 1.0 } else { score };
        report.score = w;

        // 2. fusion (eq. 2) with running sums.
        let e_t = self.frames.newest().unwrap_or(&[]);
        for (s, e) in self.sum_e.iter_mut().zip(e_t) {
            *s += w * e;
        }
        self.sum_w += w;
        self.in_window += 1;
        if self.in_window == self.window {
            let denom = self.sum_w.max(FUSION_EPS);
            for (h, s) in self.dynamics.push().iter_mut().zip(self.sum_e.iter()) {
                *h = s / denom;
            }
            self.sum_e.fill(0.0);
            self.sum_w = 0.0;
            self.in_window = 0;
            report.window_closed = true;
        }
        report.windows = self.dynamics.len();

        // 3. the goal: reason at t = 0 and whenever a window closed; held in between.
        report.goal_source = Some(match self.variant {
            Variant::Bc => GoalSource::Zeros,
            Variant::LanguageGoal => {
                self.goal.copy_from_slice(&self.instruction);
                GoalSource::Instruction
            }
            Variant::Dynamind if self.tick == 0 || report.window_closed => {
                let t0 = Instant::now();
                graphs.reason(&self.dynamics, &mut self.goal)?;
                report.reason_us = us(t0);
                GoalSource::Reasoned
            }
            Variant::Dynamind => GoalSource::Held,
        });

        // 4. act on [g, e_0, a_0, …] from the rings, into a new slot of the chunk ring (the
        // oldest of k dropped); the tick's action is the mean of every kept chunk's prediction
        // for it.
        let t0 = Instant::now();
        let chunk = self.chunks.push();
        graphs.act(&self.goal, &self.frames, &self.actions, chunk)?;
        report.act_us = us(t0);
        let kept = self.chunks.len();
        ensemble(
            (0..kept).rev().map(|i| self.chunks.row(i)),
            &mut self.action,
        );

        // 5. the command (1/H of the way from `last`), fed back with the gripper as 1.0/0.0.
        joint_command(&self.action, last, self.horizon, &mut self.command[..g]);
        self.command[g] = self.action[g];
        if let Some(slot) = self.actions.newest_mut() {
            slot.copy_from_slice(&self.command);
            slot[g] = gripper_fed_back(self.action[g]);
        }
        self.tick += 1;
        Ok(&self.command)
    }
}

/// 1.0 for the first `valid` slots, 0.0 after.
pub fn fill_mask(mask: &mut [f32], valid: usize) {
    for (i, m) in mask.iter_mut().enumerate() {
        *m = if i < valid { 1.0 } else { 0.0 };
    }
}

fn us(t0: Instant) -> f64 {
    t0.elapsed().as_secs_f64() * 1e6
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A backend with arithmetic graphs, so every tick's inputs can be checked by hand.
    #[derive(Default)]
    struct Fake {
        q0: f32,
        reasons: Vec<(u64, Vec<f32>)>,
        acts: Vec<(Vec<f32>, Vec<f32>)>,
        /// The action ring's first joint column at each act.
        joints: Vec<Vec<f32>>,
        n: u64,
        /// Write chunk value `i` of act call `n` (from 1) as `100·n + i` instead.
        ramp: bool,
    }

    impl Graphs for Fake {
        type Error = ();
        fn set_instruction(&mut self, q: &[f32]) -> Result<(), ()> {
            self.q0 = q[0];
            Ok(())
        }
        fn frame(&mut self, image: &[u8], e: &mut [f32]) -> Result<f32, ()> {
            e.fill(f32::from(image[0]));
            // Weights 1, 0.5, 1, 0.5, … so fusion is visibly weighted.
            Ok(if image[0] % 2 == 1 { 1.0 } else { 0.5 })
        }
        fn reason(&mut self, dynamics: &Ring, goal: &mut [f32]) -> Result<(), ()> {
            let rows: Vec<f32> = (0..dynamics.len()).map(|i| dynamics.row(i)[0]).collect();
            self.reasons.push((self.n, rows));
            goal.fill(100.0 + dynamics.len() as f32);
            Ok(())
        }
        fn act(
            &mut self,
            goal: &[f32],
            frames: &Ring,
            actions: &Ring,
            out: &mut [f32],
        ) -> Result<(), ()> {
            self.n += 1;
            let f: Vec<f32> = (0..frames.len()).map(|i| frames.row(i)[0]).collect();
            let a: Vec<f32> = (0..actions.len()).map(|i| actions.row(i)[1]).collect();
            self.acts.push((f, a));
            self.joints
                .push((0..actions.len()).map(|i| actions.row(i)[0]).collect());
            if self.ramp {
                for (i, v) in out.iter_mut().enumerate() {
                    *v = 100.0 * self.n as f32 + i as f32;
                }
                return Ok(());
            }
            out.fill(goal[0]);
            // Gripper logit alternates sign: fed back as 1.0 / 0.0.
            let last = out.len() - 1;
            out[last] = if self.n % 2 == 1 { 3.0 } else { -3.0 };
            Ok(())
        }
    }

    fn spec() -> ModelSpec {
        let mut s = ModelSpec::demo();
        s.embed_dim = 2;
        s.window = 2;
        s.context = 3;
        s.max_windows = 2;
        s.joints = 1;
        s.action_chunk = 1;
        s
    }

    #[test]
    fn a_chunked_tick_acts_on_the_mean_of_every_chunk_predicting_it() {
        // k = 3, A = 2: act call n writes its chunk as 100·n + i, so action o of the chunk of n
        // is 100·n + 2·o + v. At tick t (call t + 1) the action is the mean over the chunks of the
        // last min(t + 1, 3) ticks of their action for t: by hand below.
        let mut spec = spec();
        spec.action_chunk = 3;
        let mut st = TickState::new(&spec);
        let mut g = Fake {
            ramp: true,
            ..Fake::default()
        };
        st.reset(&mut g, "x").unwrap();
        let mut rep = TickReport::default();
        let mut got = Vec::new();
        let mut last = [0.0f32];
        for px in 1..=5u8 {
            let c = st.step(&mut g, &[px], &last, &mut rep).unwrap().to_vec();
            assert_eq!(c[0], st.action()[0], "H = 1: the mean is sent");
            last[0] = c[0];
            got.push(st.action().to_vec());
        }
        let want = [
            [100.0, 101.0],                                 // the first chunk alone
            [(200.0 + 102.0) / 2.0, (201.0 + 103.0) / 2.0], // calls 2 and 1
            [(300.0 + 202.0 + 104.0) / 3.0, (301.0 + 203.0 + 105.0) / 3.0], // 3, 2, 1
            [(400.0 + 302.0 + 204.0) / 3.0, (401.0 + 303.0 + 205.0) / 3.0], // 4, 3, 2
            [(500.0 + 402.0 + 304.0) / 3.0, (501.0 + 403.0 + 305.0) / 3.0], // 5, 4, 3
        ];
        assert_eq!(got, want);
        // The action ring holds the sent means, the gripper as its decision.
        assert_eq!(g.joints[4], vec![got[2][0], got[3][0], 0.0]);
        assert_eq!(g.acts[4].1, vec![1.0, 1.0, 0.0]);
        // A reset forgets the chunks: the next tick is its own chunk's first action.
        st.reset(&mut g, "x").unwrap();
        st.step(&mut g, &[1], &[0.0], &mut rep).unwrap();
        assert_eq!(st.action(), [600.0, 601.0]);
    }

    #[test]
    fn fusion_reason_schedule_and_feedback_follow_the_model_docs() {
        let spec = spec();
        let mut st = TickState::new(&spec);
        let mut g = Fake::default();
        st.reset(&mut g, "pick the red block").unwrap();
        let mut rep = TickReport::default();
        for px in 1..=5u8 {
            st.step(&mut g, &[px], &[0.0], &mut rep).unwrap();
        }
        // Windows close at ticks 1 and 3: h = (1·1 + 0.5·2)/1.5 and (1·3 + 0.5·4)/1.5.
        let (h1, h2) = (2.0 / 1.5, 5.0 / 1.5);
        assert_eq!(
            g.reasons.len(),
            3,
            "reason at t = 0 and at each closed window"
        );
        assert_eq!(g.reasons[0], (0, vec![]));
        assert_eq!(g.reasons[1].1, vec![h1]);
        assert_eq!(g.reasons[2].1, vec![h1, h2]);
        // The frame ring keeps the newest 3; the newest frame's action slot is zero during act,
        // earlier slots hold the fed-back joint target (the held goal 100 + windows).
        assert_eq!(g.acts[4].0, vec![3.0, 4.0, 5.0]);
        assert_eq!(
            g.acts[4].1,
            vec![1.0, 0.0, 0.0],
            "gripper fed back as 1.0 / 0.0"
        );
        assert_eq!(rep.tick, 4);
        assert_eq!(rep.goal_source, Some(GoalSource::Held));
        assert_eq!(st.goal()[0], 102.0);
        assert!(g.q0 != 0.0, "the instruction reached the backend");
        // A reset forgets everything: the next tick reasons on an empty ring again.
        st.reset(&mut g, "pick the red block").unwrap();
        st.step(&mut g, &[1], &[0.0], &mut rep).unwrap();
        assert_eq!(g.reasons.last().unwrap().1, Vec::<f32>::new());
        assert_eq!(g.acts.last().unwrap().0, vec![1.0]);
    }

    #[test]
    fn a_horizon_steps_one_h_th_of_the_way_and_feeds_the_command_back() {
        // The fake act graph outputs the goal (100 + windows) as the joint target. With H = 4
        // the command moves a quarter of the way from the last command each tick, and the ring
        // holds the commands, not the raw targets.
        let mut spec = spec();
        spec.action_horizon = 4;
        let mut st = TickState::new(&spec);
        let mut g = Fake::default();
        st.reset(&mut g, "x").unwrap();
        let mut rep = TickReport::default();
        let mut last = [20.0f32];
        let mut sent = Vec::new();
        for px in 1..=3u8 {
            let c = st.step(&mut g, &[px], &last, &mut rep).unwrap();
            sent.push(c[0]);
            last[0] = c[0];
        }
        // Targets 100, 101 (window closed at tick 1), 101.
        let c0 = 20.0 + (100.0 - 20.0) / 4.0;
        let c1 = c0 + (101.0 - c0) / 4.0;
        let c2 = c1 + (101.0 - c1) / 4.0;
        assert_eq!(sent, vec![c0, c1, c2]);
        assert_eq!(
            st.action()[0],
            101.0,
            "the raw output is kept for parity checks"
        );
        assert_eq!(g.joints[2], vec![c0, c1, 0.0], "commands fed back");
        // H = 1: the command is the output itself, whatever `last` is.
        let mut st1 = TickState::new(&self::spec());
        st1.reset(&mut g, "x").unwrap();
        assert_eq!(st1.step(&mut g, &[1], &[20.0], &mut rep).unwrap()[0], 100.0);
    }

    #[test]
    fn the_action_ring_holds_what_was_sent_not_what_was_asked() {
        // The fake asks for 100 every tick; the safety filter lets only 0.08 through, and the
        // next tick is stepped from that. The act graph must see 0.08 as the action taken, for
        // every horizon, since that is where the arm was sent.
        for h in [1u8, 4] {
            let mut spec = spec();
            spec.action_horizon = h;
            let mut st = TickState::new(&spec);
            let mut g = Fake::default();
            st.reset(&mut g, "x").unwrap();
            let mut rep = TickReport::default();
            let asked = st.step(&mut g, &[1], &[0.0], &mut rep).unwrap()[0];
            assert!(asked > 20.0, "H = {h}: asked {asked}");
            st.step(&mut g, &[2], &[0.08], &mut rep).unwrap();
            st.step(&mut g, &[3], &[0.16], &mut rep).unwrap();
            assert_eq!(g.joints[1], vec![0.08, 0.0], "H = {h}");
            assert_eq!(g.joints[2], vec![0.08, 0.16, 0.0], "H = {h}");
        }
    }

    #[test]
    fn equal_weighting_ignores_the_score() {
        let mut spec = spec();
        spec.weighting = Weighting::Equal;
        let mut st = TickState::new(&spec);
        let mut g = Fake::default();
        st.reset(&mut g, "x").unwrap();
        let mut rep = TickReport::default();
        st.step(&mut g, &[1], &[0.0], &mut rep).unwrap();
        st.step(&mut g, &[2], &[0.0], &mut rep).unwrap();
        assert_eq!(g.reasons[1].1, vec![1.5], "plain mean of 1 and 2");
        assert_eq!(rep.score, 1.0);
    }
}
