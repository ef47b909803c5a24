//! The Table I baselines against the original libraries' outputs: torchvision's ResNet
//! (ResNet-50's Bottleneck for resnet50 and MoCo, ResNet-18's BasicBlock for BYOL) and
//! open_clip's CLIP image tower, on narrow random-weight versions made by
//! `scripts/make_baseline_fixtures.py`, loaded from the file formats of the official releases.
//! DINOv2's CLS token is checked against the shared DINOv2 fixture.

use std::path::{Path, PathBuf};

use asolv_encoders::baselines::{Baseline, BaselineEncoder, ModelConfig};
use asolv_encoders::burn::tensor::{Device, Tensor, TensorData};
use asolv_encoders::conformance::relative_error;
use asolv_encoders::{Encoder, EncoderError};
use asolv_formats::{HostTensor, StateDict, safetensors_io};

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;

const TOLERANCE_REL: f64 = 1e-4;

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/baselines")
}

fn tensor4(t: &HostTensor, device: &Device) -> Tensor<4> {
    let shape: [usize; 4] = t.shape.clone().try_into().expect("rank 4");
    Tensor::from_data(TensorData::new(t.to_f32_vec(), shape), device)
}

fn rel_error(out: &[f32], reference: &[f32]) -> f64 {
    assert_eq!(out.len(), reference.len(), "output length");
    relative_error(out, reference)
}

/// Every baseline fixture: loads its weight file as the named baseline and compares the
/// embedding of its input images.
#[test]
fn baselines_match_the_original_libraries() {
    let device = Device::flex();
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir()).unwrap().map(|e| e.unwrap().path()).filter(|p| p.extension().is_some_and(|x| x == "safetensors")).collect();
    files.sort();
    let mut checked = Vec::new();
    for f in &files {
        let fixture = StateDict::load(f).unwrap();
        if fixture.info.get("component").and_then(|v| v.as_str()) != Some("baseline") {
            continue;
        }
        let meta = |k: &str| fixture.info.get(k).and_then(|v| v.as_str()).unwrap_or_else(|| panic!("{}: no {k}", f.display())).to_string();
        let kind = Baseline::parse(&meta("encoder")).unwrap();
        let encoder = BaselineEncoder::from_file(kind, &dir().join(meta("weights_file")), &device).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        let out = encoder.forward(tensor4(fixture.get("input.image").unwrap(), &device)).unwrap();
        let reference = fixture.get("output.features").unwrap();
        assert_eq!(out.dims().to_vec(), reference.shape, "{}", f.display());
        let err = rel_error(&out.try_into_vec_as::<f32>().unwrap(), &reference.to_f32_vec());
        eprintln!("{} ({}): relative error {err:.2e}", kind.name(), f.file_name().unwrap().to_string_lossy());
        assert!(err <= TOLERANCE_REL, "{}: relative error {err:e}", f.display());
        assert_eq!(encoder.dim(), reference.shape[1]);
        checked.push(kind);
    }
    for kind in [Baseline::Resnet50, Baseline::Moco, Baseline::Byol, Baseline::Clip] {
        assert!(checked.contains(&kind), "no fixture for {}", kind.name());
    }
    // The TorchScript archive (OpenAI's format) and the open_clip state dict are both read.
    assert_eq!(checked.iter().filter(|k| **k == Baseline::Clip).count(), 2);
}

#[test]
fn dinov2_baseline_is_the_final_norm_cls_token() {
    let shared = reference_files::fixtures_dir();
    let device = Device::flex();
    let fixture = safetensors_io::read(&shared.join("dinov2_tiny.safetensors")).unwrap();
    // The tiny ViT's 24-wide heads cannot be read off its tensors (official DINOv2s have 64-wide
    // ones), so its configuration goes with the weights as metadata, as in asolv's own files.
    let weights = StateDict::load(&shared.join("dinov2_tiny.pth")).unwrap();
    let setting = |k: &str| fixture.info[k].clone();
    let config = serde_json::json!({
        "embed_dim": setting("embed_dim"), "depth": setting("depth"), "num_heads": setting("num_heads"), "mlp_ratio": 4,
        "patch_size": setting("patch_size"), "pos_grid": setting("pos_grid"),
        "interpolate_offset": setting("interpolate_offset"), "layernorm_eps": setting("layernorm_eps"),
    });
    let file = std::env::temp_dir().join(format!("asolv-dinov2-tiny-{}.safetensors", std::process::id()));
    safetensors_io::write(&file, &weights, [("backbone_config".to_string(), config.to_string())].into()).unwrap();
    let encoder = BaselineEncoder::from_file(Baseline::Dinov2, &file, &device);
    std::fs::remove_file(&file).ok();
    let encoder = encoder.unwrap();
    // input.image_1 is 224x224, the baseline's input size.
    let out = encoder.forward(tensor4(fixture.get("input.image_1").unwrap(), &device)).unwrap();
    let reference = fixture.get("output.cls_postnorm_1").unwrap();
    let err = rel_error(&out.try_into_vec_as::<f32>().unwrap(), &reference.to_f32_vec());
    eprintln!("dinov2 CLS: relative error {err:.2e}");
    assert!(err <= TOLERANCE_REL, "relative error {err:e}");
}

