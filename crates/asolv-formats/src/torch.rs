//! PyTorch `torch.save` files (the zip format of PyTorch >= 1.6): `ARCHIVE/data.pkl` holds the
//! object graph, `ARCHIVE/data/KEY` the raw storages. Tensors are `_rebuild_tensor_v2` calls on
//! persistent storage ids; this module finds every tensor in the graph without executing it.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

use crate::pickle::{self, Value};
use crate::{FormatError, HostTensor};

/// A `torch.save` file: its object graph and the storages it refers to.
pub struct TorchArchive {
    pub root: Value,
    storages: BTreeMap<String, Vec<u8>>,
}

fn terr<T>(msg: impl Into<String>) -> Result<T, FormatError> {
    Err(FormatError::Torch(msg.into()))
}

impl TorchArchive {
    pub fn open(path: &Path) -> Result<Self, FormatError> {
        let file = std::fs::File::open(path).map_err(|e| FormatError::io(path, e))?;
        let mut zip = zip::ZipArchive::new(file)
            .map_err(|e| FormatError::Torch(format!("{}: not a readable zip archive: {e}", path.display())))?;
        let names: Vec<String> = zip.file_names().map(str::to_string).collect();
        let Some(pkl) = names.iter().find(|n| n.ends_with("data.pkl") && n.matches('/').count() == 1) else {
            return terr(format!("{}: no ARCHIVE/data.pkl entry (legacy, non-zip torch.save files are not supported)", path.display()));
        };
        let prefix = pkl.trim_end_matches("data.pkl").to_string();
        if let Some(order) = names.iter().find(|n| **n == format!("{prefix}byteorder")) {
            let order = read_entry(&mut zip, order)?;
            if order != b"little" {
                return terr(format!("byte order {:?} is not supported", String::from_utf8_lossy(&order)));
            }
        }
        let root = pickle::parse(&read_entry(&mut zip, pkl)?)?;
        let data_prefix = format!("{prefix}data/");
        let mut storages = BTreeMap::new();
        for name in &names {
            if let Some(key) = name.strip_prefix(&data_prefix) {
                storages.insert(key.to_string(), read_entry(&mut zip, name)?);
            }
        }
        Ok(TorchArchive { root, storages })
    }

    /// All tensors in a (possibly nested) dict, keyed by their dotted paths from `value`.
    /// Non-tensor leaves are skipped; a malformed tensor record is an error.
    pub fn tensors_under(&self, value: &Value) -> Result<BTreeMap<String, HostTensor>, FormatError> {
        let mut out = BTreeMap::new();
        if let Value::Dict(d) = value {
            for (k, v) in d.borrow().iter() {
                let key = match k {
                    Value::Str(s) => s.clone(),
                    Value::Int(i) => i.to_string(),
                    _ => continue,
                };
                if let Some(t) = self.named_tensor(&key, v)? {
                    out.insert(key, t);
                }
            }
        }
        Ok(out)
    }

    /// [`Self::tensor`], with a malformed tensor record reported under `name`.
    pub fn named_tensor(&self, name: &str, value: &Value) -> Result<Option<HostTensor>, FormatError> {
        self.tensor(value).map_err(|e| match e {
            FormatError::Torch(reason) => FormatError::Tensor { name: name.to_string(), reason },
            other => other,
        })
    }

