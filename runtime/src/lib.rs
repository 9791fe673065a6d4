//! The DynaMind Edge runtime: the tract engine, the safety filter, the control loop and the CAN
//! backends behind one [`can::Bus`] trait.
//!
//! A tick, as [`control::ControlLoop::tick`] runs it top to bottom: decode what the bus holds
//! (feedback, e-stop) → take the newest camera frame from the [`frames`] ring → [`engine::Engine::step`]
//! (frame graph → window fusion → reason graph when a window closes → act graph, state in
//! preallocated rings) → [`safety::SafetyFilter`] (limits, max step, gripper range, NaN/Inf hold)
//! → heartbeat → joint and gripper command frames. The deadline watchdog, feedback timeout,
//! latched e-stop and the stop-on-signal sequence live in the same file.
//!
//! * [`engine`]: bundle loading (SHA-256, shapes vs `ModelSpec::expected_io`, tract optimise once,
//!   one `SimpleState` per graph) and the per-tick inference semantics of
//!   `dynamind_firmware_config::model`; no heap allocation of its own per tick
//!   (`tests/alloc_per_tick.rs`; tract's own allocations are counted via [`alloc_probe`]).
//! * [`can`]: [`can::Frame`] / [`can::Bus`], the in-process [`can::virtual_bus`], the candump
//!   [`can::recorder`] and replayer, SocketCAN (`can::socketcan`, when built).
//! * [`demo`]: `dynamind demo`, the bundled model driving the sim arm's firmware over the virtual
//!   bus, laid out episode for episode like `dynamind-train eval`.
//! * [`mod@bench`]: `dynamind bench`, latency and allocation measurements of the engine.
//! * [`heartbeat`]: the controller heartbeat on its own thread for `dynamind run`, beating only
//!   while the control loop makes progress.
//! * [`camera`]: a V4L2 camera as a [`frames::FrameSource`] (`dynamind run --camera`): YUYV
//!   negotiated near the model's size, mmap streaming, box-filtered into the model's RGB, driver
//!   timestamps. Its `unsafe` (the V4L2 ioctls and mmap) is confined to `camera/sys.rs`.
#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod alloc_probe;
pub mod bench;
pub mod camera;
pub mod can;
pub mod control;
pub mod demo;
pub mod engine;
pub mod frames;
pub mod heartbeat;
#[cfg(feature = "ort-peer")]
pub mod peer;
pub mod safety;
