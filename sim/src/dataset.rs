//! Demonstration data sets on disk (docs/CONTRACTS.md §1): a writer, a recorder that runs the
//! expert, and a streaming reader.
//!
//! A data set is a directory with `index.json` and one `ep_NNNNN.safetensors` per episode:
//!
//! | tensor | dtype | shape | meaning |
//! |---|---|---|---|
//! | `frames` | u8 | `[T, 3, H, W]` | RGB, channel-first, what the camera saw *before* action `t` |
//! | `actions` | f32 | `[T, A]` | joint targets (rad, absolute) then gripper (1.0 close, 0.0 open) |
//! | `joint_positions` | f32 | `[T, J]` | measured joint positions when frame `t` was taken (rad) |
//! | `gripper_opening_mm` | f32 | `[T]` | measured gripper opening when frame `t` was taken |
//! | `subtask_done` | u8 | `[T, S]` | 1 once subtask `s` is complete, as of the end of step `t` |
//! | `expert_actions` | f32 | `[T, A]` | only in a relabelled episode (`relabelled`): the expert's label for the state of step `t`, where `actions` is what was sent |
//!
//! The safetensors `__metadata__` repeats the index entry's fields as strings. Files are written
//! by this module (keys sorted, no hash maps) so the same seed gives byte-identical files; they
//! are standard safetensors, readable from Python with `safetensors.numpy.load_file` alone.
//!
//! [`Dataset::load`] reads one episode file at a time, so a trainer streams the set.

use crate::camera::Camera;
use crate::expert::Expert;
use crate::rng::{Rng, derive_seed};
use crate::tasks::{HELD_OUT_FROM, PHRASINGS, Task, TaskFamily, is_held_out};
use crate::world::World;
use dynamind_firmware_config::DeviceConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The `format` number in `index.json`.
pub const FORMAT: u32 = 1;

/// Something wrong with a data set on disk.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DatasetError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// `index.json` is not a valid index.
    #[error("{path}: {message}")]
    Index {
        /// The index file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
    /// An episode file is not what the index says.
    #[error("{path}: {message}")]
    Episode {
        /// The episode file.
        path: PathBuf,
        /// What is wrong (names the tensor).
        message: String,
    },
    /// An episode index past the end.
    #[error("episode {index} does not exist; the data set has {count}")]
    NoSuchEpisode {
        /// Requested.
        index: usize,
        /// Available.
        count: usize,
    },
}

/// One entry of `index.json` (also the episode file's metadata).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeInfo {
    /// File name inside the data set directory.
    pub file: String,
    /// Task id (see [`Task::id`]).
    pub task: String,
    /// Task family name.
    pub family: String,
    /// Instruction text.
    pub instruction: String,
    /// Phrasing index of the instruction.
    pub phrasing: usize,
    /// Whether the phrasing is in the held-out split.
    pub held_out: bool,
    /// Number of steps `T`.
    pub steps: usize,
    /// Whether the episode ended in success.
    pub success: bool,
    /// Number of subtasks `S` of the task.
    pub subtasks: usize,
    /// Subtasks completed by the end.
    pub subtasks_done: usize,
    /// The episode seed (task, layout and expert style derive from it).
    pub seed: u64,
    /// Recovery demonstrations ([`Detours`]): the first `detour_ticks` actions are a decoy's,
    /// heading for a block the instruction does not name, and are not to be imitated; the expert
    /// takes over from there. 0 (the default, and absent from older files): all expert.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub detour_ticks: usize,
    /// A policy's rollout relabelled by the expert ([`record_relabelled_episode`], DAgger): the
    /// file's `expert_actions` are the labels, its `actions` what was sent. False (the default,
    /// and absent from older files): the actions are the labels.
    #[serde(default, skip_serializing_if = "is_false")]
    pub relabelled: bool,
}

fn is_false(b: &bool) -> bool {
    !*b
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

/// Recovery demonstrations: with probability `prob` an episode starts with a decoy expert
/// heading for a block the instruction does not name, for `min_ticks..=max_ticks` ticks (drawn
/// uniformly), before the real expert takes over from where the arm is. A policy trained on them
/// sees states where the arm's motion points away from the named block, so only the instruction
/// tells the way back (the decoy's own actions are marked, [`EpisodeInfo::detour_ticks`], so a
/// trainer can leave them out of its action loss).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Detours {
    /// Probability that an episode starts with a detour (0 to 1).
    pub prob: f32,
    /// Shortest detour (ticks, ≥ 1).
    pub min_ticks: usize,
    /// Longest detour (ticks, ≥ `min_ticks`).
    pub max_ticks: usize,
}

impl Detours {
    /// No detours: plain expert demonstrations.
    pub const NONE: Detours = Detours {
        prob: 0.0,
        min_ticks: 1,
        max_ticks: 1,
    };

    /// From command-line values: a probability and `[MIN, MAX]` ticks, checked.
    pub fn from_flags(prob: f32, ticks: &[usize]) -> Result<Detours, String> {
        let (min_ticks, max_ticks) = min_max(ticks, "ticks", "")?;
        let d = Detours {
            prob,
            min_ticks,
            max_ticks,
        };
        d.validate()?;
        Ok(d)
    }

    /// Check the fields; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        check_prob(self.prob, "detour")?;
        if self.min_ticks == 0 || self.max_ticks < self.min_ticks {
            return Err(format!(
                "detour ticks {}..{}: need 1 <= min <= max",
                self.min_ticks, self.max_ticks
            ));
        }
        Ok(())
    }

    /// The detour length of the episode with seed `ep_seed` (0: none). Draws from its own
    /// stream, and nothing at all when `prob` is 0, so recordings without detours are unchanged.
    pub fn ticks(&self, ep_seed: u64) -> usize {
        let Some(mut r) = happens(self.prob, ep_seed, 5) else {
            return 0;
        };
        self.min_ticks + r.below(self.max_ticks - self.min_ticks + 1)
    }
}

/// `[MIN, MAX]` from a command-line list of `what` (in `unit`), or an error naming it.
fn min_max<T: Copy + std::fmt::Debug>(
    values: &[T],
    what: &str,
    unit: &str,
) -> Result<(T, T), String> {
    match values {
        &[min, max] => Ok((min, max)),
        _ => Err(format!(
            "{what} {values:?}: give two numbers, MIN,MAX{unit}"
        )),
    }
}

/// A probability in 0..1 (NaN is not), or an error naming `what` it is of.
fn check_prob(prob: f32, what: &str) -> Result<(), String> {
    if !(0.0..=1.0).contains(&prob) {
        return Err(format!("{what} probability {prob} is not in 0..1"));
    }
    Ok(())
}

/// Whether an event of probability `prob` happens to the episode with seed `ep_seed`, drawn from
/// the episode's stream `stream`; if it does, that stream for the event's own draws. Nothing is
/// drawn when `prob` is 0, so recordings without the event are unchanged.
fn happens(prob: f32, ep_seed: u64, stream: u64) -> Option<Rng> {
    if prob <= 0.0 {
        return None;
    }
    let mut r = Rng::new(derive_seed(ep_seed, stream));
    r.chance(prob).then_some(r)
}

/// Recovery demonstrations of a missed grasp: with probability `prob` a pick-and-place episode
/// starts with a fumbler ([`Expert::fumbler`]), the expert aiming `min_m..=max_m` (drawn
/// uniformly, in a direction drawn uniformly) away from the block, so its first close misses.
/// Once its gripper has closed on nothing, the expert takes over: it re-opens, goes back to the
/// block and grasps it. The fumbler's ticks are marked like a decoy's
/// ([`EpisodeInfo::detour_ticks`]): history for a trainer, never imitated; the re-opening is the
/// expert's, and imitated.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fumbles {
    /// Probability that a pick-and-place episode starts with a fumble (0 to 1).
    pub prob: f32,
    /// Smallest aim offset (m). Above [`crate::world::GRASP_RADIUS_M`] plus the expert's own aim
    /// jitter (±8 mm a side, 11.3 mm at most) and arrival tolerance (6 mm) every fumble misses.
    pub min_m: f32,
    /// Largest aim offset (m, ≥ `min_m`).
    pub max_m: f32,
}

