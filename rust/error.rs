//! The core's one error type. `python/` converts it to the `UavEnvError` exception tree; no user
//! error is ever reported by panicking.

use std::fmt;

/// Every way a request to the core can be rejected.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A configuration value is out of range, inconsistent, or unknown.
    Config(String),
    /// A scenario name that is not registered; carries the valid names.
    UnknownScenario { name: String, valid: Vec<String> },
    /// An input array has the wrong shape.
    Shape {
        what: String,
        expected: String,
        got: String,
    },
    /// An input holds NaN or infinity.
    NonFinite { what: String, index: usize },
    /// A call that is not valid in the current state (e.g. stepping before reset).
    State(String),
    /// A request that needs more memory than allowed or available; carries the estimate.
    Memory(String),
    /// A long call stopped between chunks because an interruption (Ctrl-C) was pending.
    Interrupted,
    /// A bug: a panic caught at the Python boundary, with its message.
    Internal(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn config(msg: impl Into<String>) -> Self {
        Self::Config(msg.into())
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Config(m) => write!(f, "invalid config: {m}"),
            Self::UnknownScenario { name, valid } => write!(
                f,
                "unknown scenario {name:?}; valid scenarios are: {}",
                valid.join(", ")
            ),
            Self::Shape {
                what,
                expected,
                got,
            } => write!(f, "{what} has shape {got}, expected {expected}"),
            Self::NonFinite { what, index } => write!(
                f,
                "{what} contains a non-finite value (NaN or inf) at flat index {index}; \
                 expected finite numbers"
            ),
            Self::State(m) => write!(f, "{m}"),
            Self::Memory(m) => write!(f, "not enough memory: {m}"),
            Self::Interrupted => write!(f, "interrupted"),
            Self::Internal(m) => write!(
                f,
                "internal error in the uav_env core (please report it): {m}"
            ),
        }
    }
}

impl std::error::Error for Error {}
