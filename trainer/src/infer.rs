//! Step-by-step inference exactly as `firmware-config/src/model.rs` (module docs) specifies and the
//! runtime does it: frame → fusion → reason (when a window closed) → act, with fixed-shape,
//! left-aligned rings and masks. `eval` and the golden file both run this code.
//!
//! It is batched over independent episodes (`N` rows) only to make evaluation affordable; each row
//! is computed exactly as a `[1, …]` graph call would be (no op mixes rows).

use crate::losses::{host, tensor};
use crate::model::{DynaMind, newest_slot_proprio, pick_per_row};
use crate::rng::Rng;
use burn::tensor::Device;
use dynamind_firmware_config::model::{
    FUSION_EPS, ModelSpec, Proprio, Variant, Weighting, ensemble, gripper_fed_back, joint_command,
};
use std::collections::VecDeque;

/// What one reason call saw and produced (for the golden file).
#[derive(Debug, Clone, Default)]
pub struct ReasonRecord {
    /// `instruction [D]`.
    pub instruction: Vec<f32>,
    /// `dynamics [K, D]`.
    pub dynamics: Vec<f32>,
    /// `dynamics_mask [K]`.
    pub dynamics_mask: Vec<f32>,
    /// `next_dynamics [D]`.
    pub next_dynamics: Vec<f32>,
}

/// Everything one tick of one episode fed to and got from the graphs (for the golden file).
#[derive(Debug, Clone, Default)]
pub struct TickRecord {
    /// u8 `[3, H, W]`.
    pub image: Vec<u8>,
    /// `embedding [D]`.
    pub embedding: Vec<f32>,
    /// `score` (the FrameScorer's output, whatever the weighting).
    pub score: f32,
    /// `goal [D]`.
    pub goal: Vec<f32>,
    /// `frames [L, D]`.
    pub frames: Vec<f32>,
    /// `actions [L, A]`.
    pub actions: Vec<f32>,
    /// `mask [L]`.
    pub mask: Vec<f32>,
    /// `proprio [L, J]`: the measured joints in the newest frame's slot, zeros elsewhere (empty
    /// without `ModelSpec::proprio`).
    pub proprio: Vec<f32>,
    /// `action [A]` (gripper as the logit): the act graph's output with `action_chunk` 1, else
    /// the mean of every chunk's prediction for this tick (`ModelSpec::action_chunk`).
    pub action: Vec<f32>,
    /// The act graph's output at the newest frame token, `[k, A]` (`k = action_chunk`; with
    /// `k = 1` the same as `action`).
    pub chunk: Vec<f32>,
    /// The command this tick sends and feeds back into the action ring: the joint command of
    /// `action` ([`joint_command`]) and the gripper as 1.0 (close) / 0.0 (open).
    pub command: Vec<f32>,
    /// The reason call made at this tick, if any.
    pub reason: Option<ReasonRecord>,
}

/// Per-episode state: the rings and running sums of the inference semantics.
#[derive(Debug, Clone)]
struct Row {
    q: Vec<f32>,
    frames: VecDeque<Vec<f32>>,
    actions: VecDeque<Vec<f32>>,
    dynamics: VecDeque<Vec<f32>>,
    sum_e: Vec<f32>,
    sum_w: f32,
    n: usize,
    goal: Vec<f32>,
    /// The joint command before this tick (the measured start positions before the first).
    last: Vec<f32>,
    t: usize,
    /// For `random_frame`: which frame of the current window counts.
    pick: usize,
    /// The act graph's last `min(t, k)` chunks `[k·A]`, oldest first (`k = action_chunk`).
    chunks: VecDeque<Vec<f32>>,
}

/// Batched step-by-step inference over `N` independent episodes.
pub struct Stepper<'m> {
    model: &'m DynaMind,
    spec: ModelSpec,
    device: Device,
    rows: Vec<Row>,
    rng: Rng,
}

