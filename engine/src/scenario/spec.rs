//! The scenario file's schema (TOML): one struct or enum per table, unknown fields
//! rejected. Every field is documented in `scenarios/README.md`.

use crate::model::lti::LtiParams;
use crate::model::rig_model::RigModel;
use crate::plan::PlannerParams;
use crate::plant::PlantParams;
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

/// `[grid]`: the simulated tissue patch.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GridSpec {
    /// Lateral extent `[x, y]` (mm).
    pub size_mm: [f64; 2],
    /// Cell pitch (mm).
    #[serde(default = "default_spacing")]
    pub spacing_mm: f64,
    /// Centre of the patch (mm).
    #[serde(default)]
    pub center_mm: [f64; 2],
}
fn default_spacing() -> f64 {
    0.1
}

/// `[surface]`: the initial tissue surface.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum SurfaceSpec {
    /// Flat at z = 0.
    #[default]
    Flat,
    /// Seeded smooth noise of RMS `amplitude_mm` and correlation length `correlation_mm`.
    Uneven {
        /// RMS height (mm).
        amplitude_mm: f64,
        /// Correlation length (mm).
        correlation_mm: f64,
    },
}

/// `[objective]`: what to remove.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ObjectiveSpec {
    /// Axis-aligned rectangular well.
    RectWell {
        /// Centre (mm).
        #[serde(default)]
        center_mm: [f64; 2],
        /// Size `[x, y]` (mm).
        size_mm: [f64; 2],
        /// Depth below the initial surface (mm).
        depth_mm: f64,
    },
    /// Irregular tumour: closed periodic spline with seeded radial jitter.
    SplineTumour {
        /// Centre (mm).
        #[serde(default)]
        center_mm: [f64; 2],
        /// Mean radius (mm).
        mean_radius_mm: f64,
        /// Relative radial jitter amplitude (0 = circle).
        #[serde(default = "default_jitter")]
        jitter: f64,
        /// Spline knots.
        #[serde(default = "default_knots")]
        knots: usize,
        /// Maximum resection depth (mm).
        depth_mm: f64,
    },
}
fn default_jitter() -> f64 {
    0.2
}
fn default_knots() -> usize {
    8
}

/// `[[structures]]`: critical structures to preserve.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum StructureSpec {
    /// A sphere. `center_mm` is `[x, y, z]`, or `[x, y]` with `top_below_surface_mm`.
    Sphere {
        /// Centre (mm).
        center_mm: Vec<f64>,
        /// Radius (mm).
        radius_mm: f64,
        /// Depth of the sphere's top below the initial surface at its centre (mm).
        top_below_surface_mm: Option<f64>,
    },
    /// A triangle mesh from a Wavefront OBJ file (path relative to the scenario file).
    Mesh {
        /// The OBJ file.
        path: PathBuf,
        /// Scale applied to the vertices (file units → mm).
        #[serde(default = "one")]
        scale: f64,
        /// Translation after scaling (mm).
        #[serde(default)]
        translate_mm: [f64; 3],
    },
}
fn one() -> f64 {
    1.0
}

/// `[constraint]`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ConstraintSpec {
    /// Clearance margin above every structure (mm).
    pub margin_mm: f64,
    /// Plan against the plant's worst case: the planner's constraint is the constraint
    /// grown by the plant's lateral error bounds and raised by its depth-error bound
    /// (see `allowance::worst_case_constraint`). Metrics always use the true constraint.
    /// Unset: [`ConstraintSpec::allowance`] decides.
    pub plant_allowance: Option<bool>,
    /// A loop that learns the rig keeps the worst-case allowance until its first
    /// calibrated rescan: before it, nothing it has seen bounds how far the rig departs
    /// from its model, so it cuts no closer to a structure than the rig model's worst case
    /// allows.
    pub allowance_until_calibrated: bool,
}
impl Default for ConstraintSpec {
    fn default() -> Self {
        ConstraintSpec {
            margin_mm: 0.2,
            plant_allowance: None,
            allowance_until_calibrated: true,
        }
    }
}

