//! Demonstrations in memory and the training batches cut from them.
//!
//! A training sample is a *segment*: `T` consecutive frames of one episode starting at a window
//! boundary (so its windows line up with the ones inference closes), padded past the episode end
//! by repeating the last frame (padded ticks and windows are masked out of every loss).

use crate::rng::Rng;
use dynamind_firmware_config::instruction;
use dynamind_firmware_config::model::ModelSpec;
use dynamind_sim::tasks::{Colour, SubtaskKind, Task};
use std::path::Path;

/// Number of values per tick in [`Episode::blocks_xy`].
pub const BLOCKS_XY: usize = 2 * Colour::ALL.len();

/// Image position of the pixels drawn exactly in `rgb` in a channel-first `[3, h, w]` frame:
/// their mean, scaled so the image spans −1..1 on both axes (x to the right, y down), or `None`
/// when no pixel has that colour. Block colours are drawn flat and used by nothing else
/// (`dynamind_sim::camera`), so this is where the camera shows the block.
pub fn centroid(frame: &[u8], h: usize, w: usize, rgb: [u8; 3]) -> Option<[f32; 2]> {
    let (mut n, mut sx, mut sy) = (0usize, 0usize, 0usize);
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            if frame[i] == rgb[0] && frame[h * w + i] == rgb[1] && frame[2 * h * w + i] == rgb[2] {
                n += 1;
                sx += x;
                sy += y;
            }
        }
    }
    (n > 0).then(|| {
        let f = |s: usize, len: usize| (s as f32 / n as f32 + 0.5) / len as f32 * 2.0 - 1.0;
        [f(sx, w), f(sy, h)]
    })
}

/// The gripper centre's image position `[x, y]` (−1..1, [`centroid`]'s coordinates) for each row
/// of measured joint positions `joints [N, J]`: the sim arm's forward kinematics
/// (`ArmGeometry::for_joints`, the geometry every sim world has), mapped to the image as the
/// camera maps the table (x → x·w, y → (1 − y)·h). The target of `LossWeights::frame_gripper_aux`.
pub fn gripper_xy(joints: &[f32], j: usize) -> Vec<f32> {
    let arm = dynamind_sim::arm::ArmGeometry::for_joints(j);
    joints
        .chunks_exact(j.max(1))
        .flat_map(|q| {
            let [x, y] = arm.end_effector(q);
            [2.0 * x - 1.0, 1.0 - 2.0 * y]
        })
        .collect()
}

/// σ of [`nearness`] in image units (−1..1 across the 1 m table): 3 cm.
pub const NEAR_SIGMA: f32 = 0.06;

/// Per frame, how near the gripper (`gripper [N, 2]`, [`gripper_xy`]) is to the named block
/// (`target [N, 2]`, [`Episode::target_xy`]): `exp(−d² / 2σ²)` of their image distance `d`, with
/// σ = [`NEAR_SIGMA`]; `NaN` where the block is hidden. The target of
/// `LossWeights::frame_near_aux`.
pub fn nearness(gripper: &[f32], target: &[f32]) -> Vec<f32> {
    gripper
        .chunks_exact(2)
        .zip(target.chunks_exact(2))
        .map(|(g, t)| {
            let d2 = (g[0] - t[0]).powi(2) + (g[1] - t[1]).powi(2);
            (-d2 / (2.0 * NEAR_SIGMA * NEAR_SIGMA)).exp()
        })
        .collect()
}

/// Per frame of `steps`, the [`centroid`] `[x, y]` of each of `colours` in turn (`NaN` where the
/// colour is not drawn, or is `None`): [`Episode::blocks_xy`] with every block colour,
/// [`Episode::dest_xy`] with the destination's floor colour.
fn image_positions(
    frames: &[u8],
    steps: usize,
    h: usize,
    w: usize,
    colours: &[Option<[u8; 3]>],
) -> Vec<f32> {
    let px = 3 * h * w;
    let mut xy = Vec::with_capacity(2 * colours.len() * steps);
    for k in 0..steps {
        let frame = &frames[k * px..(k + 1) * px];
        for c in colours {
            xy.extend_from_slice(
                &c.and_then(|c| centroid(frame, h, w, c))
                    .unwrap_or([f32::NAN; 2]),
            );
        }
    }
    xy
}

/// The block colours in [`Episode::blocks_xy`] order.
fn block_colours() -> Vec<Option<[u8; 3]>> {
    Colour::ALL.iter().map(|c| Some(c.rgb())).collect()
}

