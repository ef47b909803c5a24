//! Bad input gets a clear error, never a panic: damaged images and weight files, weight files
//! that do not match the model, inputs of the wrong size or with NaN.

use std::collections::HashMap;
use std::path::Path;

use asolv_encoders::burn::tensor::{Device, Tensor, TensorData};
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::head::HeadConfig;
use asolv_encoders::preprocess::load_image;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::slots::solv::Solv;
use asolv_encoders::weights::{ParamLoader, expected_params};
use asolv_encoders::{AsolvEncoder, EncoderError};
use asolv_formats::{HostTensor, StateDict, safetensors_io};

fn tiny_backbone() -> DinoV2Config {
    DinoV2Config { embed_dim: 64, depth: 1, num_heads: 1, ..DinoV2Config::vit_s14() }
}

fn tiny_slots() -> SlotConfig {
    SlotConfig { slot_dim: 16, input_dim: 64, decoder_hidden: 32, target_dim: 64, ..SlotConfig::solv() }
}

/// A state dict with every parameter `build` asks for, filled with small positive values
/// (positive because SOLV divides by `S_s`).
fn dict_for(build: impl FnOnce(&mut ParamLoader)) -> StateDict {
    let mut d = StateDict::default();
    for (i, (name, shape)) in expected_params(build).into_iter().enumerate() {
        let n = shape.iter().product();
        d.insert(name, HostTensor::f32(shape, (0..n).map(|j| (((i * 7 + j) % 13) as f32 + 1.0) * 0.01).collect()));
    }
    d
}

fn write(dir: &Path, name: &str, d: &StateDict) -> std::path::PathBuf {
    let p = dir.join(name);
    safetensors_io::write(&p, d, HashMap::new()).unwrap();
    p
}

fn files(dir: &Path) -> (StateDict, StateDict) {
    let b = tiny_backbone();
    let s = tiny_slots();
    let dino = dict_for(|l| {
        DinoV2::load(l, &b);
    });
    let solv = dict_for(|l| {
        Solv::load(l, &s);
    });
    write(dir, "dino.safetensors", &dino);
    write(dir, "solv.safetensors", &solv);
    (dino, solv)
}

fn build(dir: &Path) -> Result<AsolvEncoder, EncoderError> {
    AsolvEncoder::from_files(&dir.join("dino.safetensors"), &dir.join("solv.safetensors"), HeadConfig::default(), &Device::flex())
}

#[test]
fn well_formed_files_load_and_encode() {
    let dir = tempfile::tempdir().unwrap();
    files(dir.path());
    let enc = build(dir.path()).unwrap();
    assert_eq!(enc.config().input_size(), (336, 504));
    let frame = image::RgbImage::from_pixel(64, 48, image::Rgb([10, 200, 30]));
    let out = enc.encode_images(&[frame.clone(), frame]).unwrap();
    assert_eq!(out.representation.dims(), [2, 4 * (16 + 100)]);
}

#[test]
fn missing_unexpected_and_mis_shaped_keys_are_listed_with_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let (mut dino, _) = files(dir.path());
    dino.tensors.remove("blocks.0.norm1.bias");
    dino.insert("blocks.0.extra", HostTensor::f32(vec![3, 2], vec![0.0; 6]));
    dino.insert("blocks.0.mlp.fc2.bias", HostTensor::f32(vec![65], vec![0.0; 65]));
    write(dir.path(), "dino.safetensors", &dino);
    let err = build(dir.path()).err().expect("mismatched weights must not load").to_string();
    assert!(err.contains("missing     blocks.0.norm1.bias (expected shape [64])"), "{err}");
    assert!(err.contains("unexpected  blocks.0.extra (shape [3, 2])"), "{err}");
    assert!(err.contains("mis-shaped  blocks.0.mlp.fc2.bias: expected [64], found [65]"), "{err}");
}

#[test]
fn wrong_file_for_the_slot_model_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    files(dir.path());
    std::fs::copy(dir.path().join("dino.safetensors"), dir.path().join("solv.safetensors")).unwrap();
    let err = build(dir.path()).err().expect("a DINOv2 file is not a SOLV checkpoint").to_string();
    assert!(err.contains("not a SOLV state dict"), "{err}");
}

