//! rerun recordings of a run (cargo feature `rerun`): `rats run --rerun FILE.rrd` or
//! `--rerun-connect ADDR` (a live viewer, e.g. `rerun+http://127.0.0.1:9876/proxy`).
//!
//! Entities (tissue frame, mm, z up):
//! - `tissue/initial`, `tissue/objective`, `tissue/constraint`: meshes, logged once;
//! - `tissue/surface`: the true surface as a mesh at the start of every plan, and as a
//!   depth image (`tissue/depth`) after every shot, on the `shot` timeline;
//! - `shots/beam`: each shot's beam as an arrow into its aim point, `shots/crater` its
//!   nominal crater outline;
//! - `tissue/violations`: after every shot, the cells the surface has put below the true
//!   constraint, as large yellow points on the surface (empty while there are none);
//! - `metrics/*`: IoU, predicted IoU and removed volume as time series, and with a
//!   constraint the clearance `min(z - c)` (negative for a violation), as in `metrics.json`.
//!
//! On a real rig (no truth) the surface entities show the planner's belief.
//!
//! The recording carries a blueprint ([`LAYOUT`]), so the viewer opens on the 3-D scene
//! (surfaces, beams, craters) beside the depth image and the time series of IoU /
//! predicted IoU and of the removed volume, instead of its default guess.
//!
//! Without the `rerun` feature, [`sink`] refuses `--rerun` with a message that says how
//! to build it, and [`Recording`] cannot be constructed.

#[cfg(not(feature = "rerun"))]
use anyhow::bail;
#[cfg(feature = "rerun")]
use anyhow::Context;
use anyhow::Result;
use rats_engine::closed_loop::Progress;
#[cfg(feature = "rerun")]
use rats_engine::model::heightfield::Heightfield;
use rats_engine::model::scene::Scene;
use rats_engine::Laser;
use std::path::PathBuf;

/// The entity paths the recording logs (tissue frame, mm).
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
pub mod path {
    /// The tissue frame's root (view coordinates: right-handed, z up).
    pub const TISSUE: &str = "tissue";
    /// The initial surface (mesh, static).
    pub const INITIAL: &str = "tissue/initial";
    /// The objective (mesh, static).
    pub const OBJECTIVE: &str = "tissue/objective";
    /// The constraint (mesh, static; only where there is one).
    pub const CONSTRAINT: &str = "tissue/constraint";
    /// The surface at the start of every plan (mesh).
    pub const SURFACE: &str = "tissue/surface";
    /// The surface's depth after every shot (depth image, mm below z = 0).
    pub const DEPTH: &str = "tissue/depth";
    /// Cells below the true constraint after each shot (points).
    pub const VIOLATIONS: &str = "tissue/violations";
    /// Each shot's beam (arrow).
    pub const BEAM: &str = "shots/beam";
    /// Each shot's nominal crater outline (line strip).
    pub const CRATER: &str = "shots/crater";
    /// Measured IoU (scalar).
    pub const IOU: &str = "metrics/iou";
    /// The planner's predicted IoU (scalar).
    pub const PREDICTED_IOU: &str = "metrics/predicted_iou";
    /// Removed volume, mm³ (scalar).
    pub const REMOVED_VOLUME: &str = "metrics/removed_volume_mm3";
    /// The surface's smallest height above the true constraint, mm (scalar).
    pub const MIN_CLEARANCE: &str = "metrics/min_clearance_mm";
}

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
/// The kind of a view of the layout.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ViewKind {
    /// A 3-D scene.
    Spatial3D,
    /// A 2-D image view.
    Spatial2D,
    /// Scalars against the `shot` timeline.
    TimeSeries,
}

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
/// One view of the layout: what it shows and how much room it gets in its column.
#[derive(Clone, Copy, Debug)]
pub struct ViewSpec {
    /// The view's kind.
    pub kind: ViewKind,
    /// Its title.
    pub name: &'static str,
    /// Entity path queries (`+ path/**` includes, `- path` excludes).
    pub contents: &'static [&'static str],
    /// Left (`0`) or right (`1`) column.
    pub column: usize,
}

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
/// The layout the recording sends: the 3-D scene on the left (two thirds of the width),
/// on the right the depth image above the IoU, removed-volume and clearance time series.
pub const LAYOUT: [ViewSpec; 5] = [
    ViewSpec {
        kind: ViewKind::Spatial3D,
        name: "Tissue, beams and craters (mm)",
        contents: &["+ /tissue/**", "+ /shots/**", "- /tissue/depth"],
        column: 0,
    },
    ViewSpec {
        kind: ViewKind::Spatial2D,
        name: "Depth below z = 0 (mm)",
        contents: &["+ /tissue/depth"],
        column: 1,
    },
    ViewSpec {
        kind: ViewKind::TimeSeries,
        name: "IoU and predicted IoU",
        contents: &["+ /metrics/iou", "+ /metrics/predicted_iou"],
        column: 1,
    },
    ViewSpec {
        kind: ViewKind::TimeSeries,
        name: "Removed volume (mm³)",
        contents: &["+ /metrics/removed_volume_mm3"],
        column: 1,
    },
    ViewSpec {
        kind: ViewKind::TimeSeries,
        name: "Clearance above the constraint (mm; < 0: violated)",
        contents: &["+ /metrics/min_clearance_mm"],
        column: 1,
    },
];

