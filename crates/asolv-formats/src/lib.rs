//! File formats asolv reads and writes, with no ML framework attached:
//! a safe pickle reader (no code execution) and a plain-data pickle writer, PyTorch `torch.save` archives, safetensors,
//! `.npy`, and [`StateDict`], the name -> tensor map every model loads its weights from.

mod atomic;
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

pub use atomic::{AtomicFile, persist_atomic, write_atomic};
pub use error::FormatError;
pub use host_tensor::{HostData, HostTensor};
pub use state_dict::{StateDict, sha256_bytes, sha256_file, tensor_digest};
