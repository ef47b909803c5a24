//! SOLV training on a tiny configuration: gradients against finite differences, the frozen
//! backbone, loss decrease, and resume after a kill.

use asolv_encoders::burn::module::Module;
use asolv_encoders::burn::optim::GradientsParams;
use asolv_encoders::burn::tensor::{Device, Tensor};
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::slots::SlotConfig;
use asolv_encoders::training::videos::InMemoryVideos;
use asolv_encoders::training::{Batch, Built, ClusterValues, ModelInit, Target, TrainConfig, train_slots};
use asolv_encoders::weights::{ParamRecord, transposed};
use asolv_encoders::{AsolvEncoder, EncoderError};
use asolv_formats::{HostData, HostTensor, StateDict, tensor_digest};
use image::{Rgb, RgbImage};

/// Training seeds the backend's global generator (dropout): runs must not overlap.
static SERIAL: std::sync::Mutex<()> = std::sync::Mutex::new(());

fn tiny(target: Target) -> TrainConfig {
    let backbone = DinoV2Config { embed_dim: 16, depth: 1, num_heads: 2, mlp_ratio: 2, patch_size: 2, pos_grid: 4, ..DinoV2Config::vit_s14() };
    let slots = SlotConfig {
        num_slots: 3,
        slot_dim: 8,
        iters: 2,
        grid: (4, 6),
        input_dim: 16,
        context_frames: 1,
        decoder_hidden: 8,
        target_dim: target.dim(2, 16),
        background_layer: false,
        segmentation: Default::default(),
        pixels: Default::default(),
        seeded_starts: false,
    };
    TrainConfig { backbone, slots, target, backbone_positions: true, decoder_positions: true, learned_slot_starts: true, batch_size: 2, epochs: 3, steps_per_epoch: 4, checkpoint_every: 2, seed: 5, lr: 3e-3, cluster_weight: 0.0, ..TrainConfig::sim_scratch() }
}

/// Squares of two colours moving across a grey 8x12 background, 1 m from the camera where the
/// background is 2 m.
fn videos() -> InMemoryVideos {
    let square = |t: u32, speed: u32| (2..6).flat_map(move |y| (0..4).map(move |x| ((x + speed * t) % 12, y)));
    let video = |colour: [u8; 3], speed: u32| {
        (0..7)
            .map(|t| {
                let mut img = RgbImage::from_pixel(12, 8, Rgb([120, 120, 120]));
                square(t, speed).for_each(|(x, y)| img.put_pixel(x, y, Rgb(colour)));
                img
            })
            .collect()
    };
    let depths = |speed: u32| {
        (0..7)
            .map(|t| {
                let mut d = vec![2.0f32; 8 * 12];
                square(t, speed).for_each(|(x, y)| d[(y * 12 + x) as usize] = 1.0);
                d
            })
            .collect()
    };
    InMemoryVideos { videos: vec![video([220, 30, 30], 1), video([30, 30, 220], 2)], depths: vec![depths(1), depths(2)], background: Some(RgbImage::from_pixel(12, 8, Rgb([120, 120, 120]))), label: "squares".into() }
}

/// The decoder's background layer and the motion-mask loss on.
fn with_motion_masks(config: TrainConfig) -> TrainConfig {
    TrainConfig { slots: SlotConfig { background_layer: true, ..config.slots }, motion_mask_weight: 0.5, ..config }
}

fn loss_of(config: &TrainConfig, backbone: &StateDict, slots: &StateDict, cue_head: &Option<StateDict>, batch: &Batch) -> f64 {
    let init = ModelInit { backbone: Some(backbone.clone()), slots: Some(slots.clone()), cue_head: cue_head.clone() };
    let built = Built::new(config, &init, &Device::flex()).unwrap();
    built.loss(config, batch).into_scalar::<f32>() as f64
}

