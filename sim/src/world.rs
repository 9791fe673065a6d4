//! The simulated world: a planar arm with a parallel gripper over a table with blocks, a bin and
//! two goal zones, and simple grasp and push physics.
//!
//! Units: table coordinates in metres on the table `[0, 1]²` (x to the right, y away from the arm
//! base, as the camera shows it), angles in radians, gripper opening in millimetres.
//!
//! Physics, in order each substep:
//! 1. every joint moves toward its target at no more than its velocity limit (as servo firmware
//!    does); the gripper opening moves toward its target at a fixed stroke rate;
//! 2. a gripper closing through the block width with a block centre within [`GRASP_RADIUS_M`] of
//!    its centre grasps that block; a carried block follows the gripper; opening past the block
//!    width drops it where it is;
//! 3. a closed gripper that carries nothing is a pusher: a disc of [`TIP_RADIUS_M`] that shoves
//!    blocks out of its way; an open gripper straddles blocks without touching them, and links
//!    pass above them;
//! 4. blocks on the table push each other apart and stay on the table.

use crate::MAX_POINTS;
use crate::arm::ArmGeometry;
use crate::rng::Rng;
use crate::tasks::{Colour, SubtaskKind, Task, Zone};
use dynamind_firmware_config::DeviceConfig;

/// Side of a (square) block (m).
pub const BLOCK_SIZE_M: f32 = 0.08;
/// Radius of a block for collisions (m).
pub const BLOCK_RADIUS_M: f32 = 0.04;
/// Radius of the closed gripper's pushing tip (m).
pub const TIP_RADIUS_M: f32 = 0.025;
/// A closing gripper grasps a block whose centre is this close to the gripper centre (m).
pub const GRASP_RADIUS_M: f32 = 0.04;
/// The reach subtask is done when the gripper centre is this close to the block centre (m).
pub const REACH_RADIUS_M: f32 = 0.05;
/// Half the side of the bin and of each goal zone (m).
pub const REGION_HALF_M: f32 = 0.1;
/// Physics substeps per second of simulated time (keeps pushing from tunnelling).
const SUBSTEPS_PER_S: f32 = 100.0;

/// An axis-aligned square on the table: the bin or a goal zone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Region {
    /// Centre (m).
    pub center: [f32; 2],
    /// Half side (m).
    pub half_m: f32,
}

impl Region {
    /// Whether a point lies inside.
    pub fn contains(&self, p: [f32; 2]) -> bool {
        self.contains_by(p, 0.0)
    }

    /// Whether a point lies at least `margin` (m) inside every edge.
    pub fn contains_by(&self, p: [f32; 2], margin: f32) -> bool {
        let h = self.half_m - margin;
        (p[0] - self.center[0]).abs() <= h && (p[1] - self.center[1]).abs() <= h
    }

    /// How far `p` is past the edge (m; negative inside), on the axis it is furthest out.
    pub fn past_edge(&self, p: [f32; 2]) -> f32 {
        (p[0] - self.center[0])
            .abs()
            .max((p[1] - self.center[1]).abs())
            - self.half_m
    }
}

/// One block on the table.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Block {
    /// Its colour (unique within a world).
    pub colour: Colour,
    /// Centre (m).
    pub pos: [f32; 2],
    /// Whether it has ever been carried (a push must not carry).
    pub was_carried: bool,
}

/// Per-joint state and limits.
#[derive(Debug, Clone)]
struct Joints {
    q: Vec<f32>,
    target: Vec<f32>,
    velocity: Vec<f32>,
    limits: Vec<(f32, f32)>,
    max_velocity: Vec<f32>,
    velocity_cmd: Vec<f32>,
    max_step: Vec<f32>,
    /// Positions at the start of the current step (preallocated for the velocity estimate).
    q_prev: Vec<f32>,
}