    /// The tensor a value describes, or `None` if it is not a tensor.
    pub fn tensor(&self, value: &Value) -> Result<Option<HostTensor>, FormatError> {
        let Some((module, name)) = value.class() else { return Ok(None) };
        let Value::Object(obj) = value else { return Ok(None) };
        let obj = obj.borrow();
        match (module.as_str(), name.as_str()) {
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(&obj.args).map(Some)
            }
            // nn.Parameter(tensor, requires_grad, hooks)
            ("torch._utils", "_rebuild_parameter") | ("torch._utils", "_rebuild_parameter_with_state") => {
                match obj.args.first() {
                    Some(inner) => self.tensor(inner),
                    None => terr("_rebuild_parameter without a tensor"),
                }
            }
            _ => Ok(None),
        }
    }

    fn rebuild_tensor(&self, args: &[Value]) -> Result<HostTensor, FormatError> {
        let [storage, offset, size, stride, ..] = args else {
            return terr("_rebuild_tensor_v2 needs (storage, offset, size, stride, ...)");
        };
        let Value::PersistentId(pid) = storage else {
            return terr("tensor storage is not a persistent id");
        };
        let pid = pid.items().unwrap_or_default();
        // ('storage', torch.FloatStorage, key, location, numel)
        let (Some(Value::Global { name: storage_type, .. }), Some(key)) = (pid.get(1), pid.get(2)) else {
            return terr("storage id is not ('storage', type, key, location, numel)");
        };
        let key = match key {
            Value::Str(s) => s.clone(),
            Value::Int(i) => i.to_string(),
            _ => return terr("storage key is neither a string nor an integer"),
        };
        let Some(bytes) = self.storages.get(&key) else {
            return terr(format!("storage data/{key} is missing from the archive"));
        };
        let dtype = StorageType::from_name(storage_type)
            .ok_or_else(|| FormatError::Torch(format!("unsupported storage type {storage_type}")))?;
        let dims = |v: &Value, what: &str| -> Result<Vec<usize>, FormatError> {
            v.items()
                .ok_or_else(|| FormatError::Torch(format!("tensor {what} is not a tuple")))?
                .iter()
                .map(|x| {
                    x.as_int()
                        .and_then(|i| usize::try_from(i).ok())
                        .ok_or_else(|| FormatError::Torch(format!("tensor {what} holds a non-size value")))
                })
                .collect()
        };
        let shape = dims(size, "size")?;
        let stride = dims(stride, "stride")?;
        let offset = offset
            .as_int()
            .and_then(|i| usize::try_from(i).ok())
            .ok_or_else(|| FormatError::Torch("tensor offset is not a size".into()))?;
        if shape.len() != stride.len() {
            return terr(format!("size {shape:?} and stride {stride:?} differ in rank"));
        }
        let numel = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b));
        let Some(numel) = numel else { return terr("tensor size overflows") };
        let available = bytes.len() / dtype.width();
        if numel > 0 {
            // Largest element index touched, checked before anything is read.
            let last = shape
                .iter()
                .zip(&stride)
                .try_fold(offset, |acc, (&n, &s)| (n - 1).checked_mul(s).and_then(|x| x.checked_add(acc)));
            match last {
                Some(last) if last < available => {}
                _ => {
                    return terr(format!(
                        "size {shape:?}, stride {stride:?}, offset {offset} read past the storage's {available} elements"
                    ))
                }
            }
        }
        let mut index = vec![0usize; shape.len()];
        let mut flat = Vec::with_capacity(numel);
        for _ in 0..numel {
            flat.push(offset + index.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>());
            for d in (0..shape.len()).rev() {
                index[d] += 1;
                if index[d] < shape[d] {
                    break;
                }
                index[d] = 0;
            }
        }
        Ok(dtype.gather(bytes, &flat, shape))
    }
}

fn read_entry<R: Read + std::io::Seek>(zip: &mut zip::ZipArchive<R>, name: &str) -> Result<Vec<u8>, FormatError> {
    let mut entry = zip
        .by_name(name)
        .map_err(|e| FormatError::Torch(format!("entry {name}: {e}")))?;
    let mut buf = Vec::new();
    entry
        .read_to_end(&mut buf)
        .map_err(|e| FormatError::Torch(format!("entry {name} is damaged: {e}")))?;
    Ok(buf)
}

#[derive(Clone, Copy)]
enum StorageType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageType {
    fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => Self::F32,
            "DoubleStorage" => Self::F64,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }

    fn width(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }

    /// Reads the elements at `indices` (already bounds-checked).
    fn gather(self, bytes: &[u8], indices: &[usize], shape: Vec<usize>) -> HostTensor {
        let w = self.width();
        let at = |i: usize| &bytes[i * w..(i + 1) * w];
        let floats = |f: &dyn Fn(&[u8]) -> f32| HostTensor::f32(shape.clone(), indices.iter().map(|&i| f(at(i))).collect());
        let ints = |f: &dyn Fn(&[u8]) -> i64| HostTensor::i64(shape.clone(), indices.iter().map(|&i| f(at(i))).collect());
        match self {
            Self::F32 => floats(&|b| f32::from_le_bytes(b.try_into().unwrap())),
            Self::F64 => floats(&|b| f64::from_le_bytes(b.try_into().unwrap()) as f32),
            Self::F16 => floats(&|b| f16_to_f32(u16::from_le_bytes(b.try_into().unwrap()))),
            Self::BF16 => floats(&|b| f32::from_bits((u16::from_le_bytes(b.try_into().unwrap()) as u32) << 16)),
            Self::I64 => ints(&|b| i64::from_le_bytes(b.try_into().unwrap())),
            Self::I32 => ints(&|b| i32::from_le_bytes(b.try_into().unwrap()) as i64),
            Self::I16 => ints(&|b| i16::from_le_bytes(b.try_into().unwrap()) as i64),
            Self::I8 => ints(&|b| b[0] as i8 as i64),
            Self::U8 | Self::Bool => ints(&|b| b[0] as i64),
        }
    }
}

/// IEEE half to single precision (exact: every f16 is representable as f32).
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    let sign = ((h >> 15) as u32) << 31;
    let exp = ((h >> 10) & 0x1f) as u32;
    let frac = (h & 0x3ff) as u32;
    let bits = match (exp, frac) {
        (0, 0) => sign,
        (0, f) => {
            // Subnormal: value = f * 2^-24.
            let v = f as f32 * (1.0 / 16_777_216.0);
            return if sign != 0 { -v } else { v };
        }
        (0x1f, f) => sign | 0x7f80_0000 | (f << 13),
        (e, f) => sign | ((e + 127 - 15) << 23) | (f << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_precision_conversion() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 5.960_464_5e-8);
        assert!(f16_to_f32(0x7c00).is_infinite());
        assert_eq!(f16_to_f32(0x3555), 0.333_251_95);
    }
}