/// The floor colour of the region a subtask of `kind` brings its block to (the bin or a zone), or
/// `None` for a reach.
pub fn destination_rgb(kind: SubtaskKind) -> Option<[u8; 3]> {
    use dynamind_sim::camera::{BIN_FLOOR, ZONES};
    match kind {
        SubtaskKind::Reach => None,
        SubtaskKind::PickPlaceBin => Some(BIN_FLOOR),
        SubtaskKind::PickPlaceZone(z) | SubtaskKind::Push(z) => Some(ZONES[z as usize]),
    }
}

/// One demonstration held in memory.
#[derive(Debug, Clone)]
pub struct Episode {
    /// u8 `[T, 3, H, W]`.
    pub frames: Vec<u8>,
    /// f32 `[T, A]`: joint targets (rad) then gripper (1.0 / 0.0), as sent: the model's history.
    pub actions: Vec<f32>,
    /// f32 `[T, A]` in a policy's rollout relabelled by the expert (the data set's
    /// `expert_actions`, DAgger): what to imitate at each tick. `None`: the actions themselves.
    pub expert_actions: Option<Vec<f32>>,
    /// f32 `[T, J]`: measured joint positions (rad) when each frame was taken. The first row is
    /// where the joint commands start from; all rows are the target of `LossWeights::joints_aux`.
    pub joints: Vec<f32>,
    /// Ticks `T`.
    pub steps: usize,
    /// The instruction text.
    pub instruction: String,
    /// Task family name (for reporting).
    pub family: String,
    /// Per tick, every block's image position (`[x, y]` in −1..1, [`centroid`]) in
    /// [`Colour::ALL`] order, `NaN` where a block is hidden. The auxiliary target of
    /// `LossWeights::blocks_aux`.
    pub blocks_xy: Vec<f32>,
    /// Which of those blocks the instruction names (its first subtask's), if any: the slot of
    /// [`Episode::target_xy`].
    pub named: Option<usize>,
    /// Per tick `[x, y]` (−1..1) of the region the first subtask brings its block to (the bin or
    /// a zone; [`destination_rgb`]): the centroid of its visible floor, which blocks and the arm
    /// on it shift a little; `NaN` for a reach or where hidden. The auxiliary target of
    /// `LossWeights::frame_dest_aux`.
    pub dest_xy: Vec<f32>,
    /// Ticks before this one are a recovery demonstration's decoy (the data set's
    /// `detour_ticks`): fed to the model as history, never imitated. 0: every tick is the expert's.
    pub imitate_from: usize,
}

impl Episode {
    /// What the actor imitates, `[T, A]`: the expert's labels of a relabelled rollout, else the
    /// actions sent.
    pub fn labels(&self) -> &[f32] {
        self.expert_actions.as_deref().unwrap_or(&self.actions)
    }

    /// Measured joint positions at the first tick (where the joint commands start from).
    pub fn start_joints(&self) -> &[f32] {
        &self.joints[..self.joints.len() / self.steps.max(1)]
    }

    /// The named block's image position at tick `i` (`NaN` if hidden or none is named): the
    /// auxiliary target of `LossWeights::target_aux`.
    pub fn target_xy(&self, i: usize) -> [f32; 2] {
        match self.named {
            Some(k) => {
                let at = i * BLOCKS_XY + 2 * k;
                [self.blocks_xy[at], self.blocks_xy[at + 1]]
            }
            None => [f32::NAN; 2],
        }
    }
}

/// Errors reading a demonstration data set.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DataError {
    /// The sim's reader refused the data set.
    #[error("data set {dir}: {message}")]
    Read {
        /// Directory.
        dir: String,
        /// What was wrong.
        message: String,
    },
    /// The data do not fit the model spec.
    #[error("data set {dir}, episode {episode}: {message}")]
    Mismatch {
        /// Directory.
        dir: String,
        /// Episode file.
        episode: String,
        /// What was wrong.
        message: String,
    },
}