/// The whole simulated scene.
#[derive(Debug, Clone)]
pub struct World {
    geometry: ArmGeometry,
    joints: Joints,
    points: [[f32; 2]; MAX_POINTS],
    wrist_angle_rad: f32,
    gripper_mm: f32,
    gripper_target_mm: f32,
    gripper_range_mm: (f32, f32),
    grip_width_mm: f32,
    gripper_speed_mm_s: f32,
    blocks: Vec<Block>,
    carried: Option<usize>,
    carry_offset: [f32; 2],
    bin: Region,
    zones: [Region; 2],
    task: Task,
    targets: Vec<usize>,
    done: Vec<bool>,
    time_s: f64,
}

/// Distance between two table points (m).
pub fn dist(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// Distance from point `p` to segment `a`–`b`.
pub fn segment_distance(p: [f32; 2], a: [f32; 2], b: [f32; 2]) -> f32 {
    let ab = [b[0] - a[0], b[1] - a[1]];
    let len2 = ab[0] * ab[0] + ab[1] * ab[1];
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * ab[0] + (p[1] - a[1]) * ab[1]) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    dist(p, [a[0] + t * ab[0], a[1] + t * ab[1]])
}

/// How far in front of a block (against the push direction) the pusher starts (m).
pub const PUSH_STANDOFF_M: f32 = BLOCK_RADIUS_M + TIP_RADIUS_M + 0.04;

impl World {
    /// A new world for `task` with a random layout drawn from `seed`; the arm starts at rest at
    /// all-zero joint angles, gripper open. Joint count, limits and velocity limits come from `cfg`.
    pub fn new(cfg: &DeviceConfig, task: &Task, seed: u64) -> World {
        let n = cfg.arm.joints.len();
        let joints = Joints {
            q: vec![0.0; n],
            target: vec![0.0; n],
            velocity: vec![0.0; n],
            limits: cfg
                .arm
                .joints
                .iter()
                .map(|j| (j.min_position_rad, j.max_position_rad))
                .collect(),
            max_velocity: cfg
                .arm
                .joints
                .iter()
                .map(|j| j.max_velocity_rad_s)
                .collect(),
            velocity_cmd: cfg
                .arm
                .joints
                .iter()
                .map(|j| j.max_velocity_rad_s)
                .collect(),
            max_step: cfg.arm.joints.iter().map(|j| j.max_step_rad).collect(),
            q_prev: vec![0.0; n],
        };
        let g = &cfg.arm.gripper;
        let range = (g.min_opening_mm, g.max_opening_mm);
        let mut w = World {
            geometry: ArmGeometry::for_joints(n),
            joints,
            points: [[0.0; 2]; MAX_POINTS],
            wrist_angle_rad: 0.0,
            gripper_mm: range.1,
            gripper_target_mm: range.1,
            gripper_range_mm: range,
            grip_width_mm: range.0 + 0.6 * (range.1 - range.0),
            gripper_speed_mm_s: 5.0 * (range.1 - range.0),
            blocks: Vec::new(),
            carried: None,
            carry_offset: [0.0; 2],
            bin: Region {
                center: [0.5, 0.72],
                half_m: REGION_HALF_M,
            },
            zones: [Region {
                center: [0.0; 2],
                half_m: REGION_HALF_M,
            }; 2],
            task: task.clone(),
            targets: Vec::new(),
            done: vec![false; task.subtasks.len()],
            time_s: 0.0,
        };
        w.layout(&mut Rng::new(seed));
        w.update_kinematics();
        w
    }

