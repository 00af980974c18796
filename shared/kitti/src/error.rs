//! The error type of every reader and writer in this crate.

use std::path::PathBuf;

/// A KITTI I/O error. Every variant names the file, and parse errors name the line (1-based) and field.
#[derive(Debug, thiserror::Error)]
pub enum KittiError {
    /// The file could not be opened, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        #[source]
        source: std::io::Error,
    },
    /// A value that does not parse (non-numeric, out of range).
    #[error("{path}:{line}: field {field}: cannot parse {value:?} ({reason})")]
    Parse {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// Field name (e.g. `truncated`, `P2[3]`).
        field: String,
        /// The offending text.
        value: String,
        /// Why it was rejected.
        reason: String,
    },
    /// A line with the wrong number of fields.
    #[error("{path}:{line}: {what}: expected {expected} fields, found {found}")]
    FieldCount {
        /// The file.
        path: PathBuf,
        /// 1-based line number.
        line: usize,
        /// What the line is (e.g. `label`, `P2`).
        what: String,
        /// Accepted counts, in words (e.g. `15 or 16`).
        expected: String,
        /// Found count.
        found: usize,
    },
    /// A required key (e.g. `P2` of a calibration) is absent.
    #[error("{path}: missing key {key}")]
    MissingKey {
        /// The file.
        path: PathBuf,
        /// The key.
        key: String,
    },
    /// The matrices parse but do not form a valid calibration.
    #[error("{path}: {source}")]
    Calibration {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        #[source]
        source: prop3d_geometry::GeometryError,
    },
    /// The PNG decoder or encoder failed.
    #[error("{path}: {source}")]
    Png {
        /// The file.
        path: PathBuf,
        /// The codec error.
        #[source]
        source: image::ImageError,
    },
    /// An image of a kind this reader does not accept (bit depth, channels).
    #[error("{path}: unsupported image: {reason}")]
    UnsupportedImage {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// A caller buffer of the wrong size.
    #[error("{path}: destination buffer holds {found} bytes, image needs {expected}")]
    BufferSize {
        /// The file.
        path: PathBuf,
        /// Bytes needed.
        expected: usize,
        /// Bytes given.
        found: usize,
    },
    /// The two images of a stereo pair differ in size or channels.
    #[error(
        "stereo pair size mismatch: {left} is {left_size:?} but {right} is {right_size:?} (width, height, channels)"
    )]
    PairMismatch {
        /// Left image.
        left: PathBuf,
        /// Right image.
        right: PathBuf,
        /// Left `(width, height, channels)`.
        left_size: (u32, u32, u32),
        /// Right `(width, height, channels)`.
        right_size: (u32, u32, u32),
    },
    /// A Velodyne file whose length is not a multiple of 16 bytes (4 f32 per point).
    #[error("{path}: velodyne file length {len} is not a multiple of 16 bytes")]
    VelodyneLength {
        /// The file.
        path: PathBuf,
        /// Its length in bytes.
        len: u64,
    },
    /// A Velodyne scan with no point whose coordinates are all finite (empty, or all NaN / infinite):
    /// nothing to fit a plane or build a cloud from, so the frame is refused rather than given a
    /// fallback without a word.
    #[error("{path}: no finite point in the velodyne scan ({points} points, all NaN or infinite)")]
    NoFinitePoint {
        /// The file.
        path: PathBuf,
        /// How many points it has.
        points: usize,
    },
    /// A value that parses but is not allowed (unknown class, empty file, ...).
    #[error("{path}:{line}: field {field}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// 1-based line number (0 when it concerns the whole file).
        line: usize,
        /// Field name.
        field: String,
        /// Why.
        reason: String,
    },
}

/// Result alias of this crate.
pub type Result<T, E = KittiError> = std::result::Result<T, E>;

pub(crate) fn io_err(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> KittiError + '_ {
    move |source| KittiError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Parses one float field, naming it in the error.
pub(crate) fn parse_f64(path: &std::path::Path, line: usize, field: &str, s: &str) -> Result<f64> {
    match s.parse::<f64>() {
        Ok(v) if v.is_finite() => Ok(v),
        Ok(_) => Err(KittiError::Parse {
            path: path.to_path_buf(),
            line,
            field: field.to_string(),
            value: s.to_string(),
            reason: "not finite".into(),
        }),
        Err(e) => Err(KittiError::Parse {
            path: path.to_path_buf(),
            line,
            field: field.to_string(),
            value: s.to_string(),
            reason: e.to_string(),
        }),
    }
}

/// Reads a whole text file.
pub(crate) fn read_text(path: &std::path::Path) -> Result<String> {
    std::fs::read_to_string(path).map_err(io_err(path))
}
