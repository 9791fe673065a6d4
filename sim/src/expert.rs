//! The scripted expert: inverse kinematics plus a phase machine per subtask, with per-episode
//! variation (speed, aim, drop spot, pauses) so demonstrations are not all alike.
//!
//! It reads the true world state (privileged information) and outputs exactly what a policy
//! outputs: absolute joint targets (rad) + gripper (1.0 close, 0.0 open). Its joint targets never
//! change by more than 95 % of `max_step_rad` per tick, so the runtime's safety filter would pass
//! them unchanged and a policy trained on them can be executed as is.
//!
//! Phases: reach → move to the block. Pick-and-place → open, go to the block, close until it is
//! held, carry to a spot in the destination, open. Push → open, go to a stand-off point behind the
//! block (opposite the goal), close, push along the block→goal line while re-centring; if the
//! block slips sideways, open and re-approach.

use crate::rng::{Rng, derive_seed};
use crate::tasks::{SubtaskKind, Task, TaskFamily};
use crate::world::{BLOCK_RADIUS_M, PUSH_STANDOFF_M, TIP_RADIUS_M, World, dist, unit};
use dynamind_firmware_config::DeviceConfig;

/// How the expert moves this tick.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Move {
    /// Stay.
    Hold,
    /// Free move in joint space (nothing touches anything).
    Transit,
    /// Straight Cartesian steps of this length (m) while in contact.
    Line(f32),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Phase {
    Start,
    GoTo,
    Close,
    Carry,
    Release,
    Approach,
    ClosePush,
    Push,
}

/// The scripted demonstrator for one episode.
#[derive(Debug, Clone)]
pub struct Expert {
    task: Task,
    rng: Rng,
    joint_speed: f32,
    push_speed_m: f32,
    aim: [f32; 2],
    drop: [f32; 2],
    pause: u32,
    subtask: usize,
    phase: Phase,
    /// `Some(block)`: a decoy that heads for this block (an index into [`World::blocks`]) with
    /// the gripper open, whatever the task says ([`Expert::decoy`]).
    decoy: Option<usize>,
    /// Added to every aim ([`Expert::fumbler`]): 0 for the expert.
    aim_offset: [f32; 2],
    /// Move on while the gripper opens instead of holding still until it is open
    /// ([`Expert::moving_while_opening`]): false for the expert.
    move_while_opening: bool,
    /// Close and release wherever that works ([`Expert::with_lenient_events`]): false for the
    /// expert.
    lenient_events: bool,
    last: Vec<f32>,
    current: Vec<f32>,
    scratch: Vec<f32>,
}

const ARRIVED_M: f32 = 0.012;
/// [`Expert::with_lenient_events`] closes with the block this near (m): half the grasp radius.
pub const LENIENT_GRASP_M: f32 = crate::world::GRASP_RADIUS_M * 0.5;
/// [`Expert::with_lenient_events`] releases with the carried block this far inside its
/// destination region (m).
pub const LENIENT_INSIDE_M: f32 = 0.03;

/// Whether the gripper is open far enough for the expert to go for a block or reach: 5 mm wider
/// than a block.
pub fn open_enough(world: &World) -> bool {
    world.gripper_opening_mm() >= world.grip_width_mm() + 5.0
}

/// Where `ee` is relative to the contact point behind a block at `block` pushed toward `goal`:
/// `(along, across)` the block → goal line, m (along < 0: behind the contact point).
pub fn push_offset(block: [f32; 2], goal: [f32; 2], ee: [f32; 2]) -> (f32, f32) {
    let d = unit([goal[0] - block[0], goal[1] - block[1]]);
    let nrm = [-d[1], d[0]];
    let r = BLOCK_RADIUS_M + TIP_RADIUS_M;
    let contact = [block[0] - d[0] * r, block[1] - d[1] * r];
    let e = [ee[0] - contact[0], ee[1] - contact[1]];
    (e[0] * d[0] + e[1] * d[1], e[0] * nrm[0] + e[1] * nrm[1])
}

/// Whether a push at [`push_offset`] `(along, across)` is one the expert keeps pushing: at most
/// 2.5 cm across the line and 8 cm behind the contact point; beyond, it opens and re-approaches.
pub fn on_push_line(along: f32, across: f32) -> bool {
    across.abs() <= 0.025 && along >= -0.08
}

