//! OCT volumes (C-scans): storage, loading from B-scan image stacks or `.npy`, saving.
//!
//! # Layout and coordinates
//! A volume holds `ny` B-scans of `nx` A-scans each, every A-scan `nz` depth pixels.
//! Voxel `(ix, iy, iz)` (A-scan, B-scan, depth pixel) is stored at
//! `data[(iy * nz + iz) * nx + ix]`: B-scan by B-scan, each one an image of `nz` rows
//! (depth, top row first) by `nx` columns (A-scans), the way the vendor software saves it.
//!
//! Its centre lies at `x = origin_mm[0] + ix * x_mm`, `y = origin_mm[1] + iy * y_mm`,
//! `z = origin_mm[2] - iz * z_mm` (z up: depth pixels go down). A loaded volume gets the
//! OCT frame's convention of `rig.rs` unless told otherwise: lateral origin at the centre of
//! the field of view, `z = 0` at depth pixel 0 ([`Volume::centered_origin`]). The simulated
//! scanner places its volumes in the tissue frame directly.
//!
//! # Files
//! - A **folder of B-scans** (`.tif`/`.tiff`/`.jpg`/`.jpeg`, 8- or 16-bit, colour images
//!   are converted to luma), taken in natural order of their names (`b2` before `b10`);
//!   every image must have the same size: width = A-scans, height = depth pixels.
//! - A **`.npy`** array of `u8`, `u16`, `f32` or `f64`, shape `(ny, nz, nx)` (B-scan,
//!   depth, A-scan) — the stack of B-scan images.
//! - **Spacing sidecar** (optional): `volume.toml` inside a B-scan folder, or `NAME.toml`
//!   beside `NAME.npy`, with the fields of [`VolumeMeta`]; explicit options (CLI flags)
//!   override it; absent both, SPEC §7's 14 µm × 28 µm × 14.59 µm.

use crate::error::{EngineError, Result};
use crate::see::geometry::OctSpacing;
use ndarray::Array3;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// An OCT volume: intensities (arbitrary units, f32) and voxel geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    /// A-scans per B-scan (lateral x).
    pub nx: usize,
    /// B-scans (lateral y).
    pub ny: usize,
    /// Depth pixels per A-scan.
    pub nz: usize,
    /// Voxel spacing (mm).
    pub spacing: OctSpacing,
    /// Position of voxel (0, 0, 0): `[x, y, z]` (mm); see the module docs.
    pub origin_mm: [f64; 3],
    /// Intensities, `data[(iy * nz + iz) * nx + ix]`.
    pub data: Vec<f32>,
}

/// The spacing sidecar (`volume.toml` / `NAME.toml`). Every field is optional.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VolumeMeta {
    /// Spacing between A-scans (mm).
    pub x_mm: Option<f64>,
    /// Spacing between B-scans (mm).
    pub y_mm: Option<f64>,
    /// Axial spacing per depth pixel (mm).
    pub z_mm: Option<f64>,
    /// Position of voxel (0, 0, 0), `[x, y, z]` (mm); default: centred field, z = 0 at
    /// depth pixel 0.
    pub origin_mm: Option<[f64; 3]>,
}

/// Options for [`Volume::load_with`]; `None` fields fall back to the sidecar, then to the
/// defaults.
#[derive(Clone, Debug, Default)]
pub struct LoadOptions {
    /// Spacing override (mm), e.g. from CLI flags.
    pub spacing: Option<OctSpacing>,
    /// Origin override (mm).
    pub origin_mm: Option<[f64; 3]>,
}

pub use crate::input::MAX_VOLUME_VOXELS;

/// Largest B-scan image accepted (pixels per side): 16384. The Lumedica writes 512 × 523;
/// an image header claiming more is refused before it is decoded.
pub const MAX_BSCAN_SIDE_PX: u32 = 16_384;

/// Most bytes one B-scan's decoder may allocate: 1 GiB (a 16384 × 16384 RGBA16 image
/// is 2 GiB, a 16-bit grayscale one 512 MiB).
const BSCAN_DECODE_BYTES: u64 = 1 << 30;

fn bscan_reader(f: &Path) -> Result<image::ImageReader<std::io::BufReader<std::fs::File>>> {
    image::ImageReader::open(f)
        .and_then(|r| r.with_guessed_format())
        .map_err(|e| EngineError::array(f, format!("cannot read B-scan image: {e}")))
}

