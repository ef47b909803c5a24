//! Conformance against the original implementations' outputs: DINOv2's forward (from its
//! safetensors and its .pth weights), SOLV's full forward from a SOLV checkpoint, and the A-SOLV
//! head (the spatial binder, then the merger's labels and the what/where representation).
//!
//! The fixtures are made by scripts/make_toto_fixtures.py from the original code (their README
//! says how). Each `*.safetensors` fixture names its component, settings and tolerance in its
//! metadata, holds the inputs and the original's outputs, and for DINOv2 and the head the
//! weights; nothing here depends on particular values. `tests/conformance.rs` runs this on the
//! CPU, and `asolv conformance --device cuda` on a GPU, where no test binary can go.

use std::path::{Path, PathBuf};

use burn::tensor::{Device, Int, Tensor, TensorData};
use serde::Serialize;

use asolv_formats::{HostTensor, StateDict};

use crate::EncoderError;
use crate::dinov2::{DinoV2, DinoV2Config};
use crate::head::{HeadConfig, what_where};
use crate::slots::SlotConfig;
use crate::slots::solv::{MergeMode, Solv, reconstruction_loss};
use crate::slots::spatial::SpatialBinder;
use crate::weights::ParamLoader;

/// The components a fixture can be of, in the order they are checked.
pub const COMPONENTS: [&str; 3] = ["dinov2", "solv", "asolv_head"];

/// One output compared with the original's.
#[derive(Debug, Clone, Serialize)]
pub struct Check {
    /// The fixture file's name.
    pub fixture: String,
    /// The output compared, e.g. `pth:features_prenorm_0` (weights read from the .pth).
    pub output: String,
    /// ||ours - theirs|| / ||theirs||; None for an exact comparison (labels, slot counts).
    pub relative_error: Option<f64>,
    /// The fixture's bound on the relative error (0 for exact comparisons).
    pub tolerance: f64,
    pub passed: bool,
}

/// ||ours - theirs|| / ||theirs|| in Frobenius norms over the pairs of values (the measure of
/// every comparison with a reference: the fixtures here, the baselines' and bf16's tests,
/// `asolv bench`'s error against f32). A zero reference gives the difference over the smallest
/// positive f64, so that any difference fails a bound.
pub fn relative_error(ours: &[f32], theirs: &[f32]) -> f64 {
    let diff = ours.iter().zip(theirs).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
    let norm = theirs.iter().map(|&b| (b as f64).powi(2)).sum::<f64>().sqrt();
    diff / norm.max(f64::MIN_POSITIVE)
}

/// Every check of `component`'s fixtures in `dir`, computed on `device`: empty where the folder
/// holds none of that component. An unreadable folder or fixture, or one that lacks what its
/// component needs, is an error.
pub fn check(dir: &Path, component: &str, device: &Device) -> Result<Vec<Check>, EncoderError> {
    let mut checks = Vec::new();
    for (path, fixture) in fixtures(dir, component)? {
        let mut fx = Fixture { path, dict: fixture, checks: &mut checks };
        match component {
            "dinov2" => fx.dinov2(device)?,
            "solv" => fx.solv(dir, device)?,
            "asolv_head" => fx.asolv_head(device)?,
            other => return Err(EncoderError::Config(format!("unknown fixture component {other:?}: {}", COMPONENTS.join(", ")))),
        }
    }
    Ok(checks)
}

/// Every `*.safetensors` fixture in `dir` of `component`, in file-name order.
fn fixtures(dir: &Path, component: &str) -> Result<Vec<(PathBuf, StateDict)>, EncoderError> {
    let unreadable = |e: std::io::Error| EncoderError::Config(format!("fixture folder {}: {e}", dir.display()));
    let mut all: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(unreadable)?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
        .collect();
    all.sort();
    let mut out = Vec::new();
    for path in all {
        let dict = StateDict::load(&path)?;
        if dict.info.get("component").and_then(|v| v.as_str()) == Some(component) {
            out.push((path, dict));
        }
    }
    Ok(out)
}

struct Fixture<'a> {
    path: PathBuf,
    dict: StateDict,
    checks: &'a mut Vec<Check>,
}