impl Expert {
    /// An expert for `task`; `seed` draws its per-episode style.
    pub fn new(task: &Task, seed: u64) -> Expert {
        let mut rng = Rng::new(seed);
        Expert {
            task: task.clone(),
            joint_speed: rng.range_f32(0.6, 0.95),
            push_speed_m: rng.range_f32(0.014, 0.022),
            aim: [0.0; 2],
            drop: [0.0; 2],
            pause: 0,
            rng,
            subtask: usize::MAX,
            phase: Phase::Start,
            decoy: None,
            aim_offset: [0.0; 2],
            move_while_opening: false,
            lenient_events: false,
            last: Vec::new(),
            current: Vec::new(),
            scratch: Vec::new(),
        }
    }

    /// A decoy for recovery demonstrations: it moves toward block `block` (an index into
    /// [`World::blocks`]) as a reach would, gripper open, ignoring which block the task names.
    pub fn decoy(task: &Task, seed: u64, block: usize) -> Expert {
        Expert {
            decoy: Some(block),
            ..Expert::new(task, seed)
        }
    }

    /// A fumbler for recovery demonstrations: the expert, but aiming `offset` (m, table
    /// coordinates) away from each block it goes for, so a pick-and-place closes where it cannot
    /// grasp (beyond [`crate::world::GRASP_RADIUS_M`]) as a policy that misjudges the block does.
    pub fn fumbler(task: &Task, seed: u64, offset: [f32; 2]) -> Expert {
        Expert {
            aim_offset: offset,
            ..Expert::new(task, seed)
        }
    }

    /// This expert, but moving on toward its next goal while its gripper opens, where the expert
    /// holds still until it is open (before going to a block, re-approaching a push, or reaching).
    /// It still waits to be open before it closes. A labeller for states a policy drove into with
    /// the gripper shut on nothing ([`crate::dataset::Relabel::move_while_opening`]): there the
    /// expert's hold is the right label only if the open it also sends is then taken.
    pub fn moving_while_opening(self) -> Expert {
        Expert {
            move_while_opening: true,
            ..self
        }
    }

    /// This expert, but closing and releasing wherever that works rather than only where it
    /// aimed: it closes once its gripper is open and the block is within [`LENIENT_GRASP_M`] (the
    /// expert: its own aim point within 6 mm, the arm at rest), and releases once the carried
    /// block is [`LENIENT_INSIDE_M`] or more inside its destination (the expert: within 1.2 cm of
    /// the drop spot it drew). A labeller for a policy's rollouts
    /// ([`crate::dataset::Relabel::lenient_events`]): the expert's own conditions are tighter than
    /// a policy can place the arm, so near the block or over the destination they say "not yet".
    pub fn with_lenient_events(self) -> Expert {
        Expert {
            lenient_events: true,
            ..self
        }
    }

    /// Whether to hold still this tick for a gripper that is not yet open enough.
    fn waits_to_open(&self, open_enough: bool) -> bool {
        !open_enough && !self.move_while_opening
    }

    /// Continue from joint command `command` (rad) instead of the measured joints, e.g. the last
    /// command a decoy sent, so the hand-over does not jump back by the arm's tracking lag.
    pub fn resume_from(&mut self, command: &[f32]) {
        self.last = command.to_vec();
        self.scratch = vec![0.0; command.len()];
        self.current = vec![0.0; command.len()];
    }

    /// The expert's label for a state someone else drove the arm into (DAgger): what it would
    /// command now, stepping from `command` (the joint command just sent, rad) instead of its own
    /// last one. Its phase is first brought in line with the world where the other driver did
    /// what the expert would have done later: a block of its subtask already held is carried
    /// (not dropped where it was picked, nor released away from the drop spot), and a gripper
    /// already shut behind the block on the push line pushes. Call it every tick of the episode,
    /// so the phase machine and its draws (aim, drop spot, pauses) advance as in a demonstration.
    pub fn label_into(&mut self, world: &World, command: &[f32], out: &mut [f32]) {
        self.resume_from(command);
        let k = world.subtasks_done();
        if k == self.subtask
            && let (Some(sub), Some(bi)) = (self.task.subtasks.get(k), world.target_block(k))
        {
            self.phase = self.resync(world, sub.kind, bi);
        }
        self.act_into(world, out);
    }