/// The gradient of one parameter, in the file's layout (transposed back for linear weights).
fn grad_in_file_layout(grads: &GradientsParams, r: &ParamRecord) -> Option<Vec<f32>> {
    fn get<const D: usize>(g: &GradientsParams, r: &ParamRecord) -> Option<Vec<f32>> {
        g.get::<D>(r.id).map(|t: Tensor<D>| t.try_into_vec_as::<f32>().unwrap())
    }
    let module_rank = if r.transposed { 2 } else { r.shape.len() };
    let g = match module_rank {
        1 => get::<1>(grads, r),
        2 => get::<2>(grads, r),
        3 => get::<3>(grads, r),
        4 => get::<4>(grads, r),
        _ => None,
    }?;
    if !r.transposed {
        return Some(g);
    }
    let d_out = r.shape[0];
    // Module (in, out) -> file (out, in).
    Some(transposed(&g, g.len() / d_out, d_out))
}

/// `dict` with `delta * direction` added to tensor `name`.
fn perturbed(dict: &StateDict, name: &str, direction: &[f32], delta: f32) -> StateDict {
    let mut d = dict.clone();
    let t = d.tensors.get_mut(name).unwrap();
    if let HostData::F32(v) = &mut t.data {
        for (x, u) in v.iter_mut().zip(direction) {
            *x += delta * u;
        }
    }
    d
}

#[test]
fn every_trainable_gradient_matches_finite_differences() {
    // With the decoder's background layer, the motion-mask loss and the clustering loss, so
    // that they are checked too.
    check_gradients(TrainConfig { cluster_weight: 0.5, ..with_motion_masks(tiny(Target::PixelPatches)) }, ModelInit::default(), 150, 30);
}

#[test]
fn the_slot_models_gradients_on_a_frozen_backbone_with_feature_clustering_match_finite_differences() {
    let config = TrainConfig { cluster_weight: 0.5, cluster_on: ClusterValues::BackboneFeatures, ..tiny(Target::BackboneFeatures) };
    check_gradients(config, ModelInit::default(), 60, 10);
}

#[test]
fn the_slot_models_gradients_with_clustering_on_the_backbones_predicted_cues_match_finite_differences() {
    // With the slot-value loss too, which reads the same values (carried 3 times as large), on
    // centred slot starts (as it is trained): through a learned start's spread near 0 (S_s ~ N(0, 0.02)) the slots curve too
    // sharply for finite differences.
    let config = TrainConfig {
        cluster_weight: 0.5,
        cluster_on: ClusterValues::BackboneCues,
        slot_value_weight: 0.5,
        slot_value_scale: 3.0,
        learned_slot_starts: false,
        ..tiny(Target::BackboneFeatures)
    };
    let (init, _) = with_cue_head(&config);
    check_gradients(config, init, 60, 10);
}

#[test]
fn the_slot_models_gradients_with_the_balanced_clustering_on_the_colour_of_what_moves_match_finite_differences() {
    let config = TrainConfig { cluster_weight: 0.5, cluster_on: ClusterValues::BackboneCues, cluster_balanced: true, learned_slot_starts: false, ..tiny(Target::BackboneFeatures) };
    let (init, _) = with_moving_cue_head(&config);
    check_gradients(config, init, 60, 10);
}

#[test]
fn the_slot_models_gradients_with_seeded_slot_starts_match_finite_differences() {
    let base = TrainConfig { cluster_weight: 0.5, cluster_on: ClusterValues::BackboneCues, ..tiny(Target::BackboneFeatures) };
    let config = TrainConfig { slots: SlotConfig { seeded_starts: true, ..base.slots }, ..base };
    let (init, _) = with_moving_cue_head(&config);
    check_gradients(config, init, 60, 10);
}

/// A random backbone with a random 3-channel cue head made for it.
fn with_cue_head(config: &TrainConfig) -> (ModelInit, StateDict) {
    with_cue_head_of(config, &["chromaticity"], &[1.0, 1.0, 1.0], &[0.5, 0.5, 0.5])
}

/// The same with a head of the moving cues, its moving mask about half the time above 0.5.
fn with_moving_cue_head(config: &TrainConfig) -> (ModelInit, StateDict) {
    with_cue_head_of(config, &["moving", "moving_chromaticity"], &[0.5, 0.3, 0.3, 0.3], &[0.5, 0.3, 0.3, 0.3])
}

