//! The planner's model of the laser and the tissue (SPEC §2, §4): the shot, the
//! laser–tissue interaction, heightfields, objectives and constraints, the rig model the
//! planner knows, and the CPU twins of the kernels that evaluate shots on a heightfield
//! (with their f32 math and counter-based random numbers).
//!
//! Everything above this layer (planning, the plant, the closed loop) speaks its
//! vocabulary; it depends only on [`crate::input`], [`crate::rng`] and [`crate::error`].

pub mod hash_rng;
pub mod heightfield;
pub mod kernel_math;
pub mod kernels;
pub mod lti;
pub mod rig_model;
pub mod scene;
pub mod shot;
