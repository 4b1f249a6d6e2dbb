//! One error type for the whole crate. Every variant carries enough context (a file, a
//! tensor name, an expected shape) for the message alone to tell the user what to fix.
use std::fmt;
use std::path::{Path, PathBuf};

#[derive(Debug)]
pub enum Error {
    /// An I/O error on a named file.
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A file that exists but whose content is wrong (malformed OBJ, truncated safetensors...).
    BadFile { path: PathBuf, problem: String },
    /// Invalid input data that did not come from a file (NaN coordinates, empty mesh...).
    BadInput(String),
    /// A wrong configuration value or command-line argument.
    Config(String),
    /// No usable GPU adapter, a missing feature, or a device error (out of memory...).
    Gpu(String),
    /// Tensor shape mismatch in an op.
    Shape(String),
    /// The model produced no surface for this seed (no active cell, an empty
    /// extraction): not a fault, another seed will do.
    NoSurface { seed: u64, reason: String },
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    pub fn bad_file(path: impl AsRef<Path>, problem: impl Into<String>) -> Self {
        Error::BadFile {
            path: path.as_ref().to_path_buf(),
            problem: problem.into(),
        }
    }
    pub fn input(msg: impl Into<String>) -> Self {
        Error::BadInput(msg.into())
    }
    pub fn config(msg: impl Into<String>) -> Self {
        Error::Config(msg.into())
    }
    pub fn gpu(msg: impl Into<String>) -> Self {
        Error::Gpu(msg.into())
    }
    pub fn shape(msg: impl Into<String>) -> Self {
        Error::Shape(msg.into())
    }
    /// Attach a file name to an error that did not know which file it was about.
    pub fn in_file(self, path: impl AsRef<Path>) -> Self {
        match self {
            Error::BadInput(problem) | Error::Shape(problem) => Error::bad_file(path, problem),
            other => other,
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Io { path, source } => write!(f, "{}: {}", path.display(), source),
            Error::BadFile { path, problem } => write!(f, "{}: {}", path.display(), problem),
            Error::BadInput(m) => write!(f, "bad input: {m}"),
            Error::Config(m) => write!(f, "configuration error: {m}"),
            Error::Gpu(m) => write!(f, "GPU error: {m}"),
            Error::Shape(m) => write!(f, "shape error: {m}"),
            Error::NoSurface { seed, reason } => {
                write!(f, "seed {seed}: no surface ({reason}); try another seed")
            }
        }
    }
}

impl std::error::Error for Error {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            Error::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}

/// Write `bytes` to `path` atomically: write a temporary sibling, fsync, then rename, so a
/// crash or a full disk never leaves a half-written checkpoint or mesh under the real name.
pub fn write_atomic(path: impl AsRef<Path>, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    let path = path.as_ref();
    let file_name = path
        .file_name()
        .ok_or_else(|| Error::config(format!("{}: not a file path", path.display())))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(file_name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = path.with_file_name(tmp_name);
    let result = (|| {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(Error::io(path, e));
    }
    Ok(())
}