/// Load every episode of a data set directory (CONTRACTS §1) and check it against `spec`.
pub fn load_dataset(dir: &Path, spec: &ModelSpec) -> Result<Vec<Episode>, DataError> {
    let d = dir.display().to_string();
    let ds = dynamind_sim::dataset::Dataset::open(dir).map_err(|e| DataError::Read {
        dir: d.clone(),
        message: e.to_string(),
    })?;
    let entries = ds.episodes().to_vec();
    let mut out = Vec::with_capacity(entries.len());
    let (h, w, a) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
        spec.action_dim(),
    );
    for (i, entry) in entries.iter().enumerate() {
        let mismatch = |message: String| DataError::Mismatch {
            dir: d.clone(),
            episode: entry.file.clone(),
            message,
        };
        let ep = ds.load(i).map_err(|e| DataError::Read {
            dir: d.clone(),
            message: e.to_string(),
        })?;
        let t = ep.steps();
        if t == 0 {
            return Err(mismatch("episode has no steps".into()));
        }
        if ep.frames.len() != t * 3 * h * w {
            return Err(mismatch(format!(
                "frames hold {} bytes, expected {t}×3×{h}×{w} for the model spec",
                ep.frames.len()
            )));
        }
        if ep.actions.len() != t * a {
            return Err(mismatch(format!(
                "actions hold {} values, expected {t}×{a} (joints + gripper)",
                ep.actions.len()
            )));
        }
        if ep.actions.iter().any(|v| !v.is_finite()) {
            return Err(mismatch("actions contain NaN or Inf".into()));
        }
        if let Some(labels) = &ep.expert_actions
            && (labels.len() != t * a || labels.iter().any(|v| !v.is_finite()))
        {
            return Err(mismatch(format!(
                "expert_actions must be {t}×{a} finite values, found {}",
                labels.len()
            )));
        }
        let j = a - 1;
        if ep.joint_positions.len() != t * j || ep.joint_positions.iter().any(|v| !v.is_finite()) {
            return Err(mismatch(format!(
                "joint positions must be {t}×{j} finite values, found {}",
                ep.joint_positions.len()
            )));
        }
        let first = Task::from_id(&entry.task)
            .map_err(|e| mismatch(format!("task id: {e}")))?
            .subtasks
            .first()
            .copied();
        let named = first.and_then(|s| Colour::ALL.iter().position(|&c| c == s.colour));
        let dest = first.and_then(|s| destination_rgb(s.kind));
        out.push(Episode {
            blocks_xy: image_positions(&ep.frames, t, h, w, &block_colours()),
            dest_xy: image_positions(&ep.frames, t, h, w, &[dest]),
            named,
            joints: ep.joint_positions,
            frames: ep.frames,
            actions: ep.actions,
            expert_actions: ep.expert_actions,
            steps: t,
            instruction: entry.instruction.clone(),
            family: entry.family.clone(),
            imitate_from: entry.detour_ticks.min(t),
        });
    }
    if out.is_empty() {
        return Err(DataError::Read {
            dir: d,
            message: "no episodes".into(),
        });
    }
    Ok(out)
}

/// The instruction embedding `q` (hash-v1) of `text` at width `d`.
pub fn embed_instruction(text: &str, d: usize) -> Vec<f32> {
    let mut q = vec![0.0; d];
    instruction::encode(text, &mut q);
    q
}

/// A batch of `B` segments of `T` frames, host side.
#[derive(Debug, Clone)]
pub struct Batch {
    /// Segments `B`.
    pub b: usize,
    /// Frames per segment `T` (a multiple of `C`).
    pub t: usize,
    /// Pixels as f32 0..=255, `[B·T, 3, H, W]`.
    pub pixels: Vec<f32>,
    /// Actions `[B, T, A]` (what the action ring holds).
    pub actions: Vec<f32>,
    /// Act-graph targets `[B, T, k, A]` from [`Episode::labels`] (`k = action_chunk`): for the
    /// chunk's action `o`, the joint command `H − 1 + o` ticks later and the gripper `o` ticks
    /// later (each clamped to the episode's last tick; `H = action_horizon`). With `k = 1` that is
    /// `[B, T, A]`: the joint command `H − 1` ticks later and the gripper of the tick itself.
    pub targets: Vec<f32>,
    /// Instruction embeddings `[B, D]`.
    pub q: Vec<f32>,
    /// Valid (not padded) ticks `[B, T]`.
    pub valid: Vec<bool>,
    /// Whether segment `b` starts at its episode's first frame.
    pub at_start: Vec<bool>,
    /// `[B, T]`: whether the tick's action is the expert's, to imitate (not a detour's decoy,
    /// [`Episode::imitate_from`]).
    pub imitate: Vec<bool>,
    /// `[B, T, 2]` from [`Episode::target_xy`] (`NaN`: hidden, masked out of its loss).
    pub target_xy: Vec<f32>,
    /// `[B, T, BLOCKS_XY]` from [`Episode::blocks_xy`].
    pub blocks_xy: Vec<f32>,
    /// `[B, T, 2]` from [`Episode::dest_xy`].
    pub dest_xy: Vec<f32>,
    /// `[B, T, J]` from [`Episode::joints`].
    pub joints: Vec<f32>,
    /// `[B·T]`: the (episode, frame) each tick was taken from (a padded tick repeats the
    /// episode's last frame).
    pub origin: Vec<(usize, usize)>,
    /// `[B·T, D]` frame embeddings, when they come from a table instead of the encoder
    /// ([`crate::train::TrainConfig::encoder_frozen`]); `None` from [`sample_batch`].
    pub embeddings: Option<Vec<f32>>,
}