impl Fumbles {
    /// The default aim offsets, `[MIN, MAX]` in mm (`record --fumble-offset-mm`).
    pub const DEFAULT_OFFSET_MM: [f32; 2] = [60.0, 75.0];

    /// No fumbles.
    pub const NONE: Fumbles = Fumbles {
        prob: 0.0,
        min_m: Self::DEFAULT_OFFSET_MM[0] / 1000.0,
        max_m: Self::DEFAULT_OFFSET_MM[1] / 1000.0,
    };

    /// From command-line values: a probability and `[MIN, MAX]` offsets in millimetres, checked.
    pub fn from_flags(prob: f32, offset_mm: &[f32]) -> Result<Fumbles, String> {
        let (min_mm, max_mm) = min_max(offset_mm, "offset", " (mm)")?;
        let f = Fumbles {
            prob,
            min_m: min_mm / 1000.0,
            max_m: max_mm / 1000.0,
        };
        f.validate()?;
        Ok(f)
    }

    /// Check the fields; the message names the bad one.
    pub fn validate(&self) -> Result<(), String> {
        check_prob(self.prob, "fumble")?;
        if !(self.min_m > 0.0 && self.min_m <= self.max_m && self.max_m <= 0.2) {
            return Err(format!(
                "fumble offset {}..{} m: need 0 < min <= max <= 0.2",
                self.min_m, self.max_m
            ));
        }
        Ok(())
    }

    /// The fumbler's aim offset for the episode with seed `ep_seed` of `family` (`None`: no
    /// fumble; always for families other than pick-and-place). Draws from its own stream, and
    /// nothing at all when `prob` is 0, so recordings without fumbles are unchanged.
    pub fn offset(&self, ep_seed: u64, family: TaskFamily) -> Option<[f32; 2]> {
        let pick_place = matches!(family, TaskFamily::PickPlaceBin | TaskFamily::PickPlaceZone);
        if !pick_place {
            return None;
        }
        let mut r = happens(self.prob, ep_seed, 8)?;
        let len = r.range_f32(self.min_m, self.max_m);
        let angle = r.range_f32(0.0, std::f32::consts::TAU);
        Some([len * angle.cos(), len * angle.sin()])
    }
}

/// Which recovery demonstrations a recording holds; an episode gets at most one, a detour first.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Recovery {
    /// Decoys before the expert.
    pub detours: Detours,
    /// Missed first grasps before the expert.
    pub fumbles: Fumbles,
}

impl Recovery {
    /// Plain expert demonstrations.
    pub const NONE: Recovery = Recovery {
        detours: Detours::NONE,
        fumbles: Fumbles::NONE,
    };
}

/// `index.json`.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Index {
    /// Format version ([`FORMAT`]).
    pub format: u32,
    /// Image height `H`.
    pub image_height: usize,
    /// Image width `W`.
    pub image_width: usize,
    /// Joints `J`.
    pub joints: usize,
    /// Action length `A = J + 1`.
    pub action_dim: usize,
    /// The episodes, in file order.
    pub episodes: Vec<EpisodeInfo>,
}

/// One episode in memory, flat row-major arrays.
#[derive(Debug, Clone, PartialEq)]
pub struct Episode {
    /// Its index entry.
    pub info: EpisodeInfo,
    /// Image height.
    pub height: usize,
    /// Image width.
    pub width: usize,
    /// Joint count `J`.
    pub joints: usize,
    /// u8 `[T, 3, H, W]`.
    pub frames: Vec<u8>,
    /// f32 `[T, J + 1]`.
    pub actions: Vec<f32>,
    /// f32 `[T, J]`.
    pub joint_positions: Vec<f32>,
    /// f32 `[T]`.
    pub gripper_opening_mm: Vec<f32>,
    /// u8 `[T, S]`.
    pub subtask_done: Vec<u8>,
    /// f32 `[T, J + 1]`, only when `info.relabelled`: the expert's label for each step's state.
    pub expert_actions: Option<Vec<f32>>,
}

impl Episode {
    /// Number of steps `T`.
    pub fn steps(&self) -> usize {
        self.info.steps
    }
    /// Bytes of one frame.
    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }
    /// Frame `t` (u8 `[3, H, W]`).
    pub fn frame(&self, t: usize) -> &[u8] {
        let n = self.frame_len();
        &self.frames[t * n..(t + 1) * n]
    }
    /// Action `t` (`J + 1` values).
    pub fn action(&self, t: usize) -> &[f32] {
        let a = self.joints + 1;
        &self.actions[t * a..(t + 1) * a]
    }
    /// Measured joint positions at step `t`.
    pub fn joint_position(&self, t: usize) -> &[f32] {
        &self.joint_positions[t * self.joints..(t + 1) * self.joints]
    }
    /// Subtask flags at step `t`.
    pub fn subtask_flags(&self, t: usize) -> &[u8] {
        let s = self.info.subtasks;
        &self.subtask_done[t * s..(t + 1) * s]
    }
}

/// Which phrasings a recording draws instructions from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Split {
    /// Training phrasings (`0..HELD_OUT_FROM`).
    Train,
    /// Held-out phrasings (`HELD_OUT_FROM..PHRASINGS`).
    HeldOut,
}

/// Run the expert on one episode and record it (frames before each action). With
/// `detour_ticks > 0` a decoy ([`Expert::decoy`], toward a block the task does not name, drawn
/// from the seed) acts for that many ticks first, and the expert continues from its last command.
pub fn record_episode(
    cfg: &DeviceConfig,
    task: &Task,
    phrasing: usize,
    seed: u64,
    camera: Camera,
    detour_ticks: usize,
) -> Episode {
    // The decoy is chosen from the world the recorder lays out, at its first tick. Every
    // layout has a block besides the named one; were there none, the decoy would head for the
    // named block (its ticks are still not imitated).
    let mut decoy: Option<Expert> = None;
    record_led_episode(
        cfg,
        task,
        phrasing,
        seed,
        camera,
        detour_ticks,
        &mut |w, _, out| {
            let d = decoy.get_or_insert_with(|| {
                let named = w.target_block(0);
                let others: Vec<usize> = (0..w.blocks().len())
                    .filter(|&b| Some(b) != named)
                    .collect();
                let k = Rng::new(derive_seed(seed, 6)).below(others.len());
                let pick = others.get(k).copied().or(named).unwrap_or(0);
                Expert::decoy(task, derive_seed(seed, 7), pick)
            });
            d.act_into(w, out);
            true
        },
    )
}

/// Run a fumbler ([`Fumbles`], aiming `offset` m away from the block) until its gripper has
/// closed without holding the block (or holds it after all), then the expert from there on;
/// record it. The fumbler acts for at most half the step budget.
pub fn record_fumble_episode(
    cfg: &DeviceConfig,
    task: &Task,
    phrasing: usize,
    seed: u64,
    camera: Camera,
    offset: [f32; 2],
) -> Episode {
    // The fumbler has the expert's style (same seed): only where it closes differs.
    let mut fumbler = Expert::fumbler(task, derive_seed(seed, 3), offset);
    let mut closing = false;
    record_led_episode(
        cfg,
        task,
        phrasing,
        seed,
        camera,
        crate::env::max_steps(task) / 2,
        &mut |w, _, out| {
            if closing && (w.gripper_shut() || w.carried().is_some()) {
                return false;
            }
            fumbler.act_into(w, out);
            closing |= crate::gripper_closes(out[w.joint_count()]);
            true
        },
    )
}

/// What acts before the expert in [`record_led_episode`]: `(world, frame, action out)`, true
/// when it wrote the tick's action, false to hand over (the expert acts this tick and after).
pub type Lead<'a> = dyn FnMut(&World, &[u8], &mut [f32]) -> bool + 'a;

