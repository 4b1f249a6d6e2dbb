//! One error type for the whole crate. Every variant carries enough context (a file, a
//! tensor name, an expected shape) for the message alone to tell the user what to fix.
use std::fmt;
use std::path::{Path, PathBuf};

/// What went wrong, with the file, tensor or value it was about. New variants may be
/// added in minor versions (`#[non_exhaustive]`): match with a `_` arm.
#[derive(Debug)]
#[non_exhaustive]
pub enum Error {
    /// An I/O error on a named file.
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said.
        source: std::io::Error,
    },
    /// A file that exists but whose content is wrong (malformed OBJ, truncated safetensors...).
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong with it.
        problem: String,
    },
    /// Invalid input data that did not come from a file (NaN coordinates, empty mesh...).
    BadInput(String),
    /// A wrong configuration value or command-line argument.
    Config(String),
    /// A GPU failure: its [`GpuError`] kind (out of memory, device lost, ...) and a message
    /// that names the tensor, pipeline or adapter it was about.
    Gpu {
        /// What kind of failure, for a host that reacts to it (retry smaller, recreate the
        /// device, report a bug).
        kind: GpuError,
        /// The full message.
        message: String,
    },
    /// Tensor shape mismatch in an op.
    Shape(String),
    /// The model produced no surface for this seed (no active cell, an empty
    /// extraction): not a fault, another seed will do.
    NoSurface {
        /// The seed of the run.
        seed: u64,
        /// Why there is no surface.
        reason: String,
    },
    /// The work was cancelled by its caller ([`crate::generator::GenerationJob::cancel`]);
    /// what it held has been freed and the generator stays usable.
    Cancelled,
}

/// The kinds of [`Error::Gpu`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum GpuError {
    /// No usable adapter, or the adapter lacks a feature or limit that is needed.
    Unavailable,
    /// An allocation failed: try a smaller batch, or [`crate::Generator::release_memory`].
    OutOfMemory,
    /// A request larger than a limit of the device (a buffer over the binding size).
    Limit,
    /// The device was lost (driver reset, unplugged, destroyed): make a new device.
    DeviceLost,
    /// wgpu rejected a pipeline or a command: a bug in qemesh or its shaders (please report).
    Validation,
    /// Anything else (a failed map, a wait that failed).
    Other,
}

impl GpuError {
    /// The kind of a wgpu error caught by an error scope or the uncaptured-error handler.
    pub fn of(e: &wgpu::Error) -> GpuError {
        match e {
            wgpu::Error::OutOfMemory { .. } => GpuError::OutOfMemory,
            wgpu::Error::Validation { .. } => GpuError::Validation,
            _ => GpuError::Other,
        }
    }
}

/// The crate's result type.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }
    /// A file whose content is wrong.
    pub fn bad_file(path: impl AsRef<Path>, problem: impl Into<String>) -> Self {
        Error::BadFile {
            path: path.as_ref().to_path_buf(),
            problem: problem.into(),
        }
    }
    /// Invalid input that did not come from a file.
    pub fn input(msg: impl Into<String>) -> Self {
        Error::BadInput(msg.into())
    }
    /// A wrong configuration value.
    pub fn config(msg: impl Into<String>) -> Self {
        Error::Config(msg.into())
    }
    /// A GPU failure of kind [`GpuError::Other`].
    pub fn gpu(msg: impl Into<String>) -> Self {
        Error::gpu_kind(GpuError::Other, msg)
    }
    /// A GPU failure of a given kind.
    pub fn gpu_kind(kind: GpuError, msg: impl Into<String>) -> Self {
        Error::Gpu {
            kind,
            message: msg.into(),
        }
    }
    /// A caught wgpu error, its kind read from it; `what` says what was being done.
    pub fn from_wgpu(what: &str, e: &wgpu::Error) -> Self {
        Error::gpu_kind(GpuError::of(e), format!("{what}: {e}"))
    }
    /// The [`GpuError`] kind of a GPU failure (`None` for every other error).
    pub fn gpu_error(&self) -> Option<GpuError> {
        match self {
            Error::Gpu { kind, .. } => Some(*kind),
            _ => None,
        }
    }
    /// A tensor shape mismatch.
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
            Error::Gpu { kind, message } => match kind {
                GpuError::OutOfMemory => write!(f, "GPU out of memory: {message}"),
                GpuError::DeviceLost => write!(f, "GPU device lost: {message}"),
                _ => write!(f, "GPU error: {message}"),
            },
            Error::Shape(m) => write!(f, "shape error: {m}"),
            Error::NoSurface { seed, reason } => {
                write!(f, "seed {seed}: no surface ({reason}); try another seed")
            }
            Error::Cancelled => write!(f, "cancelled"),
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
