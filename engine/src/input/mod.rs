//! Bounded reading of the files users bring from the lab: the size a file holds is checked
//! against a ceiling before anything is read into memory, and the read itself stops at the
//! ceiling (a pipe or a device file has no length to check beforehand).
//!
//! Each reader states its own ceiling as a named constant beside it (scenario and rig TOML,
//! plan JSON, point-cloud CSV, …) and calls [`read_text`] or [`read_bytes`]; `.npy` arrays
//! go through [`crate::input::npy`], which checks what the header declares instead.

pub mod npy;
pub mod ply;

use crate::error::{EngineError, Result};
use std::io::Read;
use std::path::Path;

/// Ceiling for small text inputs that a person writes by hand (scenario, sweep, rig.toml,
/// volume sidecars, poses.json): 16 MiB. The largest shipped scenario is under 2 kB and a
/// rig.toml under 4 kB; 16 MiB still leaves room for a generated file with long tables, and
/// keeps a mistaken or hostile file (a multi-GB TOML array) from being read at all.
pub const MAX_CONFIG_BYTES: u64 = 16 << 20;

pub use crate::error::human_bytes;

/// Most voxels a volume read from a file may have: 2^29 (537 million; 2 GiB as the f32
/// the engine holds). The paper's scanner gives 512 × 256 × 523 = 68.5 million voxels, so
/// this is ~8 such volumes; a header or a B-scan folder that declares more is refused
/// before anything is allocated. (Here, not in `oct::volume`, so that `rig.toml`'s checks
/// can use it without the rig depending on the OCT module.)
pub const MAX_VOLUME_VOXELS: u64 = 1 << 29;

/// Most points a point cloud may hold (crater clouds, `.ply` camera clouds): 10 million.
/// An OCT crater scan is 512 × 256 = 131 072 A-scans, a lab profilometer gives a few
/// million points, a D435i depth frame at 1280 × 720 under a million; the crater fit holds
/// a Jacobian of 6 f64 per point, so 10 million points are ~0.5 GB. A file declaring more
/// is refused before it is read.
pub const MAX_CLOUD_POINTS: usize = 10_000_000;

fn io_err(path: &Path, source: std::io::Error) -> EngineError {
    EngineError::Read {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads a whole file of at most `limit` bytes; `what` names the kind of file in the error
/// (e.g. `"a scenario file"`). The length on disk is checked first, and the read stops one
/// byte past the ceiling, so neither a huge file nor an endless pipe is read.
pub fn read_bytes(path: &Path, limit: u64, what: &'static str) -> Result<Vec<u8>> {
    let f = std::fs::File::open(path).map_err(|e| io_err(path, e))?;
    let meta = f.metadata().map_err(|e| io_err(path, e))?;
    if meta.is_dir() {
        return Err(EngineError::Array {
            path: path.to_path_buf(),
            message: format!("is a folder, not {what}"),
        });
    }
    let too_large = |size, at_least| EngineError::FileTooLarge {
        path: path.to_path_buf(),
        what,
        size,
        at_least,
        limit,
    };
    if meta.len() > limit {
        return Err(too_large(meta.len(), false));
    }
    let mut buf = Vec::with_capacity(meta.len() as usize);
    f.take(limit + 1).read_to_end(&mut buf).map_err(|e| io_err(path, e))?;
    if buf.len() as u64 > limit {
        return Err(too_large(buf.len() as u64, true));
    }
    Ok(buf)
}

/// [`read_bytes`], then UTF-8: the error names the byte offset of the first invalid byte.
pub fn read_text(path: &Path, limit: u64, what: &'static str) -> Result<String> {
    let bytes = read_bytes(path, limit, what)?;
    String::from_utf8(bytes).map_err(|e| EngineError::Array {
        path: path.to_path_buf(),
        message: format!(
            "not UTF-8 text (invalid byte at offset {}): not {what}",
            e.utf8_error().valid_up_to()
        ),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn human_bytes_reads_like_a_person_writes() {
        assert_eq!(human_bytes(228), "228 bytes");
        assert_eq!(human_bytes(2_400_000_000_000), "2.4 TB");
        assert_eq!(human_bytes(1_000_000_000_000_000), "1.0 PB");
        assert_eq!(human_bytes(999_999), "1.0 MB");
        assert_eq!(human_bytes(u64::MAX), "18.4 EB");
    }

    #[test]
    fn a_file_over_its_ceiling_is_refused_before_reading_and_a_pipe_is_cut_at_it() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("big.toml");
        // A sparse file: its length says 5 GB, nothing of it is read.
        std::fs::File::create(&p).unwrap().set_len(5_000_000_000).unwrap();
        let e = read_text(&p, MAX_CONFIG_BYTES, "a scenario file")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("big.toml") && e.contains("5.0 GB") && e.contains("16.8 MB") && e.contains("scenario"),
            "{e}"
        );
        // A device file reports no length; the read stops one byte past the ceiling.
        let e = read_bytes(Path::new("/dev/zero"), 1000, "a plan file")
            .unwrap_err()
            .to_string();
        assert!(e.contains("/dev/zero") && e.contains("at least 1.0 kB"), "{e}");
        std::fs::write(&p, b"a = 1\n\xff\n").unwrap();
        let e = read_text(&p, 100, "a scenario file").unwrap_err().to_string();
        assert!(e.contains("offset 6"), "{e}");
        assert!(
            read_text(&p.with_file_name("ok.toml"), 100, "x").is_err(),
            "no such file"
        );
        std::fs::write(p.with_file_name("ok.toml"), "a = 1\n").unwrap();
        assert_eq!(read_text(&p.with_file_name("ok.toml"), 100, "x").unwrap(), "a = 1\n");
    }
}