/// The policy whose rollout [`record_relabelled_episode`] records: `(world, frame, action out)`.
pub type Drive<'a> = dyn FnMut(&World, &[u8], &mut [f32]) + 'a;

/// Record one episode in which `lead(world, frame, action)` acts for the first `lead_ticks`
/// ticks or until it hands over (a decoy, a fumbler, or a policy being corrected: DAgger with
/// the expert as the labeller) and the expert from there on, continuing from the lead's last
/// command. `frame` is the image just recorded for the tick. The episode's `detour_ticks` is the
/// number of ticks the lead acted.
pub fn record_led_episode(
    cfg: &DeviceConfig,
    task: &Task,
    phrasing: usize,
    seed: u64,
    camera: Camera,
    lead_ticks: usize,
    lead: &mut Lead<'_>,
) -> Episode {
    let mut rec = Recording::new(cfg, task, phrasing, seed, camera);
    let mut expert = Expert::new(task, derive_seed(seed, 3));
    let j = rec.world.joint_count();
    let mut action = vec![0.0f32; j + 1];
    let mut led = 0;
    while rec.observe() {
        let t = rec.ep.info.steps;
        if led == t && t < lead_ticks && lead(&rec.world, &rec.frame, &mut action) {
            led += 1;
        } else {
            if t == led && t > 0 {
                expert.resume_from(&action[..j]);
            }
            expert.act_into(&rec.world, &mut action);
        }
        rec.send(&action);
    }
    rec.ep.info.detour_ticks = led;
    rec.finish()
}

/// How [`record_relabelled_episode`] labels a policy's rollout and when it ends it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Relabel {
    /// Per tick, the probability (drawn from the seed) that the label is sent instead of the
    /// policy's command: the mixture policy of DAgger's β. 0: the policy alone drives.
    pub expert_prob: f32,
    /// End the episode (unsolved) once the label has held the joints still this many ticks in a
    /// row, those ticks included; 0: never, the policy drives to success or the step budget. The
    /// expert's own demonstrations hold at most 4 ticks in a row (the pauses around a grasp, a
    /// push's close); a longer run is a state the policy keeps the arm in, labelled the same
    /// way tick after tick.
    pub stop_after_holds: usize,
    /// Label with [`Expert::moving_while_opening`]: where the expert would hold still until its
    /// gripper is open, the label opens it and moves on.
    pub move_while_opening: bool,
    /// Label with [`Expert::with_lenient_events`]: close wherever the block is within reach and
    /// release wherever the block is well inside its destination, not only where the expert
    /// aimed and drew its drop spot.
    pub lenient_events: bool,
}

impl Relabel {
    /// Classic DAgger at `expert_prob`: the expert's own labels, to the end of the episode.
    pub fn new(expert_prob: f32) -> Relabel {
        Relabel {
            expert_prob,
            stop_after_holds: 0,
            move_while_opening: false,
            lenient_events: false,
        }
    }

    /// Refuse a probability outside [0, 1], naming it.
    pub fn validate(&self) -> Result<(), String> {
        if (0.0..=1.0).contains(&self.expert_prob) {
            Ok(())
        } else {
            Err(format!(
                "expert probability {}: need 0 <= p <= 1",
                self.expert_prob
            ))
        }
    }
}

/// Record one of a policy's rollouts relabelled by the expert (DAgger): each tick `drive(world,
/// frame, action)` writes what the policy sends, the expert labels the state
/// ([`Expert::label_into`], stepping from the command sent the tick before) and, with
/// probability `relabel.expert_prob` per tick (drawn from the seed), the label is sent instead
/// (the mixture policy of DAgger's β). The policy drives to the end: success, the step budget,
/// or `relabel.stop_after_holds`. The episode's `expert_actions` are the labels and `actions`
/// what was sent.
pub fn record_relabelled_episode(
    cfg: &DeviceConfig,
    task: &Task,
    phrasing: usize,
    seed: u64,
    camera: Camera,
    relabel: Relabel,
    drive: &mut Drive<'_>,
) -> Episode {
    let mut rec = Recording::new(cfg, task, phrasing, seed, camera);
    let mut expert = Expert::new(task, derive_seed(seed, 3));
    if relabel.move_while_opening {
        expert = expert.moving_while_opening();
    }
    if relabel.lenient_events {
        expert = expert.with_lenient_events();
    }
    let mut coin = Rng::new(derive_seed(seed, 8));
    let mut sent = rec.world.joint_positions().to_vec();
    sent.push(0.0);
    let mut label = sent.clone();
    let mut labels = Vec::new();
    let j = rec.world.joint_count();
    let mut holds = 0;
    while rec.observe() {
        expert.label_into(&rec.world, &sent[..j], &mut label);
        // A hold: the label's joints are the command sent the tick before (the first tick's
        // "command" is the measured start posture, so it does not count).
        holds = if rec.ep.info.steps > 0 && label[..j] == sent[..j] {
            holds + 1
        } else {
            0
        };
        drive(&rec.world, &rec.frame, &mut sent);
        if coin.chance(relabel.expert_prob) {
            sent.copy_from_slice(&label);
        }
        labels.extend_from_slice(&label);
        rec.send(&sent);
        if relabel.stop_after_holds > 0 && holds >= relabel.stop_after_holds {
            break;
        }
    }
    rec.ep.info.relabelled = true;
    rec.ep.expert_actions = Some(labels);
    rec.finish()
}

/// One episode being recorded: the world and what has been written of it so far.
struct Recording {
    world: World,
    ep: Episode,
    camera: Camera,
    frame: Vec<u8>,
    max_steps: usize,
    dt_s: f32,
}

impl Recording {
    fn new(cfg: &DeviceConfig, task: &Task, phrasing: usize, seed: u64, camera: Camera) -> Self {
        let world = World::new(cfg, task, derive_seed(seed, 2));
        let ep = Episode {
            info: EpisodeInfo {
                file: String::new(),
                task: task.id(),
                family: task.family.name().to_string(),
                instruction: task.instruction(phrasing),
                phrasing,
                held_out: is_held_out(phrasing),
                steps: 0,
                success: false,
                subtasks: task.subtasks.len(),
                subtasks_done: 0,
                seed,
                detour_ticks: 0,
                relabelled: false,
            },
            height: camera.height,
            width: camera.width,
            joints: world.joint_count(),
            frames: Vec::with_capacity(camera.frame_len() * 80),
            actions: Vec::new(),
            joint_positions: Vec::new(),
            gripper_opening_mm: Vec::new(),
            subtask_done: Vec::new(),
            expert_actions: None,
        };
        Recording {
            world,
            ep,
            camera,
            frame: vec![0u8; camera.frame_len()],
            max_steps: crate::env::max_steps(task),
            dt_s: 1.0 / cfg.control.rate_hz.max(1) as f32,
        }
    }

    /// Render and record the next step's frame (`self.frame`) and measurements; false once the
    /// task is done or the step budget spent.
    fn observe(&mut self) -> bool {
        if self.ep.info.steps >= self.max_steps || self.world.success() {
            return false;
        }
        let (w, ep) = (&self.world, &mut self.ep);
        self.camera.render(w, &mut self.frame);
        ep.frames.extend_from_slice(&self.frame);
        ep.joint_positions.extend_from_slice(w.joint_positions());
        ep.gripper_opening_mm.push(w.gripper_opening_mm());
        true
    }

    /// Send this step's action and advance the world one tick.
    fn send(&mut self, action: &[f32]) {
        let (w, ep) = (&mut self.world, &mut self.ep);
        let j = w.joint_count();
        ep.actions.extend_from_slice(action);
        w.set_joint_targets(&action[..j]);
        w.set_gripper_closed(crate::gripper_closes(action[j]));
        w.step(self.dt_s);
        ep.subtask_done
            .extend(w.subtask_flags().iter().map(|&d| u8::from(d)));
        ep.info.steps += 1;
    }