/// A random backbone with a random head for `cues` (channel statistics `mean` and `std`).
fn with_cue_head_of(config: &TrainConfig, cues: &[&str], mean: &[f32], std: &[f32]) -> (ModelInit, StateDict) {
    let backbone = Built::new(&TrainConfig { cluster_on: ClusterValues::Chromaticity, cluster_balanced: false, ..config.clone() }, &ModelInit::default(), &Device::flex()).unwrap().state_dicts().0;
    let out = mean.len() * 2 * 2;
    let mut head = StateDict::default();
    head.insert("cue_head.weight", HostTensor::f32(vec![out, 16], (0..out * 16).map(|i| (i as f32 * 0.71).sin()).collect()));
    head.insert("cue_head.bias", HostTensor::f32(vec![out], (0..out).map(|i| (i as f32 * 0.3).cos()).collect()));
    head.info.insert("backbone_digest".into(), serde_json::json!(tensor_digest(&backbone)));
    head.info.insert("cues".into(), serde_json::json!(cues));
    head.info.insert("cue_mean".into(), serde_json::json!(mean));
    head.info.insert("cue_std".into(), serde_json::json!(std));
    (ModelInit { backbone: Some(backbone.clone()), slots: None, cue_head: Some(head) }, backbone)
}

#[test]
fn clustering_on_cues_needs_the_cue_head_of_this_backbone() {
    let config = TrainConfig { cluster_weight: 0.5, cluster_on: ClusterValues::BackboneCues, ..tiny(Target::BackboneFeatures) };
    let err = Built::new(&config, &ModelInit::default(), &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("needs a pretrained backbone and its cue head"), "{err}");
    let (mut init, _) = with_cue_head(&config);
    let other = Built::new(&TrainConfig { seed: 99, cluster_on: ClusterValues::Chromaticity, ..config.clone() }, &ModelInit::default(), &Device::flex()).unwrap().state_dicts().0;
    init.backbone = Some(other);
    let err = Built::new(&config, &init, &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("another backbone"), "{err}");
    let balanced = TrainConfig { cluster_balanced: true, ..config.clone() };
    let err = Built::new(&balanced, &with_cue_head(&balanced).0, &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("does not predict the cues moving and moving_chromaticity"), "{err}");
    let pixels = TrainConfig { target: Target::PixelPatches, slots: SlotConfig { target_dim: Target::PixelPatches.dim(2, 16), ..config.slots }, ..config };
    let err = Built::new(&pixels, &ModelInit::default(), &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("needs it frozen"), "{err}");
}

