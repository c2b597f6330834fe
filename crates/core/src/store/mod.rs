//! The stack on disk: EXR and PNG files, the `stack.json` manifest, and durable writes.

pub mod exr_io;
pub mod manifest;
pub mod metadata;
pub mod png_io;

use std::path::PathBuf;

/// A file that could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("cannot read {}: {error}", path.display())]
    Read {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("cannot write {}: {error}", path.display())]
    Write {
        path: PathBuf,
        error: std::io::Error,
    },
    #[error("{} is not a readable image: {message}", path.display())]
    Decode { path: PathBuf, message: String },
    #[error("cannot encode {}: {message}", path.display())]
    Encode { path: PathBuf, message: String },
}

/// Open a file to read, the error naming it.
pub fn open(path: &std::path::Path) -> Result<std::fs::File, StoreError> {
    std::fs::File::open(path).map_err(|error| StoreError::Read {
        path: path.to_owned(),
        error,
    })
}

/// Write `bytes` to `path` durably: a temporary file in the same folder, fsynced, then
/// renamed over the target, and the folder fsynced, so a crash leaves the old file or the
/// new one, never half of one.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), StoreError> {
    use std::io::Write;
    let err = |error| StoreError::Write {
        path: path.to_owned(),
        error,
    };
    let tmp = path.with_extension(format!(
        "{}.tmp",
        path.extension().and_then(|e| e.to_str()).unwrap_or("")
    ));
    let mut file = std::fs::File::create(&tmp).map_err(err)?;
    file.write_all(bytes).map_err(err)?;
    file.sync_all().map_err(err)?;
    drop(file);
    std::fs::rename(&tmp, path).map_err(err)?;
    sync_parent(path).map_err(err)
}

fn sync_parent(path: &std::path::Path) -> std::io::Result<()> {
    match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => std::fs::File::open(dir)?.sync_all(),
        _ => Ok(()),
    }
}