/// A B-scan's width and height from its header alone, checked against
/// [`MAX_BSCAN_SIDE_PX`].
fn bscan_dimensions(f: &Path) -> Result<(u32, u32)> {
    let (w, h) = bscan_reader(f)?
        .into_dimensions()
        .map_err(|e| EngineError::array(f, format!("cannot read B-scan image header: {e}")))?;
    if w > MAX_BSCAN_SIDE_PX || h > MAX_BSCAN_SIDE_PX || w == 0 || h == 0 {
        return Err(EngineError::field(
            f,
            "image size (width × height)",
            format!("{w} × {h}"),
            &format!("a B-scan must be 1 to {MAX_BSCAN_SIDE_PX} pixels on each side"),
        ));
    }
    Ok((w, h))
}

/// What a volume `.npy` must be: 3-D `(B-scans, depth, A-scans)`, u8, u16, f32 or f64.
const NPY_VOLUME: crate::input::npy::Expect = crate::input::npy::Expect {
    what: "an OCT volume (B-scan, depth, A-scan)",
    ndim: 3,
    dtypes: &["u1", "u2", "f4", "f8"],
    max_elements: MAX_VOLUME_VOXELS,
};

/// Image file extensions accepted in a B-scan folder.
pub const BSCAN_EXTENSIONS: [&str; 4] = ["tif", "tiff", "jpg", "jpeg"];

/// Splits a name into text and number runs so that `b2` sorts before `b10`.
fn natural_key(name: &str) -> Vec<(String, u128)> {
    let mut out = Vec::new();
    let mut text = String::new();
    let mut digits = String::new();
    for ch in name.chars() {
        if ch.is_ascii_digit() {
            digits.push(ch);
        } else {
            if !digits.is_empty() {
                out.push((std::mem::take(&mut text), digits.parse().unwrap_or(u128::MAX)));
                digits.clear();
            }
            text.push(ch.to_ascii_lowercase());
        }
    }
    out.push((
        text,
        if digits.is_empty() {
            0
        } else {
            digits.parse().unwrap_or(u128::MAX)
        },
    ));
    out
}

/// The B-scan image files of a folder, in natural order of their names.
pub fn bscan_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let rd = std::fs::read_dir(dir).map_err(|e| EngineError::array(dir, format!("cannot list folder: {e}")))?;
    let mut files: Vec<PathBuf> = rd
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.is_file()
                && p.extension()
                    .and_then(|e| e.to_str())
                    .is_some_and(|e| BSCAN_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
        })
        .collect();
    files.sort_by_cached_key(|p| {
        natural_key(
            &p.file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default(),
        )
    });
    Ok(files)
}

impl Volume {
    /// A volume of zeros.
    pub fn zeros(nx: usize, ny: usize, nz: usize, spacing: OctSpacing, origin_mm: [f64; 3]) -> Self {
        Volume {
            nx,
            ny,
            nz,
            spacing,
            origin_mm,
            data: vec![0.0; nx * ny * nz],
        }
    }

    /// The OCT-frame origin of `rig.rs` for a volume of this size: lateral centre of the
    /// field at (0, 0), depth pixel 0 at z = 0.
    pub fn centered_origin(nx: usize, ny: usize, spacing: &OctSpacing) -> [f64; 3] {
        [
            -0.5 * (nx as f64 - 1.0) * spacing.x_mm,
            -0.5 * (ny as f64 - 1.0) * spacing.y_mm,
            0.0,
        ]
    }

    /// Linear index of voxel `(ix, iy, iz)`.
    pub fn index(&self, ix: usize, iy: usize, iz: usize) -> usize {
        (iy * self.nz + iz) * self.nx + ix
    }
    /// Intensity of voxel `(ix, iy, iz)`.
    pub fn at(&self, ix: usize, iy: usize, iz: usize) -> f32 {
        self.data[self.index(ix, iy, iz)]
    }
    /// x of A-scan `ix` (mm).
    pub fn x_mm(&self, ix: usize) -> f64 {
        self.origin_mm[0] + ix as f64 * self.spacing.x_mm
    }
    /// y of B-scan `iy` (mm).
    pub fn y_mm(&self, iy: usize) -> f64 {
        self.origin_mm[1] + iy as f64 * self.spacing.y_mm
    }
    /// z of depth pixel `iz` (mm, fractional pixels allowed).
    pub fn z_mm(&self, iz: f64) -> f64 {
        self.origin_mm[2] - iz * self.spacing.z_mm
    }
    /// One A-scan (depth profile) copied out, top first.
    pub fn ascan(&self, ix: usize, iy: usize) -> Vec<f32> {
        (0..self.nz).map(|iz| self.at(ix, iy, iz)).collect()
    }
    /// Lateral field `[xmin, ymin, xmax, ymax]` of the A-scan centres (mm).
    pub fn bounds_mm(&self) -> [f64; 4] {
        [
            self.x_mm(0),
            self.y_mm(0),
            self.x_mm(self.nx.saturating_sub(1)),
            self.y_mm(self.ny.saturating_sub(1)),
        ]
    }