#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
/// Shares of the width of the layout's two columns.
pub const COLUMN_SHARES: [f32; 2] = [2.0, 1.0];

/// The rerun blueprint of [`LAYOUT`].
#[cfg(feature = "rerun")]
fn blueprint() -> rerun::blueprint::Blueprint {
    use rerun::blueprint::{
        Blueprint, ContainerLike, Horizontal, Spatial2DView, Spatial3DView, TimeSeriesView, Vertical,
    };
    let view = |v: &ViewSpec| -> ContainerLike {
        let q = v.contents.iter().copied();
        match v.kind {
            ViewKind::Spatial3D => Spatial3DView::new(v.name).with_contents(q).into(),
            ViewKind::Spatial2D => Spatial2DView::new(v.name).with_contents(q).into(),
            ViewKind::TimeSeries => TimeSeriesView::new(v.name).with_contents(q).into(),
        }
    };
    let column = |c: usize| -> Vec<ContainerLike> { LAYOUT.iter().filter(|v| v.column == c).map(view).collect() };
    let right = Vertical::new(column(1));
    let mut cols = column(0);
    cols.push(right.into());
    Blueprint::new(Horizontal::new(cols).with_column_shares(COLUMN_SHARES.to_vec())).with_auto_views(false)
}

/// Where the recording goes.
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
pub enum Sink {
    /// A `.rrd` file.
    File(PathBuf),
    /// A running viewer.
    Connect(String),
}

/// The sink of `--rerun FILE` / `--rerun-connect ADDR`, if one was asked for.
pub fn sink(file: Option<PathBuf>, addr: Option<String>) -> Result<Option<Sink>> {
    #[cfg(not(feature = "rerun"))]
    if file.is_some() || addr.is_some() {
        bail!("--rerun/--rerun-connect: this rats was built without the `rerun` feature; rebuild with `cargo build --release --features rerun`");
    }
    Ok(file.map(Sink::File).or(addr.map(Sink::Connect)))
}

/// An open recording (none can exist without the `rerun` feature).
#[cfg(not(feature = "rerun"))]
pub enum Recording {}

#[cfg(not(feature = "rerun"))]
impl Recording {
    /// Opens the recording (unreachable: no [`Sink`] is handed out without the feature).
    pub fn open(sink: Sink, _: &str, _: &Scene, _: Laser) -> Result<Self> {
        match sink {
            Sink::File(_) | Sink::Connect(_) => bail!("built without the `rerun` feature"),
        }
    }
    /// Logs one executed shot.
    pub fn shot(&self, _: &Progress) -> Result<()> {
        match *self {}
    }
    /// Flushes everything to the sink.
    pub fn finish(self) -> Result<()> {
        match self {}
    }
}

/// An open recording.
#[cfg(feature = "rerun")]
pub struct Recording {
    rec: rerun::RecordingStream,
    laser: Laser,
    /// The true constraint (`-inf` where none).
    constraint: Vec<f32>,
}

#[cfg(feature = "rerun")]
fn mesh(hf: &Heightfield, z: &[f32], color: [u8; 3], skip_neg_inf: bool) -> rerun::Mesh3D {
    let g = hf.grid;
    let pos: Vec<[f32; 3]> = (0..g.len())
        .map(|i| {
            let v = if skip_neg_inf && !z[i].is_finite() {
                f32::NAN
            } else {
                z[i]
            };
            [g.x_mm(i % g.nx) as f32, g.y_mm(i / g.nx) as f32, v]
        })
        .collect();
    let mut tris = Vec::new();
    for iy in 0..g.ny - 1 {
        for ix in 0..g.nx - 1 {
            let i = (iy * g.nx + ix) as u32;
            let (a, b, c, d) = (i, i + 1, i + g.nx as u32, i + g.nx as u32 + 1);
            if [a, b, c, d].iter().all(|&k| pos[k as usize][2].is_finite()) {
                tris.push([a, b, d]);
                tris.push([a, d, c]);
            }
        }
    }
    rerun::Mesh3D::new(
        pos.iter()
            .map(|p| if p[2].is_finite() { *p } else { [p[0], p[1], 0.0] }),
    )
    .with_triangle_indices(tris)
    .with_albedo_factor(rerun::Rgba32::from_rgb(color[0], color[1], color[2]))
}