    fn finish(mut self) -> Episode {
        self.ep.info.success = self.world.success();
        self.ep.info.subtasks_done = self.world.subtasks_done();
        self.ep
    }
}

/// The task and phrasing of episode `i` of a recording with base seed `seed`.
pub fn episode_plan(
    families: &[TaskFamily],
    i: usize,
    seed: u64,
    split: Split,
) -> (Task, usize, u64) {
    let ep_seed = derive_seed(seed, i as u64);
    let family = families[i % families.len()];
    let task = Task::sample(family, &mut Rng::new(derive_seed(ep_seed, 1)));
    let mut r = Rng::new(derive_seed(ep_seed, 4));
    let phrasing = match split {
        Split::Train => r.below(HELD_OUT_FROM),
        Split::HeldOut => HELD_OUT_FROM + r.below(PHRASINGS - HELD_OUT_FROM),
    };
    (task, phrasing, ep_seed)
}

/// Record `episodes` expert episodes cycling through `families` into `dir` (created if needed).
/// Same arguments → byte-identical files.
pub fn record(
    dir: &Path,
    cfg: &DeviceConfig,
    families: &[TaskFamily],
    episodes: usize,
    seed: u64,
    camera: Camera,
    split: Split,
) -> Result<Index, DatasetError> {
    record_with_recovery(
        dir,
        cfg,
        families,
        episodes,
        seed,
        camera,
        split,
        Recovery::NONE,
    )
}

/// [`record`], some episodes starting with a detour ([`Detours`]) or a missed grasp
/// ([`Fumbles`]).
#[allow(clippy::too_many_arguments)]
pub fn record_with_recovery(
    dir: &Path,
    cfg: &DeviceConfig,
    families: &[TaskFamily],
    episodes: usize,
    seed: u64,
    camera: Camera,
    split: Split,
    recovery: Recovery,
) -> Result<Index, DatasetError> {
    let mut writer = Writer::create(dir, cfg.arm.joints.len(), camera)?;
    for i in 0..episodes {
        let (task, phrasing, ep_seed) = episode_plan(families, i, seed, split);
        let detour = recovery.detours.ticks(ep_seed);
        let ep = match recovery.fumbles.offset(ep_seed, task.family) {
            Some(offset) if detour == 0 => {
                record_fumble_episode(cfg, &task, phrasing, ep_seed, camera, offset)
            }
            _ => record_episode(cfg, &task, phrasing, ep_seed, camera, detour),
        };
        writer.write(ep)?;
    }
    writer.finish()
}

/// Writes episode files one by one, then `index.json`.
#[derive(Debug)]
pub struct Writer {
    dir: PathBuf,
    index: Index,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io {
        path: path.to_path_buf(),
        source,
    }
}

impl Writer {
    /// Start a data set in `dir` for `joints` joints and `camera`'s image size.
    pub fn create(dir: &Path, joints: usize, camera: Camera) -> Result<Writer, DatasetError> {
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        Ok(Writer {
            dir: dir.to_path_buf(),
            index: Index {
                format: FORMAT,
                image_height: camera.height,
                image_width: camera.width,
                joints,
                action_dim: joints + 1,
                episodes: Vec::new(),
            },
        })
    }

    /// Write one episode as the next file; returns its index entry.
    pub fn write(&mut self, mut ep: Episode) -> Result<EpisodeInfo, DatasetError> {
        ep.info.file = format!("ep_{:05}.safetensors", self.index.episodes.len());
        let path = self.dir.join(&ep.info.file);
        let bytes = encode_episode(&ep);
        std::fs::write(&path, bytes).map_err(io_err(&path))?;
        self.index.episodes.push(ep.info.clone());
        Ok(ep.info)
    }

    /// Write `index.json` and return the index.
    pub fn finish(self) -> Result<Index, DatasetError> {
        let path = self.dir.join("index.json");
        let mut text =
            serde_json::to_string_pretty(&self.index).map_err(|e| DatasetError::Index {
                path: path.clone(),
                message: e.to_string(),
            })?;
        text.push('\n');
        std::fs::write(&path, text).map_err(io_err(&path))?;
        Ok(self.index)
    }
}

/// The safetensors bytes of an episode, deterministic: header keys in sorted order, f32 tensors
/// first so they stay 4-byte aligned.
pub fn encode_episode(ep: &Episode) -> Vec<u8> {
    let t = ep.info.steps;
    let (j, s) = (ep.joints, ep.info.subtasks);
    let f32_bytes = |v: &[f32]| -> Vec<u8> { v.iter().flat_map(|x| x.to_le_bytes()).collect() };
    // (name, dtype, shape, bytes) in data order.
    let mut tensors: Vec<(&str, &str, Vec<usize>, Vec<u8>)> = vec![
        ("actions", "F32", vec![t, j + 1], f32_bytes(&ep.actions)),
        (
            "gripper_opening_mm",
            "F32",
            vec![t],
            f32_bytes(&ep.gripper_opening_mm),
        ),
        (
            "joint_positions",
            "F32",
            vec![t, j],
            f32_bytes(&ep.joint_positions),
        ),
        (
            "frames",
            "U8",
            vec![t, 3, ep.height, ep.width],
            ep.frames.clone(),
        ),
        ("subtask_done", "U8", vec![t, s], ep.subtask_done.clone()),
    ];
    if let Some(labels) = &ep.expert_actions {
        // Among the f32 tensors, ahead of the u8 ones, so every f32 tensor stays 4-byte aligned.
        tensors.insert(
            1,
            ("expert_actions", "F32", vec![t, j + 1], f32_bytes(labels)),
        );
    }
    let i = &ep.info;
    let mut meta: Vec<(&str, String)> = vec![
        ("family", i.family.clone()),
        ("file", i.file.clone()),
        ("held_out", i.held_out.to_string()),
        ("instruction", i.instruction.clone()),
        ("phrasing", i.phrasing.to_string()),
        ("seed", i.seed.to_string()),
        ("steps", i.steps.to_string()),
        ("subtasks", i.subtasks.to_string()),
        ("subtasks_done", i.subtasks_done.to_string()),
        ("success", i.success.to_string()),
        ("task", i.task.clone()),
    ];
    if i.detour_ticks > 0 {
        // Only when there is one, so files without detours stay byte-identical to older ones.
        meta.insert(1, ("detour_ticks", i.detour_ticks.to_string()));
    }
    if i.relabelled {
        // Likewise only when relabelled; sorted between `phrasing` and `seed`.
        let at = meta
            .iter()
            .position(|(k, _)| *k > "relabelled")
            .unwrap_or(meta.len());
        meta.insert(at, ("relabelled", "true".to_string()));
    }
    let mut header = String::from("{\"__metadata__\":{");
    for (k, (key, value)) in meta.iter().enumerate() {
        if k > 0 {
            header.push(',');
        }
        header.push_str(&serde_json::Value::from(*key).to_string());
        header.push(':');
        header.push_str(&serde_json::Value::from(value.as_str()).to_string());
    }
    header.push('}');
    let mut offsets = Vec::new();
    let mut at = 0usize;
    for (_, _, _, bytes) in &tensors {
        offsets.push((at, at + bytes.len()));
        at += bytes.len();
    }
    let mut order: Vec<usize> = (0..tensors.len()).collect();
    order.sort_by_key(|&k| tensors[k].0);
    for k in order {
        let (name, dtype, shape, _) = &tensors[k];
        let shape: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
        header.push_str(&format!(
            ",\"{name}\":{{\"dtype\":\"{dtype}\",\"shape\":[{}],\"data_offsets\":[{},{}]}}",
            shape.join(","),
            offsets[k].0,
            offsets[k].1
        ));
    }
    header.push('}');
    while header.len() % 8 != 0 {
        header.push(' ');
    }
    let mut out = Vec::with_capacity(8 + header.len() + at);
    out.extend_from_slice(&(header.len() as u64).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for (_, _, _, bytes) in &tensors {
        out.extend_from_slice(bytes);
    }
    out
}

/// A data set opened for reading.
#[derive(Debug, Clone)]
pub struct Dataset {
    dir: PathBuf,
    index: Index,
}

impl Dataset {
    /// Open a data set directory (reads `index.json` only).
    pub fn open(dir: &Path) -> Result<Dataset, DatasetError> {
        let path = dir.join("index.json");
        let text = std::fs::read_to_string(&path).map_err(io_err(&path))?;
        let index: Index = serde_json::from_str(&text).map_err(|e| DatasetError::Index {
            path: path.clone(),
            message: format!("line {}: {e}", e.line()),
        })?;
        let bad = |message: String| DatasetError::Index {
            path: path.clone(),
            message,
        };
        if index.format != FORMAT {
            return Err(bad(format!(
                "format {} is not supported (this reader reads {FORMAT})",
                index.format
            )));
        }
        if index.action_dim != index.joints + 1 || index.image_height == 0 || index.image_width == 0
        {
            return Err(bad(
                "image size must be non-zero and action_dim must be joints + 1".into(),
            ));
        }
        Ok(Dataset {
            dir: dir.to_path_buf(),
            index,
        })
    }

    /// The index entries.
    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.index.episodes
    }

    /// The whole index (image size, joints).
    pub fn index(&self) -> &Index {
        &self.index
    }

    /// Number of episodes.
    pub fn len(&self) -> usize {
        self.index.episodes.len()
    }

    /// Whether the data set has no episodes.
    pub fn is_empty(&self) -> bool {
        self.index.episodes.is_empty()
    }

    /// Read episode `i` from its file, checking every tensor against the index.
    pub fn load(&self, i: usize) -> Result<Episode, DatasetError> {
        let info = self
            .index
            .episodes
            .get(i)
            .ok_or(DatasetError::NoSuchEpisode {
                index: i,
                count: self.len(),
            })?;
        load_file(&self.dir.join(&info.file), Some(info), &self.index)
    }

    /// Iterate over all episodes, loading one file at a time.
    pub fn iter(&self) -> impl Iterator<Item = Result<Episode, DatasetError>> + '_ {
        (0..self.len()).map(|i| self.load(i))
    }
}