    /// Checks shape, spacing and values: non-empty, data length `nx·ny·nz`, positive finite
    /// spacing, finite intensities, not all dark (every voxel equal). `source` names the
    /// file in errors.
    pub fn validate(&self, source: &Path) -> Result<()> {
        if self.nx == 0 || self.ny == 0 || self.nz < 2 {
            return Err(EngineError::field(
                source,
                "shape (ny, nz, nx)",
                format!("({}, {}, {})", self.ny, self.nz, self.nx),
                "a volume needs at least one B-scan of one A-scan and two depth pixels",
            ));
        }
        if self.data.len() != self.nx * self.ny * self.nz {
            return Err(EngineError::field(
                source,
                "data",
                format!("{} values", self.data.len()),
                &format!(
                    "shape ({}, {}, {}) needs {}",
                    self.ny,
                    self.nz,
                    self.nx,
                    self.nx * self.ny * self.nz
                ),
            ));
        }
        for (f, v) in [
            ("spacing.x_mm", self.spacing.x_mm),
            ("spacing.y_mm", self.spacing.y_mm),
            ("spacing.z_mm", self.spacing.z_mm),
        ] {
            if !(v.is_finite() && v > 0.0 && v < 10.0) {
                return Err(EngineError::field(source, f, v, "voxel spacing must be in (0, 10) mm"));
            }
        }
        if self.origin_mm.iter().any(|v| !v.is_finite()) {
            return Err(EngineError::field(
                source,
                "origin_mm",
                format!("{:?}", self.origin_mm),
                "must be finite",
            ));
        }
        if let Some(i) = self.data.iter().position(|v| !v.is_finite()) {
            let (ix, rest) = (i % self.nx, i / self.nx);
            let (iz, iy) = (rest % self.nz, rest / self.nz);
            return Err(EngineError::field(
                source,
                &format!("voxel (B-scan {iy}, depth {iz}, A-scan {ix})"),
                self.data[i],
                "intensities must be finite",
            ));
        }
        let (lo, hi) = self.min_max();
        if hi <= lo {
            return Err(EngineError::field(
                source,
                "intensities",
                format!("all {lo}"),
                "the scan is blank (every voxel has the same intensity): nothing was imaged",
            ));
        }
        Ok(())
    }

