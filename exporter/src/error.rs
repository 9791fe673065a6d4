//! The exporter's error type: every variant names the file, tensor or graph that was wrong.

use std::path::PathBuf;

/// Why an export (or loading its inputs) failed.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ExportError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// A file is not a readable safetensors file (truncated, bad header, …).
    #[error("{}: not a valid safetensors file: {message}", file.display())]
    Safetensors {
        /// The file.
        file: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// `spec.json` is unreadable or inconsistent.
    #[error("{}: {message}", file.display())]
    Spec {
        /// The spec file.
        file: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// A tensor the spec requires is not in the file.
    #[error("{}: missing tensor `{name}` (expected shape {expected:?} from the spec)", file.display())]
    MissingTensor {
        /// The file.
        file: PathBuf,
        /// The tensor name.
        name: String,
        /// The shape the spec implies.
        expected: Vec<usize>,
    },
    /// A tensor the spec does not know is in the file.
    #[error("{}: unexpected tensor `{name}` (the spec does not use it; wrong variant or a renamed field?)", file.display())]
    ExtraTensor {
        /// The file.
        file: PathBuf,
        /// The tensor name.
        name: String,
    },
    /// A tensor's shape disagrees with the spec.
    #[error("{}: tensor `{name}` has shape {found:?} but the spec implies {expected:?}", file.display())]
    Shape {
        /// The file.
        file: PathBuf,
        /// The tensor name.
        name: String,
        /// The shape the spec implies.
        expected: Vec<usize>,
        /// The shape in the file.
        found: Vec<usize>,
    },
    /// A tensor has the wrong element type.
    #[error("{}: tensor `{name}` has dtype {found} but {expected} is required", file.display())]
    Dtype {
        /// The file.
        file: PathBuf,
        /// The tensor name.
        name: String,
        /// The required dtype.
        expected: &'static str,
        /// The dtype in the file.
        found: String,
    },
    /// A weight is NaN or infinite.
    #[error("{}: tensor `{name}` element {index} is {value} (weights must be finite)", file.display())]
    NonFinite {
        /// The file.
        file: PathBuf,
        /// The tensor name.
        name: String,
        /// Flat element index.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The golden file is inconsistent (missing entries, counts that disagree).
    #[error("{}: {message}", file.display())]
    Golden {
        /// The golden file.
        file: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// The calibration data set could not be used.
    #[error("calibration data {}: {message}", dir.display())]
    Calibration {
        /// The data set directory.
        dir: PathBuf,
        /// What was wrong.
        message: String,
    },
    /// tract could not load or run a graph the exporter built.
    #[error("{graph} graph: tract: {message}")]
    Tract {
        /// Graph role name.
        graph: &'static str,
        /// tract's error chain.
        message: String,
    },
    /// A graph's output differs from the golden output by more than the bound.
    #[error(
        "{graph} graph output `{output}`: max abs error {max_abs_err:.3e} vs golden exceeds the bound {bound:.1e} ({precision}); refusing to write the bundle"
    )]
    Parity {
        /// Graph role name.
        graph: &'static str,
        /// Output name.
        output: String,
        /// Measured max abs error.
        max_abs_err: f32,
        /// The bound.
        bound: f32,
        /// Precision name.
        precision: &'static str,
    },
    /// The options are unusable (e.g. an int8 export without calibration data).
    #[error("{0}")]
    Options(String),
}

impl ExportError {
    /// Wrap an I/O error with its path.
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        ExportError::Io {
            path: path.into(),
            source,
        }
    }
}
