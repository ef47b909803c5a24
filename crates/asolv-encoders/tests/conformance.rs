//! Conformance against the original implementations' outputs (see the fixtures' README).
//!
//! Reads every fixture in `$ASOLV_FIXTURES` (default: `../shared/fixtures` beside the
//! repository) and fails, not passes, when the directory is missing or holds no fixtures.
//! Nothing here depends on particular values: shapes and settings come from each file.

use std::path::{Path, PathBuf};

use asolv_encoders::burn::tensor::{Device, Int, Tensor, TensorData};
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::weights::ParamLoader;
use asolv_formats::{HostTensor, StateDict};

fn fixtures_dir() -> PathBuf {
    match std::env::var_os("ASOLV_FIXTURES") {
        Some(d) => PathBuf::from(d),
        None => Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/fixtures"),
    }
}

/// Every `*.safetensors` fixture of a component, loaded; panics if there is none at all.
fn fixtures(component: &str) -> Vec<(PathBuf, StateDict)> {
    let dir = fixtures_dir();
    let entries = std::fs::read_dir(&dir)
        .unwrap_or_else(|e| panic!("fixture directory {} is not readable ({e}); set ASOLV_FIXTURES", dir.display()));
    let mut all: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    all.sort();
    assert!(!all.is_empty(), "no *.safetensors fixtures in {}", dir.display());
    let mut out = Vec::new();
    for p in all {
        let dict = StateDict::load(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        if dict.info.get("component").and_then(|v| v.as_str()) == Some(component) {
            out.push((p, dict));
        }
    }
    out
}

fn meta<T: serde::de::DeserializeOwned>(d: &StateDict, key: &str) -> T {
    let v = d.info.get(key).unwrap_or_else(|| panic!("fixture metadata lacks {key}"));
    serde_json::from_value(v.clone()).unwrap_or_else(|e| panic!("metadata {key}: {e}"))
}

fn host<const D: usize>(d: &StateDict, name: &str, device: &Device) -> Tensor<D> {
    let t = d.get(name).unwrap_or_else(|| panic!("fixture lacks {name}"));
    let shape: [usize; D] = t.shape.clone().try_into().unwrap_or_else(|_| panic!("{name}: rank"));
    Tensor::from_data(TensorData::new(t.to_f32_vec(), shape), device)
}

fn host_int<const D: usize>(d: &StateDict, name: &str, device: &Device) -> Tensor<D, Int> {
    let t = d.get(name).unwrap_or_else(|| panic!("fixture lacks {name}"));
    let shape: [usize; D] = t.shape.clone().try_into().unwrap();
    let v = t.as_i64().unwrap_or_else(|| panic!("{name} is not integer")).to_vec();
    Tensor::from_data(TensorData::new(v, shape), device)
}

/// ||out - ref|| / ||ref|| within the fixture's tolerance, shapes equal.
fn assert_close<const D: usize>(what: &str, out: Tensor<D>, reference: &HostTensor, tol: f64) {
    assert_eq!(out.dims().to_vec(), reference.shape, "{what}: shape");
    let out: Vec<f32> = out.into_data().to_vec().unwrap();
    let r = reference.to_f32_vec();
    let num: f64 = out.iter().zip(&r).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
    let den: f64 = r.iter().map(|b| (*b as f64).powi(2)).sum::<f64>().sqrt();
    let rel = num / den.max(1e-30);
    assert!(rel <= tol, "{what}: relative error {rel:.3e} > {tol:.1e}");
    eprintln!("{what}: relative error {rel:.2e}");
}

fn dinov2_config(d: &StateDict) -> DinoV2Config {
    DinoV2Config {
        embed_dim: meta(d, "embed_dim"),
        depth: meta(d, "depth"),
        num_heads: meta(d, "num_heads"),
        mlp_ratio: 4,
        patch_size: meta(d, "patch_size"),
        pos_grid: meta(d, "pos_grid"),
        interpolate_offset: meta(d, "interpolate_offset"),
        layernorm_eps: meta(d, "layernorm_eps"),
    }
}

#[test]
fn dinov2_matches_reference_from_safetensors_and_pth() {
    let device = Device::flex();
    let all = fixtures("dinov2");
    assert!(!all.is_empty(), "no dinov2 fixtures");
    for (path, fx) in all {
        let tol: f64 = meta(&fx, "tolerance_rel");
        let config = dinov2_config(&fx);
        let pth = path.with_extension("pth");
        let from_pth = StateDict::load(&pth).unwrap_or_else(|e| panic!("{}: {e}", pth.display()));
        for (source, weights) in [("safetensors", fx.sub("weights.")), ("pth", from_pth)] {
            let mut l = ParamLoader::from_dict(&weights, &device);
            let model = DinoV2::load(&mut l, &config);
            l.finish().unwrap_or_else(|e| panic!("{source}: {e}"));
            let images: Vec<usize> = meta::<Vec<Vec<usize>>>(&fx, "images").iter().enumerate().map(|(i, _)| i).collect();
            for i in images {
                let out = model.forward(host::<4>(&fx, &format!("input.image_{i}"), &device));
                let name = |o: &str| format!("{}:{source}:{o}_{i}", path.file_name().unwrap().to_string_lossy());
                assert_close(&name("features_prenorm"), out.patch_prenorm, fx.get(&format!("output.features_prenorm_{i}")).unwrap(), tol);
                assert_close(&name("cls_postnorm"), out.cls_postnorm, fx.get(&format!("output.cls_postnorm_{i}")).unwrap(), tol);
                assert_close(&name("patch_postnorm"), out.patch_postnorm, fx.get(&format!("output.patch_postnorm_{i}")).unwrap(), tol);
            }
        }
    }
}