    /// [`Expert::label_into`]'s phase for the world's state.
    fn resync(&self, world: &World, kind: SubtaskKind, bi: usize) -> Phase {
        let held = world.carried() == Some(bi);
        match (kind, self.phase) {
            // Close takes it from there as from its own grasp (with the pause it draws then).
            (SubtaskKind::PickPlaceBin | SubtaskKind::PickPlaceZone(_), Phase::GoTo) if held => {
                Phase::Close
            }
            (SubtaskKind::PickPlaceBin | SubtaskKind::PickPlaceZone(_), Phase::Release)
                if held && dist(world.end_effector(), self.drop) >= ARRIVED_M =>
            {
                Phase::Carry
            }
            (SubtaskKind::Push(z), Phase::Approach)
                if world.gripper_shut() && world.carried().is_none() =>
            {
                // Where [`Expert::plan`]'s push keeps on (and not past the block): push on.
                let (along, lat) = push_offset(
                    world.blocks()[bi].pos,
                    world.zone(z).center,
                    world.end_effector(),
                );
                if on_push_line(along, lat) && along <= BLOCK_RADIUS_M {
                    Phase::Push
                } else {
                    self.phase
                }
            }
            _ => self.phase,
        }
    }

    /// The action for the world's current state: joint targets (rad) then gripper (1.0 close).
    pub fn act(&mut self, world: &World) -> Vec<f32> {
        let mut out = vec![0.0; world.joint_count() + 1];
        self.act_into(world, &mut out);
        out
    }

    /// [`Expert::act`] into a caller buffer of `joints + 1` values.
    pub fn act_into(&mut self, world: &World, out: &mut [f32]) {
        let n = world.joint_count();
        if self.last.len() != n {
            self.last = world.joint_positions().to_vec();
            self.scratch = vec![0.0; n];
            self.current = vec![0.0; n];
        }
        let k = world.subtasks_done();
        if k >= self.task.subtasks.len() {
            out[..n].copy_from_slice(&self.last);
            out[n] = 0.0;
            return;
        }
        if k != self.subtask {
            self.subtask = k;
            self.phase = Phase::Start;
            self.aim = [
                self.aim_offset[0] + self.rng.range_f32(-0.008, 0.008),
                self.aim_offset[1] + self.rng.range_f32(-0.008, 0.008),
            ];
        }
        let (goal, close, mv) = self.plan(world, k);
        let limits = world.joint_limits();
        let max_step = world.joint_max_step_rad();
        match mv {
            Move::Hold => {}
            Move::Line(speed) => {
                // Contact moves: small straight Cartesian steps, IK close to the current posture.
                let ee = world.end_effector();
                let d = [goal[0] - ee[0], goal[1] - ee[1]];
                let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
                let s = if l > speed { speed / l } else { 1.0 };
                let wp = [ee[0] + d[0] * s, ee[1] + d[1] * s];
                self.current.copy_from_slice(&self.last);
                if world
                    .geometry()
                    .ik(wp, &self.current, limits, &mut self.scratch)
                {
                    for (i, q) in self.scratch.iter().enumerate() {
                        let m = 0.95 * max_step[i];
                        self.last[i] += (q - self.last[i]).clamp(-m, m);
                    }
                }
            }
            Move::Transit => {
                // Free moves: a comfortable goal posture, reached along a straight joint-space line
                // (Cartesian lines can fold the elbow into its limit near the base).
                self.current.copy_from_slice(&self.last);
                if world.geometry().ik_weighted(
                    goal,
                    &self.current,
                    limits,
                    0.05,
                    &mut self.scratch,
                ) {
                    let mut scale = 1.0f32;
                    for (i, q) in self.scratch.iter().enumerate() {
                        let m = self.joint_speed * max_step[i];
                        scale = scale.max((q - self.last[i]).abs() / m);
                    }
                    for (i, q) in self.scratch.iter().enumerate() {
                        self.last[i] += (q - self.last[i]) / scale;
                    }
                }
            }
        }
        out[..n].copy_from_slice(&self.last);
        out[n] = if close { 1.0 } else { 0.0 };
    }