impl<'m> Stepper<'m> {
    /// Start `instructions.len()` episodes (rings empty) from the measured joint positions
    /// `starts` (one `[joints]` row per episode). `seed` drives the random weightings.
    pub fn new(
        model: &'m DynaMind,
        spec: &ModelSpec,
        instructions: &[Vec<f32>],
        starts: &[Vec<f32>],
        device: &Device,
        seed: u64,
    ) -> Self {
        assert_eq!(instructions.len(), starts.len(), "one start per episode");
        let d = usize::from(spec.embed_dim);
        let mut rng = Rng::new(seed);
        let c = usize::from(spec.window);
        let rows = instructions
            .iter()
            .zip(starts)
            .map(|(q, start)| Row {
                q: q.clone(),
                frames: VecDeque::new(),
                actions: VecDeque::new(),
                dynamics: VecDeque::new(),
                sum_e: vec![0.0; d],
                sum_w: 0.0,
                n: 0,
                goal: vec![0.0; d],
                last: start.clone(),
                t: 0,
                pick: rng.below(c),
                chunks: VecDeque::new(),
            })
            .collect();
        Stepper {
            model,
            spec: spec.clone(),
            device: device.clone(),
            rows,
            rng,
        }
    }

    /// Teacher forcing (diagnostics): replace what row `i` fed back at its last tick — the action
    /// ring's newest slot by `slot` (`[A]`, gripper as 1.0 / 0.0; zeros = history dropped, as
    /// training's action dropout) and the command the next tick steps from by `last` (`[J]`).
    pub fn force_command(&mut self, i: usize, slot: &[f32], last: &[f32]) {
        let row = &mut self.rows[i];
        if let Some(s) = row.actions.back_mut() {
            s.copy_from_slice(slot);
        }
        row.last.copy_from_slice(last);
    }

