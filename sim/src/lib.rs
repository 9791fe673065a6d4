//! `dynamind-sim`: the simulated arm, camera, scripted expert, demonstrations and CAN firmware
//! stand-in of DynaMind Edge.
//!
//! No arm, camera or robot data set is available on the build machines, so this crate is the
//! little world the trainer learns from, the demo drives and the tests close the loop on.
//!
//! * [`tasks`]: task families ([`tasks::TaskFamily`]), concrete tasks ([`tasks::Task`], ids like
//!   `"pick_place_bin/red"`), instruction phrasings with a held-out split.
//! * [`world`]: [`world::World`], a planar arm (joint count and limits from the device config) with a
//!   parallel gripper over a table with coloured blocks, a bin and two goal zones; per-joint
//!   velocity limits, grasp, carry, drop and push physics; success predicates and subtask counts.
//! * [`camera`]: [`camera::Camera`], a top-down orthographic renderer to u8 RGB `[3, H, W]`
//!   (channel-first, exactly what the model sees), no allocation per frame.
//! * [`expert`]: [`expert::Expert`], the scripted demonstrator (inverse kinematics + a phase machine
//!   with per-episode variation) that solves every family.
//! * [`env`](mod@env): [`env::Env`], the closed-loop evaluation loop for the trainer.
//! * [`dataset`]: the on-disk demonstration format (docs/CONTRACTS.md §1): writer and streaming
//!   reader.
//! * [`firmware`]: [`firmware::Firmware`], the in-process arm firmware stand-in speaking the native
//!   CAN protocol of `dynamind_firmware_config::protocol`; [`socketcan_loop`] runs it on a SocketCAN
//!   interface (the `dynamind-sim firmware` command), optionally in lockstep with the controller's
//!   commands and publishing its camera over [`camera_stream`].
//! * [`render`]: PNG strips and GIF animations of episodes.
//!
//! Actions everywhere are `joints + 1` floats: absolute joint position targets (rad), then the
//! gripper (`> 0.5` = close; data sets store 1.0 / 0.0).
#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod arm;
pub mod camera;
pub mod camera_stream;
pub mod dataset;
pub mod env;
pub mod expert;
pub mod firmware;
pub mod render;
pub mod rng;
pub mod socketcan_loop;
pub mod tasks;
pub mod world;

use dynamind_firmware_config::DeviceConfig;

/// Most points of an arm polyline (base + one per joint).
pub const MAX_POINTS: usize = dynamind_firmware_config::MAX_JOINTS + 1;

/// The example device configuration (`firmware-config/examples/arm.toml`): 3 joints + gripper.
pub fn default_config() -> DeviceConfig {
    const TEXT: &str = include_str!("../../firmware-config/examples/arm.toml");
    // The file is part of this repository and covered by firmware-config's own tests.
    dynamind_firmware_config::load::from_toml_str(
        TEXT,
        std::path::Path::new("firmware-config/examples/arm.toml"),
    )
    .expect("the bundled example config is valid")
}

/// Whether an action's gripper value commands a close: actions carry 1.0 for close and 0.0 for
/// open (the expert writes exactly these), and anything above the middle counts as close.
pub fn gripper_closes(command: f32) -> bool {
    command > 0.5
}

/// The action vector length for a configuration: joints + gripper.
pub fn action_dim(cfg: &DeviceConfig) -> usize {
    cfg.arm.joints.len() + 1
}