    /// Random bin, zones and blocks such that every subtask of the task is feasible.
    fn layout(&mut self, rng: &mut Rng) {
        let task_colours: Vec<Colour> = self.task.colours().collect();
        for _attempt in 0..200 {
            self.bin.center = [
                0.5 + rng.range_f32(-0.12, 0.12),
                0.71 + rng.range_f32(-0.03, 0.03),
            ];
            self.zones[Zone::Left as usize].center = [
                0.16 + rng.range_f32(-0.03, 0.03),
                0.45 + rng.range_f32(-0.08, 0.08),
            ];
            self.zones[Zone::Right as usize].center = [
                0.84 + rng.range_f32(-0.03, 0.03),
                0.45 + rng.range_f32(-0.08, 0.08),
            ];
            let mut colours: Vec<Colour> = task_colours.clone();
            let mut others: Vec<Colour> = Colour::ALL
                .into_iter()
                .filter(|c| !colours.contains(c))
                .collect();
            rng.shuffle(&mut others);
            let total = (3 + rng.below(3))
                .max(colours.len() + 1)
                .min(Colour::ALL.len());
            colours.extend(others.into_iter().take(total - task_colours.len()));
            rng.shuffle(&mut colours);
            self.blocks.clear();
            let mut ok = true;
            for &colour in &colours {
                let Some(pos) = self.sample_block_pos(rng) else {
                    ok = false;
                    break;
                };
                self.blocks.push(Block {
                    colour,
                    pos,
                    was_carried: false,
                });
            }
            if ok && self.pushes_are_clear() {
                break;
            }
        }
        self.targets = task_colours
            .iter()
            .map(|c| self.blocks.iter().position(|b| b.colour == *c).unwrap_or(0))
            .collect();
    }

