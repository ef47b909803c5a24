//! NumPy arrays inside pickles (TOTO's datasets and `init_positions.pickle`), read from the
//! safe pickle reader's recorded calls: `numpy.core.multiarray._reconstruct(ndarray, (0,), b'b')`
//! whose `BUILD` state is `(version, shape, dtype, fortran_order, raw bytes)`.

use crate::FormatError;
use crate::pickle::Value;

/// A numeric array, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    pub shape: Vec<usize>,
    pub data: NdData,
}

#[derive(Debug, Clone, PartialEq)]
pub enum NdData {
    F64(Vec<f64>),
    I64(Vec<i64>),
    U8(Vec<u8>),
}

impl NdArray {
    /// Values as f64 (integers converted).
    pub fn to_f64(&self) -> Vec<f64> {
        match &self.data {
            NdData::F64(v) => v.clone(),
            NdData::I64(v) => v.iter().map(|&x| x as f64).collect(),
            NdData::U8(v) => v.iter().map(|&x| x as f64).collect(),
        }
    }
}

fn err<T>(msg: impl Into<String>) -> Result<T, FormatError> {
    Err(FormatError::Pickle { offset: 0, reason: msg.into() })
}

/// The array a pickled value describes; `Ok(None)` when it is plain data other than an ndarray
/// (a list, a number), an error naming the callable when it is a call to anything else.
pub fn ndarray(value: &Value) -> Result<Option<NdArray>, FormatError> {
    let refused = || Err(FormatError::Unexpected(value.unexpected("not an ndarray")));
    if matches!(value, Value::Global { .. }) {
        return refused();
    }
    let Some((module, name)) = value.class() else { return Ok(None) };
    if !matches!(module.as_str(), "numpy.core.multiarray" | "numpy._core.multiarray") || name != "_reconstruct" {
        return refused();
    }
    let Value::Object(obj) = value else { return Ok(None) };
    let obj = obj.borrow();
    let Some(state) = obj.state.as_ref().and_then(Value::items) else {
        return err("ndarray without state");
    };
    let [_, shape, dtype, fortran, raw] = &state[..] else {
        return err("ndarray state is not (version, shape, dtype, fortran, data)");
    };
    let shape: Vec<usize> = shape
        .items()
        .unwrap_or_default()
        .iter()
        .map(|d| d.as_int().and_then(|x| usize::try_from(x).ok()))
        .collect::<Option<_>>()
        .ok_or_else(|| FormatError::Pickle { offset: 0, reason: "ndarray shape holds a non-size".into() })?;
    if fortran.as_int() != Some(0) {
        return err("Fortran-ordered arrays are not supported");
    }
    let (kind, order) = dtype_of(dtype)?;
    let raw = raw_bytes(raw)?;
    let n = shape.iter().try_fold(1usize, |a, &b| a.checked_mul(b)).ok_or_else(|| FormatError::Pickle { offset: 0, reason: "ndarray size overflows".into() })?;
    if order == '>' {
        return err("big-endian arrays are not supported");
    }
    let width = match kind.as_str() {
        "f8" | "i8" => 8,
        "f4" | "i4" => 4,
        "u1" | "b1" => 1,
        k => return err(format!("unsupported dtype {k}")),
    };
    if raw.len() != n * width {
        return err(format!("ndarray of shape {shape:?} and dtype {kind} needs {} bytes, has {}", n * width, raw.len()));
    }
    let data = match kind.as_str() {
        "f8" => NdData::F64(raw.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect()),
        "f4" => NdData::F64(raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect()),
        "i8" => NdData::I64(raw.chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().unwrap())).collect()),
        "i4" => NdData::I64(raw.chunks_exact(4).map(|c| i32::from_le_bytes(c.try_into().unwrap()) as i64).collect()),
        _ => NdData::U8(raw),
    };
    Ok(Some(NdArray { shape, data }))
}

/// An array's data: bytes (protocol 3+), or a Latin-1 string, as Python 2 pickles (read with
/// `encoding='latin1'`) and protocol-2 pickles (`_codecs.encode(s, 'latin1')`) hold it.
fn raw_bytes(raw: &Value) -> Result<Vec<u8>, FormatError> {
    let latin1 = |s: &str| -> Result<Vec<u8>, FormatError> {
        s.chars()
            .map(|c| u8::try_from(c as u32).map_err(|_| FormatError::Pickle { offset: 0, reason: "ndarray data string is not Latin-1".into() }))
            .collect()
    };
    match raw {
        Value::Bytes(b) => Ok(b.clone()),
        Value::Str(s) => latin1(s),
        Value::Object(o) => {
            let o = o.borrow();
            match (o.module.as_str(), o.name.as_str(), &o.args[..]) {
                ("_codecs", "encode", [Value::Str(s), Value::Str(enc)]) if enc == "latin1" || enc == "latin-1" => latin1(s),
                _ => err(format!("ndarray data is {}.{}(...), not raw bytes", o.module, o.name)),
            }
        }
        _ => err("ndarray data is not raw bytes (object arrays are not supported)"),
    }
}

/// `numpy.dtype('f8', False, True)` with state `(3, '<', ...)` -> ("f8", '<').
fn dtype_of(dtype: &Value) -> Result<(String, char), FormatError> {
    let Value::Object(d) = dtype else { return err("ndarray dtype is not a numpy.dtype") };
    let d = d.borrow();
    if d.name != "dtype" {
        return err(format!("ndarray dtype is {}.{}", d.module, d.name));
    }
    let kind = d.args.first().and_then(Value::as_str).ok_or_else(|| FormatError::Pickle { offset: 0, reason: "dtype without a type code".into() })?;
    let order = d
        .state
        .as_ref()
        .and_then(Value::items)
        .and_then(|s| s.get(1).and_then(|o| o.as_str().and_then(|c| c.chars().next())))
        .unwrap_or('<');
    // Single-byte types are stored with order '|'.
    Ok((kind.to_string(), if order == '|' { '<' } else { order }))
}

/// An array, or a list of equally shaped arrays stacked along a new first axis.
pub fn stacked(value: &Value) -> Result<NdArray, FormatError> {
    if let Some(a) = ndarray(value)? {
        return Ok(a);
    }
    let Some(items) = value.items() else { return Err(FormatError::Unexpected(value.unexpected("neither an ndarray nor a list of them"))) };
    let arrays: Vec<NdArray> = items
        .iter()
        .map(|v| ndarray(v)?.ok_or_else(|| FormatError::Pickle { offset: 0, reason: "list item is not an ndarray".into() }))
        .collect::<Result<_, _>>()?;
    let Some(first) = arrays.first() else { return err("empty list of arrays") };
    if arrays.iter().any(|a| a.shape != first.shape) {
        return err("arrays in the list differ in shape");
    }
    let mut shape = vec![arrays.len()];
    shape.extend(&first.shape);
    Ok(NdArray { shape, data: NdData::F64(arrays.iter().flat_map(NdArray::to_f64).collect()) })
}
