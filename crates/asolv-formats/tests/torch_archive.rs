//! PyTorch archives built here byte by byte (the layout `torch.save` writes), so the reader is
//! tested on exactly the structures it must accept and reject, without PyTorch.

use std::io::Write;
use std::path::{Path, PathBuf};

use asolv_formats::{FormatError, StateDict};

/// Pickle opcodes for the pieces of a `torch.save` object graph.
struct P(Vec<u8>);

impl P {
    fn new() -> Self {
        P(b"\x80\x02".to_vec())
    }
    fn op(mut self, b: &[u8]) -> Self {
        self.0.extend_from_slice(b);
        self
    }
    fn s(mut self, text: &str) -> Self {
        self.0.push(b'X');
        self.0.extend_from_slice(&(text.len() as u32).to_le_bytes());
        self.0.extend_from_slice(text.as_bytes());
        self
    }
    fn int(mut self, v: i32) -> Self {
        self.0.push(b'J');
        self.0.extend_from_slice(&v.to_le_bytes());
        self
    }
    fn global(self, module: &str, name: &str) -> Self {
        self.op(format!("c{module}\n{name}\n").as_bytes())
    }
    /// `_rebuild_tensor_v2(storage(key, numel), offset, size, stride, False, OrderedDict())`
    fn tensor(self, key: &str, numel: i32, offset: i32, size: [i32; 2], stride: [i32; 2]) -> Self {
        self.global("torch._utils", "_rebuild_tensor_v2")
            .op(b"((")
            .s("storage")
            .global("torch", "FloatStorage")
            .s(key)
            .s("cpu")
            .int(numel)
            .op(b"tQ")
            .int(offset)
            .int(size[0])
            .int(size[1])
            .op(b"\x86")
            .int(stride[0])
            .int(stride[1])
            .op(b"\x86\x89")
            .global("collections", "OrderedDict")
            .op(b")RtR")
    }
}

fn archive(dir: &Path, pickle: &[u8], storages: &[(&str, Vec<f32>)]) -> PathBuf {
    let path = dir.join("model.pth");
    let mut z = zip::ZipWriter::new(std::fs::File::create(&path).unwrap());
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    z.start_file("model/data.pkl", opts).unwrap();
    z.write_all(pickle).unwrap();
    z.start_file("model/byteorder", opts).unwrap();
    z.write_all(b"little").unwrap();
    for (key, values) in storages {
        z.start_file(format!("model/data/{key}"), opts).unwrap();
        for v in values {
            z.write_all(&v.to_le_bytes()).unwrap();
        }
    }
    z.finish().unwrap();
    path
}

fn state_dict_with(tensor: P) -> Vec<u8> {
    // {'w': tensor}
    let p = P(tensor.0);
    P::new().op(b"}(").s("w").op(&p.0[2..]).op(b"u.").0
}

fn storage() -> Vec<(&'static str, Vec<f32>)> {
    vec![("0", vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0])]
}

#[test]
fn strided_tensor_is_read_in_logical_order() {
    let dir = tempfile::tempdir().unwrap();
    let p = archive(dir.path(), &state_dict_with(P::new().tensor("0", 6, 2, [2, 2], [1, 2])), &storage());
    let d = StateDict::load(&p).unwrap();
    let w = d.get("w").unwrap();
    assert_eq!(w.shape, vec![2, 2]);
    // element [i, j] = storage[2 + i + 2j]
    assert_eq!(w.as_f32().unwrap(), &[2.0, 4.0, 3.0, 5.0]);
}

#[test]
fn checkpoint_dict_yields_model_weights_and_plain_metadata() {
    let dir = tempfile::tempdir().unwrap();
    let tensor = P::new().tensor("0", 6, 0, [2, 3], [3, 1]);
    // {'model': {'module.w': t}, 'epoch': 3, 'args': argparse.Namespace(num_slots=8)}
    let pickle = P::new()
        .op(b"}(")
        .s("model")
        .op(b"}(")
        .s("module.w")
        .op(&tensor.0[2..])
        .op(b"u")
        .s("epoch")
        .int(3)
        .s("args")
        .global("argparse", "Namespace")
        .op(b")\x81}(")
        .s("num_slots")
        .int(8)
        .op(b"ubu.")
        .0;
    let p = archive(dir.path(), &pickle, &storage());
    let d = StateDict::load(&p).unwrap().strip_prefix("module.");
    assert_eq!(d.get("w").unwrap().shape, vec![2, 3]);
    assert_eq!(d.info["epoch"], 3);
    assert_eq!(d.info["args"]["state"]["num_slots"], 8);
    assert_eq!(d.info["args"]["__class__"], "argparse.Namespace");
}

