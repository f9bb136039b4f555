//! B-scans: a minimal uncompressed 8-bit grayscale TIFF writer/reader, a renderer for
//! the simulated scanner and a surface extractor, behind small traits so the OCT
//! module's volume loader and `extract_surface` can replace them.
//!
//! Volume geometry in the OCT frame (see `rats_engine::rig`): A-scan `i` of B-scan `j`
//! lies at `x = (i − (nx−1)/2)·dx`, `y = (j − (ny−1)/2)·dy`; depth row `k` (centre) at
//! `z = −k·dz` (z up, row 0 at zero depth).

use crate::error::{HwError, Result};
use glam::{DAffine3, DVec3};
use rats_engine::heightfield::{Grid, Heightfield};
use std::path::{Path, PathBuf};

/// An OCT volume: `ny` B-scans of `nz` rows × `nx` A-scans, intensity 0..255.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    /// A-scans per B-scan.
    pub nx: usize,
    /// B-scans.
    pub ny: usize,
    /// Depth rows.
    pub nz: usize,
    /// Spacing `[dx, dy, dz]` (mm).
    pub spacing_mm: [f64; 3],
    /// `data[(j * nz + k) * nx + i]`.
    pub data: Vec<u8>,
}

impl Volume {
    /// OCT-frame lateral position of A-scan `(i, j)` (mm).
    pub fn xy_mm(&self, i: f64, j: f64) -> (f64, f64) {
        (
            (i - 0.5 * (self.nx as f64 - 1.0)) * self.spacing_mm[0],
            (j - 0.5 * (self.ny as f64 - 1.0)) * self.spacing_mm[1],
        )
    }

    /// Writes one TIFF per B-scan: `dir/PREFIX_NNNN.tif`.
    pub fn save_bscans(&self, dir: &Path, prefix: &str) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|e| HwError::io("OCT files", dir.display().to_string(), e))?;
        let mut out = Vec::with_capacity(self.ny);
        for j in 0..self.ny {
            let p = dir.join(format!("{prefix}_{j:04}.tif"));
            let img = &self.data[j * self.nz * self.nx..(j + 1) * self.nz * self.nx];
            std::fs::write(&p, tiff_gray8(self.nx, self.nz, img)).map_err(|e| HwError::io("OCT files", p.display().to_string(), e))?;
            out.push(p);
        }
        Ok(out)
    }

    /// Loads every `.tif` in `dir` (sorted by name) as the B-scans of one volume.
    pub fn load_bscans(dir: &Path, spacing_mm: [f64; 3]) -> Result<Self> {
        let err = |m: String| HwError::InvalidFile {
            path: dir.display().to_string(),
            field: "B-scans".into(),
            value: String::new(),
            reason: m,
        };
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .map_err(|e| HwError::io("OCT files", dir.display().to_string(), e))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "tif" || x == "tiff"))
            .collect();
        files.sort();
        if files.is_empty() {
            return Err(err("no .tif B-scans saved".into()));
        }
        let mut data = Vec::new();
        let (mut nx, mut nz) = (0, 0);
        for f in &files {
            let bytes = std::fs::read(f).map_err(|e| HwError::io("OCT files", f.display().to_string(), e))?;
            let (w, h, px) = read_tiff_gray8(&bytes).map_err(|m| err(format!("{}: {m}", f.display())))?;
            if nx == 0 {
                (nx, nz) = (w, h);
            } else if (w, h) != (nx, nz) {
                return Err(err(format!("{}: {w}×{h}, the first B-scan is {nx}×{nz}", f.display())));
            }
            data.extend_from_slice(&px);
        }
        Ok(Volume {
            nx,
            ny: files.len(),
            nz,
            spacing_mm,
            data,
        })
    }
}

/// Renders a volume from a surface (the simulated scanner's optics).
pub trait Renderer: Send {
    /// `surface_z(x, y)`: the surface height in the OCT frame at OCT lateral `(x, y)` (mm).
    fn render(&self, nx: usize, ny: usize, nz: usize, spacing_mm: [f64; 3], surface_z: &dyn Fn(f64, f64) -> f64) -> Volume;
}

/// Finds the tissue surface in a volume.
pub trait SurfaceExtractor {
    /// The surface depth per A-scan, as OCT-frame heights (mm), `ny × nx` row-major;
    /// NaN where no surface was found.
    fn surface_z(&self, v: &Volume) -> Vec<f64>;
}

/// A minimal renderer: dark above the surface, bright below with exponential depth
/// attenuation; the pixel the surface crosses is lit in proportion to the part of it
/// below the surface (so the surface is recoverable to a fraction of a pixel).
pub struct SimpleRenderer {
    /// Attenuation length (mm).
    pub attenuation_mm: f64,
}