#[test]
fn truncated_and_garbage_weight_files_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    files(dir.path());
    let p = dir.path().join("dino.safetensors");
    let bytes = std::fs::read(&p).unwrap();
    for cut in [bytes.len() - 1, bytes.len() / 2, 9, 3, 0] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        assert!(build(dir.path()).is_err(), "{cut} bytes loaded");
    }
    std::fs::write(&p, b"PK\x03\x04 this is not really a zip archive").unwrap();
    assert!(build(dir.path()).err().unwrap().to_string().contains("zip"));
}

#[test]
fn nan_weights_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let (mut dino, _) = files(dir.path());
    dino.insert("pos_embed", HostTensor::f32(vec![1, 1370, 64], vec![f32::NAN; 1370 * 64]));
    write(dir.path(), "dino.safetensors", &dino);
    let err = build(dir.path()).err().unwrap().to_string();
    assert!(err.contains("pos_embed: holds NaN"), "{err}");
}

#[test]
fn undecodable_image_names_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("broken.png");
    std::fs::write(&p, b"\x89PNG\r\n\x1a\n truncated").unwrap();
    let err = load_image(&p).err().unwrap().to_string();
    assert!(err.contains("broken.png") && err.contains("decode"), "{err}");
    let missing = load_image(&dir.path().join("nope.jpg")).err().unwrap().to_string();
    assert!(missing.contains("nope.jpg"), "{missing}");
}

#[test]
fn wrong_input_size_and_nan_input_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    files(dir.path());
    let enc = build(dir.path()).unwrap();
    let device = Device::flex();
    let wrong = Tensor::<4>::zeros([1, 3, 224, 224], &device);
    let err = enc.forward(wrong).err().unwrap().to_string();
    assert!(err.contains("[3, 224, 224]") && err.contains("[3, 336, 504]"), "{err}");
    let mut v = vec![0.0f32; 3 * 336 * 504];
    v[1000] = f32::NAN;
    let nan = Tensor::<4>::from_data(TensorData::new(v, [1, 3, 336, 504]), &device);
    assert!(matches!(enc.forward(nan), Err(EncoderError::NonFinite(_))));
}

#[test]
fn impossible_slot_count_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    files(dir.path());
    let head = HeadConfig { k: 9, ..Default::default() };
    let err = AsolvEncoder::from_files(&dir.path().join("dino.safetensors"), &dir.path().join("solv.safetensors"), head, &Device::flex())
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("cannot merge 8 slots into 9"), "{err}");
}

#[test]
fn a_dinov2_file_whose_sizes_break_a_rule_names_the_rule() {
    let config = DinoV2Config { embed_dim: 96, depth: 2, num_heads: 4, ..DinoV2Config::vit_s14() };
    let mut weights = dict_for(|l| {
        DinoV2::load(l, &config);
    });
    // 96 wide: official DINOv2 files carry no head count, and all have 64-wide heads.
    let e = DinoV2Config::infer(&weights).unwrap_err();
    assert!(e.contains("width 96 is not a multiple of 64") && e.contains("backbone_config"), "{e}");
    // With that metadata the same tensors are read.
    weights.info.insert("backbone_config".into(), serde_json::to_value(config).unwrap());
    assert_eq!(DinoV2Config::of(&weights).unwrap(), config);
    // No blocks, or an MLP that is not a whole multiple of the width.
    let mut no_blocks = StateDict::default();
    let mut odd_mlp = StateDict::default();
    let wide = DinoV2Config { embed_dim: 128, depth: 1, num_heads: 2, ..DinoV2Config::vit_s14() };
    for (name, t) in dict_for(|l| {
        DinoV2::load(l, &wide);
    })
    .tensors
    {
        if !name.starts_with("blocks.") {
            no_blocks.insert(name.clone(), t.clone());
        }
        let t = if name == "blocks.0.mlp.fc1.weight" { HostTensor::f32(vec![200, 128], vec![0.01; 200 * 128]) } else { t };
        odd_mlp.insert(name, t);
    }
    let e = DinoV2Config::infer(&no_blocks).unwrap_err();
    assert!(e.contains("at least one block"), "{e}");
    let e = DinoV2Config::infer(&odd_mlp).unwrap_err();
    assert!(e.contains("MLP width 200") && e.contains("multiple of the width 128"), "{e}");
}