#[test]
fn out_of_bounds_views_and_missing_storages_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    // Offset 4 + strides reach element 7 of a 6-element storage.
    let p = archive(dir.path(), &state_dict_with(P::new().tensor("0", 6, 4, [2, 2], [1, 2])), &storage());
    let e = StateDict::load(&p).unwrap_err().to_string();
    assert!(e.contains("w") && e.contains("past the storage"), "{e}");
    let p = archive(dir.path(), &state_dict_with(P::new().tensor("9", 6, 0, [2, 2], [2, 1])), &storage());
    assert!(StateDict::load(&p).unwrap_err().to_string().contains("data/9 is missing"));
    let p = archive(dir.path(), &state_dict_with(P::new().tensor("0", 6, 0, [-1, 2], [2, 1])), &storage());
    assert!(StateDict::load(&p).unwrap_err().to_string().contains("non-size"));
}

#[test]
fn hostile_globals_are_never_called() {
    let dir = tempfile::tempdir().unwrap();
    // {'w': os.system('touch PWNED')} inside an otherwise valid archive.
    let marker = dir.path().join("PWNED");
    let pickle = P::new()
        .op(b"}(")
        .s("w")
        .global("os", "system")
        .op(b"(")
        .s(&format!("touch {}", marker.display()))
        .op(b"tRu.")
        .0;
    let p = archive(dir.path(), &pickle, &[]);
    let d = StateDict::load(&p).unwrap();
    assert!(d.tensors.is_empty());
    assert!(!marker.exists());
}

#[test]
fn damaged_archives_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = archive(dir.path(), &state_dict_with(P::new().tensor("0", 6, 0, [2, 3], [3, 1])), &storage());
    let bytes = std::fs::read(&p).unwrap();
    for cut in [bytes.len() - 10, bytes.len() / 2, 4] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        assert!(StateDict::load(&p).is_err(), "{cut} bytes loaded");
    }
    // A truncated pickle inside a well-formed zip.
    let pickle = state_dict_with(P::new().tensor("0", 6, 0, [2, 3], [3, 1]));
    let p = archive(dir.path(), &pickle[..pickle.len() - 5], &storage());
    assert!(matches!(StateDict::load(&p), Err(FormatError::Pickle { .. })));
    let p = dir.path().join("empty.pth");
    std::fs::write(&p, b"").unwrap();
    assert!(matches!(StateDict::load(&p), Err(FormatError::UnknownFormat { .. })));
}

/// `torch.jit.save` pickles the module itself: `__torch__.Outer()` whose BUILD state holds its
/// attributes, tensors and submodules alike.
#[test]
fn torchscript_modules_flatten_to_state_dict_names() {
    let dir = tempfile::tempdir().unwrap();
    let tensor = P::new().tensor("0", 6, 0, [2, 3], [3, 1]);
    // Outer{training: False, visual: Inner{proj: t, training: False}, scale: t}
    let pickle = P::new()
        .global("__torch__", "Outer")
        .op(b")\x81}(")
        .s("training")
        .op(b"\x89")
        .s("visual")
        .global("__torch__.model", "Inner")
        .op(b")\x81}(")
        .s("proj")
        .op(&tensor.0[2..])
        .s("training")
        .op(b"\x89ub")
        .s("scale")
        .op(&tensor.0[2..])
        .op(b"ub.")
        .0;
    let d = StateDict::load(&archive(dir.path(), &pickle, &storage())).unwrap();
    assert_eq!(d.tensors.keys().collect::<Vec<_>>(), ["scale", "visual.proj"]);
    assert_eq!(d.get("visual.proj").unwrap().shape, vec![2, 3]);
}

#[test]
fn a_torchscript_module_containing_itself_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    // m = __torch__.M(); m.__dict__ = {'child': m}: memo lets a file build a cycle.
    let pickle = P::new().global("__torch__", "M").op(b")\x81q\x00}(").s("child").op(b"h\x00ub.").0;
    let e = StateDict::load(&archive(dir.path(), &pickle, &[])).unwrap_err();
    assert!(matches!(e, FormatError::Torch(ref m) if m.contains("nested deeper")), "{e}");
}