impl Renderer for SimpleRenderer {
    fn render(&self, nx: usize, ny: usize, nz: usize, spacing_mm: [f64; 3], surface_z: &dyn Fn(f64, f64) -> f64) -> Volume {
        let mut v = Volume {
            nx,
            ny,
            nz,
            spacing_mm,
            data: vec![0; nx * ny * nz],
        };
        let dz = spacing_mm[2];
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = v.xy_mm(i as f64, j as f64);
                let d = -surface_z(x, y) / dz; // surface row (fractional)
                for k in 0..nz {
                    let frac = (k as f64 + 0.5 - d).clamp(0.0, 1.0);
                    if frac > 0.0 {
                        let below_mm = ((k as f64 - d).max(0.0)) * dz;
                        let att = (-below_mm / self.attenuation_mm).exp();
                        // Keep a floor so deep tissue stays detectable.
                        let full = 40.0 + 215.0 * att;
                        v.data[(j * nz + k) * nx + i] = (full * frac).round() as u8;
                    }
                }
            }
        }
        v
    }
}

/// A minimal extractor: the first row above half the A-scan's maximum, refined by the
/// partial-pixel fraction of the row above it.
pub struct ThresholdExtractor;

impl SurfaceExtractor for ThresholdExtractor {
    fn surface_z(&self, v: &Volume) -> Vec<f64> {
        let mut out = vec![f64::NAN; v.nx * v.ny];
        for j in 0..v.ny {
            for i in 0..v.nx {
                let at = |k: usize| v.data[(j * v.nz + k) * v.nx + i] as f64;
                let max = (0..v.nz).map(at).fold(0.0, f64::max);
                if max < 10.0 {
                    continue;
                }
                let Some(k) = (0..v.nz).find(|&k| at(k) >= 0.5 * max) else {
                    continue;
                };
                // The pixel the surface crosses is lit by the fraction of it below the
                // surface: row k−1 when it is lit at all, else row k itself.
                let d = if k > 0 && at(k - 1) > 0.0 {
                    (k as f64 - 0.5) - (at(k - 1) / at(k)).clamp(0.0, 1.0)
                } else if k + 1 < v.nz && at(k + 1) > 0.0 {
                    (k as f64 + 0.5) - (at(k) / at(k + 1)).clamp(0.0, 1.0)
                } else {
                    k as f64
                };
                out[j * v.nx + i] = -d * v.spacing_mm[2];
            }
        }
        out
    }
}

/// Resamples per-A-scan OCT surface heights onto the tissue grid: each cell centre goes
/// to the OCT frame through `oct_from_tissue`, the OCT surface is interpolated
/// bilinearly there and the point comes back to tissue z. Cells outside the scanned
/// field or over A-scans without a surface are errors (a scan with holes must not be
/// planned on silently).
pub fn surface_on_grid(v: &Volume, oct_z: &[f64], oct_from_tissue: &DAffine3, grid: &Grid) -> Result<Heightfield> {
    let tissue_from_oct = oct_from_tissue.inverse();
    let mut hf = Heightfield::flat(*grid, 0.0);
    let (dx, dy) = (v.spacing_mm[0], v.spacing_mm[1]);
    for iy in 0..grid.ny {
        for ix in 0..grid.nx {
            let p = oct_from_tissue.transform_point3(DVec3::new(grid.x_mm(ix), grid.y_mm(iy), 0.0));
            let fi = p.x / dx + 0.5 * (v.nx as f64 - 1.0);
            let fj = p.y / dy + 0.5 * (v.ny as f64 - 1.0);
            let bad = |why: &str| HwError::Device {
                device: "OCT (Lumedica)",
                message: format!("tissue cell ({ix}, {iy}) at ({:.3}, {:.3}) mm: {why}", grid.x_mm(ix), grid.y_mm(iy)),
            };
            if fi < -1e-6 || fj < -1e-6 || fi > v.nx as f64 - 1.0 + 1e-6 || fj > v.ny as f64 - 1.0 + 1e-6 {
                return Err(bad("outside the scanned field of view"));
            }
            let i0 = (fi.floor().max(0.0) as usize).min(v.nx - 2);
            let j0 = (fj.floor().max(0.0) as usize).min(v.ny - 2);
            let (tx, ty) = ((fi - i0 as f64).clamp(0.0, 1.0), (fj - j0 as f64).clamp(0.0, 1.0));
            let z = |i: usize, j: usize| oct_z[j * v.nx + i];
            let zs = (z(i0, j0) * (1.0 - tx) + z(i0 + 1, j0) * tx) * (1.0 - ty)
                + (z(i0, j0 + 1) * (1.0 - tx) + z(i0 + 1, j0 + 1) * tx) * ty;
            if !zs.is_finite() {
                return Err(bad("no surface found in the A-scans there"));
            }
            let q = tissue_from_oct.transform_point3(DVec3::new(p.x, p.y, zs));
            hf.z_mm[grid.index(ix, iy)] = q.z as f32;
        }
    }
    Ok(hf)
}

