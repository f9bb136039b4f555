#![recursion_limit = "256"]
//! RATS engine: laser–tissue model, sampling-based MPC planner and closed-loop
//! simulation of OCT-guided robotic laser resection. Conventions (the project's `SPEC.md`,
//! in the `shared/` folder beside the repository): tissue frame z up, millimetres,
//! seconds, joules, radians.
//!
//! # Layers
//!
//! Each folder uses only the ones listed before it (the workspace's `house_rules` test
//! checks that no two import each other):
//!
//! | module | what |
//! |---|---|
//! | [`error`], [`rng`], [`input`] | errors naming file, field and value; seeded randomness; bounded file and `.npy` reading |
//! | [`model`] | the shot, the laser–tissue model, heightfields, scenes, the rig model, the kernels' CPU twins |
//! | [`see`] | OCT volumes, scanner, extraction, segmentation; crater fits; calibration; frames |
//! | [`plant`] | the simulated tissue's truth (SPEC §3), which the planner never sees |
//! | [`plan`] | the MPC tree (Alg. 1), its kernels on the CPU or the GPU, robust samples, the allowance |
//! | [`scenario`] | scenario TOML: resolve, validate, build the scene |
//! | [`closed_loop`] | scan → plan → cut → rescan, the worlds it acts on, self-calibration, metrics |
//! | [`study`] | run folders, the report, sweeps, Table III, the benchmark problems |
//!
//! # Data flow
//!
//! ```text
//!  scenario (TOML)            scenario::Scenario  ── resolve(file or built-in), validate
//!      │ build_scene
//!      ▼
//!  scene                      model::scene::Scene ── initial surface, objective, constraint, ROI
//!      │
//!      ▼
//!  closed loop                closed_loop::run    ── scan → plan → cut → rescan, stop rules
//!      │   ▲      │  ▲
//!      │   │      ▼  │
//!      │   │   planner        plan::Planner       ── one MPC tree per replan
//!      │   │      │  ▲
//!      │   │      ▼  │
//!      │   │   evaluator      plan::Evaluator     ── tree kernels (plan::tree, model::kernels)
//!      │   │                                         on the CPU twins or the GPU (plan::gpu)
//!      ▼   │
//!  world                      closed_loop::world  ── closed_loop::plant_world::PlantWorld (the
//!      │                                             plant, scanned directly or by a simulated
//!      │                                             OCT) or the rig (rats-hardware)
//!      ▼
//!  metrics and outputs        closed_loop::metrics, study ── metrics.json, shots.csv, .npy, PNG
//! ```
//!
//! The vocabulary every layer shares: [`Shot`] (aim, tilt, duty cycle; energy via
//! [`Laser`]), [`Heightfield`] on a [`Grid`]. The rest of `rig.toml` (device tables) is
//! `rats_hardware::rig_config`.
#![warn(missing_docs)]

pub mod closed_loop;
pub mod error;
pub mod input;
pub mod model;
pub mod plan;
pub mod plant;
#[cfg(test)]
mod proptests;
pub mod rng;
pub mod scenario;
pub mod see;
pub mod study;

pub use error::{EngineError, Result};
pub use model::heightfield::{Grid, Heightfield};
pub use model::lti::{Laser, LtiParams};
pub use model::shot::Shot;
