//! File formats asolv reads and writes, with no ML framework attached:
//! a safe pickle reader (no code execution) and a plain-data pickle writer, PyTorch `torch.save` archives, safetensors,
//! `.npy`, and [`StateDict`], the name -> tensor map every model loads its weights from.

mod error;
mod host_tensor;
pub mod npy;
pub mod numpy_pickle;
pub mod pickle;
pub mod pickle_write;
pub mod safetensors_io;
mod state_dict;
pub mod torch;
pub mod variant;

pub use error::FormatError;
pub use host_tensor::{HostData, HostTensor};
pub use state_dict::{StateDict, sha256_bytes, sha256_file, tensor_digest};

/// Writes `bytes` to `path` atomically (see [`persist_atomic`]), synced to disk before the rename.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), FormatError> {
    use std::io::Write;
    persist_atomic(path, |tmp| {
        std::fs::File::create(tmp).and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all())).map_err(|e| FormatError::io_write(path, e))
    })
}

/// Lets `write` produce `path`'s content in a temporary file of the same folder, then renames
/// it into place, so readers and resumed jobs never see a partial file. `write` may be any
/// writer that only takes a path (an optimizer's `save`, say); the temporary file is removed
/// when it or the rename fails.
pub fn persist_atomic<E: From<FormatError>>(path: &std::path::Path, write: impl FnOnce(&std::path::Path) -> Result<(), E>) -> Result<(), E> {
    let tmp = temporary_beside(path);
    let result = write(&tmp).and_then(|()| std::fs::rename(&tmp, path).map_err(|e| FormatError::io_write(path, e).into()));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// `DIR/.NAME.tmpPID` for `DIR/NAME`: hidden, in the same folder (a rename within one file
/// system is atomic) and per process (two jobs writing the same file do not share it).
pub(crate) fn temporary_beside(path: &std::path::Path) -> std::path::PathBuf {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    dir.join(format!(".{name}.tmp{}", std::process::id()))
}