fn tiff_gray8(w: usize, h: usize, px: &[u8]) -> Vec<u8> {
    // Little-endian TIFF: header, pixel data, then one IFD.
    let mut b = Vec::with_capacity(px.len() + 200);
    b.extend_from_slice(b"II");
    b.extend_from_slice(&42u16.to_le_bytes());
    let ifd_at = 8 + px.len() as u32;
    let ifd_at = ifd_at + (ifd_at & 1);
    b.extend_from_slice(&ifd_at.to_le_bytes());
    b.extend_from_slice(px);
    if b.len() % 2 == 1 {
        b.push(0);
    }
    let entries: [(u16, u16, u32, u32); 9] = [
        (256, 4, 1, w as u32),         // ImageWidth
        (257, 4, 1, h as u32),         // ImageLength
        (258, 3, 1, 8),                // BitsPerSample
        (259, 3, 1, 1),                // Compression: none
        (262, 3, 1, 1),                // Photometric: black is zero
        (273, 4, 1, 8),                // StripOffsets
        (277, 3, 1, 1),                // SamplesPerPixel
        (278, 4, 1, h as u32),         // RowsPerStrip
        (279, 4, 1, px.len() as u32),  // StripByteCounts
    ];
    b.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, typ, n, v) in entries {
        b.extend_from_slice(&tag.to_le_bytes());
        b.extend_from_slice(&typ.to_le_bytes());
        b.extend_from_slice(&n.to_le_bytes());
        if typ == 3 {
            b.extend_from_slice(&(v as u16).to_le_bytes());
            b.extend_from_slice(&[0, 0]);
        } else {
            b.extend_from_slice(&v.to_le_bytes());
        }
    }
    b.extend_from_slice(&0u32.to_le_bytes());
    b
}

/// Reads an uncompressed, single-strip or multi-strip, 8-bit grayscale little-endian TIFF.
fn read_tiff_gray8(b: &[u8]) -> std::result::Result<(usize, usize, Vec<u8>), String> {
    let u16_at = |o: usize| b.get(o..o + 2).map(|s| u16::from_le_bytes([s[0], s[1]])).ok_or("truncated");
    let u32_at = |o: usize| b.get(o..o + 4).map(|s| u32::from_le_bytes([s[0], s[1], s[2], s[3]])).ok_or("truncated");
    if b.get(..4) != Some(b"II*\0") {
        return Err("not a little-endian TIFF (this minimal reader reads only what the simulated scanner writes)".into());
    }
    let ifd = u32_at(4)? as usize;
    let n = u16_at(ifd)? as usize;
    let (mut w, mut h, mut bits, mut comp, mut off, mut cnt) = (0, 0, 8, 1, Vec::new(), Vec::new());
    for e in 0..n {
        let o = ifd + 2 + 12 * e;
        let (tag, typ, count) = (u16_at(o)?, u16_at(o + 2)?, u32_at(o + 4)? as usize);
        let val = |k: usize| -> std::result::Result<u32, String> {
            let size = if typ == 3 { 2 } else { 4 };
            let base = if count * size <= 4 { o + 8 } else { u32_at(o + 8)? as usize };
            Ok(if typ == 3 { u16_at(base + 2 * k)? as u32 } else { u32_at(base + 4 * k)? })
        };
        match tag {
            256 => w = val(0)? as usize,
            257 => h = val(0)? as usize,
            258 => bits = val(0)?,
            259 => comp = val(0)?,
            273 => off = (0..count).map(val).collect::<std::result::Result<_, _>>()?,
            279 => cnt = (0..count).map(val).collect::<std::result::Result<_, _>>()?,
            _ => {}
        }
    }
    if bits != 8 || comp != 1 {
        return Err(format!("{bits}-bit, compression {comp}: only uncompressed 8-bit is read"));
    }
    let mut px = Vec::with_capacity(w * h);
    for (o, c) in off.iter().zip(&cnt) {
        px.extend_from_slice(b.get(*o as usize..(*o + *c) as usize).ok_or("strip beyond the end of the file")?);
    }
    if px.len() != w * h {
        return Err(format!("{} pixels for a {w}×{h} image", px.len()));
    }
    Ok((w, h, px))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiff_round_trip() {
        let px: Vec<u8> = (0..35).map(|v| v as u8 * 7).collect();
        let (w, h, back) = read_tiff_gray8(&tiff_gray8(7, 5, &px)).unwrap();
        assert_eq!((w, h, back), (7, 5, px));
        assert!(read_tiff_gray8(b"MM\0*").is_err());
    }

    #[test]
    fn render_then_extract_recovers_the_surface_to_a_fraction_of_a_pixel() {
        let (nx, ny, nz) = (21, 11, 200);
        let sp = [0.1, 0.1, 0.01459];
        let f = |x: f64, y: f64| -1.0 - 0.3 * (x * 1.3).sin() + 0.2 * y;
        let v = SimpleRenderer { attenuation_mm: 1.0 }.render(nx, ny, nz, sp, &f);
        let z = ThresholdExtractor.surface_z(&v);
        let mut worst = 0.0f64;
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = v.xy_mm(i as f64, j as f64);
                worst = worst.max((z[j * nx + i] - f(x, y)).abs());
            }
        }
        assert!(worst < 0.1 * sp[2], "worst {worst} mm");
        let dir = std::env::temp_dir().join(format!("rats-bscan-{}", std::process::id()));
        v.save_bscans(&dir, "t").unwrap();
        assert_eq!(Volume::load_bscans(&dir, sp).unwrap(), v);
        std::fs::remove_dir_all(&dir).ok();
    }
}
