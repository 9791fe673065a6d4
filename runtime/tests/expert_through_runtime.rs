//! The demo path can succeed: the sim's scripted expert, used as the policy, solves tasks through
//! the runtime's control loop, safety filter (max step!), virtual CAN bus and the sim firmware.
//! (A model that fails in `dynamind demo` therefore fails on its own, not because of the path.)

use dynamind_runtime::control::Policy;
use dynamind_runtime::demo::{self, DemoOptions, DemoReport};
use dynamind_runtime::engine::EngineError;
use dynamind_sim::camera::Camera;
use dynamind_sim::expert::Expert;
use dynamind_sim::tasks::TaskFamily;
use dynamind_sim::world::World;
use std::cell::RefCell;

struct ExpertPolicy<'w> {
    expert: Expert,
    world: &'w RefCell<World>,
    out: Vec<f32>,
}

impl Policy for ExpertPolicy<'_> {
    fn step(&mut self, _image: &[u8], _last: &[f32]) -> Result<&[f32], EngineError> {
        self.expert.act_into(&self.world.borrow(), &mut self.out);
        // The expert says 1.0 / 0.0 for the gripper; the runtime takes a logit (> 0 = close).
        let g = self.out.len() - 1;
        self.out[g] = if dynamind_sim::gripper_closes(self.out[g]) {
            1.0
        } else {
            -1.0
        };
        Ok(&self.out)
    }
}

#[test]
fn scripted_expert_succeeds_through_the_control_loop_and_can() {
    let cfg = dynamind_sim::default_config();
    let opts = DemoOptions {
        episodes_per_task: 3,
        seed: 1000,
        families: vec![
            TaskFamily::Reach,
            TaskFamily::PickPlaceBin,
            TaskFamily::Push,
        ],
    };
    let camera = Camera::new(32, 32);
    let mut report = DemoReport::default();
    let mut successes = 0;
    let list = demo::episodes(&opts);
    for (_, task, seed, _) in &list {
        let world = RefCell::new(World::new(&cfg, task, *seed));
        let policy = ExpertPolicy {
            expert: Expert::new(task, *seed),
            world: &world,
            out: vec![0.0; cfg.arm.joints.len() + 1],
        };
        let max = dynamind_sim::env::max_steps(task);
        let ticks = demo::episode(
            &cfg,
            policy,
            &world,
            &camera,
            max,
            0,
            None,
            None,
            &mut report,
        )
        .unwrap();
        assert!(ticks > 0);
        successes += usize::from(world.borrow().success());
    }
    println!(
        "expert through the runtime: {successes}/{} ({:?})",
        list.len(),
        report.step_clamps
    );
    assert_eq!(report.firmware_refused, 0);
    assert!(
        successes * 10 >= list.len() * 8,
        "expert through the runtime solved only {successes}/{}",
        list.len()
    );
}