/// Every trainable parameter's gradient (the slot model's alone where the backbone is frozen)
/// against central finite differences: at least `min_checked` slopes, `min_strong` of them
/// large enough to be decisive.
fn check_gradients(config: TrainConfig, init: ModelInit, min_checked: usize, min_strong: usize) {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let frozen = config.target == Target::BackboneFeatures;
    let source = videos();
    let mut batch = Batch::draw(&source, &config, 0).unwrap();
    // The merger's cluster labels are piecewise constant; the gradient is checked without it.
    batch.skip = vec![true; config.batch_size];
    let ad = Device::flex().autodiff();
    let mut built = Built::new(&config, &init, &ad).unwrap();
    // Dropout off (the finite differences run without it), every parameter tracked.
    built.model = built.model.freeze().set_require_grad(true);
    let grads = GradientsParams::from_grads(built.loss(&config, &batch).backward(), &built.model);
    let (backbone, slots) = built.state_dicts();
    let (b_records, s_records) = built.records();
    assert_eq!(s_records.iter().any(|r| r.name == "dec.background_logit"), config.slots.background_layer);
    let (mut checked, mut strong) = (0, 0);
    let b_records = if frozen { &[][..] } else { b_records };
    for (r, dict, is_backbone) in b_records.iter().map(|r| (r, &backbone, true)).chain(s_records.iter().map(|r| (r, &slots, false))) {
        let g = grad_in_file_layout(&grads, r);
        // SOLV reads the last block's tokens before the final norm.
        if is_backbone && matches!(r.name.as_str(), "norm.weight" | "norm.bias") {
            assert!(g.is_none() || g.as_ref().unwrap().iter().all(|&x| x == 0.0), "{} should not affect the loss", r.name);
            continue;
        }
        // Centred starts overwrite the starts' positions and spreads on loading: not trained.
        if !config.learned_slot_starts && matches!(r.name.as_str(), "s_bind.S_s" | "s_bind.S_p") {
            continue;
        }
        // Seeded starts take the place of the learned ones, which then do nothing.
        if config.slots.seeded_starts && matches!(r.name.as_str(), "s_bind.slots" | "s_bind.S_s" | "s_bind.S_p") {
            assert!(g.is_none() || g.as_ref().unwrap().iter().all(|&x| x == 0.0), "{} should not affect the loss", r.name);
            continue;
        }
        let g = g.unwrap_or_else(|| panic!("{} got no gradient", r.name));
        // The loss is f32 (one ulp ~6e-8 at 0.5): steps scale with the tensor so that the
        // difference is many ulps while curvature stays small (SOLV's S_s starts near 0.02).
        let values = match &dict.get(&r.name).unwrap().data {
            HostData::F32(v) => v.clone(),
            HostData::I64(_) => unreachable!(),
        };
        let rms = (values.iter().map(|x| x * x).sum::<f32>() / values.len() as f32).sqrt();
        // Richardson's extrapolation of central differences at eps and 2 eps cancels their
        // curvature error to third order, so eps can be large enough that the f32 loss's
        // rounding (about one ulp of a loss near 1.1, in an order that depends on the CPU's
        // kernels) stays small against the slopes; a single difference at a small eps was too
        // noisy on an AMD Zen 3 and too curved at a large one (the clustering and mask terms
        // curve sharply in the spreads).
        let eps = 1e-2 * rms.clamp(0.1, 1.0);
        // Along the gradient itself (the slope there is |g|) and along the largest entry alone.
        let norm = g.iter().map(|x| x * x).sum::<f32>().sqrt();
        let largest = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
        let unit: Vec<f32> = g.iter().map(|x| x / norm.max(1e-12)).collect();
        let one_hot: Vec<f32> = (0..g.len()).map(|k| f32::from(k == largest)).collect();
        for (what, direction, slope) in [("gradient direction", unit, norm), ("largest entry", one_hot, g[largest])] {
            let central = |h: f32| {
                let (plus, minus) = (perturbed(dict, &r.name, &direction, h), perturbed(dict, &r.name, &direction, -h));
                let (lp, lm) = if is_backbone {
                    (loss_of(&config, &plus, &slots, &init.cue_head, &batch), loss_of(&config, &minus, &slots, &init.cue_head, &batch))
                } else {
                    (loss_of(&config, &backbone, &plus, &init.cue_head, &batch), loss_of(&config, &backbone, &minus, &init.cue_head, &batch))
                };
                ((lp - lm) / (2.0 * h as f64), lp.abs().max(lm.abs()))
            };
            let ((near, loss), (far, _)) = (central(eps), central(2.0 * eps));
            let fd = (4.0 * near - far) / 3.0;
            // Two ulps of rounding in each loss, through the extrapolation's weights.
            let resolution = 1.5 * 2.0 * f64::from(f32::EPSILON) * loss / eps as f64;
            let a = slope as f64;
            assert!((fd - a).abs() <= 0.05 * a.abs().max(fd.abs()) + resolution, "{} along its {what}: autodiff {a:.6}, finite differences {fd:.6}", r.name);
            checked += 1;
            strong += usize::from(a.abs() > 20.0 * resolution);
        }
    }
    assert!(checked > min_checked, "{checked} entries checked");
    // Most slopes of a freshly initialised model are tiny; these are the decisive ones.
    eprintln!("{checked} slopes checked, {strong} of them large enough to be decisive");
    assert!(strong >= min_strong, "only {strong} of {checked} slopes large enough to compare");
}

#[test]
fn the_frozen_backbone_gets_no_gradient() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = tiny(Target::BackboneFeatures);
    let batch = Batch::draw(&videos(), &config, 0).unwrap();
    let ad = Device::flex().autodiff();
    let built = Built::new(&config, &ModelInit::default(), &ad).unwrap();
    let grads = GradientsParams::from_grads(built.loss(&config, &batch).backward(), &built.model);
    let (b_records, s_records) = built.records();
    for r in b_records {
        assert!(grad_in_file_layout(&grads, r).is_none(), "frozen backbone parameter {} has a gradient", r.name);
    }
    let untrained: Vec<&str> = s_records.iter().filter(|r| grad_in_file_layout(&grads, r).is_none()).map(|r| r.name.as_str()).collect();
    assert_eq!(untrained, ["s_bind.abs_grid"], "every slot-model parameter but abs_grid (SOLV: requires_grad=False) trains");

    // Centred slot starts (asolv's default) fix the starting positions and spreads too.
    let centred = TrainConfig { learned_slot_starts: false, ..config };
    let built = Built::new(&centred, &ModelInit::default(), &ad).unwrap();
    let grads = GradientsParams::from_grads(built.loss(&centred, &batch).backward(), &built.model);
    let untrained: Vec<&str> = built.records().1.iter().filter(|r| grad_in_file_layout(&grads, r).is_none()).map(|r| r.name.as_str()).collect();
    assert_eq!(untrained, ["s_bind.abs_grid", "s_bind.S_s", "s_bind.S_p"]);
}