    /// Smallest and largest intensity.
    pub fn min_max(&self) -> (f32, f32) {
        self.data
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| (a.min(v), b.max(v)))
    }

    /// Loads a B-scan folder or a `.npy` volume with spacing from its sidecar or the
    /// SPEC §7 defaults.
    pub fn load(path: &Path) -> Result<Self> {
        Self::load_with(path, &LoadOptions::default())
    }

    /// Loads with explicit overrides (see [`LoadOptions`]).
    pub fn load_with(path: &Path, opts: &LoadOptions) -> Result<Self> {
        let (mut vol, sidecar) = if path.is_dir() {
            (Self::read_bscans(path)?, path.join("volume.toml"))
        } else if path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase())
            == Some("npy".into())
        {
            (Self::read_npy(path)?, path.with_extension("toml"))
        } else if !path.exists() {
            return Err(EngineError::array(path, "no such file or folder"));
        } else {
            return Err(EngineError::array(
                path,
                "not an OCT volume: expected a folder of .tif/.jpg B-scans or a .npy array",
            ));
        };
        let meta = if sidecar.is_file() {
            VolumeMeta::load(&sidecar)?
        } else {
            VolumeMeta::default()
        };
        let d = OctSpacing::default();
        vol.spacing = opts.spacing.unwrap_or(OctSpacing {
            x_mm: meta.x_mm.unwrap_or(d.x_mm),
            y_mm: meta.y_mm.unwrap_or(d.y_mm),
            z_mm: meta.z_mm.unwrap_or(d.z_mm),
        });
        vol.origin_mm = opts
            .origin_mm
            .or(meta.origin_mm)
            .unwrap_or_else(|| Self::centered_origin(vol.nx, vol.ny, &vol.spacing));
        vol.validate(path)?;
        Ok(vol)
    }

    fn read_bscans(dir: &Path) -> Result<Self> {
        let files = bscan_files(dir)?;
        if files.is_empty() {
            return Err(EngineError::array(
                dir,
                format!("the folder holds no B-scan images ({})", BSCAN_EXTENSIONS.join(", ")),
            ));
        }
        let (mut nx, mut nz) = (0usize, 0usize);
        let mut data = Vec::new();
        for (k, f) in files.iter().enumerate() {
            // The image header's size is checked before anything is decoded.
            let (w, h) = bscan_dimensions(f)?;
            let (w, h) = (w as usize, h as usize);
            if k == 0 {
                (nx, nz) = (w, h);
                let voxels = (w as u64 * h as u64).saturating_mul(files.len() as u64);
                if voxels > MAX_VOLUME_VOXELS {
                    return Err(EngineError::array(
                        dir,
                        format!(
                            "{} B-scans of {w} × {h} pixels ({}) make {voxels} voxels, more than the ceiling of {MAX_VOLUME_VOXELS} for an OCT volume",
                            files.len(),
                            files[0].display()
                        ),
                    ));
                }
                data.reserve(w * h * files.len());
            } else if (w, h) != (nx, nz) {
                return Err(EngineError::field(
                    f,
                    "image size (width × height)",
                    format!("{w} × {h}"),
                    &format!(
                        "every B-scan must match the first ({}: {nx} × {nz})",
                        files[0].display()
                    ),
                ));
            }
            let mut reader = bscan_reader(f)?;
            let mut limits = image::Limits::default();
            limits.max_image_width = Some(MAX_BSCAN_SIDE_PX);
            limits.max_image_height = Some(MAX_BSCAN_SIDE_PX);
            limits.max_alloc = Some(BSCAN_DECODE_BYTES);
            reader.limits(limits);
            let img = reader
                .decode()
                .map_err(|e| EngineError::array(f, format!("cannot read B-scan image: {e}")))?;
            if (img.width() as usize, img.height() as usize) != (nx, nz) {
                return Err(EngineError::array(
                    f,
                    format!(
                        "decoded to {} × {} pixels, its header said {nx} × {nz}",
                        img.width(),
                        img.height()
                    ),
                ));
            }
            let sixteen = matches!(
                img.color(),
                image::ColorType::L16 | image::ColorType::La16 | image::ColorType::Rgb16 | image::ColorType::Rgba16
            );
            if sixteen {
                data.extend(img.to_luma16().into_raw().into_iter().map(|v| v as f32));
            } else {
                data.extend(img.to_luma8().into_raw().into_iter().map(|v| v as f32));
            }
        }
        let spacing = OctSpacing::default();
        Ok(Volume {
            nx,
            ny: files.len(),
            nz,
            origin_mm: Self::centered_origin(nx, files.len(), &spacing),
            spacing,
            data,
        })
    }

    fn read_npy(path: &Path) -> Result<Self> {
        let a = crate::input::npy::read(path, &NPY_VOLUME, |v| v as f32)?;
        let (ny, nz, nx) = (a.shape[0], a.shape[1], a.shape[2]);
        let data = a.data;
        let spacing = OctSpacing::default();
        Ok(Volume {
            nx,
            ny,
            nz,
            origin_mm: Self::centered_origin(nx, ny, &spacing),
            spacing,
            data,
        })
    }

    /// Writes the volume as an f32 `.npy` array of shape `(ny, nz, nx)` and its spacing and
    /// origin to the sidecar `NAME.toml` beside it.
    pub fn save_npy(&self, path: &Path) -> Result<()> {
        let arr = Array3::from_shape_vec((self.ny, self.nz, self.nx), self.data.clone())
            .map_err(|e| EngineError::array(path, e.to_string()))?;
        ndarray_npy::write_npy(path, &arr).map_err(|e| EngineError::array(path, e.to_string()))?;
        self.meta().save(&path.with_extension("toml"))
    }

    /// Writes one 16-bit grayscale TIFF per B-scan, `DIR/PREFIX_0001.tif` … (numbered from
    /// 1, as the vendor software does), plus `DIR/volume.toml` with the spacing and origin.
    /// Intensities are rounded and clamped to 0–65535.
    pub fn save_bscans(&self, dir: &Path, prefix: &str) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|source| EngineError::Write {
            path: dir.to_path_buf(),
            source,
        })?;
        let width = (self.ny.max(1) as f64).log10().floor() as usize + 1;
        let width = width.max(4);
        let mut out = Vec::with_capacity(self.ny);
        for iy in 0..self.ny {
            let p = dir.join(format!("{prefix}_{:0width$}.tif", iy + 1));
            let start = iy * self.nz * self.nx;
            let px: Vec<u16> = self.data[start..start + self.nz * self.nx]
                .iter()
                .map(|&v| v.round().clamp(0.0, 65535.0) as u16)
                .collect();
            let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(self.nx as u32, self.nz as u32, px)
                .ok_or_else(|| EngineError::array(&p, "B-scan buffer size mismatch"))?;
            img.save(&p)
                .map_err(|e| EngineError::array(&p, format!("cannot write B-scan: {e}")))?;
            out.push(p);
        }
        self.meta().save(&dir.join("volume.toml"))?;
        Ok(out)
    }

    /// The sidecar describing this volume.
    pub fn meta(&self) -> VolumeMeta {
        VolumeMeta {
            x_mm: Some(self.spacing.x_mm),
            y_mm: Some(self.spacing.y_mm),
            z_mm: Some(self.spacing.z_mm),
            origin_mm: Some(self.origin_mm),
        }
    }
}

