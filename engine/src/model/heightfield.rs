//! Regular grids and heightfields `z(x, y)` (tissue frame, z up, millimetres).

use crate::error::{EngineError, Result};
use ndarray::Array2;
use std::path::Path;

/// Most cells a heightfield read from a `.npy` may have: 2^26 (67 million, 256 MiB as
/// f32). A scenario grid is at most 4096 × 4096 = 2^24 cells (`grid.size_mm`); the ceiling
/// leaves 4× room for scans on finer grids and refuses a header that would need gigabytes.
pub const MAX_HEIGHTFIELD_CELLS: u64 = 1 << 26;

/// What a heightfield `.npy` must be: 2-D, f32 or f64, at most [`MAX_HEIGHTFIELD_CELLS`].
const NPY_HEIGHTFIELD: crate::input::npy::Expect = crate::input::npy::Expect {
    what: "a heightfield",
    ndim: 2,
    dtypes: &["f4", "f8"],
    max_elements: MAX_HEIGHTFIELD_CELLS,
};

/// A regular lateral grid. Cell `(ix, iy)` has its centre at
/// `origin_mm + (ix, iy) * spacing_mm`; storage is row-major, `index = iy * nx + ix`.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Grid {
    /// Cells along x.
    pub nx: usize,
    /// Cells along y.
    pub ny: usize,
    /// Cell pitch in x and y (mm).
    pub spacing_mm: f64,
    /// Centre of cell (0, 0) (mm).
    pub origin_mm: [f64; 2],
}

impl Grid {
    /// A grid of `nx × ny` cells centred on `center_mm`.
    pub fn centered(nx: usize, ny: usize, spacing_mm: f64, center_mm: [f64; 2]) -> Self {
        let ox = center_mm[0] - 0.5 * (nx as f64 - 1.0) * spacing_mm;
        let oy = center_mm[1] - 0.5 * (ny as f64 - 1.0) * spacing_mm;
        Grid {
            nx,
            ny,
            spacing_mm,
            origin_mm: [ox, oy],
        }
    }
    /// Number of cells.
    pub fn len(&self) -> usize {
        self.nx * self.ny
    }
    /// True when the grid has no cells.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Cell area (mm²).
    pub fn cell_area_mm2(&self) -> f64 {
        self.spacing_mm * self.spacing_mm
    }
    /// x of column `ix`'s centre.
    pub fn x_mm(&self, ix: usize) -> f64 {
        self.origin_mm[0] + ix as f64 * self.spacing_mm
    }
    /// y of row `iy`'s centre.
    pub fn y_mm(&self, iy: usize) -> f64 {
        self.origin_mm[1] + iy as f64 * self.spacing_mm
    }
    /// Linear index of a cell.
    pub fn index(&self, ix: usize, iy: usize) -> usize {
        iy * self.nx + ix
    }
    /// Continuous cell coordinates of a point (cell centres at integers).
    pub fn to_cell(&self, x_mm: f64, y_mm: f64) -> (f64, f64) {
        (
            (x_mm - self.origin_mm[0]) / self.spacing_mm,
            (y_mm - self.origin_mm[1]) / self.spacing_mm,
        )
    }
    /// The lateral extent covered by cell centres: `[xmin, ymin, xmax, ymax]`.
    pub fn bounds_mm(&self) -> [f64; 4] {
        [
            self.origin_mm[0],
            self.origin_mm[1],
            self.x_mm(self.nx.saturating_sub(1)),
            self.y_mm(self.ny.saturating_sub(1)),
        ]
    }
}

/// A heightfield on a [`Grid`], heights in mm (f32, the precision the kernels use).
#[derive(Clone, Debug, PartialEq)]
pub struct Heightfield {
    /// The grid.
    pub grid: Grid,
    /// Heights, row-major.
    pub z_mm: Vec<f32>,
}

impl Heightfield {
    /// A flat heightfield at height `z_mm`.
    pub fn flat(grid: Grid, z_mm: f32) -> Self {
        Heightfield {
            grid,
            z_mm: vec![z_mm; grid.len()],
        }
    }

    /// Builds a heightfield from a function of the cell centre.
    pub fn from_fn(grid: Grid, mut f: impl FnMut(f64, f64) -> f32) -> Self {
        let mut z_mm = Vec::with_capacity(grid.len());
        for iy in 0..grid.ny {
            for ix in 0..grid.nx {
                z_mm.push(f(grid.x_mm(ix), grid.y_mm(iy)));
            }
        }
        Heightfield { grid, z_mm }
    }

    /// Height of cell `(ix, iy)`.
    pub fn at(&self, ix: usize, iy: usize) -> f32 {
        self.z_mm[self.grid.index(ix, iy)]
    }

    /// Bilinear interpolation at a lateral point; points outside the grid take the
    /// value of the nearest edge (clamped).
    pub fn sample(&self, x_mm: f64, y_mm: f64) -> f32 {
        bilinear(&self.grid, &self.z_mm, x_mm as f32, y_mm as f32)
    }