    fn sample_block_pos(&self, rng: &mut Rng) -> Option<[f32; 2]> {
        let base = self.geometry.base;
        'try_pos: for _ in 0..500 {
            let p = [rng.range_f32(0.1, 0.9), rng.range_f32(0.22, 0.85)];
            let r = dist(p, base);
            if !(0.28..=0.62).contains(&r) {
                continue;
            }
            for region in self.regions() {
                let m = region.half_m + BLOCK_RADIUS_M + 0.03;
                if (p[0] - region.center[0]).abs() < m && (p[1] - region.center[1]).abs() < m {
                    continue 'try_pos;
                }
            }
            if self.blocks.iter().any(|b| dist(b.pos, p) < 0.14) {
                continue;
            }
            return Some(p);
        }
        None
    }

    /// Every push has a reachable start point and a path free of other blocks and regions.
    fn pushes_are_clear(&self) -> bool {
        for s in &self.task.subtasks {
            let SubtaskKind::Push(z) = s.kind else {
                continue;
            };
            let Some(b) = self.blocks.iter().find(|b| b.colour == s.colour) else {
                return false;
            };
            let goal = self.zones[z as usize].center;
            let d = unit([goal[0] - b.pos[0], goal[1] - b.pos[1]]);
            let start = [
                b.pos[0] - d[0] * PUSH_STANDOFF_M,
                b.pos[1] - d[1] * PUSH_STANDOFF_M,
            ];
            let r = dist(start, self.geometry.base);
            if !(0.2..=0.66).contains(&r) || !(0.03..=0.97).contains(&start[0]) || start[1] < 0.05 {
                return false;
            }
            for o in &self.blocks {
                if o.colour != s.colour && segment_distance(o.pos, start, goal) < 0.13 {
                    return false;
                }
            }
            let others = [self.bin, self.zones[1 - z as usize]];
            if others
                .iter()
                .any(|r| segment_distance(r.center, b.pos, goal) < 0.19)
            {
                return false;
            }
        }
        true
    }

    fn regions(&self) -> [Region; 3] {
        [self.bin, self.zones[0], self.zones[1]]
    }

    fn update_kinematics(&mut self) {
        let n = self.joints.q.len();
        self.wrist_angle_rad = self
            .geometry
            .forward(&self.joints.q, &mut self.points[..=n]);
    }

    /// Set every joint's position target (rad), clamped to the joint limits; extra values are
    /// ignored, missing ones keep their target; NaN keeps the previous target.
    pub fn set_joint_targets(&mut self, targets_rad: &[f32]) {
        for (i, &t) in targets_rad.iter().enumerate().take(self.joints.q.len()) {
            self.set_joint_target(i, t, None);
        }
    }

    /// Set one joint's target (rad, clamped to limits) and optionally a velocity limit for the
    /// move (rad/s, never above the configured one). Returns whether the target was clamped.
    pub fn set_joint_target(
        &mut self,
        joint: usize,
        target_rad: f32,
        max_velocity_rad_s: Option<f32>,
    ) -> bool {
        let Some(&(lo, hi)) = self.joints.limits.get(joint) else {
            return false;
        };
        if !target_rad.is_finite() {
            return false;
        }
        let clamped = target_rad.clamp(lo, hi);
        self.joints.target[joint] = clamped;
        let vmax = self.joints.max_velocity[joint];
        self.joints.velocity_cmd[joint] = max_velocity_rad_s.map_or(vmax, |v| v.clamp(0.0, vmax));
        clamped != target_rad
    }

    /// Make every joint hold where it is now (targets = measured positions), gripper included.
    pub fn hold(&mut self) {
        self.joints.target.copy_from_slice(&self.joints.q);
        self.gripper_target_mm = self.gripper_mm;
    }

    /// Command the gripper closed (`true`) or open.
    pub fn set_gripper_closed(&mut self, closed: bool) {
        self.gripper_target_mm = if closed {
            self.gripper_range_mm.0
        } else {
            self.gripper_range_mm.1
        };
    }

    /// Command a gripper opening (mm), clamped to the configured range; returns whether clamped.
    pub fn set_gripper_target_mm(&mut self, opening_mm: f32) -> bool {
        if !opening_mm.is_finite() {
            return false;
        }
        let c = opening_mm.clamp(self.gripper_range_mm.0, self.gripper_range_mm.1);
        self.gripper_target_mm = c;
        c != opening_mm
    }

    /// Advance the world by `dt_s` seconds.
    pub fn step(&mut self, dt_s: f32) {
        if dt_s <= 0.0 || !dt_s.is_finite() {
            return;
        }
        let n_sub = ((dt_s * SUBSTEPS_PER_S).ceil() as usize).clamp(1, 1000);
        let h = dt_s / n_sub as f32;
        self.joints.q_prev.copy_from_slice(&self.joints.q);
        for _ in 0..n_sub {
            self.substep(h);
        }
        let j = &mut self.joints;
        for ((v, q), q0) in j.velocity.iter_mut().zip(&j.q).zip(&j.q_prev) {
            *v = (q - q0) / dt_s;
        }
        self.time_s += f64::from(dt_s);
        self.update_subtasks();
    }

    fn substep(&mut self, h: f32) {
        let j = &mut self.joints;
        for i in 0..j.q.len() {
            let max = j.velocity_cmd[i] * h;
            j.q[i] += (j.target[i] - j.q[i]).clamp(-max, max);
        }
        let was_mm = self.gripper_mm;
        let max = self.gripper_speed_mm_s * h;
        let mut next =
            self.gripper_mm + (self.gripper_target_mm - self.gripper_mm).clamp(-max, max);
        self.update_kinematics();
        let ee = self.end_effector();
        let w = self.grip_width_mm;
        match self.carried {
            None => {
                if was_mm > w && next <= w {
                    let best = self
                        .blocks
                        .iter()
                        .enumerate()
                        .map(|(i, b)| (i, dist(b.pos, ee)))
                        .filter(|&(_, d)| d < GRASP_RADIUS_M)
                        .min_by(|a, b| a.1.total_cmp(&b.1));
                    if let Some((i, _)) = best {
                        self.carried = Some(i);
                        self.blocks[i].was_carried = true;
                        self.carry_offset =
                            [self.blocks[i].pos[0] - ee[0], self.blocks[i].pos[1] - ee[1]];
                        next = w;
                    }
                }
            }
            Some(_) => {
                // The fingers stop on the block while holding it.
                next = next.max(w);
                if next > w + 0.5 {
                    self.carried = None;
                }
            }
        }
        self.gripper_mm = next;
        if let Some(i) = self.carried {
            self.blocks[i].pos = [ee[0] + self.carry_offset[0], ee[1] + self.carry_offset[1]];
        } else if self.gripper_mm < w {
            // Closed and empty: the tip pushes.
            let reach = BLOCK_RADIUS_M + TIP_RADIUS_M;
            for b in &mut self.blocks {
                let d = [b.pos[0] - ee[0], b.pos[1] - ee[1]];
                let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
                if l < reach {
                    let u = if l > 1e-6 {
                        [d[0] / l, d[1] / l]
                    } else {
                        [0.0, 1.0]
                    };
                    b.pos = [ee[0] + u[0] * reach, ee[1] + u[1] * reach];
                }
            }
        }
        self.separate_blocks();
    }

    fn separate_blocks(&mut self) {
        let min = 2.0 * BLOCK_RADIUS_M;
        for _ in 0..3 {
            let mut moved = false;
            for a in 0..self.blocks.len() {
                for b in (a + 1)..self.blocks.len() {
                    if self.carried == Some(a) || self.carried == Some(b) {
                        continue;
                    }
                    let (pa, pb) = (self.blocks[a].pos, self.blocks[b].pos);
                    let d = [pb[0] - pa[0], pb[1] - pa[1]];
                    let l = (d[0] * d[0] + d[1] * d[1]).sqrt();
                    if l < min {
                        let u = if l > 1e-6 {
                            [d[0] / l, d[1] / l]
                        } else {
                            [1.0, 0.0]
                        };
                        let push = 0.5 * (min - l);
                        self.blocks[a].pos = [pa[0] - u[0] * push, pa[1] - u[1] * push];
                        self.blocks[b].pos = [pb[0] + u[0] * push, pb[1] + u[1] * push];
                        moved = true;
                    }
                }
            }
            let r = BLOCK_SIZE_M / 2.0;
            for b in &mut self.blocks {
                b.pos[0] = b.pos[0].clamp(r, 1.0 - r);
                b.pos[1] = b.pos[1].clamp(r, 1.0 - r);
            }
            if !moved {
                break;
            }
        }
    }

    fn subtask_satisfied(&self, k: usize) -> bool {
        let s = &self.task.subtasks[k];
        let bi = self.targets[k];
        let Some(b) = self.blocks.get(bi) else {
            return false;
        };
        let resting = self.carried != Some(bi);
        match s.kind {
            SubtaskKind::Reach => dist(self.end_effector(), b.pos) < REACH_RADIUS_M,
            SubtaskKind::PickPlaceBin => resting && self.bin.contains(b.pos),
            SubtaskKind::PickPlaceZone(z) => resting && self.zones[z as usize].contains(b.pos),
            SubtaskKind::Push(z) => {
                resting && !b.was_carried && self.zones[z as usize].contains(b.pos)
            }
        }
    }

    fn update_subtasks(&mut self) {
        for k in 0..self.done.len() {
            if self.done[k] {
                continue;
            }
            if self.subtask_satisfied(k) {
                self.done[k] = true;
            } else {
                break;
            }
        }
    }

    /// Whether every subtask is done.
    pub fn success(&self) -> bool {
        self.done.iter().all(|&d| d)
    }

    /// How many subtasks are done (they complete in order and stay done).
    pub fn subtasks_done(&self) -> usize {
        self.done.iter().take_while(|&&d| d).count()
    }

    /// Per-subtask completion flags.
    pub fn subtask_flags(&self) -> &[bool] {
        &self.done
    }

    /// The task this world was laid out for.
    pub fn task(&self) -> &Task {
        &self.task
    }

    /// Index into [`World::blocks`] of the block subtask `k` acts on.
    pub fn target_block(&self, k: usize) -> Option<usize> {
        self.targets.get(k).copied()
    }

    /// Measured joint positions (rad).
    pub fn joint_positions(&self) -> &[f32] {
        &self.joints.q
    }

    /// Joint velocities over the last step (rad/s).
    pub fn joint_velocities(&self) -> &[f32] {
        &self.joints.velocity
    }

    /// Current joint targets (rad).
    pub fn joint_targets(&self) -> &[f32] {
        &self.joints.target
    }

    /// Joint position limits (rad).
    pub fn joint_limits(&self) -> &[(f32, f32)] {
        &self.joints.limits
    }

    /// Per-joint largest target change per control tick (rad), from the config; the runtime's
    /// safety filter enforces it, so the expert keeps its commands within it.
    pub fn joint_max_step_rad(&self) -> &[f32] {
        &self.joints.max_step
    }

    /// Number of joints.
    pub fn joint_count(&self) -> usize {
        self.joints.q.len()
    }

    /// Gripper opening (mm).
    pub fn gripper_opening_mm(&self) -> f32 {
        self.gripper_mm
    }

    /// The opening at which the fingers touch a block (mm): below it the gripper is closed.
    pub fn grip_width_mm(&self) -> f32 {
        self.grip_width_mm
    }

    /// The gripper's configured opening range (mm).
    pub fn gripper_range_mm(&self) -> (f32, f32) {
        self.gripper_range_mm
    }

    /// Whether the gripper is shut: within 0.5 mm of its smallest opening, which it reaches only
    /// holding nothing.
    pub fn gripper_shut(&self) -> bool {
        self.gripper_mm <= self.gripper_range_mm.0 + 0.5
    }

    /// The block being carried, if any.
    pub fn carried(&self) -> Option<usize> {
        self.carried
    }

    /// Gripper centre (m).
    pub fn end_effector(&self) -> [f32; 2] {
        self.points[self.joints.q.len()]
    }

    /// Base, joint and end points of the arm (m), `joint_count() + 1` of them.
    pub fn arm_points(&self) -> &[[f32; 2]] {
        &self.points[..=self.joints.q.len()]
    }

    /// Absolute angle of the last link (rad), the direction the gripper faces.
    pub fn wrist_angle_rad(&self) -> f32 {
        self.wrist_angle_rad
    }

    /// The arm's geometry (for inverse kinematics).
    pub fn geometry(&self) -> &ArmGeometry {
        &self.geometry
    }

    /// The blocks.
    pub fn blocks(&self) -> &[Block] {
        &self.blocks
    }

    /// The bin.
    pub fn bin(&self) -> Region {
        self.bin
    }

    /// A goal zone.
    pub fn zone(&self, z: Zone) -> Region {
        self.zones[z as usize]
    }

    /// Simulated time since the start (s).
    pub fn time_s(&self) -> f64 {
        self.time_s
    }
}