/// Read one episode file on its own (e.g. for `dynamind-sim render`), taking sizes from its shapes.
pub fn load_episode_file(path: &Path) -> Result<Episode, DatasetError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    let bad = |message: String| DatasetError::Episode {
        path: path.to_path_buf(),
        message,
    };
    let st = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let frames = st
        .tensor("frames")
        .map_err(|e| bad(format!("tensor frames: {e}")))?;
    let actions = st
        .tensor("actions")
        .map_err(|e| bad(format!("tensor actions: {e}")))?;
    let (fs, as_) = (frames.shape().to_vec(), actions.shape().to_vec());
    if fs.len() != 4 || as_.len() != 2 || as_[1] == 0 {
        return Err(bad(format!(
            "frames shape {fs:?} / actions shape {as_:?} are not [T,3,H,W] / [T,A]"
        )));
    }
    let index = Index {
        format: FORMAT,
        image_height: fs[2],
        image_width: fs[3],
        joints: as_[1] - 1,
        action_dim: as_[1],
        episodes: Vec::new(),
    };
    drop(st);
    decode(path, &bytes, None, &index)
}

fn load_file(
    path: &Path,
    info: Option<&EpisodeInfo>,
    index: &Index,
) -> Result<Episode, DatasetError> {
    let bytes = std::fs::read(path).map_err(io_err(path))?;
    decode(path, &bytes, info, index)
}

fn decode(
    path: &Path,
    bytes: &[u8],
    info: Option<&EpisodeInfo>,
    index: &Index,
) -> Result<Episode, DatasetError> {
    use safetensors::Dtype;
    let bad = |message: String| DatasetError::Episode {
        path: path.to_path_buf(),
        message,
    };
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| bad(format!("not a safetensors file: {e}")))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| bad(format!("bad header: {e}")))?;
    let info = match info {
        Some(i) => i.clone(),
        None => info_from_metadata(meta.metadata().as_ref()).map_err(bad)?,
    };
    let (t, s, j) = (info.steps, info.subtasks, index.joints);
    let (h, w) = (index.image_height, index.image_width);
    let get = |name: &str, dtype: Dtype, shape: &[usize]| -> Result<Vec<u8>, DatasetError> {
        let v = st
            .tensor(name)
            .map_err(|e| bad(format!("tensor {name}: {e}")))?;
        if v.dtype() != dtype || v.shape() != shape {
            return Err(bad(format!(
                "tensor {name} is {:?} {:?}, the index says {dtype:?} {shape:?}",
                v.dtype(),
                v.shape()
            )));
        }
        Ok(v.data().to_vec())
    };
    let f32s = |b: Vec<u8>| -> Vec<f32> {
        b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect()
    };
    Ok(Episode {
        frames: get("frames", Dtype::U8, &[t, 3, h, w])?,
        actions: f32s(get("actions", Dtype::F32, &[t, j + 1])?),
        joint_positions: f32s(get("joint_positions", Dtype::F32, &[t, j])?),
        gripper_opening_mm: f32s(get("gripper_opening_mm", Dtype::F32, &[t])?),
        subtask_done: get("subtask_done", Dtype::U8, &[t, s])?,
        expert_actions: if info.relabelled {
            Some(f32s(get("expert_actions", Dtype::F32, &[t, j + 1])?))
        } else {
            None
        },
        info,
        height: h,
        width: w,
        joints: j,
    })
}