#[test]
fn loss_decreases_and_a_killed_run_resumes_to_the_same_weights() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = TrainConfig { epochs: 25, steps_per_epoch: 4, ..tiny(Target::PixelPatches) };
    let source = videos();
    let device = Device::flex();
    let whole = tempfile::tempdir().unwrap();
    let full = train_slots(&source, &config, &ModelInit::default(), whole.path(), false, &device, |_| {}).unwrap();
    let first: f32 = full.losses[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = full.losses[95..].iter().sum::<f32>() / 5.0;
    assert!(last < 0.8 * first, "loss {first} -> {last}");

    let killed = tempfile::tempdir().unwrap();
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_slots(&source, &config, &ModelInit::default(), killed.path(), false, &device, |s| {
            assert!(s.step < 7, "killed at step 7");
        })
    }));
    assert!(run.is_err(), "the run was interrupted");
    let again = train_slots(&source, &config, &ModelInit::default(), killed.path(), false, &device, |_| {});
    assert!(matches!(again, Err(EncoderError::Checkpoint { .. })), "an existing run is not overwritten without --resume");
    let resumed = train_slots(&source, &config, &ModelInit::default(), killed.path(), true, &device, |_| {}).unwrap();
    assert_eq!(resumed.losses, full.losses);
    for file in ["backbone.safetensors", "slots.safetensors"] {
        let (a, b) = (StateDict::load(&whole.path().join(file)).unwrap(), StateDict::load(&killed.path().join(file)).unwrap());
        assert_eq!(a.tensors, b.tensors, "{file} differs after resuming");
    }
    let other = TrainConfig { lr: 1e-3, ..config.clone() };
    let mismatch = train_slots(&source, &other, &ModelInit::default(), killed.path(), true, &device, |_| {});
    assert!(matches!(mismatch, Err(EncoderError::Checkpoint { .. })));

    // The trained files are an encoder.
    let head = asolv_encoders::head::HeadConfig { k: 2, ..Default::default() };
    let encoder = AsolvEncoder::from_files(&whole.path().join("backbone.safetensors"), &whole.path().join("slots.safetensors"), head, &device).unwrap();
    assert_eq!(encoder.config().slots, config.slots);
    assert_eq!(encoder.config().backbone, config.backbone);
}

#[test]
fn a_depth_target_reads_each_middle_frames_depth_standardised() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = tiny(Target::PixelPatchesAndDepth);
    let batch = Batch::draw(&videos(), &config, 0).unwrap();
    assert_eq!(batch.depth.len(), config.batch_size * 8 * 12);
    for map in batch.depth.chunks(8 * 12) {
        let mean = map.iter().sum::<f32>() / map.len() as f32;
        let var = map.iter().map(|d| (d - mean).powi(2)).sum::<f32>() / map.len() as f32;
        assert!(mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-4, "mean {mean}, variance {var}");
        // The 16 pixels of the (nearer) square, and only they, lie below the mean.
        assert_eq!(map.iter().filter(|&&d| d < 0.0).count(), 16);
    }
    let built = Built::new(&config, &ModelInit::default(), &Device::flex()).unwrap();
    assert!(built.loss(&config, &batch).into_scalar::<f32>().is_finite());

    // Recorded videos have no depth: a clear error, not a panic.
    let no_depth = InMemoryVideos { depths: vec![], ..videos() };
    let err = Batch::draw(&no_depth, &config, 0).unwrap_err().to_string();
    assert!(err.contains("needs depth maps"), "{err}");
}