impl Batch {
    /// What the frame read-outs train on.
    pub fn truth(&self) -> FrameTruth<'_> {
        FrameTruth {
            blocks_xy: &self.blocks_xy,
            joints: &self.joints,
            target_xy: &self.target_xy,
            dest_xy: &self.dest_xy,
        }
    }
}

/// Cut a batch of `b` segments of `t` frames from `episodes`.
pub fn sample_batch(
    episodes: &[Episode],
    qs: &[Vec<f32>],
    spec: &ModelSpec,
    b: usize,
    t: usize,
    start_prob: f32,
    rng: &mut Rng,
) -> Batch {
    let c = usize::from(spec.window);
    let a = spec.action_dim();
    let px = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
    let d = usize::from(spec.embed_dim);
    let horizon = usize::from(spec.action_horizon.max(1));
    let chunk = usize::from(spec.action_chunk.max(1));
    let mut batch = Batch {
        b,
        t,
        pixels: Vec::with_capacity(b * t * px),
        actions: Vec::with_capacity(b * t * a),
        targets: Vec::with_capacity(b * t * chunk * a),
        q: Vec::with_capacity(b * d),
        valid: Vec::with_capacity(b * t),
        at_start: Vec::with_capacity(b),
        imitate: Vec::with_capacity(b * t),
        target_xy: Vec::with_capacity(b * t * 2),
        blocks_xy: Vec::with_capacity(b * t * BLOCKS_XY),
        dest_xy: Vec::with_capacity(b * t * 2),
        joints: Vec::with_capacity(b * t * (a - 1)),
        origin: Vec::with_capacity(b * t),
        embeddings: None,
    };
    for _ in 0..b {
        let ei = rng.below(episodes.len());
        let ep = &episodes[ei];
        // Later starts mimic inference once the dynamics ring has dropped its oldest windows.
        let last_window = ep.steps.saturating_sub(1) / c;
        let start = if rng.uniform() < start_prob || last_window == 0 {
            0
        } else {
            c * rng.below(last_window + 1)
        };
        for k in 0..t {
            let i = (start + k).min(ep.steps - 1);
            batch.valid.push(start + k < ep.steps);
            batch.imitate.push(i >= ep.imitate_from);
            batch.origin.push((ei, i));
            batch.pixels.extend(
                ep.frames[i * px..(i + 1) * px]
                    .iter()
                    .map(|&p| f32::from(p)),
            );
            batch
                .actions
                .extend_from_slice(&ep.actions[i * a..(i + 1) * a]);
            let labels = ep.labels();
            for o in 0..chunk {
                let ahead = (i + horizon - 1 + o).min(ep.steps - 1);
                let grip = (i + o).min(ep.steps - 1);
                batch
                    .targets
                    .extend_from_slice(&labels[ahead * a..ahead * a + a - 1]);
                batch.targets.push(labels[grip * a + a - 1]);
            }
            batch.target_xy.extend_from_slice(&ep.target_xy(i));
            batch
                .dest_xy
                .extend_from_slice(&ep.dest_xy[2 * i..2 * i + 2]);
            batch
                .blocks_xy
                .extend_from_slice(&ep.blocks_xy[BLOCKS_XY * i..BLOCKS_XY * (i + 1)]);
            batch
                .joints
                .extend_from_slice(&ep.joints[i * (a - 1)..(i + 1) * (a - 1)]);
        }
        batch.q.extend_from_slice(&qs[ei]);
        batch.at_start.push(start == 0);
    }
    batch
}

/// `n` single frames from random episodes and ticks, for training the encoder on its own
/// (`TrainConfig::encoder_pretrain_steps`): pixels as f32 0..=255 `[n, 3, H, W]`, each frame's
/// episode instruction embedding (`qs[e]` for episode `e`) and what is known about the frame.
pub fn sample_frames(
    episodes: &[Episode],
    qs: &[Vec<f32>],
    spec: &ModelSpec,
    n: usize,
    rng: &mut Rng,
) -> Frames {
    let px = 3 * usize::from(spec.image_height) * usize::from(spec.image_width);
    let j = spec.action_dim() - 1;
    let mut out = Frames {
        pixels: Vec::with_capacity(n * px),
        q: Vec::with_capacity(n * usize::from(spec.embed_dim)),
        blocks_xy: Vec::with_capacity(n * BLOCKS_XY),
        joints: Vec::with_capacity(n * j),
        target_xy: Vec::with_capacity(n * 2),
        dest_xy: Vec::with_capacity(n * 2),
    };
    for _ in 0..n {
        let e = rng.below(episodes.len());
        let ep = &episodes[e];
        let i = rng.below(ep.steps);
        out.pixels.extend(
            ep.frames[i * px..(i + 1) * px]
                .iter()
                .map(|&p| f32::from(p)),
        );
        out.q.extend_from_slice(&qs[e]);
        out.blocks_xy
            .extend_from_slice(&ep.blocks_xy[i * BLOCKS_XY..(i + 1) * BLOCKS_XY]);
        out.joints.extend_from_slice(&ep.joints[i * j..(i + 1) * j]);
        out.target_xy.extend_from_slice(&ep.target_xy(i));
        out.dest_xy.extend_from_slice(&ep.dest_xy[2 * i..2 * i + 2]);
    }
    out
}