impl ConstraintSpec {
    /// Whether the planner plans against the plant's worst case: `plant_allowance` when the
    /// scenario sets it; unset, only when the planner cannot learn the rig. A feedback loop
    /// that calibrates itself from its rescans and evaluates every candidate under robust
    /// samples of what it still does not know (`learns`) plans against the constraint
    /// itself; a plan executed open loop, a loop that learns nothing, and a loop on a real
    /// rig (`closed_loop` passes `learns = false` there) get the fixed worst-case box.
    pub fn allowance(&self, learns: bool) -> bool {
        self.plant_allowance.unwrap_or(!learns)
    }
}

/// Where a rescan's surface comes from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ScanSource {
    /// The plant's surface plus speckle and repositioning error (`[plant]`).
    #[default]
    Plant,
    /// A simulated OCT C-scan of the plant (surface and structures), rendered and then
    /// extracted; the constraint comes from segmenting the initial scan.
    Oct,
}

/// `[scan]`: how the loop sees the tissue.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScanSpec {
    /// `plant` (default) or `oct`.
    pub source: ScanSource,
    /// A-scans per grid cell along x and y (`oct`).
    pub ascans_per_cell: usize,
    /// Depth of the scanned field below its top (mm) (`oct`).
    pub depth_mm: f64,
    /// Speckle looks of the simulated scanner (1 = fully developed speckle) (`oct`).
    pub speckle_looks: f64,
    /// Segment every rescan's volume too, not only the first (`oct`).
    pub resegment: bool,
    /// Surface extraction's lateral box-filter half-width (A-scans) (`oct`).
    pub extract_lateral_smooth: usize,
    /// Surface extraction's lateral median half-width (A-scans) (`oct`).
    pub extract_median_radius: usize,
    /// Bound a structure's hidden flanks by its shadow (`oct::SegmentParams::shadow_bound`;
    /// off for structures that let light through) (`oct`).
    pub shadow_bound: bool,
}
impl Default for ScanSpec {
    fn default() -> Self {
        ScanSpec {
            source: ScanSource::Plant,
            ascans_per_cell: 2,
            depth_mm: 3.0,
            speckle_looks: 1.0,
            // Measured at 3 A-scans per 0.1 mm cell on craters with steep walls
            // (`oct::tests::lower_bound_holds_at_crater_walls`): the default 3-A-scan box
            // filter reads cells beside a wall 0.17 mm high on average, none 0.05 mm.
            extract_lateral_smooth: 0,
            extract_median_radius: 1,
            resegment: true,
            shadow_bound: true,
        }
    }
}

/// `[roi]`: region of interest for metrics and cost.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RoiSpec {
    /// Dilation of the objective footprint (mm).
    pub margin_mm: f64,
    /// Explicit rectangle `[xmin, ymin, xmax, ymax]` (mm); overrides the margin.
    pub rect_mm: Option<[f64; 4]>,
}
impl Default for RoiSpec {
    fn default() -> Self {
        RoiSpec {
            margin_mm: 1.0,
            rect_mm: None,
        }
    }
}

/// `[laser]`: the LTI model and the exposure.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LaserSpec {
    /// A (mm/J).
    pub a_mm_per_j: f64,
    /// sigma (mm).
    pub sigma_mm: f64,
    /// P.
    pub p: f64,
    /// phi (J).
    pub phi_j: f64,
    /// Largest energy the planner may use (J).
    pub e_max_j: f64,
    /// Exposure per shot (s); Table I energies scale linearly from its 1.5 s.
    pub exposure_s: f64,
    /// How the crater's width grows with energy, `sigma(E) = sigma_mm ln(E/phi)^width_exp`
    /// (`LtiParams::width_exp`); 0, the paper's one width, by default.
    pub width_exp: f64,
}
impl Default for LaserSpec {
    fn default() -> Self {
        let m = LtiParams::default();
        LaserSpec {
            a_mm_per_j: m.a_mm_per_j,
            sigma_mm: m.sigma_mm,
            p: m.p,
            phi_j: m.phi_j,
            e_max_j: m.e_max_j,
            exposure_s: 1.5,
            width_exp: m.width_exp,
        }
    }
}

