//! RATS hardware module: drives the lab rig (UR5e, the laser's Raspberry Pi, the Lumedica
//! OCT) and simulated twins that speak the same protocols on loopback sockets and a pty.
//!
//! - Protocols are pure (bytes in, messages out): [`rtde`], [`urscript`], [`laser_proto`],
//!   [`lumedica_proto`]; [`dashboard`]: the UR dashboard's replies and its client.
//! - [`laserd`]: the laser daemon that runs on the Pi (binary `rats-laserd`) and keeps the
//!   laser off on its own: deadman, on-time and duty limits, off at start, exit and signal;
//!   [`laser_auth`]: the HMAC proof its `start`/`set_pwm` need.
//! - Devices behind traits ([`devices::Arm`], [`devices::Laser`], [`devices::OctScanner`]),
//!   with real-transport clients in [`devices`] and simulated devices in [`sim`].
//! - [`kinematics`]: UR5e FK and analytical IK; [`chain`]: shot → flange pose through
//!   `rig.toml` and the checks that refuse a pose before anything moves.
//! - [`executor`]: shot by shot, move → settle → fire → confirm → log, with the interlocks;
//!   [`sessions`]: scan → plan → cut → rescan through the devices.
//! - [`plan`]: the executable plan file; [`log`]: the MCAP session log, written with the
//!   `mcap` crate and read back by [`mcap_read`], a reader that survives damaged files;
//!   [`foxglove`]: the log's Foxglove channels (schemas and messages).
#![warn(missing_docs)]

pub mod bscan;
pub mod camera_stage;
pub mod chain;
pub mod dashboard;
pub mod devices;
pub mod error;
pub mod executor;
pub mod foxglove;
pub mod kinematics;
pub mod laser_auth;
pub mod laser_proto;
pub mod laserd;
pub mod log;
pub mod lumedica_proto;
pub mod mcap_read;
pub mod plan;
#[cfg(test)]
mod proptests;
pub mod rig_config;
pub mod rtde;
pub mod sessions;
pub mod sim;
pub mod urscript;

pub use error::{HwError, Result};