    /// Goal point, gripper command and speed for this tick; advances the phase machine.
    fn plan(&mut self, world: &World, k: usize) -> ([f32; 2], bool, Move) {
        let mut sub = self.task.subtasks[k];
        let Some(bi) = self.decoy.or(world.target_block(k)) else {
            return (world.end_effector(), false, Move::Hold);
        };
        if self.decoy.is_some() {
            sub.kind = SubtaskKind::Reach;
        }
        let block = world.blocks()[bi].pos;
        let ee = world.end_effector();
        let open_enough = open_enough(world);
        let closed = world.gripper_shut();
        let aimed = [block[0] + self.aim[0], block[1] + self.aim[1]];
        let hold = (ee, false, Move::Hold);
        if self.pause > 0 {
            self.pause -= 1;
            let close = matches!(self.phase, Phase::Carry | Phase::Push | Phase::ClosePush);
            return (ee, close, Move::Hold);
        }
        match sub.kind {
            SubtaskKind::Reach => {
                if world.carried().is_some() || self.waits_to_open(open_enough) {
                    return hold;
                }
                (aimed, false, Move::Transit)
            }
            SubtaskKind::PickPlaceBin | SubtaskKind::PickPlaceZone(_) => {
                let region = match sub.kind.zone() {
                    Some(z) => world.zone(z),
                    None => world.bin(),
                };
                loop {
                    match self.phase {
                        Phase::Start => {
                            let j = 0.03;
                            self.drop = [
                                region.center[0] + self.rng.range_f32(-j, j),
                                region.center[1] + self.rng.range_f32(-j, j),
                            ];
                            self.phase = if world.carried() == Some(bi) {
                                Phase::Carry
                            } else {
                                Phase::GoTo
                            };
                        }
                        Phase::GoTo => {
                            if world.carried().is_some() || self.waits_to_open(open_enough) {
                                return hold;
                            }
                            let lenient = self.lenient_events && dist(ee, block) < LENIENT_GRASP_M;
                            if open_enough
                                && (lenient
                                    || dist(ee, aimed) < ARRIVED_M * 0.5
                                        && world.joint_velocities().iter().all(|v| v.abs() < 0.5))
                            {
                                self.phase = Phase::Close;
                                continue;
                            }
                            return (aimed, false, Move::Transit);
                        }
                        Phase::Close => {
                            if world.carried() == Some(bi) {
                                self.phase = Phase::Carry;
                                self.pause = self.rng.below(3) as u32;
                                continue;
                            }
                            if closed || world.carried().is_some() {
                                self.phase = Phase::GoTo;
                                return hold;
                            }
                            return (ee, true, Move::Hold);
                        }
                        Phase::Carry => {
                            if world.carried() != Some(bi) {
                                self.phase = Phase::GoTo;
                                continue;
                            }
                            if dist(ee, self.drop) < ARRIVED_M
                                || self.lenient_events
                                    && region.contains_by(world.blocks()[bi].pos, LENIENT_INSIDE_M)
                            {
                                self.phase = Phase::Release;
                                continue;
                            }
                            return (self.drop, true, Move::Transit);
                        }
                        _ => {
                            // Release: open in place; if the block did not end up inside, pick again.
                            if world.carried().is_none() && open_enough {
                                self.phase = Phase::GoTo;
                                self.pause = self.rng.below(2) as u32;
                            }
                            return hold;
                        }
                    }
                }
            }
            SubtaskKind::Push(z) => {
                let goal = world.zone(z).center;
                let d = unit([goal[0] - block[0], goal[1] - block[1]]);
                let pre = [
                    block[0] - d[0] * PUSH_STANDOFF_M,
                    block[1] - d[1] * PUSH_STANDOFF_M,
                ];
                let contact_r = BLOCK_RADIUS_M + TIP_RADIUS_M;
                let contact = [block[0] - d[0] * contact_r, block[1] - d[1] * contact_r];
                loop {
                    match self.phase {
                        Phase::Start
                        | Phase::GoTo
                        | Phase::Close
                        | Phase::Carry
                        | Phase::Release => {
                            self.phase = Phase::Approach;
                        }
                        Phase::Approach => {
                            if world.carried().is_some() || self.waits_to_open(open_enough) {
                                return hold;
                            }
                            if open_enough && dist(ee, pre) < ARRIVED_M {
                                self.phase = Phase::ClosePush;
                                continue;
                            }
                            return (pre, false, Move::Transit);
                        }
                        Phase::ClosePush => {
                            if world.carried().is_some() {
                                self.phase = Phase::Approach;
                                return hold;
                            }
                            if closed {
                                self.phase = Phase::Push;
                                continue;
                            }
                            return (pre, true, Move::Hold);
                        }
                        Phase::Push => {
                            let (along, lat) = push_offset(block, goal, ee);
                            if !on_push_line(along, lat) || world.carried().is_some() {
                                self.phase = Phase::Approach;
                                return hold;
                            }
                            let target = [contact[0] + d[0] * 0.03, contact[1] + d[1] * 0.03];
                            return (target, true, Move::Line(self.push_speed_m));
                        }
                    }
                }
            }
        }
    }
}

