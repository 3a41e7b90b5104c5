use std::path::PathBuf;

/// Errors of the network crate. Weight errors name the tensor; file errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A weights file that cannot be parsed (truncated, not a checkpoint, unsupported content).
    #[error("{path}: {what}")]
    File { path: PathBuf, what: String },
    /// A tensor that is missing or has the wrong shape or type.
    #[error("tensor `{name}`: {what}")]
    Tensor { name: String, what: String },
    /// An input cloud or feature set the network cannot use.
    #[error("invalid input: {0}")]
    Input(String),
    #[error(transparent)]
    Registration(#[from] fastreg_registration::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn file(path: impl Into<PathBuf>, what: impl Into<String>) -> Self {
        Error::File { path: path.into(), what: what.into() }
    }
    pub(crate) fn tensor(name: impl Into<String>, what: impl Into<String>) -> Self {
        Error::Tensor { name: name.into(), what: what.into() }
    }
}
