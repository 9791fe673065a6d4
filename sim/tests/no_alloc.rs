//! The per-tick hot path of the sim allocates nothing: expert action, world step, camera render
//! and a firmware tick with its frame handling (counted with a wrapping global allocator, on the
//! test's own thread only: the test harness's other threads allocate when they please).

use dynamind_firmware_config::protocol::{
    HeartbeatRepr, JointCommandRepr, MAX_PAYLOAD, Message, NodeState,
};
use dynamind_sim::camera::Camera;
use dynamind_sim::expert::Expert;
use dynamind_sim::firmware::Firmware;
use dynamind_sim::tasks::Task;
use dynamind_sim::world::World;
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::sync::atomic::{AtomicUsize, Ordering};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

thread_local! {
    /// Set only on the thread being measured.
    static ON: Cell<bool> = const { Cell::new(false) };
}

fn note() {
    // `try_with` so an allocation during thread teardown never panics.
    if ON.try_with(Cell::get).unwrap_or(false) {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
    }
}

// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc(layout) }
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        note();
        unsafe { System.alloc_zeroed(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        note();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

#[test]
fn a_tick_of_expert_world_camera_and_firmware_allocates_nothing() {
    let cfg = dynamind_sim::default_config();
    let task = Task::from_id("pick_place_bin/red+push/blue/left").unwrap();
    let mut world = World::new(&cfg, &task, 3);
    let mut fw_world = world.clone();
    let mut expert = Expert::new(&task, 3);
    let mut fw = Firmware::new(&cfg);
    let cam = Camera::new(64, 64);
    let mut frame = vec![0u8; cam.frame_len()];
    let mut action = vec![0.0f32; 4];
    let mut sent = 0usize;
    let mut tick = |t: u64, world: &mut World, fw_world: &mut World| {
        expert.act_into(world, &mut action);
        world.set_joint_targets(&action[..3]);
        world.set_gripper_closed(dynamind_sim::gripper_closes(action[3]));
        world.step(0.05);
        cam.render(world, &mut frame);
        let mut buf = [0u8; MAX_PAYLOAD];
        let hb = Message::ControllerHeartbeat(HeartbeatRepr {
            sequence: t as u8,
            state: NodeState::Running,
        });
        let (id, len) = hb.encode(&cfg, &mut buf).unwrap();
        fw.handle_frame(id, false, &buf[..len], t * 50_000);
        let j0 = &cfg.arm.joints[0];
        let cmd = JointCommandRepr {
            position_lsb: j0.rad_to_lsb(action[0]),
            max_velocity_mrad_s: 0,
            sequence: 1,
            enable: true,
        };
        let (id, len) = Message::JointCommand {
            joint: 0,
            repr: cmd,
        }
        .encode(&cfg, &mut buf)
        .unwrap();
        fw.handle_frame(id, false, &buf[..len], t * 50_000);
        fw.tick(t * 50_000, fw_world, &mut |_, _| sent += 1);
    };
    // Warm up (first calls size the expert's buffers), then count.
    for t in 0..5 {
        tick(t, &mut world, &mut fw_world);
    }
    let before = ALLOCS.load(Ordering::Relaxed);
    ON.with(|c| c.set(true));
    for t in 5..60 {
        tick(t, &mut world, &mut fw_world);
    }
    ON.with(|c| c.set(false));
    let allocs = ALLOCS.load(Ordering::Relaxed) - before;
    assert_eq!(allocs, 0, "allocations in 55 ticks");
    assert!(
        sent > 55 * 4,
        "the firmware emitted its feedback ({sent} frames)"
    );
}