#[cfg(feature = "rerun")]
impl Recording {
    /// Opens the recording and logs the static scene.
    pub fn open(sink: Sink, name: &str, scene: &Scene, laser: Laser) -> Result<Self> {
        let _ = name;
        let builder = rerun::RecordingStreamBuilder::new("rats").with_blueprint(blueprint());
        let rec = match sink {
            Sink::File(p) => builder.save(&p).with_context(|| format!("--rerun {}", p.display()))?,
            Sink::Connect(addr) => builder
                .connect_grpc_opts(addr.clone())
                .with_context(|| format!("--rerun-connect {addr}"))?,
        };
        rec.log_static(path::TISSUE, &rerun::ViewCoordinates::RIGHT_HAND_Z_UP())?;
        rec.log_static(path::INITIAL, &mesh(&scene.z0, &scene.z0.z_mm, [200, 200, 190], false))?;
        rec.log_static(path::OBJECTIVE, &mesh(&scene.z0, &scene.target, [60, 160, 60], false))?;
        if scene.constraint.iter().any(|c| c.is_finite()) {
            rec.log_static(
                path::CONSTRAINT,
                &mesh(&scene.z0, &scene.constraint, [220, 40, 40], true),
            )?;
        }
        Ok(Recording {
            rec,
            laser,
            constraint: scene.constraint.clone(),
        })
    }

    /// Logs one executed shot.
    pub fn shot(&self, p: &Progress) -> Result<()> {
        let rec = &self.rec;
        rec.set_time_sequence("shot", p.shots as i64);
        let surface = p.truth.unwrap_or(p.belief);
        let g = surface.grid;
        if p.first_of_plan {
            rec.log(path::SURFACE, &mesh(surface, &surface.z_mm, [230, 170, 120], false))?;
        }
        let depth_mm: Vec<f32> = surface.z_mm.iter().map(|z| -z).collect();
        let bytes: Vec<u8> = depth_mm.iter().flat_map(|d| d.to_le_bytes()).collect();
        let depth =
            rerun::DepthImage::from_data_type_and_bytes(bytes, [g.nx as u32, g.ny as u32], rerun::ChannelDatatype::F32)
                .with_meter(1.0);
        rec.log(path::DEPTH, &depth)?;
        let s = p.shot;
        let v = s.beam_direction().map(|c| c as f32);
        let (x, y) = match p.delivery {
            Some(d) => (d.x_mm, d.y_mm),
            None => (s.x_mm as f32, s.y_mm as f32),
        };
        let aim = [x, y, s.z_mm as f32];
        let len = 3.0f32;
        let origin = [aim[0] - len * v[0], aim[1] - len * v[1], aim[2] - len * v[2]];
        rec.log(
            path::BEAM,
            &rerun::Arrows3D::from_vectors([[len * v[0], len * v[1], len * v[2]]])
                .with_origins([origin])
                .with_colors([rerun::Color::from_rgb(255, 40, 40)]),
        )?;
        let r = self.laser.lti.radius_mm(self.laser.energy_j(s).unwrap_or(0.0)) as f32;
        let ring: Vec<[f32; 3]> = (0..=48)
            .map(|k| {
                let a = std::f32::consts::TAU * k as f32 / 48.0;
                [aim[0] + r * a.cos(), aim[1] + r * a.sin(), aim[2] + 0.01]
            })
            .collect();
        rec.log(
            path::CRATER,
            &rerun::LineStrips3D::new([ring]).with_colors([rerun::Color::from_rgb(255, 200, 0)]),
        )?;
        if let Some(iou) = p.history.iou {
            rec.log(path::IOU, &rerun::Scalars::single(iou))?;
        }
        rec.log(path::PREDICTED_IOU, &rerun::Scalars::single(p.history.predicted_iou))?;
        if let Some(v) = p.history.removed_volume_mm3 {
            rec.log(path::REMOVED_VOLUME, &rerun::Scalars::single(v))?;
        }
        if let Some((_, d)) = rats_engine::closed_loop::metrics::closest_approach(&self.constraint, &surface.z_mm) {
            rec.log(path::MIN_CLEARANCE, &rerun::Scalars::single(d))?;
            let crossed = violated_cells(&self.constraint, surface);
            rec.log(
                path::VIOLATIONS,
                &rerun::Points3D::new(crossed)
                    .with_radii([rerun::Radius::new_scene_units(0.6 * g.spacing_mm as f32)])
                    .with_colors([rerun::Color::from_rgb(255, 225, 0)]),
            )?;
        }
        Ok(())
    }

