//! Error types.

use std::path::PathBuf;

/// Errors building or loading a world.
#[derive(Debug, thiserror::Error)]
pub enum WorldError {
    /// An object has invalid geometry or pose.
    #[error("object {index}: {message}")]
    InvalidObject {
        /// Index of the object.
        index: usize,
        /// What was wrong.
        message: String,
    },
    /// The scene file is not valid (JSON syntax, unknown field, wrong type).
    #[error("scene file: {message}")]
    Scene {
        /// The parser's message (with line and column).
        message: String,
    },
    /// An OBJ mesh is malformed.
    #[error("OBJ {path}:{line}: {message}")]
    Obj {
        /// The file.
        path: PathBuf,
        /// 1-based line (0 for the whole file).
        line: usize,
        /// What was wrong.
        message: String,
    },
    /// A file could not be read.
    #[error("I/O error on {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// Errors of sensor settings.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SettingsError {
    /// A setting is out of its valid range.
    #[error("invalid setting `{name}` = {value}: {reason}")]
    Invalid {
        /// The setting.
        name: &'static str,
        /// Its value.
        value: f64,
        /// Why it is invalid.
        reason: &'static str,
    },
    /// The camera model is invalid.
    #[error("camera: {0}")]
    Camera(#[from] sensor_types::CameraError),
}

/// `Ok` if `ok`, else the [`SettingsError::Invalid`] of setting `name` = `value`.
pub(crate) fn check_setting(
    name: &'static str,
    value: f64,
    ok: bool,
    reason: &'static str,
) -> Result<(), SettingsError> {
    if ok {
        Ok(())
    } else {
        Err(SettingsError::Invalid {
            name,
            value,
            reason,
        })
    }
}