impl Fixture<'_> {
    fn name(&self) -> String {
        self.path.file_name().map_or_else(String::new, |n| n.to_string_lossy().into_owned())
    }

    fn bad(&self, what: String) -> EncoderError {
        EncoderError::Config(format!("fixture {}: {what}", self.path.display()))
    }

    fn meta<T: serde::de::DeserializeOwned>(&self, key: &str) -> Result<T, EncoderError> {
        let v = self.dict.info.get(key).ok_or_else(|| self.bad(format!("its metadata lacks {key}")))?;
        serde_json::from_value(v.clone()).map_err(|e| self.bad(format!("metadata {key}: {e}")))
    }

    fn tensor(&self, name: &str) -> Result<&HostTensor, EncoderError> {
        self.dict.get(name).ok_or_else(|| self.bad(format!("it lacks {name}")))
    }

    fn input<const D: usize>(&self, name: &str, device: &Device) -> Result<Tensor<D>, EncoderError> {
        let t = self.tensor(name)?;
        let shape: [usize; D] = t.shape.clone().try_into().map_err(|_| self.bad(format!("{name} has shape {:?}, not rank {D}", t.shape)))?;
        Ok(Tensor::from_data(TensorData::new(t.to_f32_vec(), shape), device))
    }

    fn integers(&self, name: &str) -> Result<Vec<i64>, EncoderError> {
        Ok(self.tensor(name)?.as_i64().ok_or_else(|| self.bad(format!("{name} is not integer")))?.to_vec())
    }

    fn integer_input<const D: usize>(&self, name: &str, device: &Device) -> Result<Tensor<D, Int>, EncoderError> {
        let shape: [usize; D] = self.tensor(name)?.shape.clone().try_into().map_err(|_| self.bad(format!("{name}: not rank {D}")))?;
        Ok(Tensor::from_data(TensorData::new(self.integers(name)?, shape), device))
    }

    /// Records ||out - theirs|| / ||theirs|| against the fixture's output `reference`.
    fn close<const D: usize>(&mut self, output: String, out: Tensor<D>, reference: &str, tolerance: f64) -> Result<(), EncoderError> {
        let theirs = self.tensor(reference)?;
        if out.dims().to_vec() != theirs.shape {
            return Err(self.bad(format!("{output}: ours has shape {:?}, the original's {:?}", out.dims(), theirs.shape)));
        }
        let theirs = theirs.to_f32_vec();
        let ours = crate::encoder::read_floats(out)?;
        let rel = relative_error(&ours, &theirs);
        // A NaN fails: `rel <= tolerance` is false for it.
        self.checks.push(Check { fixture: self.name(), output, relative_error: Some(rel), tolerance, passed: rel <= tolerance });
        Ok(())
    }

    fn exact(&mut self, output: String, equal: bool) {
        self.checks.push(Check { fixture: self.name(), output, relative_error: None, tolerance: 0.0, passed: equal });
    }

    fn dinov2_config(&self) -> Result<DinoV2Config, EncoderError> {
        Ok(DinoV2Config {
            embed_dim: self.meta("embed_dim")?,
            depth: self.meta("depth")?,
            num_heads: self.meta("num_heads")?,
            mlp_ratio: 4,
            patch_size: self.meta("patch_size")?,
            pos_grid: self.meta("pos_grid")?,
            interpolate_offset: self.meta("interpolate_offset")?,
            layernorm_eps: self.meta("layernorm_eps")?,
        })
    }

    /// The forward's three outputs for every image, with the weights read from the fixture
    /// (safetensors) and from the .pth beside it (the official checkpoint format).
    fn dinov2(&mut self, device: &Device) -> Result<(), EncoderError> {
        let tol: f64 = self.meta("tolerance_rel")?;
        let config = self.dinov2_config()?;
        let pth = self.path.with_extension("pth");
        let from_pth = StateDict::load(&pth)?;
        let images = self.meta::<Vec<serde_json::Value>>("images")?.len();
        for (source, weights) in [("safetensors", self.dict.sub("weights.")), ("pth", from_pth)] {
            let mut loader = ParamLoader::from_dict(&weights, device);
            let model = DinoV2::load(&mut loader, &config);
            loader.finish().map_err(|error| EncoderError::Load { path: self.path.clone(), error })?;
            for i in 0..images {
                let out = model.forward(self.input::<4>(&format!("input.image_{i}"), device)?);
                let name = |output: &str| (format!("{source}:{output}_{i}"), format!("output.{output}_{i}"));
                let (ours, theirs) = name("features_prenorm");
                self.close(ours, out.patch_prenorm, &theirs, tol)?;
                let (ours, theirs) = name("cls_postnorm");
                self.close(ours, out.cls_postnorm, &theirs, tol)?;
                let (ours, theirs) = name("patch_postnorm");
                self.close(ours, out.patch_postnorm, &theirs, tol)?;
            }
        }
        Ok(())
    }

    /// SOLV's forward (spatial binder, temporal binder, merger, decoder) and loss, with the
    /// weights of the SOLV checkpoint the fixture names, under the checkpoint's own arguments.
    fn solv(&mut self, dir: &Path, device: &Device) -> Result<(), EncoderError> {
        let tol: f64 = self.meta("tolerance_rel")?;
        let ckpt = dir.join(self.meta::<String>("weights")?);
        let dict = StateDict::load(&ckpt)?;
        let args = dict.info.get("args").ok_or_else(|| self.bad(format!("its checkpoint {} carries no args", ckpt.display())))?;
        let features = self.tensor("input.features")?;
        let config = SlotConfig::from_solv_args(args, features.shape[2]).map_err(|e| self.bad(format!("checkpoint args: {e}")))?;
        // The checkpoint's arguments describe the model the fixture was made with.
        let grid: Vec<usize> = self.meta("grid")?;
        let settings = [
            ("num_slots", config.num_slots, self.meta::<usize>("num_slots")?),
            ("slot_dim", config.slot_dim, self.meta("slot_dim")?),
            ("iters", config.iters, self.meta("iters")?),
            ("frames", config.window(), self.meta("frames")?),
        ];
        for (what, ours, theirs) in settings {
            if ours != theirs {
                return Err(self.bad(format!("the checkpoint's {what} is {ours}, the fixture's {theirs}")));
            }
        }
        if vec![config.grid.0, config.grid.1] != grid {
            return Err(self.bad(format!("the checkpoint's grid is {:?}, the fixture's {grid:?}", config.grid)));
        }
        let model = Solv::from_state_dict(&dict, &config, device).map_err(|error| EncoderError::Load { path: ckpt.clone(), error })?;
        let present = self.input::<2>("input.frame_mask", device)?.greater_elem(0.5);
        let mode = MergeMode::Threshold { distance: self.meta("merge_distance_threshold")?, skip: vec![] };
        let out = model.forward(self.input::<3>("input.features", device)?, self.integer_input::<2>("input.token_indices", device)?, present, &mode, None);
        let expected: Vec<usize> = self.integers("output.slot_nums")?.iter().map(|&x| x as usize).collect();
        self.exact("slot_nums".into(), out.slot_nums == expected);
        let loss = reconstruction_loss(out.reconstruction.clone(), self.input::<3>("input.target", device)?);
        self.close("spatial_slots".into(), out.spatial_slots, "output.spatial_slots", tol)?;
        self.close("spatial_attn_mid".into(), out.spatial_attn_mid, "output.spatial_attn_mid", tol)?;
        self.close("temporal_slot_mid".into(), out.temporal_slot_mid, "output.temporal_slot_mid", tol)?;
        self.close("merged_slots".into(), out.merged_slots, "output.merged_slots", tol)?;
        self.close("masks".into(), out.masks, "output.masks", tol)?;
        self.close("reconstruction".into(), out.reconstruction, "output.reconstruction", tol)?;
        self.close("loss".into(), loss, "output.loss", tol)
    }

    /// The spatial binder's slots and attention, then for each K the merger's labels (exact)
    /// and the what/where representation.
    fn asolv_head(&mut self, device: &Device) -> Result<(), EncoderError> {
        let tol: f64 = self.meta("tolerance_rel")?;
        let grid: Vec<usize> = self.meta("grid")?;
        let where_grid: Vec<usize> = self.meta("where_grid")?;
        let (&[rows, cols], Some(&where_side)) = (grid.as_slice(), where_grid.first()) else {
            return Err(self.bad(format!("grid {grid:?} and where_grid {where_grid:?}: two sides and one")));
        };
        let input_dim = self.tensor("input.features")?.shape[2];
        let config = SlotConfig {
            num_slots: self.meta("num_slots")?,
            slot_dim: self.meta("slot_dim")?,
            iters: 3,
            grid: (rows, cols),
            input_dim,
            context_frames: 0,
            decoder_hidden: 1024,
            target_dim: input_dim,
            background_layer: false,
            segmentation: Default::default(),
            pixels: Default::default(),
            seeded_starts: false,
        };
        let weights = self.dict.sub("weights.s_bind.");
        let mut loader = ParamLoader::from_dict(&weights, device);
        let binder = SpatialBinder::load(&mut loader, &config);
        loader.finish().map_err(|error| EncoderError::Load { path: self.path.clone(), error })?;
        let out = binder.forward(self.input::<3>("input.features", device)?, None);
        self.close("slots".into(), out.slots.clone(), "output.slots", tol)?;
        self.close("attn".into(), out.attn.clone(), "output.attn", tol)?;
        for k in self.meta::<Vec<usize>>("merge_k")? {
            let head = HeadConfig { k, where_grid: where_side, where_scale: Some(self.meta("where_scale")?), what_only: false };
            let o = what_where(out.slots.clone(), out.attn.clone(), config.grid, &head, device);
            let labels: Vec<i64> = o.labels.iter().flatten().map(|&x| x as i64).collect();
            self.exact(format!("labels_k{k}"), labels == self.integers(&format!("output.labels_k{k}"))?);
            self.close(format!("representation_k{k}"), o.representation, &format!("output.representation_k{k}"), tol)?;
        }
        Ok(())
    }
}
