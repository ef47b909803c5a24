use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use sha2::{Digest, Sha256};

use crate::pickle::Value;
use crate::torch::TorchArchive;
use crate::{FormatError, HostTensor, safetensors_io};

/// Named tensors from a weight file, with whatever the file says about itself.
///
/// Read from safetensors or from `torch.save` files: a plain state_dict (the official
/// `dinov2_vitb14_pretrain.pth`) or a training checkpoint `{model, optimizer, epoch, args, ...}`
/// (SOLV's), whose `model` entry is taken and whose other plain entries land in `info`.
#[derive(Debug, Clone, Default)]
pub struct StateDict {
    pub tensors: BTreeMap<String, HostTensor>,
    /// Non-tensor content: safetensors metadata, or a checkpoint's `epoch`/`args` as JSON.
    pub info: serde_json::Map<String, serde_json::Value>,
}

/// Checkpoint entries that hold the model's weights, in the order they are looked for.
const MODEL_KEYS: [&str; 3] = ["model", "state_dict", "model_state_dict"];

impl StateDict {
    pub fn load(path: &Path) -> Result<Self, FormatError> {
        let mut magic = [0u8; 8];
        let n = std::fs::File::open(path)
            .and_then(|mut f| f.read(&mut magic))
            .map_err(|e| FormatError::io(path, e))?;
        if n >= 2 && &magic[..2] == b"PK" {
            Self::from_torch(&TorchArchive::open(path)?)
        } else if n == 8 {
            safetensors_io::read(path)
        } else {
            Err(FormatError::UnknownFormat { path: path.into(), magic: magic[..n].to_vec() })
        }
    }

    fn from_torch(archive: &TorchArchive) -> Result<Self, FormatError> {
        let root = &archive.root;
        let Value::Dict(entries) = root else {
            return Err(FormatError::Torch("the archive's top-level object is not a dict".into()));
        };
        let model = MODEL_KEYS.iter().find_map(|k| root.get(k).filter(|v| matches!(v, Value::Dict(_))));
        let Some(model) = model else {
            return Ok(StateDict { tensors: archive.tensors_under(root)?, info: Default::default() });
        };
        let mut info = serde_json::Map::new();
        for (k, v) in entries.borrow().iter() {
            let Some(k) = k.as_str() else { continue };
            // Optimiser and scheduler state are large and not needed to describe the file.
            if !MODEL_KEYS.contains(&k) && !matches!(k, "optimizer" | "scheduler") {
                info.insert(k.to_string(), v.to_json());
            }
        }
        Ok(StateDict { tensors: archive.tensors_under(&model)?, info })
    }

    /// Removes `prefix` from every key that has it (e.g. DistributedDataParallel's `module.`).
    pub fn strip_prefix(mut self, prefix: &str) -> Self {
        self.tensors = std::mem::take(&mut self.tensors)
            .into_iter()
            .map(|(k, v)| match k.strip_prefix(prefix) {
                Some(s) => (s.to_string(), v),
                None => (k, v),
            })
            .collect();
        self
    }

    /// The tensors whose names start with `prefix`, with it removed.
    pub fn sub(&self, prefix: &str) -> StateDict {
        StateDict {
            tensors: self
                .tensors
                .iter()
                .filter_map(|(k, v)| k.strip_prefix(prefix).map(|s| (s.to_string(), v.clone())))
                .collect(),
            info: self.info.clone(),
        }
    }

    pub fn insert(&mut self, name: impl Into<String>, t: HostTensor) {
        self.tensors.insert(name.into(), t);
    }

    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.tensors.get(name)
    }
}

/// SHA-256 of bytes in memory (e.g. embedded weights), hex.
pub fn sha256_bytes(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of a file, hex: identifies weight files in sidecars and caches.
pub fn sha256_file(path: &Path) -> Result<String, FormatError> {
    let mut f = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| FormatError::io(path, e))?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}
