//! Errors of the engine library. Every error names what was wrong and, where a file is
//! involved, the file, the field and the value.

use std::path::PathBuf;

/// The engine's error type.
#[derive(Debug, thiserror::Error)]
pub enum EngineError {
    /// A scenario file could not be read.
    #[error("cannot read scenario {path}: {source}")]
    ReadScenario {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// A scenario argument is neither a file nor a built-in scenario.
    #[error("scenario `{name}`: no such file, and not a built-in scenario ({builtins})")]
    UnknownScenario {
        /// What the user gave.
        name: String,
        /// The built-in names.
        builtins: String,
    },
    /// A file of a run folder (`metrics.json`, `shots.csv`, …) is missing or malformed.
    #[error("{path}: {message}")]
    RunFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        message: String,
    },
    /// A scan does not cover the cells the planner needs.
    #[error("{0}")]
    OutsideScan(String),
    /// A scenario file is not valid TOML or does not match the schema (unknown field,
    /// wrong type).
    #[error("{path}: {message}")]
    ParseScenario {
        /// The file (or `<embedded NAME>`).
        path: String,
        /// What the TOML parser said, with the field path and position.
        message: String,
    },
    /// A scenario field has a value the engine cannot use.
    #[error("{path}: field `{field}` = {value}: {reason}")]
    InvalidField {
        /// The file (or `<embedded NAME>`).
        path: String,
        /// The dotted field path, e.g. `planner.nodes`.
        field: String,
        /// The offending value as written.
        value: String,
        /// Why it is rejected and what is allowed.
        reason: String,
    },
    /// A heightfield or array file could not be read or written.
    #[error("{path}: {message}")]
    Array {
        /// The file.
        path: PathBuf,
        /// What went wrong.
        message: String,
    },
    /// An input file could not be read (see [`crate::input`]).
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// An input file is larger than the ceiling its reader allows (see [`crate::input`]).
    #[error(
        "{}: the file holds {}{}, more than the {} ceiling for {what}",
        path.display(),
        if *at_least { "at least " } else { "" },
        human_bytes(*size),
        human_bytes(*limit)
    )]
    FileTooLarge {
        /// The file.
        path: PathBuf,
        /// What kind of file it should be, e.g. `a scenario file`.
        what: &'static str,
        /// Its length (bytes), or how much was read before the ceiling stopped the read.
        size: u64,
        /// Whether `size` is only what was read (a pipe or device file has no length).
        at_least: bool,
        /// The ceiling (bytes).
        limit: u64,
    },
    /// A shot is outside the range the laser or the model allows.
    #[error("shot out of range: {0}")]
    ShotOutOfRange(String),
    /// A heightfield holds a NaN or infinite height.
    #[error("{what}: non-finite height {value} at cell (ix={ix}, iy={iy})")]
    NonFinite {
        /// Which surface.
        what: String,
        /// The column index.
        ix: usize,
        /// The row index.
        iy: usize,
        /// The value found.
        value: f32,
    },
    /// Grids of two fields that must match do not.
    #[error("grid mismatch: {0}")]
    GridMismatch(String),
    /// Writing an output failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Result with [`EngineError`].
pub type Result<T, E = EngineError> = std::result::Result<T, E>;

impl EngineError {
    /// A file that cannot be read as what it should be, with what went wrong.
    pub fn array(path: &std::path::Path, message: impl Into<String>) -> Self {
        EngineError::Array {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }

    /// A bad value in a file: the file, the field, the value and why it is refused.
    pub fn field(path: &std::path::Path, field: &str, value: impl std::fmt::Display, reason: &str) -> Self {
        EngineError::InvalidField {
            path: path.display().to_string(),
            field: field.to_string(),
            value: value.to_string(),
            reason: reason.to_string(),
        }
    }
}

/// Bytes as a person reads them: `228 bytes`, `2.4 TB` (decimal units, one decimal).
pub fn human_bytes(n: u64) -> String {
    const UNITS: [&str; 6] = ["kB", "MB", "GB", "TB", "PB", "EB"];
    if n < 1000 {
        return format!("{n} bytes");
    }
    let mut v = n as f64 / 1000.0;
    let mut u = 0;
    while v >= 999.95 && u + 1 < UNITS.len() {
        v /= 1000.0;
        u += 1;
    }
    format!("{v:.1} {}", UNITS[u])
}
