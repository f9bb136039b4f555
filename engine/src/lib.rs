#![recursion_limit = "256"]
//! RATS engine: laser–tissue model, sampling-based MPC planner and closed-loop
//! simulation of OCT-guided robotic laser resection. Conventions (the project's `SPEC.md`,
//! in the `shared/` folder beside the repository): tissue frame z up, millimetres,
//! seconds, joules, radians.
//!
//! # Data flow
//!
//! ```text
//!  scenario (TOML)            scenario::Scenario  ── resolve(file or built-in), validate
//!      │ build_scene
//!      ▼
//!  scene                      scene::Scene        ── initial surface, objective, constraint, ROI
//!      │
//!      ▼
//!  closed loop                closed_loop::run    ── scan → plan → cut → rescan, stop rules
//!      │   ▲      │  ▲
//!      │   │      ▼  │
//!      │   │   planner        planner::Planner    ── one MPC tree per replan
//!      │   │      │  ▲
//!      │   │      ▼  │
//!      │   │   evaluator      planner::Evaluator  ── tree kernels (tree, kernels) on the
//!      │   │                                         CPU twins or the GPU (gpu, shaders/)
//!      ▼   │
//!  world                      world::World        ── plant_world::PlantWorld (the plant,
//!      │                                             scanned directly or by a simulated OCT)
//!      │                                             or the rig (rats-hardware)
//!      ▼
//!  metrics and outputs        metrics, outputs, report ── metrics.json, shots.csv, .npy, PNG
//! ```
//!
//! The vocabulary every layer shares: [`shot::Shot`] (aim, tilt, duty cycle; energy via
//! [`lti::Laser`]), [`heightfield::Heightfield`] on a [`heightfield::Grid`].
//!
//! The "See" half of the paper lives in [`oct`] (volumes, simulated scanner, surface
//! extraction, segmentation), [`fit`] (crater fits) and [`calib`] (calibration);
//! [`geometry`] holds the rig's transforms and OCT spacing (the rest of `rig.toml` is
//! `rats_hardware::rig_config`); [`sweep`] runs parameter sweeps; [`bench`] builds the
//! benchmark problems of `rats bench` and the criterion benches.
#![warn(missing_docs)]

pub mod allowance;
pub mod backend;
pub mod bench;
pub mod calib;
pub mod closed_loop;
pub mod error;
pub mod fit;
pub mod frame;
pub mod gpu;
pub mod hash_rng;
pub mod heightfield;
pub mod input;
pub mod kernel_math;
pub mod kernels;
pub mod lti;
pub mod metrics;
pub mod npy;
pub mod oct;
pub mod outputs;
pub mod planner;
pub mod plant;
pub mod plant_world;
#[cfg(test)]
mod proptests;
pub mod report;
pub mod geometry;
pub mod rig_model;
pub mod rng;
pub mod scenario;
pub mod scene;
pub mod selfcal;
pub mod shot;
pub mod sweep;
pub mod sweep_paired;
pub mod sweep_plot;
pub mod table3;
pub mod tree;
pub mod uncertainty;
pub mod world;

pub use error::{EngineError, Result};
pub use heightfield::{Grid, Heightfield};
pub use lti::{Laser, LtiParams};
pub use shot::Shot;