fn info_from_metadata(
    meta: Option<&std::collections::HashMap<String, String>>,
) -> Result<EpisodeInfo, String> {
    let meta = meta.ok_or("no __metadata__ in the header")?;
    let get = |k: &str| {
        meta.get(k)
            .cloned()
            .ok_or(format!("metadata field {k:?} is missing"))
    };
    let num = |k: &str| -> Result<u64, String> {
        get(k)?
            .parse()
            .map_err(|_| format!("metadata field {k:?} is not a number"))
    };
    let flag = |k: &str| -> Result<bool, String> {
        get(k)?
            .parse()
            .map_err(|_| format!("metadata field {k:?} is not true/false"))
    };
    Ok(EpisodeInfo {
        file: get("file")?,
        task: get("task")?,
        family: get("family")?,
        instruction: get("instruction")?,
        phrasing: num("phrasing")? as usize,
        held_out: flag("held_out")?,
        steps: num("steps")? as usize,
        success: flag("success")?,
        subtasks: num("subtasks")? as usize,
        subtasks_done: num("subtasks_done")? as usize,
        seed: num("seed")?,
        detour_ticks: match meta.get("detour_ticks") {
            None => 0,
            Some(_) => num("detour_ticks")? as usize,
        },
        relabelled: match meta.get("relabelled") {
            None => false,
            Some(_) => flag("relabelled")?,
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn families() -> Vec<TaskFamily> {
        TaskFamily::ALL.to_vec()
    }

    #[test]
    fn same_seed_gives_identical_bytes_and_a_different_seed_does_not() {
        let cfg = crate::default_config();
        let (a, b, c) = (
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
            tempfile::tempdir().unwrap(),
        );
        let cam = Camera::new(32, 32);
        record(a.path(), &cfg, &families(), 5, 42, cam, Split::Train).unwrap();
        record(b.path(), &cfg, &families(), 5, 42, cam, Split::Train).unwrap();
        record(c.path(), &cfg, &families(), 5, 43, cam, Split::Train).unwrap();
        for f in ["index.json", "ep_00000.safetensors", "ep_00004.safetensors"] {
            let (x, y, z) = (
                std::fs::read(a.path().join(f)).unwrap(),
                std::fs::read(b.path().join(f)).unwrap(),
                std::fs::read(c.path().join(f)).unwrap(),
            );
            assert_eq!(x, y, "{f} differs between two recordings with one seed");
            assert_ne!(x, z, "{f} is the same for another seed");
        }
    }

    #[test]
    fn episodes_read_back_with_the_shapes_and_values_written() {
        let cfg = crate::default_config();
        let dir = tempfile::tempdir().unwrap();
        let cam = Camera::new(64, 64);
        let index = record(dir.path(), &cfg, &families(), 5, 7, cam, Split::HeldOut).unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        assert_eq!(ds.len(), 5);
        assert_eq!(ds.index(), &index);
        for (i, ep) in ds.iter().enumerate() {
            let ep = ep.unwrap();
            let (task, phrasing, seed) = episode_plan(&families(), i, 7, Split::HeldOut);
            assert_eq!(ep.info.task, task.id());
            assert!(ep.info.held_out && is_held_out(phrasing));
            assert!(ep.info.success, "{}", ep.info.task);
            let again = record_episode(&cfg, &task, phrasing, seed, cam, 0);
            assert_eq!(ep.frames, again.frames);
            assert_eq!(ep.actions, again.actions);
            assert!(ep.subtask_flags(ep.steps() - 1).iter().all(|&f| f == 1));
            assert!(ep.subtask_flags(0).iter().all(|&f| f == 0));
            assert_eq!(ep.frame(0).len(), 3 * 64 * 64);
            assert_eq!(ep.action(0).len(), 4);
            assert!(ep.gripper_opening_mm[0] > 79.0);
            let solo = load_episode_file(&dir.path().join(&ep.info.file)).unwrap();
            assert_eq!(solo, ep, "metadata carries the index entry");
        }
        assert!(matches!(
            ds.load(5),
            Err(DatasetError::NoSuchEpisode { index: 5, count: 5 })
        ));
    }

    /// `episodes` of `families` (seed 3, 16×16 frames) recorded plain and with `recovery`:
    /// `(plain dir, its index, recovery dir, its index)`.
    fn recorded_plain_and_with(
        families: &[TaskFamily],
        episodes: usize,
        recovery: Recovery,
    ) -> (tempfile::TempDir, Index, tempfile::TempDir, Index) {
        let cfg = crate::default_config();
        let (plain, led) = (tempfile::tempdir().unwrap(), tempfile::tempdir().unwrap());
        let cam = Camera::new(16, 16);
        let a = record(plain.path(), &cfg, families, episodes, 3, cam, Split::Train).unwrap();
        let b = record_with_recovery(
            led.path(),
            &cfg,
            families,
            episodes,
            3,
            cam,
            Split::Train,
            recovery,
        )
        .unwrap();
        (plain, a, led, b)
    }

    /// The expert's first tick `n` continues from the lead's last command: no joint jumps more
    /// than its max step.
    fn assert_smooth_hand_over(cfg: &DeviceConfig, ep: &Episode, n: usize, k: usize) {
        for (j, joint) in cfg.arm.joints.iter().enumerate() {
            let jump = (ep.action(n)[j] - ep.action(n - 1)[j]).abs();
            assert!(
                jump <= joint.max_step_rad,
                "episode {k} joint {j}: jump {jump}"
            );
        }
    }

    #[test]
    fn detour_episodes_start_off_course_then_the_expert_recovers() {
        let cfg = crate::default_config();
        let fams = [
            TaskFamily::Reach,
            TaskFamily::PickPlaceBin,
            TaskFamily::Push,
        ];
        let d = Detours {
            prob: 1.0,
            min_ticks: 5,
            max_ticks: 8,
        };
        let recovery = Recovery {
            detours: d,
            ..Recovery::NONE
        };
        let (plain, a, detour, b) = recorded_plain_and_with(&fams, 9, recovery);
        let text = std::fs::read_to_string(plain.path().join("index.json")).unwrap();
        assert!(
            !text.contains("detour_ticks"),
            "plain recordings keep the old index"
        );
        let ds = Dataset::open(detour.path()).unwrap();
        for (k, (pa, de)) in a.episodes.iter().zip(&b.episodes).enumerate() {
            assert!((5..=8).contains(&de.detour_ticks), "{de:?}");
            assert!(pa.success && de.success, "episode {k}: the expert recovers");
            let ep = ds.load(k).unwrap();
            assert_eq!(ep.info, *de);
            let solo = load_episode_file(&detour.path().join(&de.file)).unwrap();
            assert_eq!(
                solo.info.detour_ticks, de.detour_ticks,
                "metadata carries it"
            );
            let first = Dataset::open(plain.path()).unwrap().load(k).unwrap();
            assert_eq!(first.frame(0), ep.frame(0), "same layout");
            let n = de.detour_ticks;
            assert!(
                (0..n).all(|t| ep.action(t)[3] == 0.0),
                "the decoy keeps the gripper open"
            );
            assert_ne!(
                &first.actions[..4 * n],
                &ep.actions[..4 * n],
                "the decoy moves elsewhere"
            );
            assert_smooth_hand_over(&cfg, &ep, n, k);
        }
        let mut half = 0;
        let p = Detours { prob: 0.5, ..d };
        for s in 0..400 {
            assert_eq!(Detours::NONE.ticks(s), 0);
            half += usize::from(p.ticks(s) > 0);
        }
        assert!((160..240).contains(&half), "{half} of 400 with p = 0.5");
        assert!(
            Detours { prob: 1.5, ..d }
                .validate()
                .unwrap_err()
                .contains("probability")
        );
        let e = Detours { min_ticks: 9, ..d }.validate().unwrap_err();
        assert!(e.contains("9..8"), "{e}");
        assert_eq!(Detours::from_flags(1.0, &[5, 8]), Ok(d));
        let e = Detours::from_flags(1.0, &[5]).unwrap_err();
        assert!(e.contains("[5]: give two numbers"), "{e}");
        assert!(Detours::from_flags(f32::NAN, &[5, 8]).is_err());
    }

    #[test]
    fn fumble_episodes_close_beside_the_block_then_the_expert_reopens_and_grasps() {
        let cfg = crate::default_config();
        let fams = [
            TaskFamily::Reach,
            TaskFamily::PickPlaceBin,
            TaskFamily::PickPlaceZone,
            TaskFamily::Push,
        ];
        let recovery = Recovery {
            fumbles: Fumbles {
                prob: 1.0,
                ..Fumbles::NONE
            },
            ..Recovery::NONE
        };
        let (plain, _, fumbled, b) = recorded_plain_and_with(&fams, 8, recovery);
        let (pa, fu) = (
            Dataset::open(plain.path()).unwrap(),
            Dataset::open(fumbled.path()).unwrap(),
        );
        let shut_mm = cfg.arm.gripper.min_opening_mm + 0.5;
        for (k, info) in b.episodes.iter().enumerate() {
            let (first, ep) = (pa.load(k).unwrap(), fu.load(k).unwrap());
            let n = info.detour_ticks;
            if !info.family.starts_with("pick_place") {
                assert_eq!(
                    n, 0,
                    "episode {k} ({}): only pick-and-place fumbles",
                    info.family
                );
                assert_eq!(first.actions, ep.actions, "episode {k}: unchanged");
                continue;
            }
            assert!(n > 0 && info.success, "episode {k}: {info:?}");
            assert_eq!(first.frame(0), ep.frame(0), "episode {k}: same layout");
            assert!(
                (0..n).any(|t| ep.action(t)[3] == 1.0),
                "episode {k}: the fumbler closes"
            );
            assert!(
                ep.gripper_opening_mm[n] <= shut_mm,
                "episode {k}: handed over shut on nothing ({} mm)",
                ep.gripper_opening_mm[n]
            );
            assert_eq!(
                ep.action(n)[3],
                0.0,
                "episode {k}: the expert re-opens first"
            );
            // Shut on nothing at the hand-over, a success at the end: the expert's own close
            // grasped the block.
            assert!(
                (n..ep.steps()).any(|t| ep.action(t)[3] == 1.0),
                "episode {k}: the expert closes again"
            );
            assert_smooth_hand_over(&cfg, &ep, n, k);
        }
        for s in 0..50 {
            assert_eq!(Fumbles::NONE.offset(s, TaskFamily::PickPlaceBin), None);
            let o = recovery
                .fumbles
                .offset(s, TaskFamily::PickPlaceZone)
                .unwrap();
            let len = (o[0] * o[0] + o[1] * o[1]).sqrt();
            assert!((0.06 - 1e-6..=0.075 + 1e-6).contains(&len), "{len}");
            assert_eq!(recovery.fumbles.offset(s, TaskFamily::Push), None);
        }
        assert_eq!(
            Fumbles::from_flags(1.0, &Fumbles::DEFAULT_OFFSET_MM),
            Ok(recovery.fumbles)
        );
        let e = Fumbles::from_flags(1.0, &[70.0, 55.0]).unwrap_err();
        assert!(e.contains("0.07..0.055"), "{e}");
        assert!(Fumbles::from_flags(1.0, &[0.0, 55.0]).is_err());
        let e = Fumbles::from_flags(2.0, &[55.0, 70.0]).unwrap_err();
        assert!(e.contains("probability 2"), "{e}");
        let e = Fumbles::from_flags(1.0, &[55.0]).unwrap_err();
        assert!(e.contains("[55.0]: give two numbers"), "{e}");
    }

    #[test]
    fn corrupt_files_are_refused_naming_the_file_and_tensor() {
        let cfg = crate::default_config();
        let dir = tempfile::tempdir().unwrap();
        record(
            dir.path(),
            &cfg,
            &[TaskFamily::Reach],
            1,
            1,
            Camera::new(16, 16),
            Split::Train,
        )
        .unwrap();
        let idx = dir.path().join("index.json");
        let text = std::fs::read_to_string(&idx).unwrap();
        std::fs::write(
            &idx,
            text.replace("\"joints\": 3", "\"joints\": 2")
                .replace("\"action_dim\": 4", "\"action_dim\": 3"),
        )
        .unwrap();
        let e = Dataset::open(dir.path())
            .unwrap()
            .load(0)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ep_00000.safetensors") && e.contains("tensor actions"),
            "{e}"
        );
        std::fs::write(&idx, "{\"format\": 2}").unwrap();
        let e = Dataset::open(dir.path()).unwrap_err().to_string();
        assert!(e.contains("index.json"), "{e}");
        std::fs::write(dir.path().join("ep_00000.safetensors"), b"garbage").unwrap();
        let e = load_episode_file(&dir.path().join("ep_00000.safetensors"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("not a safetensors file"), "{e}");
    }

    /// A relabelled episode of `task` (seed `seed`, 16×16 frames) driven by `driver`, and per
    /// tick what the driver saw: (its target block held, gripper shut on nothing, in the push).
    fn relabelled_by(
        task: &Task,
        seed: u64,
        relabel: Relabel,
        mut driver: Expert,
    ) -> (Episode, Vec<(bool, bool)>) {
        let cfg = crate::default_config();
        let mut seen = Vec::new();
        let ep = record_relabelled_episode(
            &cfg,
            task,
            0,
            seed,
            Camera::new(16, 16),
            relabel,
            &mut |w, _, out| {
                let k = w.subtasks_done().min(task.subtasks.len() - 1);
                let held = w.carried().is_some() && w.carried() == w.target_block(k);
                seen.push((held, w.gripper_shut() && w.carried().is_none()));
                driver.act_into(w, out);
            },
        );
        (ep, seen)
    }

    #[test]
    fn the_expert_relabelling_its_own_rollout_gives_its_own_actions() {
        for (i, family) in families().into_iter().enumerate() {
            for n in 0..3u64 {
                let seed = derive_seed(77, 10 * i as u64 + n);
                let task = Task::sample(family, &mut Rng::new(seed));
                let (ep, _) = relabelled_by(
                    &task,
                    seed,
                    Relabel::new(0.5),
                    Expert::new(&task, derive_seed(seed, 3)),
                );
                assert!(
                    ep.info.relabelled && ep.info.success,
                    "{family:?} {n}: {:?}",
                    ep.info
                );
                let labels = ep.expert_actions.as_ref().unwrap();
                assert_eq!(labels.len(), ep.actions.len());
                assert_eq!(
                    labels, &ep.actions,
                    "{family:?} {n}: labels differ from what was sent"
                );
            }
        }
    }

    #[test]
    fn labels_reopen_a_gripper_shut_on_nothing_and_carry_a_block_another_driver_grasped() {
        // (A labeller joining a push is `expert::tests::a_labeller_joining_mid_push_pushes_on`.)
        let a = 4;
        let (mut missed, mut held) = ([0, 0], [0, 0]);
        for family in [TaskFamily::PickPlaceBin, TaskFamily::PickPlaceZone] {
            for n in 0..6u64 {
                let seed = derive_seed(91, n + 10 * family as u64);
                let task = Task::sample(family, &mut Rng::new(seed));
                // A fumbler closes beside the block: the labels say open wherever it is shut.
                let fumbler = Expert::fumbler(&task, derive_seed(seed, 3), [0.065, 0.0]);
                let (ep, seen) = relabelled_by(&task, seed, Relabel::new(0.0), fumbler);
                let labels = ep.expert_actions.unwrap();
                for (t, &(_, shut)) in seen.iter().enumerate() {
                    if shut {
                        missed[0] += 1;
                        missed[1] += usize::from(labels[t * a + 3] == 0.0);
                    }
                }
                // Another expert's style (its own aim and speed) grasps first; while it holds
                // the block closed, the labels carry it (releasing only at the labeller's own
                // drop spot, a few ticks).
                let other = Expert::new(&task, derive_seed(seed ^ 0x5eed, 3));
                let (ep, seen) = relabelled_by(&task, seed, Relabel::new(0.0), other);
                let labels = ep.expert_actions.unwrap();
                for (t, &(hold, _)) in seen.iter().enumerate() {
                    if hold && ep.actions[t * a + 3] == 1.0 {
                        held[0] += 1;
                        held[1] += usize::from(labels[t * a + 3] == 1.0);
                    }
                }
            }
        }
        assert!(
            missed[0] > 20 && missed[1] == missed[0],
            "shut on nothing {missed:?}"
        );
        assert!(
            held[0] > 100 && held[1] * 10 >= held[0] * 9,
            "held {held:?}"
        );
    }

    /// The longest run of hold labels (joints equal to the command sent the tick before) in `ep`,
    /// and the tick it ends on.
    fn longest_hold(ep: &Episode) -> (usize, usize) {
        let (a, j) = (ep.joints + 1, ep.joints);
        let labels = ep.expert_actions.as_ref().unwrap();
        let (mut run, mut best) = (0, (0, 0));
        for t in 1..ep.info.steps {
            let hold = labels[t * a..t * a + j] == ep.actions[(t - 1) * a..(t - 1) * a + j];
            run = if hold { run + 1 } else { 0 };
            if run > best.0 {
                best = (run, t);
            }
        }
        best
    }

    #[test]
    fn a_relabelled_rollout_stops_where_the_label_keeps_holding_still() {
        // A fumbler closes beside the block and drives on shut: the expert's label holds still
        // (open first) tick after tick. With `stop_after_holds` the episode is the same rollout
        // cut at the end of the first run of that many holds.
        let mut cut = 0;
        for n in 0..6u64 {
            let seed = derive_seed(93, n);
            let task = Task::sample(TaskFamily::PickPlaceBin, &mut Rng::new(seed));
            let fumbler = || Expert::fumbler(&task, derive_seed(seed, 3), [0.065, 0.0]);
            let (whole, _) = relabelled_by(&task, seed, Relabel::new(0.5), fumbler());
            let stop = Relabel {
                stop_after_holds: 5,
                ..Relabel::new(0.5)
            };
            let (ep, _) = relabelled_by(&task, seed, stop, fumbler());
            let t = ep.info.steps;
            assert!(t <= whole.info.steps && ep.info.relabelled);
            let a = ep.joints + 1;
            assert_eq!(ep.actions[..], whole.actions[..t * a], "{n}: not a prefix");
            assert_eq!(
                ep.expert_actions.as_ref().unwrap()[..],
                whole.expert_actions.as_ref().unwrap()[..t * a]
            );
            assert_eq!(ep.frames.len(), t * Camera::new(16, 16).frame_len());
            if t < whole.info.steps {
                cut += 1;
                assert!(!ep.info.success, "{n}: {:?}", ep.info);
                // It ends on the fifth hold in a row, the first such run.
                assert_eq!(longest_hold(&ep), (5, t - 1), "{n}");
            } else {
                assert!(longest_hold(&whole).0 < 5, "{n}: ran past a run of 5 holds");
            }
        }
        assert!(cut >= 3, "only {cut} of 6 fumbled rollouts were cut");
    }

    #[test]
    fn a_labeller_moving_while_opening_opens_and_moves_on_where_the_expert_holds() {
        // The same fumbled rollouts: where the expert's label would hold still with the gripper
        // shut on nothing, the moving labeller's says open and steps toward the block.
        let (mut shut, mut expert_holds, mut moving_holds) = (0, 0, 0);
        for n in 0..6u64 {
            let seed = derive_seed(93, n);
            let task = Task::sample(TaskFamily::PickPlaceBin, &mut Rng::new(seed));
            let fumbler = || Expert::fumbler(&task, derive_seed(seed, 3), [0.065, 0.0]);
            let moving = Relabel {
                move_while_opening: true,
                ..Relabel::new(0.0)
            };
            // With β = 0 the fumbler alone drives: both rollouts are the same, only the labels
            // differ.
            let (ep, seen) = relabelled_by(&task, seed, Relabel::new(0.0), fumbler());
            let (mv, _) = relabelled_by(&task, seed, moving, fumbler());
            assert_eq!(ep.actions, mv.actions, "{n}");
            let a = ep.joints + 1;
            let (l0, l1) = (ep.expert_actions.unwrap(), mv.expert_actions.unwrap());
            for (t, &(_, s)) in seen.iter().enumerate().skip(1) {
                if s {
                    shut += 1;
                    let prev = &ep.actions[(t - 1) * a..(t - 1) * a + 3];
                    expert_holds += usize::from(&l0[t * a..t * a + 3] == prev);
                    moving_holds += usize::from(&l1[t * a..t * a + 3] == prev);
                    assert_eq!(l1[t * a + 3], 0.0, "{n} tick {t}: not labelled open");
                }
            }
        }
        assert!(shut > 100, "{shut}");
        assert!(
            expert_holds * 2 > shut,
            "expert holds {expert_holds} of {shut}"
        );
        assert!(
            moving_holds * 10 < shut,
            "moving labeller holds {moving_holds} of {shut}"
        );
    }

    #[test]
    fn lenient_labels_close_near_the_block_and_release_inside_the_destination() {
        // A driver aiming 1.5 cm beside the block (inside the grasp radius, outside the expert's
        // 6 mm) and dropping at its own spot: near the block the lenient labeller says close
        // where the expert says go on to its own aim; carrying the block well inside the
        // destination it says release where the expert carries on to its own drop spot.
        use crate::expert::{LENIENT_GRASP_M, LENIENT_INSIDE_M};
        let cfg = crate::default_config();
        let a = 4;
        // [ticks, expert labels the event, lenient labels the event], for the close and release.
        let (mut close, mut release) = ([0usize; 3], [0usize; 3]);
        for family in [TaskFamily::PickPlaceBin, TaskFamily::PickPlaceZone] {
            for n in 0..6u64 {
                let seed = derive_seed(95, n + 10 * family as u64);
                let task = Task::sample(family, &mut Rng::new(seed));
                let mut labels = Vec::new();
                let mut near = Vec::new();
                for lenient_events in [false, true] {
                    let relabel = Relabel {
                        lenient_events,
                        ..Relabel::new(0.0)
                    };
                    let mut driver = Expert::fumbler(&task, derive_seed(seed, 3), [0.015, 0.0]);
                    near.clear();
                    let ep = record_relabelled_episode(
                        &cfg,
                        &task,
                        0,
                        seed,
                        Camera::new(16, 16),
                        relabel,
                        &mut |w, _, out| {
                            let bi = w.target_block(0).unwrap();
                            let b = w.blocks()[bi].pos;
                            let d = crate::world::dist(b, w.end_effector());
                            let open = crate::expert::open_enough(w);
                            let region = match task.subtasks[0].kind.zone() {
                                Some(z) => w.zone(z),
                                None => w.bin(),
                            };
                            let inside = region.contains_by(b, LENIENT_INSIDE_M + 0.005);
                            near.push((
                                open && w.carried().is_none() && d < LENIENT_GRASP_M - 0.002,
                                w.carried() == Some(bi) && inside,
                            ));
                            driver.act_into(w, out);
                        },
                    );
                    labels.push(ep.expert_actions.unwrap());
                }
                for (t, &(by_block, over_goal)) in near.iter().enumerate() {
                    let g = |l: &Vec<f32>| l[t * a + 3];
                    if by_block {
                        close[0] += 1;
                        close[1] += usize::from(g(&labels[0]) == 1.0);
                        close[2] += usize::from(g(&labels[1]) == 1.0);
                    }
                    if over_goal {
                        release[0] += 1;
                        release[1] += usize::from(g(&labels[0]) == 0.0);
                        release[2] += usize::from(g(&labels[1]) == 0.0);
                    }
                }
            }
        }
        assert!(close[0] > 20 && close[2] == close[0], "close {close:?}");
        assert!(
            close[1] * 2 < close[0],
            "the expert closes there too: {close:?}"
        );
        assert!(
            release[0] > 20 && release[2] * 10 >= release[0] * 9,
            "release {release:?}"
        );
        assert!(
            release[1] * 2 < release[0],
            "the expert releases there too: {release:?}"
        );
    }

    #[test]
    fn relabelled_episodes_read_back_with_their_labels() {
        let cfg = crate::default_config();
        let dir = tempfile::tempdir().unwrap();
        let task = Task::sample(TaskFamily::Reach, &mut Rng::new(4));
        let mut w = Writer::create(dir.path(), 3, Camera::new(16, 16)).unwrap();
        let drive =
            &mut |_: &World, _: &[u8], out: &mut [f32]| out.copy_from_slice(&[0.1, 0.2, 0.3, 0.0]);
        let ep = record_relabelled_episode(
            &cfg,
            &task,
            1,
            4,
            Camera::new(16, 16),
            Relabel::new(0.0),
            drive,
        );
        assert!(ep.actions.chunks(4).all(|c| c == [0.1, 0.2, 0.3, 0.0]));
        assert_ne!(ep.expert_actions.as_ref(), Some(&ep.actions));
        w.write(ep.clone()).unwrap();
        w.write(record_episode(&cfg, &task, 1, 4, Camera::new(16, 16), 0))
            .unwrap();
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let back = ds.load(0).unwrap();
        assert_eq!(back.expert_actions, ep.expert_actions);
        assert_eq!(
            back.info,
            EpisodeInfo {
                file: "ep_00000.safetensors".into(),
                ..ep.info
            }
        );
        assert_eq!(ds.load(1).unwrap().expert_actions, None);
        let text = std::fs::read_to_string(dir.path().join("index.json")).unwrap();
        assert_eq!(text.matches("\"relabelled\": true").count(), 1, "{text}");
        // An index that says relabelled over a file without labels is refused, naming the tensor.
        let mut idx: Index = serde_json::from_str(&text).unwrap();
        idx.episodes[1].relabelled = true;
        let path = dir.path().join("index.json");
        std::fs::write(&path, serde_json::to_string(&idx).unwrap()).unwrap();
        let e = Dataset::open(dir.path())
            .unwrap()
            .load(1)
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("ep_00001") && e.contains("expert_actions"),
            "{e}"
        );
    }
}