    /// One control tick for every row: `images` is u8 `[N, 3, H, W]`, `joints` `[N, J]` the arm's
    /// measured joint positions at the tick (read only with `ModelSpec::proprio`). Returns the
    /// `N` actions (`[A]` each, gripper as the logit) and what each graph saw.
    pub fn step(&mut self, images: &[u8], joints: &[f32]) -> Vec<TickRecord> {
        let s = &self.spec;
        let (d, c, k, l, a) = (
            usize::from(s.embed_dim),
            usize::from(s.window),
            usize::from(s.max_windows),
            usize::from(s.context),
            s.action_dim(),
        );
        let (h, w) = (usize::from(s.image_height), usize::from(s.image_width));
        let n = self.rows.len();
        let px = 3 * h * w;
        assert_eq!(images.len(), n * px, "one [3, H, W] image per row");
        let j = a - 1;
        assert_eq!(joints.len(), n * j, "one [J] joint reading per row");
        let dev = &self.device;

        // 1. frame graph.
        let pixels = tensor(
            images.iter().map(|&p| f32::from(p)).collect(),
            [n, 3, h, w],
            dev,
        );
        let q: Vec<f32> = self.rows.iter().flat_map(|r| r.q.iter().copied()).collect();
        let e = self.model.encoder.forward(pixels, tensor(q, [n, d], dev));
        let score = self.model.scorer.forward(e.clone());
        let e_host = host(e);
        let score_host = host(score);

        let mut recs: Vec<TickRecord> = (0..n)
            .map(|i| TickRecord {
                image: images[i * px..(i + 1) * px].to_vec(),
                embedding: e_host[i * d..(i + 1) * d].to_vec(),
                score: score_host[i],
                ..Default::default()
            })
            .collect();

        // 2. fusion, pushing into the rings.
        let mut reason_rows = Vec::new();
        for (i, row) in self.rows.iter_mut().enumerate() {
            let e_t = &e_host[i * d..(i + 1) * d];
            if row.frames.len() == l {
                row.frames.pop_front();
                row.actions.pop_front();
            }
            row.frames.push_back(e_t.to_vec());
            row.actions.push_back(vec![0.0; a]);
            let w_t = match s.weighting {
                Weighting::Learned => score_host[i],
                Weighting::Equal => 1.0,
                Weighting::Random => self.rng.uniform(),
                Weighting::RandomFrame => f32::from(u8::from(row.n == row.pick)),
            };
            for (acc, &v) in row.sum_e.iter_mut().zip(e_t) {
                *acc += w_t * v;
            }
            row.sum_w += w_t;
            row.n += 1;
            let mut closed = false;
            if row.n == c {
                let den = row.sum_w.max(FUSION_EPS);
                let hv: Vec<f32> = row.sum_e.iter().map(|v| v / den).collect();
                if row.dynamics.len() == k {
                    row.dynamics.pop_front();
                }
                row.dynamics.push_back(hv);
                row.sum_e.iter_mut().for_each(|v| *v = 0.0);
                row.sum_w = 0.0;
                row.n = 0;
                row.pick = self.rng.below(c);
                closed = true;
            }
            if row.t == 0 || closed {
                reason_rows.push(i);
            }
        }

        // 3. reason graph (fixed K slots, left-aligned, output at the last valid token).
        match s.variant {
            Variant::Dynamind if !reason_rows.is_empty() => {
                let reasoner = self
                    .model
                    .reasoner
                    .as_ref()
                    .expect("dynamind variant has a reasoner");
                let r = reason_rows.len();
                let mut q = Vec::with_capacity(r * d);
                let mut dyn_in = vec![0.0; r * k * d];
                let mut mask = vec![0.0; r * k];
                let mut pos = Vec::with_capacity(r);
                for (j, &i) in reason_rows.iter().enumerate() {
                    let row = &self.rows[i];
                    q.extend_from_slice(&row.q);
                    for (slot, hv) in row.dynamics.iter().enumerate() {
                        dyn_in[(j * k + slot) * d..(j * k + slot + 1) * d].copy_from_slice(hv);
                        mask[j * k + slot] = 1.0;
                    }
                    pos.push(row.dynamics.len());
                }
                let preds = reasoner.forward(
                    tensor(q.clone(), [r, d], dev),
                    tensor(dyn_in.clone(), [r, k, d], dev),
                );
                let goal = host(pick_per_row(preds, &pos));
                for (j, &i) in reason_rows.iter().enumerate() {
                    let g = goal[j * d..(j + 1) * d].to_vec();
                    self.rows[i].goal = g.clone();
                    recs[i].reason = Some(ReasonRecord {
                        instruction: q[j * d..(j + 1) * d].to_vec(),
                        dynamics: dyn_in[j * k * d..(j + 1) * k * d].to_vec(),
                        dynamics_mask: mask[j * k..(j + 1) * k].to_vec(),
                        next_dynamics: g,
                    });
                }
            }
            Variant::Dynamind => {}
            Variant::Bc => self.rows.iter_mut().for_each(|r| r.goal = vec![0.0; d]),
            Variant::LanguageGoal => self.rows.iter_mut().for_each(|r| r.goal = r.q.clone()),
        }

        // 4. act graph.
        let mut goal = Vec::with_capacity(n * d);
        let mut frames = vec![0.0; n * l * d];
        let mut actions = vec![0.0; n * l * a];
        let mut mask = vec![0.0; n * l];
        let mut newest = Vec::with_capacity(n);
        for (i, row) in self.rows.iter().enumerate() {
            goal.extend_from_slice(&row.goal);
            for (slot, (f, u)) in row.frames.iter().zip(&row.actions).enumerate() {
                frames[(i * l + slot) * d..(i * l + slot + 1) * d].copy_from_slice(f);
                actions[(i * l + slot) * a..(i * l + slot + 1) * a].copy_from_slice(u);
                mask[i * l + slot] = 1.0;
            }
            newest.push(row.frames.len() - 1);
        }
        let proprio = (s.proprio != Proprio::None).then(|| {
            let rows = newest.iter().enumerate();
            newest_slot_proprio(rows.map(|(i, &slot)| (slot, &joints[i * j..])), l, j)
        });
        let out = self.model.actor.forward(
            tensor(goal.clone(), [n, d], dev),
            tensor(frames.clone(), [n, l, d], dev),
            tensor(actions.clone(), [n, l, a], dev),
            proprio.clone().map(|p| tensor(p, [n, l, j], dev)),
        );
        let act = host(pick_per_row(out, &newest));
        let kc = usize::from(s.action_chunk);

        // 5. the command, fed back into the action ring.
        for (i, row) in self.rows.iter_mut().enumerate() {
            let chunk = &act[i * kc * a..(i + 1) * kc * a];
            if row.chunks.len() == kc {
                row.chunks.pop_front();
            }
            row.chunks.push_back(chunk.to_vec());
            let raw = &mut vec![0.0; a];
            ensemble(row.chunks.iter().rev().map(Vec::as_slice), raw);
            let mut taken = vec![0.0; a];
            joint_command(raw, &row.last, s.action_horizon, &mut taken[..a - 1]);
            taken[a - 1] = gripper_fed_back(raw[a - 1]);
            row.last.copy_from_slice(&taken[..a - 1]);
            *row.actions.back_mut().expect("pushed above") = taken.clone();
            row.t += 1;
            let rec = &mut recs[i];
            rec.goal = goal[i * d..(i + 1) * d].to_vec();
            rec.frames = frames[i * l * d..(i + 1) * l * d].to_vec();
            rec.actions = actions[i * l * a..(i + 1) * l * a].to_vec();
            rec.mask = mask[i * l..(i + 1) * l].to_vec();
            if let Some(p) = &proprio {
                rec.proprio = p[i * l * j..(i + 1) * l * j].to_vec();
            }
            rec.action = raw.to_vec();
            rec.chunk = chunk.to_vec();
            rec.command = taken;
        }
        recs
    }
}

