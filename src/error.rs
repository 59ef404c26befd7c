//! Typed errors at the library boundary. Every reader error names the file, where in it (line or byte
//! offset) and what is wrong; the library never panics, prints or exits on bad data.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in a file a problem was found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Location {
    /// 1-based line number in a text file.
    Line(usize),
    /// 0-based byte offset in a binary file.
    Byte(u64),
}

impl fmt::Display for Location {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Location::Line(line) => write!(f, "line {line}"),
            Location::Byte(offset) => write!(f, "byte {offset}"),
        }
    }
}

/// What is wrong with a file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ReadErrorKind {
    /// The file or directory does not exist.
    #[error("no such file or directory")]
    NotFound,
    /// Any other operating-system error while opening or reading.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// The file holds nothing usable.
    #[error("the file is empty")]
    Empty,
    /// The file ends before a complete record was read.
    #[error("truncated: {0}")]
    Truncated(String),
    /// The YAML text does not parse.
    #[error("malformed YAML: {0}")]
    Yaml(String),
    /// A required key is absent.
    #[error("missing required key `{0}`")]
    MissingKey(&'static str),
    /// A key or field holds a value of the wrong type or out of range.
    #[error("invalid `{key}`: {message}")]
    InvalidValue {
        /// The key or field name.
        key: String,
        /// What is wrong with it.
        message: String,
    },
    /// A file referenced from this one (a map image, a bag's .mcap) does not exist.
    #[error("referenced file {0} does not exist")]
    MissingReferencedFile(PathBuf),
    /// An image that cannot be decoded.
    #[error("bad image: {0}")]
    Image(String),
    /// A malformed MCAP container.
    #[error("bad MCAP data: {0}")]
    Mcap(String),
    /// A message whose schema is not the expected one.
    #[error("topic `{topic}` has schema `{found}`, expected `{expected}`")]
    WrongSchema {
        /// The topic read.
        topic: String,
        /// The schema name wanted.
        expected: String,
        /// The schema name found.
        found: String,
    },
    /// A CDR payload that does not decode.
    #[error("bad CDR message: {0}")]
    Cdr(String),
    /// The requested topic is not in the bag.
    #[error("topic `{topic}` not found; LaserScan topics here: {available:?}")]
    TopicNotFound {
        /// The topic asked for.
        topic: String,
        /// The topics of the wanted type that the file has.
        available: Vec<String>,
    },
    /// No topic was named and the bag does not have exactly one topic of the wanted type.
    #[error("cannot choose a {message_type} topic (found {available:?}); pass --topic")]
    AmbiguousTopic {
        /// The message type wanted.
        message_type: String,
        /// The candidate topics.
        available: Vec<String>,
    },
    /// A text record with too few numbers.
    #[error("{record} record has {found} fields, needs at least {expected}")]
    TooFewFields {
        /// The record keyword (FLASER, ODOM, ...).
        record: String,
        /// Fields needed.
        expected: usize,
        /// Fields present.
        found: usize,
    },
    /// A field that should be a number is not.
    #[error("field {index} of {record} is `{text}`, not a number")]
    NotANumber {
        /// The record keyword.
        record: String,
        /// 0-based field index after the keyword.
        index: usize,
        /// The offending text.
        text: String,
    },
    /// The file is not in a format this reader understands.
    #[error("unrecognised format: {0}")]
    UnknownFormat(String),
}

/// An error reading one file: which file, where in it, and what is wrong.
#[derive(Debug, thiserror::Error)]
pub struct ReadError {
    /// The file that could not be read.
    pub path: PathBuf,
    /// Where in the file, when known.
    pub location: Option<Location>,
    /// What is wrong (shown in the message, so not also reported as the error's source).
    pub kind: ReadErrorKind,
}

impl fmt::Display for ReadError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.path.display())?;
        if let Some(location) = self.location {
            write!(f, ", {location}")?;
        }
        write!(f, ": {}", self.kind)
    }
}

impl ReadError {
    /// An error for `path` with no location.
    pub fn new(path: impl AsRef<Path>, kind: ReadErrorKind) -> Self {
        Self {
            path: path.as_ref().to_path_buf(),
            location: None,
            kind,
        }
    }

    /// An error at a 1-based line.
    pub fn at_line(path: impl AsRef<Path>, line: usize, kind: ReadErrorKind) -> Self {
        Self {
            location: Some(Location::Line(line)),
            ..Self::new(path, kind)
        }
    }

    /// An error at a 0-based byte offset.
    pub fn at_byte(path: impl AsRef<Path>, offset: u64, kind: ReadErrorKind) -> Self {
        Self {
            location: Some(Location::Byte(offset)),
            ..Self::new(path, kind)
        }
    }

    /// Wraps an I/O error, turning "not found" into [`ReadErrorKind::NotFound`].
    pub fn io(path: impl AsRef<Path>, error: std::io::Error) -> Self {
        let kind = if error.kind() == std::io::ErrorKind::NotFound {
            ReadErrorKind::NotFound
        } else {
            ReadErrorKind::Io(error)
        };
        Self::new(path, kind)
    }
}

/// An error writing a file.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {}", path.display())]
pub struct WriteError {
    /// The file that could not be written.
    pub path: PathBuf,
    /// The operating-system error.
    #[source]
    pub source: std::io::Error,
}

/// An inconsistent map or map-building request.
#[derive(Debug, thiserror::Error, PartialEq)]
#[non_exhaustive]
pub enum MapError {
    /// Width or height is zero, or the cell count does not match.
    #[error("invalid grid size {width} x {height} with {cells} cells")]
    BadSize {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
        /// Cells supplied.
        cells: usize,
    },
    /// The resolution is not a positive finite number.
    #[error("resolution must be a positive number of metres per cell, got {0}")]
    BadResolution(f64),
    /// No scan contributed anything to the map.
    #[error("no scans to build a map from: {0}")]
    NoData(String),
    /// The map would be too large to hold.
    #[error("the map would be {width} x {height} cells, more than the limit of {limit}")]
    TooLarge {
        /// Columns.
        width: usize,
        /// Rows.
        height: usize,
        /// The cell limit.
        limit: usize,
    },
}

/// A configuration value out of its valid range.
#[derive(Debug, thiserror::Error, PartialEq)]
#[error("invalid configuration `{field}`: {message}")]
pub struct ConfigError {
    /// The field name.
    pub field: &'static str,
    /// What is wrong.
    pub message: String,
}
