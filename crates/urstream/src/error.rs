//! The crate's error: invalid input, with a message that names what is wrong.

use std::fmt;

/// Refused input (NaN, wrong shape, beyond a limit, a command the stream cannot take now).
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Error {
    /// A value, a shape or a limit is wrong.
    Value(String),
    /// The stream cannot take the command in its current state (freedrive, a fault, no program).
    State(String),
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Value(m) | Error::State(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Error {}

pub(crate) fn value(msg: impl Into<String>) -> Error {
    Error::Value(msg.into())
}
