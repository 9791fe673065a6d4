//! The vocabulary shared by everything that crosses onto a DynaMind Edge device.
//!
//! * [`config`]: the device configuration (CAN interface, joints and their limits, gripper,
//!   control rates, model bundle) and its validation. With `std`, [`load`] reads it from TOML with
//!   errors that name the file, line and field.
//! * [`blob`]: the validated configuration as a small binary blob (postcard + magic + version +
//!   CRC-32) for devices that have no TOML parser.
//! * [`protocol`]: the project's native CAN wire protocol, one view + representation pair per frame
//!   type (smoltcp style). The byte layouts are documented there and exported as DBC by [`dbc`].
//! * [`model`]: the model specification and (with `std`) the bundle manifest that the exporter
//!   writes and the runtime reads.
//! * [`instruction`]: the deterministic instruction-text encoder that the trainer and runtime share
//!   bit for bit.
//!
//! The crate is `no_std` without allocation by default for firmware; the `std` feature adds file,
//! TOML, JSON and DBC work.
#![cfg_attr(not(any(test, feature = "std")), no_std)]
#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod blob;
pub mod config;
pub mod instruction;
pub mod model;
pub mod protocol;

#[cfg(feature = "std")]
pub mod dbc;
#[cfg(feature = "std")]
pub mod load;

pub use config::{DeviceConfig, MAX_JOINTS};
