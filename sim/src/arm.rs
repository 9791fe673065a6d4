//! Planar arm kinematics: forward kinematics and a closed-form inverse with a redundancy search.
//!
//! The arm lies in the table plane, seen from above. Joint `i` rotates link `i`; absolute link
//! angles are `θ_k = π/2 + Σ_{i ≤ k} q_i` (all zeros = the arm points straight up the image).
//! With three or more joints the last links form the wrist; their common direction `φ` is the one
//! redundant degree of freedom, chosen by [`ArmGeometry::ik`] for feasibility and continuity.

use std::f32::consts::{FRAC_PI_2, PI};

/// Where the arm's base sits on the table (table coordinates, metres; the table is `[0, 1]²`).
pub const BASE: [f32; 2] = [0.5, 0.1];

/// Wrap an angle into `(-π, π]`.
pub fn wrap(a: f32) -> f32 {
    let mut a = a % (2.0 * PI);
    if a > PI {
        a -= 2.0 * PI;
    } else if a <= -PI {
        a += 2.0 * PI;
    }
    a
}

/// Link lengths for an arm of `joints` joints: about 0.72 m of reach in every case.
pub fn link_lengths_m(joints: usize) -> Vec<f32> {
    match joints {
        0 => Vec::new(),
        1 => vec![0.6],
        2 => vec![0.38, 0.34],
        n => {
            let mut v = vec![0.32, 0.28];
            let tail = 0.12 / (n - 2) as f32;
            v.extend(std::iter::repeat_n(tail, n - 2));
            v
        }
    }
}

/// The arm's shape: base position and link lengths.
#[derive(Debug, Clone, PartialEq)]
pub struct ArmGeometry {
    /// Base position (m).
    pub base: [f32; 2],
    /// Link lengths (m), base first.
    pub links_m: Vec<f32>,
}

fn dir(a: f32) -> [f32; 2] {
    [a.cos(), a.sin()]
}

impl ArmGeometry {
    /// The default geometry for `joints` joints.
    pub fn for_joints(joints: usize) -> Self {
        Self {
            base: BASE,
            links_m: link_lengths_m(joints),
        }
    }

    /// Total reach (m).
    pub fn reach_m(&self) -> f32 {
        self.links_m.iter().sum()
    }

    /// Joint positions: `points[0]` is the base, `points[i + 1]` the end of link `i`.
    /// Returns the absolute angle of the last link.
    pub fn forward(&self, q: &[f32], points: &mut [[f32; 2]]) -> f32 {
        let mut p = self.base;
        let mut theta = FRAC_PI_2;
        points[0] = p;
        for (i, (&l, &qi)) in self.links_m.iter().zip(q).enumerate() {
            theta += qi;
            let d = dir(theta);
            p = [p[0] + l * d[0], p[1] + l * d[1]];
            points[i + 1] = p;
        }
        theta
    }

    /// The end point of the arm (the gripper centre).
    pub fn end_effector(&self, q: &[f32]) -> [f32; 2] {
        let mut pts = [[0.0; 2]; crate::MAX_POINTS];
        self.forward(q, &mut pts[..=q.len()]);
        pts[q.len()]
    }

    /// Joint angles that put the end effector at `target`, within `limits` (rad, per joint),
    /// closest to `current`. Returns false (and leaves `out` alone) if no candidate is feasible.
    pub fn ik(
        &self,
        target: [f32; 2],
        current: &[f32],
        limits: &[(f32, f32)],
        out: &mut [f32],
    ) -> bool {
        self.ik_weighted(target, current, limits, 1.0, out)
    }