#[test]
fn the_foreground_target_is_the_frame_minus_its_background() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = tiny(Target::ForegroundPatches);
    let source = videos();
    let batch = Batch::draw(&source, &config, 0).unwrap();
    let built = Built::new(&config, &ModelInit::default(), &Device::flex()).unwrap();
    let loss = built.loss(&config, &batch).into_scalar::<f32>();
    // The target is zero but where the square is: its 16 pixels in each middle frame.
    let per_frame = 3 * 8 * 12;
    let middle = |i: usize| &batch.pixels[(i * batch.frames_per_window + batch.frames_per_window / 2) * per_frame..][..per_frame];
    for i in 0..config.batch_size {
        let moved = middle(i).iter().zip(&batch.background).filter(|(p, b)| (*p - *b).abs() > 1e-6).count();
        assert_eq!(moved, 3 * 16, "sample {i}: only the square differs from the background");
    }
    assert!(loss.is_finite());

    let no_background = InMemoryVideos { background: None, ..videos() };
    let err = Batch::draw(&no_background, &config, 0).unwrap_err().to_string();
    assert!(err.contains("background"), "{err}");
}

#[test]
fn motion_masks_are_the_pixels_that_differ_from_the_background() {
    let _serial = SERIAL.lock().unwrap_or_else(|e| e.into_inner());
    let config = with_motion_masks(tiny(Target::PixelPatches));
    let batch = Batch::draw(&videos(), &config, 0).unwrap();
    let n = config.slots.tokens();
    assert_eq!(batch.moving.len(), config.batch_size * n);
    for (i, shares) in batch.moving.chunks(n).enumerate() {
        // Each middle frame's square covers 16 pixels, 4 per token of 2x2 pixels: whole tokens
        // or halves of them, as its column falls; everything else is the background.
        let pixels: f32 = shares.iter().sum::<f32>() * 4.0;
        assert!((pixels - 16.0).abs() < 1e-4, "sample {i}: {pixels} moving pixels");
        assert!(shares.iter().all(|&s| [0.0, 0.5, 1.0].iter().any(|v| (s - v).abs() < 1e-6)), "{shares:?}");
    }
    let built = Built::new(&config, &ModelInit::default(), &Device::flex()).unwrap();
    let with = built.loss(&config, &batch).into_scalar::<f32>();
    let without = built.loss(&TrainConfig { motion_mask_weight: 0.0, ..config.clone() }, &batch).into_scalar::<f32>();
    // A fresh model leaves about 1 / (S + 1) to the background everywhere: the cross-entropy
    // is large where the square is not.
    assert!(with - without > 0.1, "motion-mask term {}", with - without);
}

#[test]
fn impossible_slot_counts_clips_warm_ups_and_background_layers_are_configuration_errors() {
    let base = tiny(Target::PixelPatches);
    let no_slots = TrainConfig { slots: SlotConfig { num_slots: 0, ..base.slots }, ..base.clone() };
    let no_clip = TrainConfig { grad_clip: 0.0, ..base.clone() };
    let all_warm_up = TrainConfig { warmup_fraction: 1.0, ..base.clone() };
    let foreground = tiny(Target::ForegroundPatches);
    let layer_on_foreground = TrainConfig { slots: SlotConfig { background_layer: true, ..foreground.slots }, ..foreground };
    let masks_without_layer = TrainConfig { motion_mask_weight: 0.5, ..base.clone() };
    let negative_masks = TrainConfig { motion_mask_weight: -1.0, ..with_motion_masks(base.clone()) };
    let negative_clusters = TrainConfig { cluster_weight: -1.0, ..base.clone() };
    for (config, expected) in [
        (no_slots, "at least one slot"),
        (no_clip, "gradient clip"),
        (all_warm_up, "warm-up fraction"),
        (layer_on_foreground, "needs the pixel_patches target"),
        (masks_without_layer, "only with the decoder's background layer"),
        (negative_masks, "must be at least 0"),
        (negative_clusters, "clustering weight"),
    ] {
        let err = Built::new(&config, &ModelInit::default(), &Device::flex()).err().expect("refused").to_string();
        assert!(err.contains(expected), "{err}");
    }
    assert!(Built::new(&TrainConfig { slots: SlotConfig { num_slots: 5, ..base.slots }, grad_clip: 0.05, warmup_fraction: 0.25, ..base }, &ModelInit::default(), &Device::flex()).is_ok());
}
