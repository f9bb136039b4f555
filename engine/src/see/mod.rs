//! The "See" half of the paper: OCT volumes, the simulated scanner, surface extraction and
//! segmentation ([`oct`]), crater fits ([`fit`]), calibration ([`calib`]), the RGB-D
//! camera's frames and intrinsics ([`camera`]), the region of interest it shows and the
//! OCT fields that cover it ([`roi`]), the rig's transforms and OCT spacing
//! ([`geometry`]), frame changes of the planner's fields ([`frame`]) and several OCT
//! fields stitched into one heightfield ([`stitch`]).

pub mod calib;
pub mod camera;
pub mod fit;
pub mod frame;
pub mod geometry;
pub mod oct;
pub mod roi;
pub mod stitch;
