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

/// Writes `bytes` to `path` via a temporary file in the same folder and a rename, so readers
/// and resumed jobs never see a partial file.
pub fn write_atomic(path: &std::path::Path, bytes: &[u8]) -> Result<(), FormatError> {
    use std::io::Write;
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(std::path::Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = std::fs::File::create(&tmp)
        .and_then(|mut f| f.write_all(bytes).and_then(|_| f.sync_all()))
        .and_then(|_| std::fs::rename(&tmp, path));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(|e| FormatError::io(path, e))
}