    /// [`ArmGeometry::ik`] with a chosen weight on closeness to `current` against staying clear
    /// of the joint limits: 1.0 for small Cartesian steps, small for picking a comfortable goal
    /// posture to move to in joint space.
    pub fn ik_weighted(
        &self,
        target: [f32; 2],
        current: &[f32],
        limits: &[(f32, f32)],
        continuity: f32,
        out: &mut [f32],
    ) -> bool {
        let n = self.links_m.len();
        let rel = [target[0] - self.base[0], target[1] - self.base[1]];
        let radial = rel[1].atan2(rel[0]);
        let feasible = |q: &[f32]| {
            q.iter()
                .zip(limits)
                .all(|(&v, &(lo, hi))| v >= lo + 0.02 && v <= hi - 0.02)
        };
        // Continuity plus a soft wall near the limits: continuity alone can fold the elbow into
        // its limit while tracking a target that moves toward the base, a dead end.
        let cost = |q: &[f32]| -> f32 {
            q.iter()
                .zip(current)
                .zip(limits)
                .map(|((a, b), &(lo, hi))| {
                    let u = (2.0 * a - lo - hi) / (hi - lo).max(1e-6);
                    continuity * (a - b) * (a - b) + 0.3 * u.powi(6)
                })
                .sum()
        };
        let mut best: Option<(f32, [f32; crate::MAX_POINTS])> = None;
        let mut consider = |q: &[f32], extra: f32| {
            if feasible(q) {
                let c = cost(q) + extra;
                if best.as_ref().is_none_or(|(bc, _)| c < *bc) {
                    let mut buf = [0.0; crate::MAX_POINTS];
                    buf[..q.len()].copy_from_slice(q);
                    best = Some((c, buf));
                }
            }
        };
        match n {
            0 => return false,
            1 => {
                let q = [wrap(radial - FRAC_PI_2)];
                consider(&q, 0.0);
            }
            _ => {
                let (l1, l2) = (self.links_m[0], self.links_m[1]);
                let tail: f32 = self.links_m[2..].iter().sum();
                // Candidate wrist directions around the radial one (only one for 2 joints).
                const OFFSETS: [f32; 17] = [
                    0.0, 0.3, -0.3, 0.6, -0.6, 0.9, -0.9, 1.2, -1.2, 1.5, -1.5, 1.8, -1.8, 2.1,
                    -2.1, 2.4, -2.4,
                ];
                let offsets: &[f32] = if n == 2 { &OFFSETS[..1] } else { &OFFSETS };
                let mut q = [0.0f32; crate::MAX_POINTS];
                for &delta in offsets {
                    let phi = radial + delta;
                    let w = [rel[0] - tail * phi.cos(), rel[1] - tail * phi.sin()];
                    let d2 = w[0] * w[0] + w[1] * w[1];
                    let c = (d2 - l1 * l1 - l2 * l2) / (2.0 * l1 * l2);
                    if !(-1.0..=1.0).contains(&c) {
                        continue;
                    }
                    for sign in [1.0f32, -1.0] {
                        let e = sign * c.acos();
                        let t1 = w[1].atan2(w[0]) - (l2 * e.sin()).atan2(l1 + l2 * e.cos());
                        q[0] = wrap(t1 - FRAC_PI_2);
                        q[1] = e;
                        if n > 2 {
                            q[2] = wrap(phi - (t1 + e));
                            for v in q.iter_mut().take(n).skip(3) {
                                *v = 0.0;
                            }
                        }
                        consider(&q[..n], 0.02 * delta * delta);
                    }
                }
            }
        }
        match best {
            Some((_, q)) => {
                out[..n].copy_from_slice(&q[..n]);
                true
            }
            None => false,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ik_reaches_the_workspace_for_every_arm_size() {
        for joints in 2..=6 {
            let g = ArmGeometry::for_joints(joints);
            let limits = vec![(-2.6f32, 2.6f32); joints];
            let mut q = vec![0.0; joints];
            let cur = vec![0.0; joints];
            for (x, y) in [
                (0.2, 0.45),
                (0.8, 0.45),
                (0.5, 0.72),
                (0.5, 0.38),
                (0.7, 0.3),
            ] {
                assert!(
                    g.ik([x, y], &cur, &limits, &mut q),
                    "{joints} joints, ({x}, {y})"
                );
                let p = g.end_effector(&q);
                assert!(
                    (p[0] - x).abs() < 1e-4 && (p[1] - y).abs() < 1e-4,
                    "{p:?} vs ({x}, {y})"
                );
            }
            assert!(!g.ik([0.5, 0.99], &cur, &limits, &mut q), "out of reach");
        }
    }

    #[test]
    fn forward_kinematics_of_zero_points_up() {
        let g = ArmGeometry::for_joints(3);
        let p = g.end_effector(&[0.0, 0.0, 0.0]);
        assert!(
            (p[0] - 0.5).abs() < 1e-6 && (p[1] - 0.82).abs() < 1e-5,
            "{p:?}"
        );
    }
}