/// Single frames with what is known about them ([`sample_frames`]).
#[derive(Debug, Clone)]
pub struct Frames {
    /// Pixels as f32 0..=255, `[n, 3, H, W]`.
    pub pixels: Vec<f32>,
    /// The frame's instruction embedding, `[n, D]`.
    pub q: Vec<f32>,
    /// `[n, BLOCKS_XY]`, `NaN` where hidden.
    pub blocks_xy: Vec<f32>,
    /// `[n, J]`.
    pub joints: Vec<f32>,
    /// `[n, 2]` from [`Episode::target_xy`].
    pub target_xy: Vec<f32>,
    /// `[n, 2]` from [`Episode::dest_xy`].
    pub dest_xy: Vec<f32>,
}

impl Frames {
    /// What the frame read-outs train on.
    pub fn truth(&self) -> FrameTruth<'_> {
        FrameTruth {
            blocks_xy: &self.blocks_xy,
            joints: &self.joints,
            target_xy: &self.target_xy,
            dest_xy: &self.dest_xy,
        }
    }
}

/// What is known about `N` frames, for the frame read-outs (`train::frame_aux_loss`).
#[derive(Debug, Clone, Copy)]
pub struct FrameTruth<'a> {
    /// `[N, BLOCKS_XY]`, `NaN` where hidden.
    pub blocks_xy: &'a [f32],
    /// `[N, J]`.
    pub joints: &'a [f32],
    /// `[N, 2]`, the named block ([`Episode::target_xy`]), `NaN` where hidden or none is named.
    pub target_xy: &'a [f32],
    /// `[N, 2]`, the destination region ([`Episode::dest_xy`]), `NaN` where hidden or none.
    pub dest_xy: &'a [f32],
}

/// Each of `rows` instruction embeddings `q [rows, D]` repeated for its `per_row` frames:
/// `[rows·per_row, D]`, what the encoder takes beside the frames (`Encoder::forward`).
pub fn per_frame(q: &[f32], d: usize, per_row: usize) -> Vec<f32> {
    q.chunks_exact(d)
        .flat_map(|row| std::iter::repeat_n(row, per_row).flatten().copied())
        .collect()
}

