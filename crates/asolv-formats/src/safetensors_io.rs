//! safetensors reading (any float width -> f32, integers -> i64) and writing, atomically.

use std::collections::HashMap;
use std::path::Path;

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{FormatError, HostData, HostTensor, StateDict, torch::f16_to_f32};

pub fn read(path: &Path) -> Result<StateDict, FormatError> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    read_bytes(&bytes, &path.display().to_string())
}

/// A safetensors file already in memory (e.g. weights embedded in the binary); `label` names
/// it in errors.
pub fn read_bytes(bytes: &[u8], label: &str) -> Result<StateDict, FormatError> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| FormatError::Safetensors(format!("{label}: {e}")))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| FormatError::Safetensors(format!("{label}: {e}")))?;
    let mut out = StateDict::default();
    for (name, view) in st.tensors() {
        out.insert(name.clone(), convert(&name, &view)?);
    }
    if let Some(m) = meta.metadata() {
        for (k, v) in m {
            // The fixtures JSON-encode their metadata values; anything else is kept as a string.
            let value = serde_json::from_str(v).unwrap_or_else(|_| serde_json::Value::String(v.clone()));
            out.info.insert(k.clone(), value);
        }
    }
    Ok(out)
}

fn convert(name: &str, view: &TensorView) -> Result<HostTensor, FormatError> {
    let shape = view.shape().to_vec();
    let b = view.data();
    let w = view.dtype().bitsize() / 8;
    let chunks = b.chunks_exact(w.max(1));
    let data = match view.dtype() {
        Dtype::F32 => HostData::F32(chunks.map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()),
        Dtype::F64 => HostData::F32(chunks.map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32).collect()),
        Dtype::F16 => HostData::F32(chunks.map(|c| f16_to_f32(u16::from_le_bytes(c.try_into().unwrap()))).collect()),
        Dtype::BF16 => HostData::F32(
            chunks.map(|c| f32::from_bits((u16::from_le_bytes(c.try_into().unwrap()) as u32) << 16)).collect(),
        ),
        Dtype::I64 => HostData::I64(chunks.map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()),
        Dtype::I32 => HostData::I64(chunks.map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect()),
        Dtype::U8 | Dtype::BOOL => HostData::I64(b.iter().map(|&x| x as i64).collect()),
        other => {
            return Err(FormatError::Tensor { name: name.into(), reason: format!("unsupported dtype {other:?}") });
        }
    };
    Ok(HostTensor { shape, data })
}

/// Writes tensors and string metadata to `path` through a temporary file and a rename, so a
/// killed process never leaves a half-written file under the final name.
pub fn write(path: &Path, dict: &StateDict, metadata: HashMap<String, String>) -> Result<(), FormatError> {
    let bytes: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = dict
        .tensors
        .iter()
        .map(|(k, t)| {
            let (dtype, raw) = match &t.data {
                HostData::F32(v) => (Dtype::F32, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
                HostData::I64(v) => (Dtype::I64, v.iter().flat_map(|x| x.to_le_bytes()).collect()),
            };
            (k.clone(), dtype, t.shape.clone(), raw)
        })
        .collect();
    let views: Vec<(String, TensorView)> = bytes
        .iter()
        .map(|(k, d, s, raw)| {
            TensorView::new(*d, s.clone(), raw)
                .map(|v| (k.clone(), v))
                .map_err(|e| FormatError::Safetensors(format!("{k}: {e}")))
        })
        .collect::<Result<_, _>>()?;
    let encoded = safetensors::serialize(views, Some(metadata))
        .map_err(|e| FormatError::Safetensors(e.to_string()))?;
    crate::write_atomic(path, &encoded)
}