impl VolumeMeta {
    /// Reads a sidecar; unknown fields are errors.
    pub fn load(path: &Path) -> Result<Self> {
        let text = crate::input::read_text(path, crate::input::MAX_CONFIG_BYTES, "a volume sidecar (TOML)")?;
        toml::from_str(&text).map_err(|e| EngineError::ParseScenario {
            path: path.display().to_string(),
            message: e.to_string().trim_end().to_string(),
        })
    }
    /// Writes a sidecar.
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = toml::to_string(self).map_err(|e| EngineError::array(path, e.to_string()))?;
        std::fs::write(path, format!("# OCT voxel spacing and origin (mm)\n{text}")).map_err(|source| {
            EngineError::Write {
                path: path.to_path_buf(),
                source,
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("rats-vol-{}-{name}", std::process::id()));
        std::fs::remove_dir_all(&d).ok();
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn ramp() -> Volume {
        let sp = OctSpacing {
            x_mm: 0.02,
            y_mm: 0.04,
            z_mm: 0.015,
        };
        let mut v = Volume::zeros(6, 3, 5, sp, [0.1, 0.2, 0.3]);
        for (i, d) in v.data.iter_mut().enumerate() {
            *d = (i * 7 % 251) as f32;
        }
        v
    }

    #[test]
    fn natural_order_puts_2_before_10() {
        let mut names = vec!["scan_10.tif", "scan_2.tif", "scan_1.tif"];
        names.sort_by_key(|n| natural_key(n));
        assert_eq!(names, ["scan_1.tif", "scan_2.tif", "scan_10.tif"]);
    }

    #[test]
    fn npy_and_bscan_round_trips_keep_values_spacing_and_order() {
        let d = tmp("rt");
        let v = ramp();
        v.save_npy(&d.join("v.npy")).unwrap();
        assert_eq!(Volume::load(&d.join("v.npy")).unwrap(), v);
        let files = v.save_bscans(&d.join("bs"), "Bscan").unwrap();
        assert_eq!(files.len(), 3);
        let back = Volume::load(&d.join("bs")).unwrap();
        assert_eq!(back, v);
        // Flags override the sidecar.
        let sp = OctSpacing { x_mm: 0.5, ..v.spacing };
        let o = LoadOptions {
            spacing: Some(sp),
            origin_mm: None,
        };
        assert_eq!(Volume::load_with(&d.join("bs"), &o).unwrap().spacing.x_mm, 0.5);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn jpg_bscans_load_as_8_bit_in_order() {
        let d = tmp("jpg");
        for k in 0..3u8 {
            let img = image::GrayImage::from_fn(16, 8, |_, _| image::Luma([40 * k + 20]));
            img.save(d.join(format!("scan{}.jpg", [10, 2, 1][k as usize]))).unwrap();
        }
        let v = Volume::load(&d).unwrap();
        assert_eq!((v.nx, v.ny, v.nz), (16, 3, 8));
        // Natural order: scan1 (k = 2), scan2 (k = 1), scan10 (k = 0); JPEG is lossy.
        for (iy, want) in [(0, 100.0), (1, 60.0), (2, 20.0)] {
            assert!((v.at(3, iy, 4) - want).abs() <= 3.0, "B-scan {iy}: {}", v.at(3, iy, 4));
        }
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn u8_and_u16_npy_load_without_sidecar_with_spec_spacing() {
        let d = tmp("types");
        let a = Array3::from_shape_fn((2, 4, 3), |(i, j, k)| (i * 12 + j * 3 + k) as u8);
        ndarray_npy::write_npy(d.join("a.npy"), &a).unwrap();
        let v = Volume::load(&d.join("a.npy")).unwrap();
        assert_eq!((v.ny, v.nz, v.nx), (2, 4, 3));
        assert_eq!(v.at(2, 1, 3), (12 + 9 + 2) as f32);
        assert_eq!(v.spacing, OctSpacing::default());
        assert!((v.x_mm(1) - 0.0).abs() < 1e-12, "centred field");
        let b = a.mapv(|x| x as u16 * 300);
        ndarray_npy::write_npy(d.join("b.npy"), &b).unwrap();
        assert_eq!(Volume::load(&d.join("b.npy")).unwrap().at(2, 1, 3), 23.0 * 300.0);
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn bad_volumes_are_clear_errors() {
        let d = tmp("bad");
        // Wrong shape: a 2-D array.
        ndarray_npy::write_npy(d.join("flat.npy"), &ndarray::Array2::<f32>::zeros((3, 3))).unwrap();
        let e = Volume::load(&d.join("flat.npy")).unwrap_err().to_string();
        assert!(
            e.contains("flat.npy") && e.contains("shape") && e.contains("2-D"),
            "{e}"
        );
        // Truncated.
        let v = ramp();
        v.save_npy(&d.join("t.npy")).unwrap();
        let bytes = std::fs::read(d.join("t.npy")).unwrap();
        std::fs::write(d.join("t.npy"), &bytes[..bytes.len() - 10]).unwrap();
        let e = Volume::load(&d.join("t.npy")).unwrap_err().to_string();
        assert!(e.contains("t.npy") && e.contains("truncated"), "{e}");
        // NaN.
        let mut n = ramp();
        let i = n.index(4, 2, 1);
        n.data[i] = f32::NAN;
        n.save_npy(&d.join("n.npy")).unwrap();
        let e = Volume::load(&d.join("n.npy")).unwrap_err().to_string();
        assert!(
            e.contains("n.npy") && e.contains("B-scan 2, depth 1, A-scan 4") && e.contains("NaN"),
            "{e}"
        );
        // All dark.
        let z = Volume::zeros(4, 2, 3, OctSpacing::default(), [0.0; 3]);
        z.save_npy(&d.join("z.npy")).unwrap();
        let e = Volume::load(&d.join("z.npy")).unwrap_err().to_string();
        assert!(e.contains("blank"), "{e}");
        // Empty folder, empty array, mismatched B-scans, wrong dtype, bad sidecar.
        std::fs::create_dir_all(d.join("empty")).unwrap();
        let e = Volume::load(&d.join("empty")).unwrap_err().to_string();
        assert!(e.contains("no B-scan images"), "{e}");
        ndarray_npy::write_npy(d.join("e.npy"), &Array3::<f32>::zeros((0, 4, 4))).unwrap();
        let e = Volume::load(&d.join("e.npy")).unwrap_err().to_string();
        assert!(e.contains("e.npy") && e.contains("(0, 4, 4)"), "{e}");
        let files = ramp().save_bscans(&d.join("mix"), "b").unwrap();
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(2, 2, vec![1, 2, 3, 4])
            .unwrap()
            .save(&files[1])
            .unwrap();
        let e = Volume::load(&d.join("mix")).unwrap_err().to_string();
        assert!(e.contains("b_0002.tif") && e.contains("2 × 2"), "{e}");
        ndarray_npy::write_npy(d.join("i.npy"), &Array3::<i64>::zeros((2, 2, 2))).unwrap();
        let e = Volume::load(&d.join("i.npy")).unwrap_err().to_string();
        assert!(e.contains("dtype"), "{e}");
        std::fs::write(d.join("t.toml"), "x_mm = -1.0\n").unwrap();
        ramp().save_npy(&d.join("s.npy")).unwrap();
        std::fs::write(d.join("s.toml"), "x_mm = -1.0\n").unwrap();
        let e = Volume::load(&d.join("s.npy")).unwrap_err().to_string();
        assert!(e.contains("spacing.x_mm") && e.contains("-1"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    /// A little-endian baseline TIFF whose header claims `w × h` 8-bit grey pixels in one
    /// strip, followed by only 16 bytes of pixel data.
    fn tiff_claiming(w: u32, h: u32) -> Vec<u8> {
        let entries: [(u16, u16, u32); 8] = [
            (256, 4, w),                   // ImageWidth, LONG
            (257, 4, h),                   // ImageLength
            (258, 3, 8),                   // BitsPerSample, SHORT
            (259, 3, 1),                   // Compression: none
            (262, 3, 1),                   // PhotometricInterpretation: black is zero
            (273, 4, 122),                 // StripOffsets: right after the IFD
            (278, 4, h),                   // RowsPerStrip
            (279, 4, w.saturating_mul(h)), // StripByteCounts
        ];
        let mut b = b"II*\0".to_vec();
        b.extend_from_slice(&8u32.to_le_bytes());
        b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        for (tag, ty, v) in entries {
            b.extend_from_slice(&tag.to_le_bytes());
            b.extend_from_slice(&ty.to_le_bytes());
            b.extend_from_slice(&1u32.to_le_bytes());
            if ty == 3 {
                b.extend_from_slice(&(v as u16).to_le_bytes());
                b.extend_from_slice(&[0, 0]);
            } else {
                b.extend_from_slice(&v.to_le_bytes());
            }
        }
        b.extend_from_slice(&0u32.to_le_bytes());
        assert_eq!(b.len(), 110);
        b.extend_from_slice(&[7; 16]);
        b
    }

    #[test]
    fn bscan_headers_claiming_huge_images_are_refused_before_decoding() {
        let d = tmp("huge");
        std::fs::write(d.join("b1.tif"), tiff_claiming(100_000, 100_000)).unwrap();
        let e = Volume::load(&d).unwrap_err().to_string();
        assert!(
            e.contains("b1.tif") && e.contains("100000 × 100000") && e.contains("16384"),
            "{e}"
        );
        // Each image within the side limit, but the stack over the voxel ceiling.
        std::fs::remove_file(d.join("b1.tif")).unwrap();
        for k in 1..=3 {
            std::fs::write(d.join(format!("b{k}.tif")), tiff_claiming(16_384, 16_384)).unwrap();
        }
        let e = Volume::load(&d).unwrap_err().to_string();
        assert!(e.contains("805306368 voxels") && e.contains("ceiling"), "{e}");
        // A small claim that the data does not back: a decode error naming the file.
        for k in 1..=3 {
            std::fs::remove_file(d.join(format!("b{k}.tif"))).unwrap();
        }
        std::fs::write(d.join("b1.tif"), tiff_claiming(64, 64)).unwrap();
        let e = Volume::load(&d).unwrap_err().to_string();
        assert!(e.contains("b1.tif") && e.contains("cannot read B-scan"), "{e}");
        std::fs::remove_dir_all(&d).ok();
    }

    #[test]
    fn volume_npy_headers_are_checked_against_the_file_and_the_ceiling() {
        let d = tmp("npyhuge");
        let p = d.join("vol.npy");
        std::fs::write(
            &p,
            crate::input::npy::encode("|u1", false, &[100_000, 100_000, 100_000], &[9; 16]),
        )
        .unwrap();
        let e = Volume::load(&p).unwrap_err().to_string();
        assert!(
            e.contains("vol.npy")
                && e.contains("(100000, 100000, 100000)")
                && e.contains("1.0 PB")
                && e.contains("16 bytes after its 128-byte header")
                && e.contains("ceiling"),
            "{e}"
        );
        std::fs::remove_dir_all(&d).ok();
    }
}
