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
        if is_script_module(root) {
            let mut tensors = BTreeMap::new();
            flatten_script_module(archive, root, "", 0, &mut tensors)?;
            return Ok(StateDict { tensors, info: Default::default() });
        }
        let Value::Dict(entries) = root else {
            return Err(FormatError::Torch("the archive's top-level object is neither a dict nor a TorchScript module".into()));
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

/// A TorchScript archive (`torch.jit.save`, e.g. OpenAI's CLIP releases) pickles its module as
/// an instance of a `__torch__.*` class whose state is the attribute dict.
fn is_script_module(value: &Value) -> bool {
    value.class().is_some_and(|(module, _)| module == "__torch__" || module.starts_with("__torch__."))
}

/// Deeper module nesting than any real network has: a hostile file cannot recurse without end.
const MAX_MODULE_DEPTH: usize = 64;

/// A scripted module's parameters and buffers under their dotted paths, as its `state_dict()`
/// names them: tensor attributes are entries, submodule attributes are descended into, and
/// everything else (flags such as `training`, hooks, ints) is left out.
fn flatten_script_module(archive: &TorchArchive, module: &Value, prefix: &str, depth: usize, out: &mut BTreeMap<String, HostTensor>) -> Result<(), FormatError> {
    if depth > MAX_MODULE_DEPTH {
        return Err(FormatError::Torch(format!("TorchScript modules nested deeper than {MAX_MODULE_DEPTH} levels at {prefix}")));
    }
    let Value::Object(obj) = module else { return Ok(()) };
    let Some(Value::Dict(attributes)) = obj.borrow().state.clone() else { return Ok(()) };
    for (name, value) in attributes.borrow().iter() {
        let Some(name) = name.as_str() else { continue };
        let path = format!("{prefix}{name}");
        if let Some(t) = archive.named_tensor(&path, value)? {
            out.insert(path, t);
        } else if is_script_module(value) {
            flatten_script_module(archive, value, &format!("{path}."), depth + 1, out)?;
        }
    }
    Ok(())
}

/// SHA-256 of a dict's tensors (names, shapes and values as f32, in name order), hex: the same
/// weights give the same digest whatever file and metadata hold them.
pub fn tensor_digest(dict: &StateDict) -> String {
    let mut h = Sha256::new();
    for (name, t) in &dict.tensors {
        h.update(name.as_bytes());
        h.update([0]);
        for d in &t.shape {
            h.update((*d as u64).to_le_bytes());
        }
        for v in t.to_f32_vec() {
            h.update(v.to_le_bytes());
        }
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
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
