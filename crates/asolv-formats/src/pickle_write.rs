//! Writing pickles that Python's `pickle.load` (with NumPy) reads as plain data: lists, dicts
//! with string keys, strings, numbers and NumPy arrays — what TOTO's dataset files hold.
//!
//! Protocol 4 (Python >= 3.4), no memo. Arrays are written as NumPy itself pickles them:
//! `numpy.core.multiarray._reconstruct(numpy.ndarray, (0,), b'b')` then `BUILD` with
//! `(1, shape, dtype, False, raw bytes)`. `numpy.core` (not `numpy._core`) so that both NumPy 1
//! and NumPy 2 load the file.

use std::path::Path;

use crate::{AtomicFile, FormatError};
use crate::numpy_pickle::{NdArray, NdData};

/// A value to pickle.
#[derive(Debug, Clone, PartialEq)]
pub enum Pickled {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    List(Vec<Pickled>),
    /// A dict with string keys, in this order.
    Dict(Vec<(String, Pickled)>),
    Array(NdArray),
}

const PROTO: u8 = 0x80;
const STOP: u8 = b'.';
const MARK: u8 = b'(';
const EMPTY_LIST: u8 = b']';
const EMPTY_DICT: u8 = b'}';
const EMPTY_TUPLE: u8 = b')';
const APPENDS: u8 = b'e';
const SETITEMS: u8 = b'u';
const TUPLE: u8 = b't';
const NONE: u8 = b'N';
const NEWTRUE: u8 = 0x88;
const NEWFALSE: u8 = 0x89;
const BININT: u8 = b'J';
const LONG1: u8 = 0x8a;
const BINFLOAT: u8 = b'G';
const SHORT_BINUNICODE: u8 = 0x8c;
const BINUNICODE: u8 = b'X';
const SHORT_BINBYTES: u8 = b'C';
const BINBYTES: u8 = b'B';
const BINBYTES8: u8 = 0x8e;
const GLOBAL: u8 = b'c';
const REDUCE: u8 = b'R';
const BUILD: u8 = b'b';
const TUPLE1: u8 = 0x85;
const TUPLE3: u8 = 0x87;

/// Items per `APPENDS`/`SETITEMS` batch, as CPython's pickler does (keeps the stack small).
const BATCH: usize = 1000;

/// The bytes of `value` pickled.
pub fn to_bytes(value: &Pickled) -> Vec<u8> {
    let mut out = vec![PROTO, 4];
    put(value, &mut out);
    out.push(STOP);
    out
}

/// A pickled list written item by item (one trajectory in memory at a time), atomically: the
/// file appears only on [`ListFile::finish`], and an export that fails part-way leaves nothing.
pub struct ListFile {
    out: AtomicFile,
    in_batch: usize,
}

impl ListFile {
    pub fn create(path: &Path) -> Result<Self, FormatError> {
        let mut out = AtomicFile::create(path)?;
        out.write_all(&[PROTO, 4, EMPTY_LIST, MARK])?;
        Ok(ListFile { out, in_batch: 0 })
    }

    pub fn push(&mut self, item: &Pickled) -> Result<(), FormatError> {
        let mut bytes = Vec::new();
        put(item, &mut bytes);
        self.in_batch += 1;
        if self.in_batch == BATCH {
            bytes.extend_from_slice(&[APPENDS, MARK]);
            self.in_batch = 0;
        }
        self.out.write_all(&bytes)
    }

    pub fn finish(mut self) -> Result<(), FormatError> {
        self.out.write_all(&[APPENDS, STOP])?;
        self.out.commit()
    }
}

fn put(value: &Pickled, out: &mut Vec<u8>) {
    match value {
        Pickled::None => out.push(NONE),
        Pickled::Bool(b) => out.push(if *b { NEWTRUE } else { NEWFALSE }),
        Pickled::Int(i) => put_int(*i, out),
        Pickled::Float(f) => {
            out.push(BINFLOAT);
            out.extend_from_slice(&f.to_be_bytes());
        }
        Pickled::Str(s) => put_str(s, out),
        Pickled::List(items) => {
            out.push(EMPTY_LIST);
            for chunk in items.chunks(BATCH) {
                out.push(MARK);
                chunk.iter().for_each(|v| put(v, out));
                out.push(APPENDS);
            }
        }
        Pickled::Dict(items) => {
            out.push(EMPTY_DICT);
            for chunk in items.chunks(BATCH) {
                out.push(MARK);
                for (k, v) in chunk {
                    put_str(k, out);
                    put(v, out);
                }
                out.push(SETITEMS);
            }
        }
        Pickled::Array(a) => put_array(a, out),
    }
}

fn put_int(i: i64, out: &mut Vec<u8>) {
    if let Ok(small) = i32::try_from(i) {
        out.push(BININT);
        out.extend_from_slice(&small.to_le_bytes());
    } else {
        // Two's complement, little-endian, 8 bytes (always enough for an i64).
        out.extend_from_slice(&[LONG1, 8]);
        out.extend_from_slice(&i.to_le_bytes());
    }
}

fn put_str(s: &str, out: &mut Vec<u8>) {
    if s.len() < 256 {
        out.extend_from_slice(&[SHORT_BINUNICODE, s.len() as u8]);
    } else {
        out.push(BINUNICODE);
        out.extend_from_slice(&(s.len() as u32).to_le_bytes());
    }
    out.extend_from_slice(s.as_bytes());
}