/// The expert's measured performance on one family.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EvalReport {
    /// The family.
    pub family: TaskFamily,
    /// Episodes run.
    pub episodes: usize,
    /// Episodes that ended in success within the step budget.
    pub successes: usize,
    /// Median episode length (ticks).
    pub median_steps: usize,
    /// Longest episode (ticks).
    pub max_steps: usize,
}

impl EvalReport {
    /// Success rate in `[0, 1]`.
    pub fn rate(&self) -> f64 {
        self.successes as f64 / self.episodes.max(1) as f64
    }
}

/// Run the expert on `episodes` seeded episodes of `family` (tasks, layouts and styles drawn as
/// [`crate::dataset::record`] draws them, without rendering) and count successes.
pub fn evaluate(cfg: &DeviceConfig, family: TaskFamily, episodes: usize, seed: u64) -> EvalReport {
    let dt_s = 1.0 / cfg.control.rate_hz.max(1) as f32;
    let mut lengths = Vec::with_capacity(episodes);
    let mut successes = 0;
    for i in 0..episodes {
        let (task, _, ep_seed) =
            crate::dataset::episode_plan(&[family], i, seed, crate::dataset::Split::Train);
        let mut world = World::new(cfg, &task, derive_seed(ep_seed, 2));
        let mut expert = Expert::new(&task, derive_seed(ep_seed, 3));
        let j = world.joint_count();
        let mut action = vec![0.0; j + 1];
        let max = crate::env::max_steps(&task);
        let mut t = 0;
        while t < max && !world.success() {
            expert.act_into(&world, &mut action);
            world.set_joint_targets(&action[..j]);
            world.set_gripper_closed(crate::gripper_closes(action[j]));
            world.step(dt_s);
            t += 1;
        }
        successes += usize::from(world.success());
        lengths.push(t);
    }
    lengths.sort_unstable();
    EvalReport {
        family,
        episodes,
        successes,
        median_steps: lengths.get(lengths.len() / 2).copied().unwrap_or(0),
        max_steps: lengths.last().copied().unwrap_or(0),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn expert_solves_every_family_at_least_98_percent() {
        let cfg = crate::default_config();
        for fam in TaskFamily::ALL {
            let r = evaluate(&cfg, fam, 50, 1000);
            assert!(r.successes * 100 >= 98 * r.episodes, "{r:?}");
            let budget = if fam == TaskFamily::Composite {
                250
            } else {
                80
            };
            assert!(r.median_steps <= budget, "{r:?}");
        }
    }

    #[test]
    fn expert_style_varies_with_the_seed() {
        let cfg = crate::default_config();
        let task = Task::from_id("pick_place_bin/red").unwrap();
        let world = World::new(&cfg, &task, 1);
        let run = |seed| {
            let mut w = world.clone();
            let mut x = Expert::new(&task, seed);
            let mut trace = Vec::new();
            while !w.success() && trace.len() < 200 {
                let a = x.act(&w);
                w.set_joint_targets(&a[..3]);
                w.set_gripper_closed(crate::gripper_closes(a[3]));
                w.step(0.05);
                trace.push(a);
            }
            assert!(w.success());
            trace
        };
        assert_eq!(run(1), run(1));
        assert_ne!(run(1), run(2));
    }

    #[test]
    fn expert_targets_respect_the_max_step_limit() {
        let cfg = crate::default_config();
        let task = Task::from_id("push/red/left+pick_place_bin/blue").unwrap();
        let mut w = World::new(&cfg, &task, 8);
        let mut x = Expert::new(&task, 8);
        let mut prev = w.joint_positions().to_vec();
        while !w.success() {
            let a = x.act(&w);
            for (i, j) in cfg.arm.joints.iter().enumerate() {
                assert!(
                    (a[i] - prev[i]).abs() <= j.max_step_rad,
                    "joint {i}: {} -> {}",
                    prev[i],
                    a[i]
                );
            }
            prev = a[..3].to_vec();
            w.set_joint_targets(&a[..3]);
            w.set_gripper_closed(crate::gripper_closes(a[3]));
            w.step(0.05);
        }
    }

    #[test]
    fn a_decoy_goes_to_the_block_it_is_given_whatever_the_task() {
        let cfg = crate::default_config();
        for id in ["reach/red", "pick_place_bin/green"] {
            let task = Task::from_id(id).unwrap();
            let world = World::new(&cfg, &task, 4);
            let named = world.target_block(0).unwrap();
            for b in (0..world.blocks().len()).filter(|&b| b != named) {
                let mut w = world.clone();
                let mut x = Expert::decoy(&task, 9, b);
                for _ in 0..60 {
                    let a = x.act(&w);
                    assert_eq!(a[3], 0.0, "{id}: the decoy never closes the gripper");
                    w.set_joint_targets(&a[..3]);
                    w.set_gripper_closed(false);
                    w.step(0.05);
                }
                let d = dist(w.end_effector(), w.blocks()[b].pos);
                assert!(d < 0.03, "{id}: decoy for block {b} ended {d} m from it");
                assert!(!w.success(), "{id}: a decoy does not do the task");
            }
        }
    }

    #[test]
    fn expert_recovers_from_random_perturbations() {
        // Random joint wiggles and gripper toggles first (blocks may get pushed or grasped), then
        // the expert takes over from wherever the world is: what a DAgger-style labeller needs.
        let cfg = crate::default_config();
        for fam in TaskFamily::ALL {
            let (mut ok, n) = (0, 30);
            for e in 0..n {
                let mut r = Rng::new(e);
                let task = Task::sample(fam, &mut r);
                let mut w = World::new(&cfg, &task, e);
                let mut tgt = [0.0f32; 3];
                for _ in 0..5 + r.below(15) {
                    for t in tgt.iter_mut() {
                        *t += r.range_f32(-0.08, 0.08);
                    }
                    w.set_joint_targets(&tgt);
                    w.set_gripper_closed(r.chance(0.5));
                    w.step(0.05);
                }
                let mut x = Expert::new(&task, e);
                for _ in 0..crate::env::max_steps(&task) {
                    if w.success() {
                        break;
                    }
                    let a = x.act(&w);
                    w.set_joint_targets(&a[..3]);
                    w.set_gripper_closed(crate::gripper_closes(a[3]));
                    w.step(0.05);
                }
                ok += usize::from(w.success());
            }
            assert!(ok * 100 >= 98 * n as usize, "{fam}: {ok}/{n}");
        }
    }

    #[test]
    fn a_labeller_joining_mid_push_pushes_on() {
        // The expert pushes; a labeller that never saw the episode joins once the block has moved
        // under the closed gripper. Its first label only starts its phase machine (a push starts
        // open); from its second it pushes on instead of opening to re-approach.
        let cfg = crate::default_config();
        let mut joined = 0;
        for e in 0..8u64 {
            let task = Task::sample(TaskFamily::Push, &mut Rng::new(e));
            let mut w = World::new(&cfg, &task, e);
            let bi = w.target_block(0).unwrap();
            let start = w.blocks()[bi].pos;
            let mut x = Expert::new(&task, e);
            for _ in 0..crate::env::max_steps(&task) {
                if dist(w.blocks()[bi].pos, start) > 0.02 && w.gripper_shut() {
                    break;
                }
                let a = x.act(&w);
                w.set_joint_targets(&a[..3]);
                w.set_gripper_closed(crate::gripper_closes(a[3]));
                w.step(0.05);
            }
            if w.success() || !w.gripper_shut() {
                continue;
            }
            let mut label = [0.0f32; 4];
            let mut late = Expert::new(&task, e + 100);
            late.label_into(&w, w.joint_targets(), &mut label);
            late.label_into(&w, w.joint_targets(), &mut label);
            assert_eq!(label[3], 1.0, "episode {e}: the labeller opens mid-push");
            joined += 1;
        }
        assert!(joined >= 6, "only {joined} of 8 episodes reached a push");
    }
}