/// A synthetic task family for tests: a bright square moves toward one of two corners named by
/// the instruction; the action is the square's next position (2 "joints") and a gripper that
/// closes in the second half of the episode. Learnable from images + instruction alone.
pub fn synthetic_episodes(spec: &ModelSpec, n: usize, steps: usize, seed: u64) -> Vec<Episode> {
    let (h, w) = (
        usize::from(spec.image_height),
        usize::from(spec.image_width),
    );
    let a = spec.action_dim();
    let mut rng = Rng::new(seed);
    (0..n)
        .map(|e| {
            let right = e % 2 == 0;
            let (x0, y0) = (rng.uniform() * 0.4 + 0.3, rng.uniform() * 0.4 + 0.3);
            let (gx, gy) = if right { (0.85, 0.15) } else { (0.15, 0.85) };
            let pos = |k: usize| {
                let f = k as f32 / steps as f32;
                (x0 + (gx - x0) * f, y0 + (gy - y0) * f)
            };
            let mut frames = vec![0u8; steps * 3 * h * w];
            let mut actions = vec![0.0; steps * a];
            // The one "block" is the corner the instruction names, in −1..1, and it is named.
            let mut blocks_xy = vec![f32::NAN; BLOCKS_XY * steps];
            // So is the "destination".
            let dest_xy = [gx * 2.0 - 1.0, gy * 2.0 - 1.0].repeat(steps);
            // The "joints" are the square's coordinates.
            let mut joints = vec![0.0; steps * (a - 1)];
            for k in 0..steps {
                let (x, y) = pos(k);
                joints[k * (a - 1)] = x;
                if a > 2 {
                    joints[k * (a - 1) + 1] = y;
                }
                let (cx, cy) = ((x * w as f32) as usize, (y * h as f32) as usize);
                let img = &mut frames[k * 3 * h * w..(k + 1) * 3 * h * w];
                for yy in cy.saturating_sub(3)..(cy + 3).min(h) {
                    for xx in cx.saturating_sub(3)..(cx + 3).min(w) {
                        img[yy * w + xx] = 250;
                        img[h * w + yy * w + xx] = 200;
                    }
                }
                let (nx, ny) = pos(k + 1);
                let act = &mut actions[k * a..(k + 1) * a];
                act[0] = nx;
                if a > 2 {
                    act[1] = ny;
                }
                act[a - 1] = if 2 * k >= steps { 1.0 } else { 0.0 };
                blocks_xy[k * BLOCKS_XY..k * BLOCKS_XY + 2]
                    .copy_from_slice(&[gx * 2.0 - 1.0, gy * 2.0 - 1.0]);
            }
            Episode {
                frames,
                actions,
                expert_actions: None,
                joints,
                steps,
                instruction: if right {
                    "reach the right zone"
                } else {
                    "reach the left zone"
                }
                .into(),
                family: "synthetic".into(),
                blocks_xy,
                named: Some(0),
                dest_xy,
                imitate_from: 0,
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tiny_spec;

    #[test]
    fn targets_aim_h_minus_1_ticks_ahead_with_the_gripper_of_the_tick() {
        let spec = ModelSpec {
            action_horizon: 3,
            ..tiny_spec()
        };
        let eps = synthetic_episodes(&spec, 1, 6, 1);
        let ep = &eps[0];
        let a = spec.action_dim();
        let qs = vec![vec![0.0; usize::from(spec.embed_dim)]];
        let mut rng = Rng::new(0);
        // start_prob 1: the segment starts at tick 0 and runs 2 ticks past the episode's end.
        let b = sample_batch(&eps, &qs, &spec, 1, 8, 1.0, &mut rng);
        targets_are_the_labels_ahead(&b, ep, 3, 1);
        for tau in 0..8 {
            let i = tau.min(5);
            assert_eq!(
                &b.actions[tau * a..(tau + 1) * a],
                &ep.actions[i * a..(i + 1) * a]
            );
            assert_eq!(&b.target_xy[tau * 2..tau * 2 + 2], &ep.target_xy(i));
            assert_eq!(
                &b.joints[tau * (a - 1)..(tau + 1) * (a - 1)],
                &ep.joints[i * (a - 1)..(i + 1) * (a - 1)],
                "joints at tick {tau}"
            );
        }
        assert_eq!(ep.start_joints(), &ep.joints[..a - 1]);
        assert_eq!(b.blocks_xy.len(), 8 * BLOCKS_XY);
        // H = 1: the target is the tick's own action.
        let b1 = sample_batch(&eps, &qs, &tiny_spec(), 1, 8, 1.0, &mut Rng::new(0));
        assert_eq!(b1.targets, b1.actions);
        // A relabelled rollout: the history is what was sent, the targets the expert's labels.
        let mut relabelled = eps.clone();
        let labels: Vec<f32> = ep.actions.iter().map(|v| v + 10.0).collect();
        relabelled[0].expert_actions = Some(labels.clone());
        let b2 = sample_batch(&relabelled, &qs, &tiny_spec(), 1, 8, 1.0, &mut Rng::new(0));
        assert_eq!(b2.actions, b1.actions);
        for tau in 0..8 {
            let i = tau.min(5);
            assert_eq!(
                &b2.targets[tau * a..(tau + 1) * a],
                &labels[i * a..(i + 1) * a]
            );
        }
    }

    /// Batch `b` is one segment of 8 ticks from the start of `ep` (6 ticks), cut with
    /// `action_horizon` `h` and `action_chunk` `k`: chunk action `o` of tick `τ` must aim at the
    /// joint command `h − 1 + o` ticks later and the gripper `o` ticks later, both clamped to the
    /// episode's last tick (padded ticks repeat the last).
    fn targets_are_the_labels_ahead(b: &Batch, ep: &Episode, h: usize, k: usize) {
        let a = ep.actions.len() / ep.steps;
        assert_eq!(b.targets.len(), 8 * k * a);
        for tau in 0..8 {
            let i = tau.min(5);
            for o in 0..k {
                let got = &b.targets[(tau * k + o) * a..(tau * k + o + 1) * a];
                let ahead = (i + h - 1 + o).min(5);
                let grip = (i + o).min(5);
                let what = format!("tick {tau}, chunk action {o}");
                assert_eq!(
                    &got[..a - 1],
                    &ep.actions[ahead * a..ahead * a + a - 1],
                    "{what}"
                );
                assert_eq!(got[a - 1], ep.actions[grip * a + a - 1], "gripper: {what}");
            }
        }
    }

    #[test]
    fn a_chunk_target_holds_the_next_k_labels_clamped_at_the_end() {
        // k = 3 with H = 2: chunk action o aims at the joint command 1 + o ticks later and the
        // gripper o ticks later, both clamped to the last tick (5); chunk action 0 is the k = 1
        // target.
        let spec = ModelSpec {
            action_horizon: 2,
            action_chunk: 3,
            ..tiny_spec()
        };
        let eps = synthetic_episodes(&spec, 1, 6, 1);
        let ep = &eps[0];
        let a = spec.action_dim();
        let qs = vec![vec![0.0; usize::from(spec.embed_dim)]];
        let b = sample_batch(&eps, &qs, &spec, 1, 8, 1.0, &mut Rng::new(0));
        let one = ModelSpec {
            action_chunk: 1,
            ..spec.clone()
        };
        let b1 = sample_batch(&eps, &qs, &one, 1, 8, 1.0, &mut Rng::new(0));
        targets_are_the_labels_ahead(&b, ep, 2, 3);
        for tau in 0..8 {
            assert_eq!(
                &b.targets[tau * 3 * a..(tau * 3 + 1) * a],
                &b1.targets[tau * a..(tau + 1) * a],
                "chunk action 0 is the one-action target"
            );
        }
        assert_ne!(
            b.targets[a..2 * a],
            b.targets[..a],
            "the chunk is not one label repeated"
        );
    }

    /// An episode of one (unused) frame with these block positions.
    fn one_frame(blocks_xy: Vec<f32>, named: Option<usize>) -> Episode {
        Episode {
            frames: Vec::new(),
            actions: Vec::new(),
            expert_actions: None,
            joints: Vec::new(),
            steps: 1,
            instruction: String::new(),
            family: String::new(),
            blocks_xy,
            named,
            dest_xy: vec![f32::NAN; 2],
            imitate_from: 0,
        }
    }

    #[test]
    fn destinations_are_where_the_sim_put_the_regions() {
        // Render sim worlds of every family and compare the destination read-out's target with
        // the region's centre (the camera maps x → x·w, y → (1 − y)·h). Blocks and the arm on a
        // region hide part of its floor and shift the centroid; the rim and edge are not floor.
        use dynamind_sim::camera::Camera;
        use dynamind_sim::world::World;
        let cam = Camera::new(64, 64);
        let mut img = vec![0u8; cam.frame_len()];
        let (mut checked, mut near) = (0, 0);
        for (id, region) in [
            ("pick_place_bin/red", "bin"),
            ("pick_place_zone/green/left", "left"),
            ("pick_place_zone/blue/right", "right"),
            ("push/yellow/left", "left"),
            ("push/purple/right", "right"),
            ("reach/red", ""),
        ] {
            let task = Task::from_id(id).unwrap();
            let kind = task.subtasks[0].kind;
            for seed in 0..6 {
                let world = World::new(&dynamind_sim::default_config(), &task, seed);
                cam.render(&world, &mut img);
                let got = image_positions(&img, 1, 64, 64, &[destination_rgb(kind)]);
                let r = match region {
                    "bin" => world.bin(),
                    "left" => world.zone(dynamind_sim::tasks::Zone::Left),
                    "right" => world.zone(dynamind_sim::tasks::Zone::Right),
                    _ => {
                        assert!(got.iter().all(|v| v.is_nan()), "{id}: a reach has none");
                        continue;
                    }
                };
                let want = [2.0 * r.center[0] - 1.0, 1.0 - 2.0 * r.center[1]];
                let err = (got[0] - want[0]).abs().max((got[1] - want[1]).abs());
                // The region is 0.2 m = 12.8 px wide: within 2 px unless something covers it,
                // and never off by more than a third of the region.
                assert!(err < 0.2, "{id} seed {seed}: {got:?} vs {want:?}");
                near += usize::from(err < 4.0 / 64.0);
                checked += 1;
            }
        }
        assert_eq!(checked, 30);
        assert!(near >= 24, "only {near} of 30 within 2 px");
    }

    #[test]
    fn nearness_by_hand() {
        // At the block 1; one σ (3 cm = 0.06 image units) away e^(−1/2); two σ away along both
        // axes (d² = 2·0.12²) e^(−4); a hidden block (NaN) stays NaN.
        let g = [0.1, 0.2, 0.1, 0.2, 0.0, 0.0, 0.5, 0.5];
        let t = [0.1, 0.2, 0.1, 0.26, 0.12, 0.12, f32::NAN, f32::NAN];
        let n = nearness(&g, &t);
        assert_eq!(n.len(), 4);
        assert!((n[0] - 1.0).abs() < 1e-6, "{n:?}");
        assert!((n[1] - (-0.5f32).exp()).abs() < 1e-5, "{n:?}");
        assert!((n[2] - (-4.0f32).exp()).abs() < 1e-5, "{n:?}");
        assert!(n[3].is_nan());
    }

    #[test]
    fn gripper_xy_is_where_the_camera_draws_the_gripper() {
        // Sim worlds in several postures: gripper_xy of the measured joints is the world's own end
        // effector in image coordinates, and the drawn fingers (colour [10, 10, 10]) centre on it
        // within 1.5 px (they reach 3 cm behind the gripper centre and 2.5 cm ahead of it).
        use dynamind_sim::camera::Camera;
        use dynamind_sim::world::World;
        let cam = Camera::new(64, 64);
        let mut img = vec![0u8; cam.frame_len()];
        let task = Task::from_id("reach/red").unwrap();
        for seed in 0..8 {
            let mut world = World::new(&dynamind_sim::default_config(), &task, seed);
            let q: Vec<f32> = world.joint_positions().to_vec();
            let target: Vec<f32> = q
                .iter()
                .enumerate()
                .map(|(i, v)| v + 0.15 * (i as f32 - 1.0))
                .collect();
            world.set_joint_targets(&target);
            for _ in 0..10 {
                world.step(0.05);
            }
            let j = world.joint_positions().len();
            let got = gripper_xy(world.joint_positions(), j);
            let ee = world.end_effector();
            let want = [2.0 * ee[0] - 1.0, 1.0 - 2.0 * ee[1]];
            assert!((got[0] - want[0]).abs() < 1e-5 && (got[1] - want[1]).abs() < 1e-5);
            cam.render(&world, &mut img);
            let drawn = centroid(&img, 64, 64, [10, 10, 10]).expect("fingers drawn");
            for ax in 0..2 {
                assert!(
                    (drawn[ax] - got[ax]).abs() < 3.0 / 64.0,
                    "seed {seed}: {drawn:?} vs {got:?}"
                );
            }
        }
        // Two rows in, two points out.
        assert_eq!(gripper_xy(&[0.0; 6], 3).len(), 4);
    }

    #[test]
    fn centroids_are_where_the_sim_put_the_blocks() {
        // Render real sim worlds and compare each block's centroid with its position (the camera
        // maps x → x·w, y → (1 − y)·h). Every block shows some pixels in these worlds; one the
        // arm covers in part is found but its centroid shifts, so only clear ones are compared.
        use dynamind_sim::camera::Camera;
        use dynamind_sim::world::World;
        let cam = Camera::new(64, 64);
        let mut img = vec![0u8; cam.frame_len()];
        let mut checked = 0;
        for seed in 0..6 {
            let task = Task::from_id("reach/green").unwrap();
            let world = World::new(&dynamind_sim::default_config(), &task, seed);
            cam.render(&world, &mut img);
            let blocks = image_positions(&img, 1, 64, 64, &block_colours());
            let green = Colour::ALL.iter().position(|&c| c == Colour::Green);
            let target = one_frame(blocks.clone(), green).target_xy(0);
            for (k, b) in world.blocks().iter().enumerate() {
                let got = &blocks[2 * (b.colour as usize)..2 * (b.colour as usize) + 2];
                assert!(got[0].is_finite(), "seed {seed}: block {k} not found");
                let want = [2.0 * b.pos[0] - 1.0, 1.0 - 2.0 * b.pos[1]];
                // Within 1.5 px (a pixel is 2/64 wide); the arm may hide part of a block.
                if (b.pos[0] - 0.5).abs() > 0.06 {
                    for ax in 0..2 {
                        assert!(
                            (got[ax] - want[ax]).abs() < 3.0 / 64.0,
                            "seed {seed}: {got:?} vs {want:?}"
                        );
                    }
                    checked += 1;
                }
                if b.colour == Colour::Green {
                    assert_eq!(&target[..], got);
                }
            }
        }
        assert!(checked >= 20, "only {checked} blocks clear of the arm");
        // A colour that is not in the picture is NaN, and so is the target with no named block.
        let blank = vec![0u8; 3 * 8 * 8];
        assert_eq!(centroid(&blank, 8, 8, Colour::Red.rgb()), None);
        let t = one_frame(image_positions(&blank, 1, 8, 8, &block_colours()), None).target_xy(0);
        assert!(t.iter().all(|v| v.is_nan()));
        // Two pixels at (1, 2) and (3, 2) of an 8×8 image: mean (2, 2) → ((2.5 / 8)·2 − 1, …).
        let mut two = vec![0u8; 3 * 64];
        for i in [2 * 8 + 1, 2 * 8 + 3] {
            two[i] = 225;
            two[64 + i] = 30;
            two[128 + i] = 30;
        }
        assert_eq!(
            centroid(&two, 8, 8, Colour::Red.rgb()),
            Some([-0.375, -0.375])
        );
    }
}
