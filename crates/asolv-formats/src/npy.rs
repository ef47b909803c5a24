//! NumPy `.npy` (format 1.0): what asolv hands users (f32 representations, f64 trajectories),
//! and reads back.

use std::path::Path;

use crate::{FormatError, HostTensor};

/// Element types written to `.npy`, little-endian.
pub trait NpyElement: Copy {
    const DESCR: &'static str;
    fn put(self, out: &mut Vec<u8>);
}

impl NpyElement for f32 {
    const DESCR: &'static str = "<f4";
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for f64 {
    const DESCR: &'static str = "<f8";
    fn put(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for u8 {
    const DESCR: &'static str = "|u1";
    fn put(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

/// Encodes a C-order array.
pub fn encode<T: NpyElement>(shape: &[usize], data: &[T]) -> Vec<u8> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_str = match dims.len() {
        1 => format!("({},)", dims[0]),
        _ => format!("({})", dims.join(", ")),
    };
    let mut header = format!("{{'descr': '{}', 'fortran_order': False, 'shape': {shape_str}, }}", T::DESCR);
    // Magic (6) + version (2) + length (2) + header + '\n' is padded to a multiple of 64.
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + data.len() * 4);
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for x in data {
        x.put(&mut out);
    }
    out
}

pub fn write<T: NpyElement>(path: &Path, shape: &[usize], data: &[T]) -> Result<(), FormatError> {
    crate::write_atomic(path, &encode(shape, data))
}

/// Reads a little-endian C-order `.npy` of f32 or f64 (as f64).
pub fn read_f64(path: &Path) -> Result<(Vec<usize>, Vec<f64>), FormatError> {
    let (shape, descr, body) = read_raw(path)?;
    let data = match descr.as_str() {
        "<f8" => body.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().unwrap())).collect(),
        "<f4" => body.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap()) as f64).collect(),
        d => return Err(FormatError::Npy(format!("{}: dtype {d} is not f32/f64", path.display()))),
    };
    Ok((shape, data))
}

/// Reads a C-order `.npy` of bytes (frames).
pub fn read_u8(path: &Path) -> Result<(Vec<usize>, Vec<u8>), FormatError> {
    let (shape, descr, body) = read_raw(path)?;
    if descr != "|u1" {
        return Err(FormatError::Npy(format!("{}: dtype {descr}, expected |u1", path.display())));
    }
    Ok((shape, body))
}

/// Reads a `.npy` holding little-endian f32 in C order.
pub fn read_f32(path: &Path) -> Result<HostTensor, FormatError> {
    let (shape, descr, body) = read_raw(path)?;
    if descr != "<f4" {
        return Err(FormatError::Npy(format!("{}: dtype {descr}, expected <f4", path.display())));
    }
    let data = body.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    Ok(HostTensor::f32(shape, data))
}

/// Shape, dtype descriptor and data bytes (length checked against the shape).
fn read_raw(path: &Path) -> Result<(Vec<usize>, String, Vec<u8>), FormatError> {
    let bytes = std::fs::read(path).map_err(|e| FormatError::io(path, e))?;
    let bad = |m: &str| FormatError::Npy(format!("{}: {m}", path.display()));
    if bytes.len() < 10 || &bytes[..6] != b"\x93NUMPY" {
        return Err(bad("no .npy magic"));
    }
    let (hlen, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 if bytes.len() >= 12 => (u32::from_le_bytes(bytes[8..12].try_into().unwrap()) as usize, 12),
        _ => return Err(bad("unsupported version")),
    };
    let header = bytes.get(start..start + hlen).ok_or_else(|| bad("truncated header"))?;
    let header = std::str::from_utf8(header).map_err(|_| bad("header is not text"))?;
    if header.contains("'fortran_order': True") {
        return Err(bad("only C order is supported"));
    }
    let descr = header
        .split("'descr': '")
        .nth(1)
        .and_then(|s| s.split('\'').next())
        .ok_or_else(|| bad("no dtype in header"))?
        .to_string();
    let width = match descr.as_str() {
        "<f4" => 4,
        "<f8" => 8,
        "|u1" => 1,
        d => return Err(bad(&format!("unsupported dtype {d}"))),
    };
    let shape_txt = header
        .split("'shape': (")
        .nth(1)
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| bad("no shape in header"))?;
    let shape: Vec<usize> = shape_txt
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| bad("bad shape")))
        .collect::<Result<_, _>>()?;
    let body = &bytes[start + hlen..];
    let needed = shape.iter().try_fold(width, |a: usize, &d| a.checked_mul(d)).ok_or_else(|| bad("shape overflows"))?;
    if body.len() != needed {
        return Err(bad(&format!("shape {shape:?} needs {needed} bytes of data, found {}", body.len())));
    }
    Ok((shape, descr, body.to_vec()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_header_alignment() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        write(&p, &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, -6.5]).unwrap();
        let bytes = std::fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        let t = read_f32(&p).unwrap();
        assert_eq!(t.shape, vec![2, 3]);
        assert_eq!(t.as_f32().unwrap()[5], -6.5);
    }

    #[test]
    fn f64_round_trip_keeps_every_bit() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("b.npy");
        let v = [0.1f64, -1e-300, std::f64::consts::PI];
        write(&p, &[3], &v).unwrap();
        assert_eq!(read_f64(&p).unwrap(), (vec![3], v.to_vec()));
        assert!(read_f32(&p).is_err(), "f64 data is not read as f32");
    }

    #[test]
    fn u8_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.npy");
        let v: Vec<u8> = (0..24).collect();
        write(&p, &[2, 2, 2, 3], &v).unwrap();
        assert_eq!(read_u8(&p).unwrap(), (vec![2, 2, 2, 3], v));
        assert!(read_f64(&p).is_err());
    }

    #[test]
    fn truncated_file_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.npy");
        let mut bytes = encode(&[4], &[1.0f32; 4]);
        bytes.truncate(bytes.len() - 3);
        std::fs::write(&p, bytes).unwrap();
        assert!(read_f32(&p).is_err());
    }
}