/// The command an action asks for when `H = 1`: joint targets and the gripper as 1.0 (close) /
/// 0.0 (open).
pub fn to_command(action: &[f32]) -> Vec<f32> {
    let mut c = action.to_vec();
    if let Some(g) = c.last_mut() {
        *g = gripper_fed_back(*g);
    }
    c
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{embed_instruction, per_frame, synthetic_episodes};
    use crate::losses::fuse;
    use crate::model::{DynaMind, tiny_spec};

    #[test]
    fn step_by_step_matches_one_full_sequence_forward() {
        let _serial = crate::serial_test();
        // What training computes in one causal pass over a left-aligned sequence must be what
        // inference computes tick by tick with fixed-shape rings — including after the frame ring
        // (L = 4) and the dynamics ring (K = 4 windows of C = 2) have wrapped, and with an action
        // horizon (the ring then holds the commands, not the raw outputs).
        for horizon in [1, 3] {
            step_by_step_at(horizon, Proprio::None);
        }
        // With the measured joints: the newest slot alone carries them, into the token and (with
        // `Residual`) onto the joint outputs.
        step_by_step_at(1, Proprio::Input);
        step_by_step_at(3, Proprio::Residual);
    }

    #[test]
    fn with_film_each_row_sees_its_own_instruction() {
        let _serial = crate::serial_test();
        use burn::module::Param;
        use burn::tensor::{Distribution, Tensor};
        let spec = ModelSpec {
            encoder_film: true,
            ..tiny_spec()
        };
        let d = 16;
        let dev = Device::flex();
        let mut model = DynaMind::new(&spec, &dev, 2);
        for f in &mut model.encoder.films {
            let shape = f.weight.val().dims();
            f.weight =
                Param::from_tensor(Tensor::random(shape, Distribution::Normal(0.0, 0.5), &dev));
        }
        let eps = synthetic_episodes(&spec, 2, 2, 6);
        let qs: Vec<Vec<f32>> = ["go to the red block", "push the blue block"]
            .iter()
            .map(|t| embed_instruction(t, d))
            .collect();
        let starts = vec![eps[0].start_joints().to_vec(); 2];
        let mut st = Stepper::new(&model, &spec, &qs, &starts, &dev, 0);
        let px = 3 * 32 * 32;
        let image = &eps[0].frames[..px];
        let j = starts[0].len();
        let recs = st.step(&[image, image].concat(), &vec![0.0; 2 * j]);
        for (r, q) in recs.iter().zip(&qs) {
            let one = host(model.encoder.forward(
                tensor(
                    image.iter().map(|&p| f32::from(p)).collect(),
                    [1, 3, 32, 32],
                    &dev,
                ),
                tensor(q.clone(), [1, d], &dev),
            ));
            for (a, b) in r.embedding.iter().zip(&one) {
                assert!((a - b).abs() < 1e-5, "{a} vs {b}");
            }
        }
        let diff: f32 = recs[0]
            .embedding
            .iter()
            .zip(&recs[1].embedding)
            .map(|(a, b)| (a - b).abs())
            .sum();
        assert!(
            diff > 1e-3,
            "same image, other instruction: the embedding must differ ({diff})"
        );
    }

    #[test]
    fn force_command_replaces_what_the_next_tick_sees_and_steps_from() {
        let _serial = crate::serial_test();
        let spec = ModelSpec {
            action_horizon: 2,
            ..tiny_spec()
        };
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 3);
        let ep = &synthetic_episodes(&spec, 1, 4, 2)[0];
        let q = embed_instruction(&ep.instruction, 16);
        let start = ep.start_joints().to_vec();
        let mut st = Stepper::new(&model, &spec, std::slice::from_ref(&q), &[start], &dev, 0);
        let px = 3 * 32 * 32;
        st.step(&ep.frames[..px], &ep.joints[..2]);
        st.force_command(0, &[0.0; 3], &[0.5, -0.5]);
        let r = st.step(&ep.frames[px..2 * px], &ep.joints[2..4]).remove(0);
        assert_eq!(
            &r.actions[..3],
            &[0.0; 3],
            "the forced slot is what the act graph saw"
        );
        for (j, l) in [0.5f32, -0.5].iter().enumerate() {
            assert!((r.command[j] - (l + (r.action[j] - l) / 2.0)).abs() < 1e-6);
        }
    }

    #[test]
    fn a_chunked_tick_acts_on_the_mean_of_every_chunk_predicting_it() {
        let _serial = crate::serial_test();
        // (`model::ensemble` is checked by hand in firmware-config.) In the stepper: k = 3, every tick's action (and so its command) is that mean over the
        // chunks of the last min(t + 1, 3) ticks, and the gripper is decided on the mean logit.
        let spec = ModelSpec {
            action_chunk: 3,
            ..tiny_spec()
        };
        let (a, k) = (3, 3);
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 5);
        let ep = &synthetic_episodes(&spec, 1, 6, 2)[0];
        let q = embed_instruction(&ep.instruction, 16);
        let start = ep.start_joints().to_vec();
        let mut st = Stepper::new(&model, &spec, std::slice::from_ref(&q), &[start], &dev, 0);
        let px = 3 * 32 * 32;
        let recs: Vec<TickRecord> = (0..ep.steps)
            .map(|t| {
                let img = &ep.frames[t * px..(t + 1) * px];
                st.step(img, &ep.joints[t * 2..t * 2 + 2]).remove(0)
            })
            .collect();
        for (t, r) in recs.iter().enumerate() {
            assert_eq!(r.chunk.len(), k * a);
            let ages = 0..=t.min(k - 1);
            let n = ages.clone().count() as f32;
            for v in 0..a {
                let sum: f32 = ages.clone().map(|o| recs[t - o].chunk[o * a + v]).sum();
                assert!((r.action[v] - sum / n).abs() < 1e-6, "tick {t} value {v}");
            }
            assert_eq!(
                &r.command[..a - 1],
                &r.action[..a - 1],
                "H = 1: the mean is sent"
            );
            assert_eq!(r.command[a - 1], gripper_fed_back(r.action[a - 1]));
            if t > 0 {
                assert_ne!(
                    r.action,
                    r.chunk[..a],
                    "tick {t} is not the newest chunk alone"
                );
            }
        }
    }

    fn step_by_step_at(horizon: u8, proprio: Proprio) {
        let spec = ModelSpec {
            action_horizon: horizon,
            proprio,
            ..tiny_spec()
        };
        let (d, c, l, a) = (16, 2, 4, 3);
        let dev = Device::flex();
        let model = DynaMind::new(&spec, &dev, 9);
        let ep = &synthetic_episodes(&spec, 1, 12, 4)[0];
        let q = embed_instruction(&ep.instruction, d);
        let start = ep.start_joints().to_vec();
        let mut st = Stepper::new(&model, &spec, std::slice::from_ref(&q), &[start], &dev, 0);
        let px = 3 * 32 * 32;
        let j = a - 1;
        let recs: Vec<TickRecord> = (0..ep.steps)
            .map(|t| {
                st.step(
                    &ep.frames[t * px..(t + 1) * px],
                    &ep.joints[t * j..(t + 1) * j],
                )
                .remove(0)
            })
            .collect();

        let pixels = tensor(
            ep.frames.iter().map(|&p| f32::from(p)).collect(),
            [12, 3, 32, 32],
            &dev,
        );
        let e = model
            .encoder
            .forward(pixels, tensor(per_frame(&q, d, 12), [12, d], &dev));
        let w = model.scorer.forward(e.clone());
        let h = fuse(e.clone().reshape([1, 6, c, d]), w.reshape([1, 6, c, 1]));
        let e_host = host(e);
        let close = |x: &[f32], y: &[f32], what: &str| {
            assert_eq!(x.len(), y.len(), "{what}");
            for (p, q) in x.iter().zip(y) {
                assert!((p - q).abs() < 1e-4, "{what}: {p} vs {q}");
            }
        };
        // Before the dynamics ring wraps (≤ 4 windows), token n_h of one pass is the goal.
        let preds = host(model.reasoner.as_ref().unwrap().forward(
            tensor(q.clone(), [1, d], &dev),
            h.clone().slice([0..1, 0..4]),
        ));
        for (t, r) in recs.iter().enumerate() {
            close(&r.embedding, &e_host[t * d..(t + 1) * d], "embedding");
            let nh = (t + 1) / c;
            assert_eq!(
                r.reason.is_some(),
                t == 0 || (t + 1) % c == 0,
                "reason at tick {t}"
            );
            if nh <= 4 {
                close(
                    &r.goal,
                    &preds[nh * d..(nh + 1) * d],
                    &format!("goal at tick {t}"),
                );
            }
            // The act graph's output at the newest slot equals the full-context pass over the
            // same history (left-aligned until the ring is full).
            let nf = (t + 1).min(l);
            let st0 = t + 1 - nf;
            let mut frames = vec![0.0; l * d];
            frames[..nf * d].copy_from_slice(&e_host[st0 * d..(t + 1) * d]);
            close(&r.frames, &frames, "frames ring");
            assert_eq!(r.mask.iter().sum::<f32>(), nf as f32);
            let mut acts = vec![0.0; l * a];
            for s in 0..nf - 1 {
                acts[s * a..(s + 1) * a].copy_from_slice(&recs[st0 + s].command);
            }
            close(&r.actions, &acts, "actions ring");
            let mut joints = vec![0.0; l * j];
            joints[(nf - 1) * j..nf * j].copy_from_slice(&ep.joints[t * j..(t + 1) * j]);
            let with = proprio != Proprio::None;
            close(
                &r.proprio,
                if with { &joints } else { &[] },
                "proprio input",
            );
            let out = host(model.actor.forward(
                tensor(r.goal.clone(), [1, d], &dev),
                tensor(frames[..].to_vec(), [1, l, d], &dev),
                tensor(acts, [1, l, a], &dev),
                with.then(|| tensor(joints, [1, l, j], &dev)),
            ));
            close(
                &r.action,
                &out[(nf - 1) * a..nf * a],
                &format!("action at tick {t}"),
            );
            let last = if t == 0 {
                ep.start_joints()
            } else {
                &recs[t - 1].command[..a - 1]
            };
            for ((&l, &out), &cmd) in last.iter().zip(&r.action).zip(&r.command) {
                let want = l + (out - l) / f32::from(horizon);
                assert!((cmd - want).abs() < 1e-6, "command at tick {t}");
            }
        }
        // After 5 closed windows the ring holds windows 2..5: the reasoner sees those.
        let late = recs[9].reason.as_ref().unwrap();
        close(
            &late.dynamics,
            &host(h.slice([0..1, 1..5])),
            "dynamics ring after wrap",
        );
        assert_eq!(late.dynamics_mask, vec![1.0; 4]);
    }
}