/// Feedforward or feedback execution.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Plan on the model's prediction only; never rescan.
    Feedforward,
    /// Rescan every `rescan_every` shots and re-plan from the scan.
    Feedback,
}

impl std::fmt::Display for Mode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Mode::Feedforward => "feedforward",
            Mode::Feedback => "feedback",
        })
    }
}

/// `[run]`: the closed loop.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunSpec {
    /// Default mode (the command line may override it).
    pub mode: Mode,
    /// Shots between rescans in feedback mode (paper: 9).
    pub rescan_every: usize,
    /// Stop when the believed undercut falls to this (%).
    pub stop_uc_pct: f64,
    /// Shot budget.
    pub max_shots: usize,
    /// Learn the rig from the loop's own scans (`selfcal`): the beam's offset, the energy
    /// scale, every scan's placement; the planner then models the rig with the estimates.
    pub self_calibrate: bool,
    /// Weight each earlier rescan's step keeps in the learned crater (energy scale, shape
    /// gains) when a new one is added: `1` remembers every step alike, `0.75`
    /// about the last four (early roughing steps at high energy then do not decide the
    /// crater of late near-threshold ones). In `(0, 1]`.
    pub calibration_forgetting: f64,
    /// Stop when a rescan shows the tissue cut clearly deeper than every robust sample of
    /// the step's shots allowed (`stop_reason = "model_mismatch"`, `closed_loop::mismatch`).
    pub stop_on_model_mismatch: bool,
    /// Feedback: rescan right after the shots of a plan whose tree accepted less than this
    /// share of the candidates it evaluated (`0`: never). Such a tree's few accepted shots
    /// passed the robust check by the luck of their own perturbation draws, not because
    /// the shot is safe under the rig's spread; the rescan calibrates the rig before the
    /// next plan instead of planning more such shots. In `[0, 1]`.
    pub rescan_below_accepted_share: f64,
}
impl Default for RunSpec {
    fn default() -> Self {
        RunSpec {
            mode: Mode::Feedback,
            rescan_every: 9,
            stop_uc_pct: 15.0,
            max_shots: 200,
            self_calibrate: true,
            calibration_forgetting: 1.0,
            stop_on_model_mismatch: true,
            rescan_below_accepted_share: 1e-3,
        }
    }
}

/// A whole scenario file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScenarioFile {
    /// Name used in outputs.
    pub name: String,
    /// Free text.
    #[serde(default)]
    pub description: String,
    /// Seed of the geometry (surface relief, tumour jitter); the run's seed when absent.
    pub geometry_seed: Option<u64>,
    /// `[grid]`.
    pub grid: GridSpec,
    /// `[surface]`.
    #[serde(default)]
    pub surface: SurfaceSpec,
    /// `[objective]`.
    pub objective: ObjectiveSpec,
    /// `[[structures]]`.
    #[serde(default)]
    pub structures: Vec<StructureSpec>,
    /// `[constraint]`.
    #[serde(default)]
    pub constraint: ConstraintSpec,
    /// `[roi]`.
    #[serde(default)]
    pub roi: RoiSpec,
    /// `[laser]`.
    #[serde(default)]
    pub laser: LaserSpec,
    /// `[planner]`.
    #[serde(default)]
    pub planner: PlannerParams,
    /// `[plant]`: the simulation's truth; nothing but the plant and the metrics reads it.
    #[serde(default)]
    pub plant: PlantParams,
    /// `[rig_model]`: what the planner, the allowance and the self-calibration assume of
    /// the rig.
    #[serde(default)]
    pub rig_model: RigModel,
    /// `[run]`.
    #[serde(default)]
    pub run: RunSpec,
    /// `[scan]`.
    #[serde(default)]
    pub scan: ScanSpec,
}
