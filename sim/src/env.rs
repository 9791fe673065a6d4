//! The closed-loop environment the trainer evaluates policies in.
//!
//! One [`Env::step`] is one control tick at `cfg.control.rate_hz`, applied as the firmware applies
//! a command: targets clamped to the joint limits, joints moving toward them no faster than their
//! velocity limits, gripper closing when the gripper value is above 0.5. The per-tick `max_step_rad`
//! limit is the runtime safety filter's job, not the firmware's, so it is not applied here.

use crate::camera::Camera;
use crate::tasks::Task;
use crate::world::World;
use dynamind_firmware_config::DeviceConfig;

/// The step budget of an episode of `task`: generous for the expert (≤ ~60 ticks per subtask).
pub fn max_steps(task: &Task) -> usize {
    60 + 90 * task.subtasks.len()
}

/// One episode of the evaluation layout `dynamind demo` and `dynamind-train eval` share.
#[derive(Debug, Clone, PartialEq)]
pub struct DemoEpisode {
    /// The task.
    pub task: Task,
    /// The world (layout) seed.
    pub world_seed: u64,
    /// The instruction phrasing (a seen one).
    pub phrasing: usize,
}

impl DemoEpisode {
    /// Episode `index` of `family` for base seed `seed`: stream `i = family_index · 1000 + index`
    /// gives `s = derive_seed(seed, i)`; the task is `Task::sample(family, Rng(s))`, the world seed
    /// is `s`, the phrasing that rng's next `below(HELD_OUT_FROM)`.
    pub fn new(seed: u64, family: crate::tasks::TaskFamily, index: usize) -> Self {
        use crate::rng::{Rng, derive_seed};
        use crate::tasks::{HELD_OUT_FROM, TaskFamily};
        let fi = TaskFamily::ALL
            .iter()
            .position(|x| *x == family)
            .unwrap_or(0) as u64;
        let s = derive_seed(seed, fi * 1000 + index as u64);
        let mut rng = Rng::new(s);
        let task = Task::sample(family, &mut rng);
        let phrasing = rng.below(HELD_OUT_FROM);
        Self {
            task,
            world_seed: s,
            phrasing,
        }
    }

    /// The instruction text.
    pub fn instruction(&self) -> String {
        self.task.instruction(self.phrasing)
    }

    /// The step budget ([`max_steps`]).
    pub fn max_ticks(&self) -> usize {
        max_steps(&self.task)
    }
}

/// An action that cannot be applied.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ActionError {
    /// The action vector has the wrong length.
    #[error("action has {got} values, expected {want} (joint targets in rad, then the gripper)")]
    WrongLength {
        /// Values given.
        got: usize,
        /// Values expected (`joints + 1`).
        want: usize,
    },
}

/// A world, a camera and a step counter.
#[derive(Debug, Clone)]
pub struct Env {
    world: World,
    camera: Camera,
    dt_s: f32,
    steps: usize,
    max_steps: usize,
}

impl Env {
    /// A fresh episode of `task` laid out from `seed`.
    pub fn new(cfg: &DeviceConfig, task: &Task, seed: u64, camera: Camera) -> Env {
        Env {
            world: World::new(cfg, task, seed),
            camera,
            dt_s: 1.0 / cfg.control.rate_hz.max(1) as f32,
            steps: 0,
            max_steps: max_steps(task),
        }
    }

    /// Render the current camera image into `out` (u8 `[3, H, W]`).
    pub fn observe(&self, out: &mut [u8]) {
        self.camera.render(&self.world, out);
    }

    /// Apply one action (joint targets in rad, then gripper: > 0.5 closes) for one control tick.
    /// Non-finite joint targets keep the previous target (as the firmware would hold).
    pub fn step(&mut self, action: &[f32]) -> Result<(), ActionError> {
        let n = self.world.joint_count();
        if action.len() != n + 1 {
            return Err(ActionError::WrongLength {
                got: action.len(),
                want: n + 1,
            });
        }
        self.world.set_joint_targets(&action[..n]);
        if action[n].is_finite() {
            self.world
                .set_gripper_closed(crate::gripper_closes(action[n]));
        }
        self.world.step(self.dt_s);
        self.steps += 1;
        Ok(())
    }

    /// Whether the episode is over: success or the step budget used up.
    pub fn done(&self) -> bool {
        self.world.success() || self.steps >= self.max_steps
    }

    /// Whether the task is accomplished.
    pub fn success(&self) -> bool {
        self.world.success()
    }

    /// Subtasks completed so far.
    pub fn subtasks_done(&self) -> usize {
        self.world.subtasks_done()
    }

    /// The step budget.
    pub fn max_steps(&self) -> usize {
        self.max_steps
    }

    /// Steps taken.
    pub fn steps(&self) -> usize {
        self.steps
    }

    /// The world (for the expert, metrics and rendering).
    pub fn world(&self) -> &World {
        &self.world
    }

    /// The camera.
    pub fn camera(&self) -> Camera {
        self.camera
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::expert::Expert;

    #[test]
    fn expert_succeeds_through_env_and_bad_actions_are_refused() {
        let cfg = crate::default_config();
        let task = Task::from_id("pick_place_bin/red+push/blue/left").unwrap();
        let mut env = Env::new(&cfg, &task, 11, Camera::default());
        let mut x = Expert::new(&task, 11);
        let mut img = vec![0u8; 3 * 64 * 64];
        assert!(env.step(&[0.0; 3]).is_err());
        while !env.done() {
            env.observe(&mut img);
            let a = x.act(env.world());
            env.step(&a).unwrap();
        }
        assert!(
            env.success(),
            "after {} steps, {} subtasks",
            env.steps(),
            env.subtasks_done()
        );
        assert_eq!(env.subtasks_done(), 2);
    }

    #[test]
    fn doing_nothing_fails_within_the_budget() {
        let cfg = crate::default_config();
        let task = Task::from_id("reach/green").unwrap();
        let mut env = Env::new(&cfg, &task, 3, Camera::default());
        while !env.done() {
            env.step(&[0.0, 0.0, 0.0, 0.0]).unwrap();
        }
        assert!(!env.success());
        assert_eq!(env.steps(), env.max_steps());
    }
}
