//! The inference rings of `firmware-config`'s `model` module, steps 1–5, as plain `Vec`s: the
//! frame and action rings of `L` slots, the window sums of eq. 2 and the dynamics ring of `K`.
//! Shared by the fixture's golden generator (on the reference) and the `end_to_end` example (on
//! tract plans); the runtime's engine keeps its own preallocated rings.

use dynamind_firmware_config::model::{
    FUSION_EPS, ModelSpec, Variant, ensemble, gripper_fed_back, joint_command,
};
use std::collections::VecDeque;

/// One episode's rings.
pub struct Rings {
    d: usize,
    k: usize,
    l: usize,
    c: usize,
    a: usize,
    horizon: u8,
    variant: Variant,
    frames: VecDeque<Vec<f32>>,
    actions: VecDeque<Vec<f32>>,
    dynamics: VecDeque<Vec<f32>>,
    /// The act graph's outputs of the last `min(t, action_chunk)` ticks, oldest first.
    chunks: VecDeque<Vec<f32>>,
    chunk: usize,
    sum_e: Vec<f32>,
    sum_w: f32,
    in_window: usize,
    ticks: usize,
    last: Vec<f32>,
}

impl Rings {
    /// Empty rings for `spec`, the joint commands starting at `start_joints` (the measured joint
    /// positions at the episode's start).
    pub fn new(spec: &ModelSpec, start_joints: &[f32]) -> Rings {
        Rings {
            d: usize::from(spec.embed_dim),
            k: usize::from(spec.max_windows),
            l: usize::from(spec.context),
            c: usize::from(spec.window),
            a: spec.action_dim(),
            horizon: spec.action_horizon,
            variant: spec.variant,
            frames: VecDeque::new(),
            actions: VecDeque::new(),
            dynamics: VecDeque::new(),
            chunks: VecDeque::new(),
            chunk: usize::from(spec.action_chunk.max(1)),
            sum_e: vec![0.0; usize::from(spec.embed_dim)],
            sum_w: 0.0,
            in_window: 0,
            ticks: 0,
            last: start_joints.to_vec(),
        }
    }

    /// Steps 1–2: the tick's frame embedding and score into the rings (the action slot zero
    /// until [`Rings::feed_back`]) and the window sums; a window's fused dynamics `Σwe / Σw`
    /// (eq. 2) into the dynamics ring when it closes. Returns whether the reasoner runs this tick
    /// (DynaMind, at the first tick and at every window close).
    pub fn push_frame(&mut self, embedding: &[f32], score: f32) -> bool {
        if self.frames.len() == self.l {
            self.frames.pop_front();
            self.actions.pop_front();
        }
        self.frames.push_back(embedding.to_vec());
        self.actions.push_back(vec![0.0; self.a]);
        for (s, e) in self.sum_e.iter_mut().zip(embedding) {
            *s += score * e;
        }
        self.sum_w += score;
        self.in_window += 1;
        let mut closed = false;
        if self.in_window == self.c {
            let h: Vec<f32> = self
                .sum_e
                .iter()
                .map(|v| v / self.sum_w.max(FUSION_EPS))
                .collect();
            if self.dynamics.len() == self.k {
                self.dynamics.pop_front();
            }
            self.dynamics.push_back(h);
            self.sum_e.iter_mut().for_each(|v| *v = 0.0);
            (self.sum_w, self.in_window, closed) = (0.0, 0, true);
        }
        let first = self.ticks == 0;
        self.ticks += 1;
        self.variant == Variant::Dynamind && (first || closed)
    }

    /// The reason graph's `dynamics [K·D]` and `mask [K]`, left-aligned.
    pub fn reason_inputs(&self) -> (Vec<f32>, Vec<f32>) {
        let (d, k) = (self.d, self.k);
        let (mut dy, mut m) = (vec![0f32; k * d], vec![0f32; k]);
        for (i, h) in self.dynamics.iter().enumerate() {
            dy[i * d..(i + 1) * d].copy_from_slice(h);
            m[i] = 1.0;
        }
        (dy, m)
    }

    /// The act graph's `frames [L·D]`, `actions [L·A]` and `mask [L]`, left-aligned.
    pub fn act_inputs(&self) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
        let (d, l, a) = (self.d, self.l, self.a);
        let (mut fr, mut ac, mut m) = (vec![0f32; l * d], vec![0f32; l * a], vec![0f32; l]);
        for (i, (f, av)) in self.frames.iter().zip(&self.actions).enumerate() {
            fr[i * d..(i + 1) * d].copy_from_slice(f);
            ac[i * a..(i + 1) * a].copy_from_slice(av);
            m[i] = 1.0;
        }
        (fr, ac, m)
    }

    /// Step 4's end: keeps the act graph's output `chunk` (`action_chunk·A`) and returns the
    /// tick's action `[A]`, the ensemble of the kept chunks (with `action_chunk` 1, `chunk`).
    pub fn act_output(&mut self, chunk: &[f32]) -> Vec<f32> {
        if self.chunks.len() == self.chunk {
            self.chunks.pop_front();
        }
        self.chunks.push_back(chunk.to_vec());
        let mut action = vec![0f32; self.a];
        ensemble(self.chunks.iter().rev().map(Vec::as_slice), &mut action);
        action
    }

    /// Step 5: the tick's `action` ([`Rings::act_output`]) becomes its command (joints `1/H` of
    /// the way from the last command, the gripper as its decision), which fills the newest action
    /// slot.
    pub fn feed_back(&mut self, action: &[f32]) {
        let a = self.a;
        let mut fed = vec![0f32; a];
        joint_command(action, &self.last, self.horizon, &mut fed[..a - 1]);
        self.last.copy_from_slice(&fed[..a - 1]);
        fed[a - 1] = gripper_fed_back(action[a - 1]);
        if let Some(slot) = self.actions.back_mut() {
            *slot = fed;
        }
    }
}
