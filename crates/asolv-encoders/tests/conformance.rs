//! Conformance against the original implementations' outputs (see the fixtures' README).
//!
//! Reads every fixture in `$ASOLV_FIXTURES` (default: the subset committed in
//! tests/fixtures/reference, see tests/support/reference_files.rs) and fails, not passes, when
//! the directory is missing or holds no fixtures of a component. Nothing here depends on
//! particular values: shapes and settings come from each file.

use std::path::PathBuf;

use asolv_encoders::burn::tensor::{Device, Int, Tensor, TensorData};
use asolv_encoders::dinov2::{DinoV2, DinoV2Config};
use asolv_encoders::head::{HeadConfig, what_where};
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::slots::solv::{MergeMode, Solv, reconstruction_loss};
use asolv_encoders::slots::spatial::SpatialBinder;
use asolv_encoders::weights::ParamLoader;
use asolv_formats::{HostTensor, StateDict};

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;
use reference_files::fixtures_dir;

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
    let out: Vec<f32> = out.try_into_vec_as::<f32>().unwrap();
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

fn int_output(fx: &StateDict, name: &str) -> Vec<i64> {
    fx.get(name).unwrap_or_else(|| panic!("fixture lacks {name}")).as_i64().unwrap_or_else(|| panic!("{name}: not integer")).to_vec()
}

#[test]
#[ignore = "needs the full reference set (SOLV's 23 MB checkpoint is not in the repository): set ASOLV_FIXTURES=DIR and run with --include-ignored"]
fn solv_forward_matches_reference_from_solv_checkpoint() {
    let device = Device::flex();
    let all = fixtures("solv");
    assert!(!all.is_empty(), "no solv fixtures in {}: set ASOLV_FIXTURES to the full reference set", fixtures_dir().display());
    for (path, fx) in all {
        let label = path.file_name().unwrap().to_string_lossy().to_string();
        let tol: f64 = meta(&fx, "tolerance_rel");
        let ckpt = fixtures_dir().join(meta::<String>(&fx, "weights"));
        let dict = StateDict::load(&ckpt).unwrap_or_else(|e| panic!("{}: {e}", ckpt.display()));
        let args = dict.info.get("args").expect("SOLV checkpoint carries args");
        let features = fx.get("input.features").unwrap();
        let config = SlotConfig::from_solv_args(args, features.shape[2]).unwrap();
        // The checkpoint's arguments describe the same model as the fixture's settings.
        assert_eq!(config.num_slots, meta::<usize>(&fx, "num_slots"));
        assert_eq!(config.slot_dim, meta::<usize>(&fx, "slot_dim"));
        assert_eq!(config.iters, meta::<usize>(&fx, "iters"));
        assert_eq!(config.window(), meta::<usize>(&fx, "frames"));
        let grid: Vec<usize> = meta(&fx, "grid");
        assert_eq!(vec![config.grid.0, config.grid.1], grid);
        let model = Solv::from_state_dict(&dict, &config, &device).unwrap_or_else(|e| panic!("{label}: {e}"));

        let present = host::<2>(&fx, "input.frame_mask", &device).greater_elem(0.5);
        let mode = MergeMode::Threshold { distance: meta(&fx, "merge_distance_threshold"), skip: vec![] };
        let out = model.forward(
            host::<3>(&fx, "input.features", &device),
            host_int::<2>(&fx, "input.token_indices", &device),
            present,
            &mode,
            None,
        );
        let r = |n: &str| fx.get(&format!("output.{n}")).unwrap_or_else(|| panic!("fixture lacks output.{n}"));
        let name = |n: &str| format!("{label}:{n}");
        let expected_nums: Vec<usize> = int_output(&fx, "output.slot_nums").iter().map(|&x| x as usize).collect();
        assert_eq!(out.slot_nums, expected_nums, "{label}: slot_nums");
        assert_close(&name("spatial_slots"), out.spatial_slots, r("spatial_slots"), tol);
        assert_close(&name("spatial_attn_mid"), out.spatial_attn_mid, r("spatial_attn_mid"), tol);
        assert_close(&name("temporal_slot_mid"), out.temporal_slot_mid, r("temporal_slot_mid"), tol);
        assert_close(&name("merged_slots"), out.merged_slots, r("merged_slots"), tol);
        assert_close(&name("masks"), out.masks, r("masks"), tol);
        let loss = reconstruction_loss(out.reconstruction.clone(), host::<3>(&fx, "input.target", &device));
        assert_close(&name("reconstruction"), out.reconstruction, r("reconstruction"), tol);
        assert_close(&name("loss"), loss, r("loss"), tol);
    }
}

#[test]
fn asolv_head_matches_reference_labels_and_representations() {
    let device = Device::flex();
    let all = fixtures("asolv_head");
    assert!(!all.is_empty(), "no asolv_head fixtures");
    for (path, fx) in all {
        let label = path.file_name().unwrap().to_string_lossy().to_string();
        let tol: f64 = meta(&fx, "tolerance_rel");
        let grid: Vec<usize> = meta(&fx, "grid");
        let where_grid: Vec<usize> = meta(&fx, "where_grid");
        let features = fx.get("input.features").unwrap();
        let config = SlotConfig {
            num_slots: meta(&fx, "num_slots"),
            slot_dim: meta(&fx, "slot_dim"),
            iters: 3,
            grid: (grid[0], grid[1]),
            input_dim: features.shape[2],
            context_frames: 0,
            decoder_hidden: 1024,
            target_dim: features.shape[2],
            background_layer: false,
            segmentation: Default::default(),
            pixels: Default::default(),
            seeded_starts: false,
        };
        let weights = fx.sub("weights.s_bind.");
        let mut l = ParamLoader::from_dict(&weights, &device);
        let binder = SpatialBinder::load(&mut l, &config);
        l.finish().unwrap_or_else(|e| panic!("{label}: {e}"));
        let out = binder.forward(host::<3>(&fx, "input.features", &device), None);
        assert_close(&format!("{label}:slots"), out.slots.clone(), fx.get("output.slots").unwrap(), tol);
        assert_close(&format!("{label}:attn"), out.attn.clone(), fx.get("output.attn").unwrap(), tol);
        for k in meta::<Vec<usize>>(&fx, "merge_k") {
            let head = HeadConfig { k, where_grid: where_grid[0], where_scale: Some(meta(&fx, "where_scale")), what_only: false };
            let o = what_where(out.slots.clone(), out.attn.clone(), config.grid, &head, &device);
            let labels: Vec<i64> = o.labels.iter().flatten().map(|&x| x as i64).collect();
            assert_eq!(labels, int_output(&fx, &format!("output.labels_k{k}")), "{label}: labels_k{k}");
            assert_eq!(o.representation.dims()[1], head.dim(config.slot_dim));
            assert_close(&format!("{label}:representation_k{k}"), o.representation, fx.get(&format!("output.representation_k{k}")).unwrap(), tol);
        }
    }
}