    /// Flushes everything to the sink.
    pub fn finish(self) -> Result<()> {
        self.rec.flush_blocking().context("flushing the rerun recording")?;
        Ok(())
    }
}

/// The cells of `surface` below `constraint`, as points on the surface (tissue frame, mm).
#[cfg_attr(not(feature = "rerun"), allow(dead_code))]
fn violated_cells(constraint: &[f32], surface: &rats_engine::model::heightfield::Heightfield) -> Vec<[f32; 3]> {
    let g = surface.grid;
    (0..g.len())
        .filter(|&i| surface.z_mm[i] < constraint[i])
        .map(|i| [g.x_mm(i % g.nx) as f32, g.y_mm(i / g.nx) as f32, surface.z_mm[i]])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_violation_layer_holds_exactly_the_cells_below_the_constraint() {
        use rats_engine::model::heightfield::{Grid, Heightfield};
        let g = Grid::centered(3, 2, 0.5, [0.0, 0.0]);
        let surface = Heightfield {
            grid: g,
            z_mm: vec![0.0, -1.0, -0.2, 0.0, -0.6, 0.0],
        };
        let n = f32::NEG_INFINITY;
        let c = [n, -0.5, -0.2, n, -0.5, n];
        // Cell 1 is below, cell 2 touches (not a violation), cell 4 is below.
        let pts = violated_cells(&c, &surface);
        assert_eq!(pts.len(), 2);
        assert_eq!(pts[0], [g.x_mm(1) as f32, g.y_mm(0) as f32, -1.0]);
        assert_eq!(pts[1], [g.x_mm(1) as f32, g.y_mm(1) as f32, -0.6]);
    }

    /// Whether a view's queries show `entity` (the last matching rule wins, as in rerun).
    fn shows(v: &ViewSpec, entity: &str) -> bool {
        let mut shown = false;
        for q in v.contents {
            let (include, pat) = match q.split_once(' ') {
                Some(("-", p)) => (false, p),
                Some(("+", p)) => (true, p),
                _ => panic!("query {q}: `+ path` or `- path`"),
            };
            let e = format!("/{entity}");
            let hit = match pat.strip_suffix("/**") {
                Some(root) => e == root || e.starts_with(&format!("{root}/")),
                None => e == pat,
            };
            if hit {
                shown = include;
            }
        }
        shown
    }

    #[test]
    fn the_layout_shows_each_logged_entity_where_it_belongs() {
        let views = |e: &str| -> Vec<ViewKind> { LAYOUT.iter().filter(|v| shows(v, e)).map(|v| v.kind).collect() };
        for e in [
            path::INITIAL,
            path::OBJECTIVE,
            path::CONSTRAINT,
            path::SURFACE,
            path::VIOLATIONS,
            path::BEAM,
            path::CRATER,
        ] {
            assert_eq!(views(e), [ViewKind::Spatial3D], "{e}");
        }
        assert_eq!(
            views(path::DEPTH),
            [ViewKind::Spatial2D],
            "the depth image only in the 2-D view"
        );
        for e in [
            path::IOU,
            path::PREDICTED_IOU,
            path::REMOVED_VOLUME,
            path::MIN_CLEARANCE,
        ] {
            assert_eq!(views(e), [ViewKind::TimeSeries], "{e}");
        }
        let series: Vec<&ViewSpec> = LAYOUT.iter().filter(|v| v.kind == ViewKind::TimeSeries).collect();
        assert!(
            shows(series[0], path::IOU) && shows(series[0], path::PREDICTED_IOU),
            "IoU and its prediction share a plot"
        );
        assert!(!shows(series[0], path::REMOVED_VOLUME), "mm³ is not on the IoU axis");
        assert!(
            LAYOUT
                .iter()
                .filter(|v| shows(v, path::MIN_CLEARANCE))
                .all(|v| !shows(v, path::IOU) && !shows(v, path::REMOVED_VOLUME)),
            "the clearance has its own axis"
        );
        assert_eq!(
            LAYOUT.iter().filter(|v| v.column == 0).count(),
            1,
            "the 3-D scene has the left column"
        );
        assert!(LAYOUT.iter().all(|v| v.column < COLUMN_SHARES.len()));
    }
}
