//! Typed errors of the event readers, the voxel grid and the submission writer.

use std::path::PathBuf;

/// Which camera of the stereo pair a message is about.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Camera {
    Left,
    Right,
}

impl std::fmt::Display for Camera {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Camera::Left => "left",
            Camera::Right => "right",
        })
    }
}

#[derive(Debug, thiserror::Error)]
pub enum EventsError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: HDF5: {source}")]
    Hdf5 {
        path: PathBuf,
        #[source]
        source: hdf5::Error,
    },
    #[error("{path}: missing {what}")]
    Missing { path: PathBuf, what: String },
    #[error("{path}: {what}")]
    Format { path: PathBuf, what: String },
    #[error("{camera} events: timestamps go backwards at event {index} ({prev} us then {next} us)")]
    TimeNotMonotonic {
        camera: Camera,
        index: u64,
        prev: i64,
        next: i64,
    },
    #[error("{what}: arrays of different lengths ({lengths})")]
    LengthMismatch { what: String, lengths: String },
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    #[error("submission check failed: {0}")]
    Submission(String),
    #[error(transparent)]
    Staging(#[from] tes_staging::StagingError),
}

pub type Result<T> = std::result::Result<T, EventsError>;

/// Attach a path to an io error.
pub(crate) fn io_err(path: impl Into<PathBuf>) -> impl FnOnce(std::io::Error) -> EventsError {
    let path = path.into();
    move |source| EventsError::Io { path, source }
}

/// Attach a path to an HDF5 error.
pub(crate) fn h5_err(path: impl Into<PathBuf>) -> impl FnOnce(hdf5::Error) -> EventsError {
    let path = path.into();
    move |source| EventsError::Hdf5 { path, source }
}

pub(crate) fn format_err(path: impl Into<PathBuf>, what: impl Into<String>) -> EventsError {
    EventsError::Format {
        path: path.into(),
        what: what.into(),
    }
}