#[test]
fn random_baselines_have_the_official_sizes_and_are_labelled() {
    let device = Device::flex();
    for kind in [Baseline::Byol, Baseline::Clip] {
        let e = BaselineEncoder::random(kind, 3, &device);
        assert_eq!(e.dim(), kind.dim());
        assert_eq!(*e.config(), ModelConfig::official(kind));
        assert_eq!(e.name(), format!("{} (random init)", kind.name()));
        let frames = vec![image::RgbImage::from_pixel(40, 30, image::Rgb([10, 200, 30])); 2];
        let rows = e.encode(&frames).unwrap();
        assert_eq!(rows.len(), 2 * kind.dim());
        assert!(rows.iter().all(|x| x.is_finite()));
        // Same seed, same encoder.
        assert_eq!(BaselineEncoder::random(kind, 3, &device).encode(&frames).unwrap(), rows);
        assert_ne!(BaselineEncoder::random(kind, 4, &device).encode(&frames).unwrap(), rows);
    }
}

#[test]
fn wrong_files_and_inputs_are_clear_errors() {
    let device = Device::flex();
    // A CLIP file given as a ResNet: no ResNet in it.
    let e = BaselineEncoder::from_file(Baseline::Resnet50, &dir().join("clip_visual.pt"), &device).unwrap_err();
    assert!(e.to_string().contains("not a torchvision ResNet"), "{e}");
    // A ResNet-18 (BYOL) file holds no Bottleneck blocks: the loader lists what is missing.
    let mut dict = StateDict::load(&dir().join("byol_basic.pt")).unwrap();
    dict.tensors.remove("layer2.0.downsample.1.running_var");
    let tmp = std::env::temp_dir().join(format!("asolv-byol-missing-{}.safetensors", std::process::id()));
    safetensors_io::write(&tmp, &dict, Default::default()).unwrap();
    let e = BaselineEncoder::from_file(Baseline::Byol, &tmp, &device).unwrap_err();
    std::fs::remove_file(&tmp).ok();
    assert!(matches!(e, EncoderError::Load { .. }), "{e}");
    assert!(e.to_string().contains("missing     layer2.0.downsample.1.running_var (expected shape [16])"), "{e}");
    // CLIP's position embedding fixes its input size.
    let clip = BaselineEncoder::from_file(Baseline::Clip, &dir().join("clip_visual.pt"), &device).unwrap();
    let e = clip.forward(Tensor::zeros([1, 3, 32, 32], &device)).unwrap_err();
    assert!(matches!(e, EncoderError::InputShape { expected: [3, 64, 64], .. }), "{e}");
}

/// The frame transform against TOTO's (torchvision ToTensor, Resize((224, 224)) with
/// antialiasing, Normalize) on a render-sized frame.
#[test]
fn preprocessing_matches_totos_transform() {
    let fixture = StateDict::load(&dir().join("preprocess.safetensors")).unwrap();
    let frame = fixture.get("input.frame").unwrap();
    let [h, w, 3] = frame.shape[..] else { panic!("frame shape {:?}", frame.shape) };
    let pixels: Vec<u8> = frame.to_f32_vec().iter().map(|&v| v as u8).collect();
    let img = image::RgbImage::from_raw(w as u32, h as u32, pixels).unwrap();
    let ours = asolv_encoders::preprocess::normalised(&img, (224, 224), asolv_encoders::preprocess::IMAGENET_MEAN, asolv_encoders::preprocess::IMAGENET_STD);
    let reference = fixture.get("output.imagenet").unwrap().to_f32_vec();
    let err = rel_error(&ours, &reference);
    let max = ours.iter().zip(&reference).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    eprintln!("preprocessing: relative error {err:.2e}, largest difference {max:.2e}");
    assert!(err <= TOLERANCE_REL, "relative error {err:e}, largest difference {max:e}");
}
