//! The library's error type. Every variant names what went wrong and where (file, key, shape),
//! so the CLI can print one line and the app can show it without a crash.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },

    /// A file that exists but whose content is not what we need.
    #[error("{}: {msg}", path.display())]
    File { path: PathBuf, msg: String },

    /// A checkpoint tensor that is missing, mis-shaped or of the wrong type.
    #[error("checkpoint key `{key}`: {msg}")]
    Key { key: String, msg: String },

    /// A model configuration we cannot build (bad ctor string, unsupported head, ...).
    #[error("model config: {0}")]
    Config(String),

    /// A bad argument or input that is not tied to one file (shapes, indices, sizes).
    #[error("{0}")]
    Invalid(String),

    #[error("gpu: {0}")]
    Gpu(String),

    #[error("cancelled")]
    Cancelled,
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub fn file(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::File { path: path.into(), msg: msg.into() }
    }
    pub fn key(key: impl Into<String>, msg: impl Into<String>) -> Self {
        Error::Key { key: key.into(), msg: msg.into() }
    }
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
}