fn put_bytes(b: &[u8], out: &mut Vec<u8>) {
    if b.len() < 256 {
        out.extend_from_slice(&[SHORT_BINBYTES, b.len() as u8]);
    } else if let Ok(n) = u32::try_from(b.len()) {
        out.push(BINBYTES);
        out.extend_from_slice(&n.to_le_bytes());
    } else {
        out.push(BINBYTES8);
        out.extend_from_slice(&(b.len() as u64).to_le_bytes());
    }
    out.extend_from_slice(b);
}

fn put_global(module: &str, name: &str, out: &mut Vec<u8>) {
    out.push(GLOBAL);
    out.extend_from_slice(format!("{module}\n{name}\n").as_bytes());
}

fn put_array(a: &NdArray, out: &mut Vec<u8>) {
    let (code, order, raw): (&str, &str, Vec<u8>) = match &a.data {
        NdData::F64(v) => ("f8", "<", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        NdData::I64(v) => ("i8", "<", v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        NdData::U8(v) => ("u1", "|", v.clone()),
    };
    // _reconstruct(ndarray, (0,), b'b')
    put_global("numpy.core.multiarray", "_reconstruct", out);
    put_global("numpy", "ndarray", out);
    put_int(0, out);
    out.push(TUPLE1);
    put_bytes(b"b", out);
    out.push(TUPLE3);
    out.push(REDUCE);
    // BUILD state: (1, shape, dtype, False, raw)
    out.push(MARK);
    put_int(1, out);
    if a.shape.is_empty() {
        out.push(EMPTY_TUPLE);
    } else {
        out.push(MARK);
        a.shape.iter().for_each(|&d| put_int(d as i64, out));
        out.push(TUPLE);
    }
    // dtype(code, False, True) with state (3, order, None, None, None, -1, -1, 0)
    put_global("numpy", "dtype", out);
    put_str(code, out);
    out.push(NEWFALSE);
    out.push(NEWTRUE);
    out.push(TUPLE3);
    out.push(REDUCE);
    out.push(MARK);
    put_int(3, out);
    put_str(order, out);
    out.extend_from_slice(&[NONE, NONE, NONE]);
    put_int(-1, out);
    put_int(-1, out);
    put_int(0, out);
    out.push(TUPLE);
    out.push(BUILD);
    out.push(NEWFALSE);
    put_bytes(&raw, out);
    out.push(TUPLE);
    out.push(BUILD);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::numpy_pickle::{ndarray, stacked};
    use crate::pickle::{Value, parse};

    #[test]
    fn scalars_and_containers_read_back() {
        let v = Pickled::Dict(vec![
            ("s".into(), Pickled::Str("é".repeat(200))),
            ("i".into(), Pickled::Int(-5)),
            ("big".into(), Pickled::Int(i64::MIN)),
            ("f".into(), Pickled::Float(0.1)),
            ("l".into(), Pickled::List((0..2500).map(Pickled::Int).collect())),
            ("n".into(), Pickled::None),
            ("b".into(), Pickled::Bool(true)),
        ]);
        let back = parse(&to_bytes(&v)).unwrap();
        assert_eq!(back.get("s").unwrap().as_str(), Some("é".repeat(200).as_str()));
        assert_eq!(back.get("i").unwrap().as_int(), Some(-5));
        assert_eq!(back.get("big").unwrap().as_int(), Some(i64::MIN));
        assert!(matches!(back.get("f").unwrap(), Value::Float(f) if f == 0.1));
        let l = back.get("l").unwrap().items().unwrap();
        assert_eq!(l.len(), 2500);
        assert_eq!(l[2499].as_int(), Some(2499));
        assert!(matches!(back.get("n").unwrap(), Value::None));
        assert_eq!(back.get("b").unwrap().as_int(), Some(1));
    }

    #[test]
    fn arrays_read_back_with_shape_and_type() {
        let arrays = [
            NdArray { shape: vec![2, 3], data: NdData::F64(vec![1.0, -2.5, 3.0, f64::MAX, 0.0, 1e-300]) },
            NdArray { shape: vec![4], data: NdData::I64(vec![1, -1, i64::MAX, 0]) },
            NdArray { shape: vec![1, 2, 2, 3], data: NdData::U8((0..12).collect()) },
            NdArray { shape: vec![], data: NdData::F64(vec![7.0]) },
        ];
        for a in arrays {
            let back = parse(&to_bytes(&Pickled::Array(a.clone()))).unwrap();
            assert_eq!(ndarray(&back).unwrap(), Some(a));
        }
        let list = Pickled::List(vec![
            Pickled::Array(NdArray { shape: vec![2], data: NdData::F64(vec![1.0, 2.0]) }),
            Pickled::Array(NdArray { shape: vec![2], data: NdData::F64(vec![3.0, 4.0]) }),
        ]);
        let s = stacked(&parse(&to_bytes(&list)).unwrap()).unwrap();
        assert_eq!((s.shape.clone(), s.to_f64()), (vec![2, 2], vec![1.0, 2.0, 3.0, 4.0]));
    }

    #[test]
    fn a_streamed_list_equals_the_list_pickled_at_once() {
        let dir = tempfile::tempdir().unwrap();
        for n in [0, 1, BATCH, BATCH + 1] {
            let items: Vec<Pickled> = (0..n as i64).map(Pickled::Int).collect();
            let path = dir.path().join(format!("{n}.pickle"));
            let mut file = ListFile::create(&path).unwrap();
            items.iter().for_each(|i| file.push(i).unwrap());
            file.finish().unwrap();
            let back = parse(&std::fs::read(&path).unwrap()).unwrap().items().unwrap();
            assert_eq!(back.iter().map(|v| v.as_int().unwrap()).collect::<Vec<_>>(), (0..n as i64).collect::<Vec<_>>());
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 4, "no temporary files left");
    }
}
