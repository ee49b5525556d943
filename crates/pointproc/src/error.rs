//! The crate's one error type. The Python binding maps each variant to a Python exception.

use std::fmt;

/// What went wrong, with a message that names the argument, what was expected and what was given.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// A value is out of range or inconsistent (maps to `ValueError`).
    Value(String),
    /// An array has the wrong element type (maps to `TypeError`).
    Type(String),
}

impl Error {
    pub(crate) fn value(msg: impl Into<String>) -> Self {
        Error::Value(msg.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Value(m) | Error::Type(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Error {}

pub type Result<T> = std::result::Result<T, Error>;