/// `v / |v|` (or zero).
pub fn unit(v: [f32; 2]) -> [f32; 2] {
    let l = (v[0] * v[0] + v[1] * v[1]).sqrt();
    if l > 1e-9 {
        [v[0] / l, v[1] / l]
    } else {
        [0.0, 0.0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::TaskFamily;

    fn world(id: &str, seed: u64) -> World {
        World::new(&crate::default_config(), &Task::from_id(id).unwrap(), seed)
    }

    #[test]
    fn past_edge_is_the_distance_beyond_the_furthest_out_edge() {
        let r = Region {
            center: [0.5, -0.25],
            half_m: 0.125,
        };
        // 0.125 right of the edge on x; 0.0625 inside on y: x decides.
        assert_eq!(r.past_edge([0.75, -0.1875]), 0.125);
        // Inside on both axes: the nearest edge, negative.
        assert_eq!(r.past_edge([0.5, -0.1875]), -0.0625);
        assert!(r.past_edge([0.5, -0.25]) == -0.125 && !r.contains([0.75, -0.1875]));
    }

    #[test]
    fn joints_move_no_faster_than_their_velocity_limit() {
        let cfg = crate::default_config();
        let mut w = world("reach/red", 1);
        w.set_joint_targets(&[2.0, -2.0, 2.0]);
        w.step(0.05);
        for (i, j) in cfg.arm.joints.iter().enumerate() {
            let moved = w.joint_positions()[i].abs();
            assert!(
                (moved - j.max_velocity_rad_s * 0.05).abs() < 1e-5,
                "joint {i} moved {moved}"
            );
        }
        w.set_joint_targets(&[9.0, 0.0, 0.0]);
        assert_eq!(
            w.joint_targets()[0],
            cfg.arm.joints[0].max_position_rad,
            "clamped to limit"
        );
    }

    #[test]
    fn closing_near_a_block_carries_it_and_opening_drops_it() {
        let mut w = world("pick_place_bin/red", 4);
        let bi = w.target_block(0).unwrap();
        let p = w.blocks()[bi].pos;
        let mut q = vec![0.0; 3];
        let (cur, lim) = (w.joint_positions().to_vec(), w.joint_limits().to_vec());
        assert!(w.geometry().ik(p, &cur, &lim, &mut q));
        w.set_joint_targets(&q);
        for _ in 0..40 {
            w.step(0.05);
        }
        w.set_gripper_closed(true);
        for _ in 0..6 {
            w.step(0.05);
        }
        assert_eq!(w.carried(), Some(bi));
        let bin = w.bin().center;
        assert!(w.geometry().ik(bin, &q.clone(), &lim, &mut q));
        w.set_joint_targets(&q);
        for _ in 0..40 {
            w.step(0.05);
        }
        assert!(
            dist(w.blocks()[bi].pos, bin) < 0.01,
            "the block travelled with the gripper"
        );
        assert!(!w.success(), "still carried");
        w.set_gripper_closed(false);
        for _ in 0..6 {
            w.step(0.05);
        }
        assert_eq!(w.carried(), None);
        assert!(w.success());
        assert_eq!(w.subtasks_done(), 1);
    }

    #[test]
    fn a_closed_gripper_pushes_and_an_open_one_passes_over() {
        let mut w = world("push/red/left", 2);
        let bi = w.target_block(0).unwrap();
        let p = w.blocks()[bi].pos;
        let lim = w.joint_limits().to_vec();
        let mut q = vec![0.0; 3];
        // Park beside the block, then sweep through it open: it must not move.
        let side = [p[0] + 0.1, p[1]];
        let through = [p[0] - 0.1, p[1]];
        let mut go = |w: &mut World, target: [f32; 2]| {
            let cur = w.joint_positions().to_vec();
            for k in 1..=20 {
                let t = k as f32 / 20.0;
                let e = w.end_effector();
                let wp = [e[0] + (target[0] - e[0]) * t, e[1] + (target[1] - e[1]) * t];
                assert!(w.geometry().ik(wp, &cur, &lim, &mut q));
                w.set_joint_targets(&q);
                w.step(0.05);
            }
            for _ in 0..20 {
                w.step(0.05);
            }
        };
        go(&mut w, side);
        go(&mut w, through);
        assert_eq!(w.blocks()[bi].pos, p, "an open gripper straddles blocks");
        go(&mut w, side);
        w.set_gripper_closed(true);
        for _ in 0..6 {
            w.step(0.05);
        }
        assert_eq!(w.carried(), None, "too far to grasp");
        go(&mut w, through);
        assert!(
            w.blocks()[bi].pos[0] < p[0] - 0.03,
            "pushed left: {:?} from {p:?}",
            w.blocks()[bi].pos
        );
    }

    #[test]
    fn layouts_depend_on_the_seed_and_hold_every_task_block() {
        let mut rng = Rng::new(5);
        for fam in TaskFamily::ALL {
            let t = Task::sample(fam, &mut rng);
            let a = World::new(&crate::default_config(), &t, 1);
            let b = World::new(&crate::default_config(), &t, 2);
            assert_ne!(a.blocks()[0].pos, b.blocks()[0].pos);
            for (k, c) in t.colours().enumerate() {
                assert_eq!(a.blocks()[a.target_block(k).unwrap()].colour, c);
            }
            assert!(
                a.blocks().len() > t.subtasks.len(),
                "at least one distractor"
            );
            assert!(!a.success());
        }
    }
}
