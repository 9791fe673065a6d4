//! The DynaMind Edge runtime: the tract engine, the safety filter, the control loop and the CAN
//! backends behind one [`can::Bus`] trait.
#![deny(unsafe_code)]
#![warn(missing_docs)]

pub mod alloc_probe;
pub mod bench;
pub mod can;
pub mod control;
pub mod demo;
pub mod engine;
pub mod frames;
#[cfg(feature = "ort-peer")]
pub mod peer;
pub mod safety;
