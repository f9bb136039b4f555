//! Errors of the hardware module, layered as transport → protocol → device, each naming
//! the device and what it sent.

/// The hardware module's error type.
#[derive(Debug, thiserror::Error)]
pub enum HwError {
    /// The connection failed or dropped.
    #[error("{device}: connection to {addr} failed: {cause}")]
    Transport {
        /// Which device.
        device: &'static str,
        /// Address or port name.
        addr: String,
        /// The I/O error (shown in the message, so not a separate error source).
        cause: std::io::Error,
    },
    /// The device sent bytes that do not follow its protocol.
    #[error("{device}: protocol error: {message}")]
    Protocol {
        /// Which device.
        device: &'static str,
        /// What was wrong, with what it sent.
        message: String,
    },
    /// No (complete) reply in time.
    #[error("{device}: timeout after {after_s:.3} s waiting for {what}")]
    Timeout {
        /// Which device.
        device: &'static str,
        /// What was awaited.
        what: String,
        /// How long it waited (s).
        after_s: f64,
    },
    /// The device answered but reports a fault or refused the request.
    #[error("{device}: {message}")]
    Device {
        /// Which device.
        device: &'static str,
        /// The fault.
        message: String,
    },
    /// A pose or shot refused before anything moved.
    #[error("refused before moving: {0}")]
    Refused(String),
    /// A plan or log file is invalid.
    #[error("{path}: field `{field}` = {value}: {reason}")]
    InvalidFile {
        /// The file.
        path: String,
        /// The field.
        field: String,
        /// The value found.
        value: String,
        /// Why it is rejected.
        reason: String,
    },
    /// The operator interrupted (Ctrl-C) or the watchdog fired.
    #[error("interrupted: {0}")]
    Interrupted(String),
    /// The session log could not be written or read.
    #[error("session log {path}: {message}")]
    Log {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// An engine error (scenario, heightfield, rig.toml).
    #[error(transparent)]
    Engine(#[from] rats_engine::EngineError),
}

/// Result with [`HwError`].
pub type Result<T, E = HwError> = std::result::Result<T, E>;

impl HwError {
    /// A transport error for `device` at `addr`.
    pub fn io(device: &'static str, addr: impl Into<String>, cause: std::io::Error) -> Self {
        HwError::Transport {
            device,
            addr: addr.into(),
            cause,
        }
    }
}