    /// Minimum and maximum height.
    pub fn min_max(&self) -> (f32, f32) {
        self.z_mm
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &z| {
                (lo.min(z), hi.max(z))
            })
    }

    /// Fails on the first NaN or infinite height, naming the cell.
    pub fn check_finite(&self, what: &str) -> Result<()> {
        if let Some(i) = self.z_mm.iter().position(|z| !z.is_finite()) {
            return Err(EngineError::NonFinite {
                what: what.to_string(),
                ix: i % self.grid.nx,
                iy: i / self.grid.nx,
                value: self.z_mm[i],
            });
        }
        Ok(())
    }

    /// Writes the heights as a 2-D `.npy` array of f32, shape `(ny, nx)` (row = y).
    pub fn write_npy(&self, path: &Path) -> Result<()> {
        let arr = Array2::from_shape_vec((self.grid.ny, self.grid.nx), self.z_mm.clone()).map_err(|e| {
            EngineError::Array {
                path: path.into(),
                message: e.to_string(),
            }
        })?;
        ndarray_npy::write_npy(path, &arr).map_err(|e| EngineError::Array {
            path: path.into(),
            message: e.to_string(),
        })
    }

    /// Reads the values of a 2-D `.npy` array (f32 or f64) in row-major order, NaN and
    /// infinities included (for fields such as the constraint, which is `-inf` off-structure).
    /// The header is checked against the file and [`MAX_HEIGHTFIELD_CELLS`] first.
    pub fn read_npy_raw(path: &Path) -> Result<Vec<f32>> {
        Ok(crate::input::npy::read(path, &NPY_HEIGHTFIELD, |v| v as f32)?.data)
    }

    /// Reads a 2-D `.npy` array (f32 or f64, shape `(ny, nx)`) onto a grid with the given
    /// spacing and origin. NaN or infinite heights are rejected; the header is checked
    /// against the file and [`MAX_HEIGHTFIELD_CELLS`] before the data is read.
    pub fn read_npy(path: &Path, spacing_mm: f64, origin_mm: [f64; 2]) -> Result<Self> {
        let err = |m: String| EngineError::Array {
            path: path.into(),
            message: m,
        };
        let arr = crate::input::npy::read(path, &NPY_HEIGHTFIELD, |v| v as f32)?;
        let (ny, nx) = (arr.shape[0], arr.shape[1]);
        if nx < 2 || ny < 2 {
            return Err(err(format!("heightfield must be at least 2×2, got {ny}×{nx}")));
        }
        if !(spacing_mm.is_finite() && spacing_mm > 0.0) {
            return Err(err(format!("spacing_mm must be positive, got {spacing_mm}")));
        }
        let grid = Grid {
            nx,
            ny,
            spacing_mm,
            origin_mm,
        };
        let hf = Heightfield { grid, z_mm: arr.data };
        hf.check_finite(&path.display().to_string())?;
        Ok(hf)
    }
}

/// Bilinear interpolation of a row-major field at `(x_mm, y_mm)`, clamped to the grid.
/// The CPU twin of the WGSL helper of the same name: f32 throughout.
pub fn bilinear(grid: &Grid, z: &[f32], x_mm: f32, y_mm: f32) -> f32 {
    let s = grid.spacing_mm as f32;
    let fx = ((x_mm - grid.origin_mm[0] as f32) / s).clamp(0.0, (grid.nx - 1) as f32);
    let fy = ((y_mm - grid.origin_mm[1] as f32) / s).clamp(0.0, (grid.ny - 1) as f32);
    // `fx, fy ≥ 0` after the clamp (or NaN, which both forms take to 0), so truncation is
    // the floor: the same cell as `floor()`, without a libm call per sample (`floorf` was
    // 7 % of a square_well run, most of it in self-calibration's residuals).
    let ix = (fx as usize).min(grid.nx - 2);
    let iy = (fy as usize).min(grid.ny - 2);
    let tx = fx - ix as f32;
    let ty = fy - iy as f32;
    let i = iy * grid.nx + ix;
    let z00 = z[i];
    let z10 = z[i + 1];
    let z01 = z[i + grid.nx];
    let z11 = z[i + grid.nx + 1];
    let a = z00 + (z10 - z00) * tx;
    let b = z01 + (z11 - z01) * tx;
    a + (b - a) * ty
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_reproduces_a_plane_and_clamps_outside() {
        let g = Grid::centered(11, 7, 0.1, [0.0, 0.0]);
        let hf = Heightfield::from_fn(g, |x, y| (2.0 * x - 3.0 * y + 0.5) as f32);
        for &(x, y) in &[(0.0, 0.0), (0.123, -0.217), (-0.45, 0.29)] {
            let want = 2.0 * x - 3.0 * y + 0.5;
            assert!((hf.sample(x, y) as f64 - want).abs() < 1e-5, "at ({x},{y})");
        }
        // Outside: the value at the nearest edge point.
        let edge = hf.sample(0.5, 0.0);
        assert!((hf.sample(9.0, 0.0) - edge).abs() < 1e-6);
    }

    #[test]
    fn npy_round_trip_keeps_shape_and_values() {
        let dir = std::env::temp_dir().join(format!("rats-hf-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("s.npy");
        let g = Grid::centered(5, 3, 0.2, [1.0, 2.0]);
        let hf = Heightfield::from_fn(g, |x, y| (x * 10.0 + y) as f32);
        hf.write_npy(&path).unwrap();
        let back = Heightfield::read_npy(&path, 0.2, g.origin_mm).unwrap();
        assert_eq!(back, hf);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn nan_in_a_scan_is_an_error_naming_the_cell() {
        let g = Grid::centered(4, 4, 0.1, [0.0, 0.0]);
        let mut hf = Heightfield::flat(g, 0.0);
        hf.z_mm[g.index(2, 1)] = f32::NAN;
        let e = hf.check_finite("scan").unwrap_err().to_string();
        assert!(e.contains("ix=2") && e.contains("iy=1") && e.contains("NaN"), "{e}");
    }
}
