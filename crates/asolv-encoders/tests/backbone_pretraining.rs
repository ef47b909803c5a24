//! Backbone pretraining on dense cues (`training::backbone`) on a tiny configuration: the cues
//! and the loss by hand, gradients against finite differences, resume after a kill, and the
//! supervision record in the saved file.

use asolv_encoders::burn::module::Module;
use asolv_encoders::burn::optim::GradientsParams;
use asolv_encoders::burn::tensor::{Device, Tensor, TensorData};
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::training::backbone::{AFFINITY_SCALE, BackboneProgress, BackboneTrainConfig, CUE_HEAD_FILE, Cue, CueBuilt, CueFrames, CueHead, Supervision, affinity_loss, cue_statistics, step_loss, train_backbone, train_cue_head};
use asolv_encoders::weights::transposed;
use asolv_encoders::EncoderError;
use asolv_formats::{HostData, StateDict};
use image::{Rgb, RgbImage};

fn tiny() -> BackboneTrainConfig {
    BackboneTrainConfig {
        backbone: DinoV2Config { embed_dim: 16, depth: 1, num_heads: 2, mlp_ratio: 2, patch_size: 2, pos_grid: 4, ..DinoV2Config::vit_s14() },
        input: (4, 6),
        positions: true,
        cues: vec![Cue::Chromaticity, Cue::Travel],
        batch_size: 3,
        steps: 40,
        lr: 3e-3,
        warmup_fraction: 0.05,
        grad_clip: 1.0,
        seed: 9,
        checkpoint_every: 4,
        affinity_weight: 0.0,
        frozen_backbone: None,
    }
}

/// A red square moving over grey, its travel map 1 on the square and 0 elsewhere.
fn frames() -> CueFrames {
    let (mut images, mut maps) = (vec![], vec![]);
    for t in 0..6u32 {
        let mut img = RgbImage::from_pixel(6, 4, Rgb([120, 120, 120]));
        let mut travel = vec![0.0f32; 24];
        for y in 1..3 {
            for x in [t % 5, t % 5 + 1] {
                img.put_pixel(x, y, Rgb([200, 40, 40]));
                travel[(y * 6 + x) as usize] = 1.0;
            }
        }
        images.push(img);
        maps.push(travel);
    }
    CueFrames { images, maps, background: Some(RgbImage::from_pixel(6, 4, Rgb([120, 120, 120]))), label: "square".into() }
}

/// [`frames`] with one mask per moving cue: the square's travel map serves as what moves.
fn moving_frames() -> CueFrames {
    let mut frames = frames();
    frames.maps = frames.maps.iter().map(|m| [m.clone(), m.clone()].concat()).collect();
    frames.background = None;
    frames
}

fn progress_for(config: &BackboneTrainConfig, frames: &CueFrames) -> BackboneProgress {
    let (cue_mean, cue_std) = cue_statistics(frames, config).unwrap();
    BackboneProgress { config: config.clone(), data: frames.fingerprint(), cue_mean, cue_std, steps_done: 0, losses: vec![], seconds: 0.0 }
}

#[test]
fn cues_are_chromaticity_then_the_simulators_maps_and_the_loss_is_their_mse() {
    let config = tiny();
    let frames = frames();
    let cues = frames.cues(&config, 0).unwrap();
    assert_eq!(cues.len(), 4 * 24, "3 chromaticity channels and 1 travel channel of 4x6");
    // Grey: chromaticity 3 * 120 / (360 + 2.55) for each channel (the floor is 0.01 of 0..3).
    let grey = 3.0 * (120.0 / 255.0) / (3.0 * 120.0 / 255.0 + 0.01);
    assert!((cues[0] - grey).abs() < 1e-5 && (cues[24] - grey).abs() < 1e-5 && (cues[48] - grey).abs() < 1e-5);
    // Red (200, 40, 40) at (0, 1): 3 * 200 / 280 in red, 3 * 40 / 280 in green.
    let sum = 280.0 / 255.0 + 0.01;
    assert!((cues[6] - 3.0 * (200.0 / 255.0) / sum).abs() < 1e-5 && (cues[24 + 6] - 3.0 * (40.0 / 255.0) / sum).abs() < 1e-5);
    assert_eq!(&cues[72..], &frames.maps[0][..], "the travel map follows");

    // A model that predicts its head's bias alone: the loss is the mean of (bias - target)^2
    // over the standardised cues of the batch's frames.
    let progress = progress_for(&config, &frames);
    let built = CueBuilt::new(&config, None, &Device::flex()).unwrap();
    let mut all = built.combined();
    let out = all.get("cue_head.weight").unwrap().shape.clone();
    all.insert("cue_head.weight".to_string(), asolv_formats::HostTensor::f32(out.clone(), vec![0.0; out.iter().product()]));
    all.insert("cue_head.bias".to_string(), asolv_formats::HostTensor::f32(vec![out[0]], vec![0.25; out[0]]));
    let zero_head = CueBuilt::new(&config, Some(&all), &Device::flex()).unwrap();
    let loss: f32 = step_loss(&zero_head, &frames, &progress, 0, &Device::flex()).unwrap().into_scalar();
    // The batch's frames, drawn as training draws them: every frame's standardised cues.
    let mean_over = |i: usize| -> f64 {
        let c = frames.cues(&config, i).unwrap();
        let (mean, std) = (&progress.cue_mean, &progress.cue_std);
        let squares: f64 = c.chunks(24).enumerate().map(|(ch, v)| v.iter().map(|x| (0.25 - ((x - mean[ch]) / std[ch]) as f64).powi(2)).sum::<f64>()).sum();
        squares / c.len() as f64
    };
    let candidates: Vec<f64> = (0..6).map(mean_over).collect();
    // Three frames drawn with replacement: the loss is the mean of three of these.
    let found = (0..6).flat_map(|a| (0..6).flat_map(move |b| (0..6).map(move |c| (a, b, c)))).any(|(a, b, c)| ((candidates[a] + candidates[b] + candidates[c]) / 3.0 - loss as f64).abs() < 1e-5);
    assert!(found, "loss {loss} is not a mean of three frames' {candidates:?}");
}

#[test]
fn foreground_cues_are_what_differs_from_the_background_and_its_colour() {
    let config = BackboneTrainConfig { cues: vec![Cue::Foreground, Cue::ForegroundChromaticity], ..tiny() };
    let mut frames = frames();
    frames.maps = vec![vec![]; frames.images.len()];
    let cues = frames.cues(&config, 0).unwrap();
    assert_eq!(cues.len(), 4 * 24);
    // Frame 0's square covers x 0..2, y 1..3 (pixels 6, 7, 12, 13).
    let square = [6usize, 7, 12, 13];
    for i in 0..24 {
        let inside = square.contains(&i);
        assert_eq!(cues[i], f32::from(u8::from(inside)), "foreground at pixel {i}");
        // Red (200, 40, 40): chromaticity 3 * 200 / 280 (less the floor) inside, 0 outside.
        let red = 3.0 * (200.0 / 255.0) / (280.0 / 255.0 + 0.01);
        assert!((cues[24 + i] - if inside { red } else { 0.0 }).abs() < 1e-5, "red chromaticity at pixel {i}: {}", cues[24 + i]);
    }
    // A pixel within 10/255 of the background is background.
    frames.images[0].put_pixel(5, 0, Rgb([125, 120, 115]));
    assert_eq!(frames.cues(&config, 0).unwrap()[5], 0.0);
    frames.images[0].put_pixel(5, 0, Rgb([131, 120, 120]));
    assert_eq!(frames.cues(&config, 0).unwrap()[5], 1.0);
    frames.background = None;
    let err = frames.cues(&config, 0).unwrap_err().to_string();
    assert!(err.contains("need the videos' background"), "{err}");
}

#[test]
fn moving_cues_are_the_simulators_mask_and_the_colour_under_it() {
    let config = BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], ..tiny() };
    let mut frames = moving_frames();
    let cues = frames.cues(&config, 0).unwrap();
    assert_eq!(cues.len(), 4 * 24, "the mask, then 3 chromaticity channels under it");
    let red = 3.0 * (200.0 / 255.0) / (280.0 / 255.0 + 0.01);
    let green = 3.0 * (40.0 / 255.0) / (280.0 / 255.0 + 0.01);
    for i in 0..24 {
        let inside = [6usize, 7, 12, 13].contains(&i);
        assert_eq!(cues[i], f32::from(u8::from(inside)), "moving at pixel {i}");
        let (r, g) = if inside { (red, green) } else { (0.0, 0.0) };
        assert!((cues[24 + i] - r).abs() < 1e-5 && (cues[48 + i] - g).abs() < 1e-5, "chromaticity at pixel {i}");
    }
    // A fractional mask (the map resized at an edge) scales the colour.
    frames.maps[0][24 + 6] = 0.5;
    assert!((frames.cues(&config, 0).unwrap()[24 + 6] - 0.5 * red).abs() < 1e-5);
    frames.maps[1].truncate(24);
    let err = frames.cues(&config, 1).unwrap_err().to_string();
    assert!(err.contains("frame 1 has 24 cue values, 2 maps"), "{err}");
}

#[test]
fn the_cue_head_file_gives_each_tokens_mean_predicted_cue_and_only_for_its_backbone() {
    let config = BackboneTrainConfig { steps: 4, ..tiny() };
    let dir = tempfile::tempdir().unwrap();
    train_backbone(&frames(), &config, dir.path(), false, &Device::flex(), |_| {}).unwrap();
    let backbone = StateDict::load(&dir.path().join("backbone.safetensors")).unwrap();
    let file = StateDict::load(&dir.path().join(CUE_HEAD_FILE)).unwrap();
    let head = CueHead::from_dict(&file, &backbone, 16, 2, &Device::flex()).unwrap();
    // By hand: out = W x + b over 4 channels x 4 pixels, channel-major; each channel's mean.
    let x: Vec<f32> = (0..16).map(|i| (i as f32 * 0.37).sin()).collect();
    let (w, b) = (file.get("cue_head.weight").unwrap(), file.get("cue_head.bias").unwrap());
    assert_eq!((w.shape.clone(), b.shape.clone()), (vec![16, 16], vec![16]));
    let (w, b) = (w.to_f32_vec(), b.to_f32_vec());
    let out: Vec<f32> = (0..16).map(|j| b[j] + (0..16).map(|d| w[j * 16 + d] * x[d]).sum::<f32>()).collect();
    let expected: Vec<f32> = out.chunks(4).map(|c| c.iter().sum::<f32>() / 4.0).collect();
    let tokens = Tensor::<3>::from_data(TensorData::new(x, [1, 1, 16]), &Device::flex());
    let got = head.token_cues(tokens).try_into_vec_as::<f32>().unwrap();
    assert!(got.iter().zip(&expected).all(|(g, e)| (g - e).abs() < 1e-5), "{got:?} vs {expected:?}");
    // Another backbone's head, or a head without the record, is refused.
    let mut other = backbone.clone();
    let t = other.tensors.get_mut("cls_token").unwrap();
    *t = asolv_formats::HostTensor::f32(t.shape.clone(), vec![0.5; t.shape.iter().product()]);
    let err = CueHead::from_dict(&file, &other, 16, 2, &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("another backbone"), "{err}");
    let mut bare = file.clone();
    bare.info.clear();
    let err = CueHead::from_dict(&bare, &backbone, 16, 2, &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("backbone_digest"), "{err}");
    let mut short = file.clone();
    short.info.insert("cue_std".into(), serde_json::json!([1.0, 1.0]));
    let err = CueHead::from_dict(&short, &backbone, 16, 2, &Device::flex()).err().expect("refused").to_string();
    assert!(err.contains("4 / 2 channel statistics"), "{err}");
}

#[test]
fn with_the_moving_cues_tokens_cluster_by_the_colour_of_what_moves_in_them() {
    let config = BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], ..tiny() };
    let backbone = CueBuilt::new(&config, None, &Device::flex()).unwrap().backbone_dict();
    // A head whose weight is 0 predicts its bias: per channel, its 4 pixels' standardised values.
    let (mean, std) = ([0.1f32, 0.2, 0.2, 0.1], [0.3f32, 0.5, 0.5, 0.4]);
    let head_for = |moving: [f32; 4], colour: [f32; 3]| {
        let raw: Vec<f32> = (0..4).flat_map(|ch| (0..4).map(move |px| if ch == 0 { moving[px] } else { colour[ch - 1] * moving[px] })).collect();
        constant_head(&backbone, &["moving", "moving_chromaticity"], &raw, mean, std)
    };
    let values = |head: &CueHead| head.clustering_values(Tensor::<3>::zeros([1, 1, 16], &Device::flex())).try_into_vec_as::<f32>().unwrap();
    // Most of the token moves (mean 0.75): its moving pixels' colour, (sum of m c) / (sum of m).
    let got = values(&head_for([0.5, 1.0, 0.5, 1.0], [1.5, 1.2, 0.3]));
    assert!(got.iter().zip([1.5, 1.2, 0.3]).all(|(g, e)| (g - e).abs() < 1e-4), "{got:?}");
    // An edge token, a quarter moving, is the static stage: 0.
    assert_eq!(values(&head_for([0.0, 1.0, 0.0, 0.0], [1.5, 1.2, 0.3])), vec![0.0; 3]);
}

#[test]
fn with_the_raised_cues_tokens_cluster_by_the_colour_of_what_stands_above_the_table() {
    // The same maps as the moving cues (the mask once per cue), the same values from them.
    let config = BackboneTrainConfig { cues: vec![Cue::Raised, Cue::RaisedChromaticity], ..tiny() };
    let moving = BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], ..tiny() };
    assert_eq!(moving_frames().cues(&config, 2).unwrap(), moving_frames().cues(&moving, 2).unwrap());
    let backbone = CueBuilt::new(&config, None, &Device::flex()).unwrap().backbone_dict();
    let (mean, std) = ([0.1f32, 0.2, 0.2, 0.1], [0.3f32, 0.5, 0.5, 0.4]);
    let raw: Vec<f32> = (0..4).flat_map(|ch| (0..4).map(move |px| { let m = [1.0, 1.0, 0.0, 1.0][px]; if ch == 0 { m } else { [0.9, 1.1, 1.0][ch - 1] * m } })).collect();
    let head = constant_head(&backbone, &["raised", "raised_chromaticity"], &raw, mean, std);
    let got = head.clustering_values(Tensor::<3>::zeros([1, 1, 16], &Device::flex())).try_into_vec_as::<f32>().unwrap();
    assert!(got.iter().zip([0.9, 1.1, 1.0]).all(|(g, e)| (g - e).abs() < 1e-4), "{got:?}");
    assert!(head.gives_colours() && head.predicts_mask());
    // With both masks, the raised one is the readout's: pixel 1 of each patch raised, pixel 2 moving.
    let raw: Vec<f32> = (0..4).flat_map(|ch| (0..4).map(move |px| f32::from(u8::from((ch == 0 && px == 2) || (ch == 1 && px == 1))))).collect();
    let head = constant_head(&backbone, &["moving", "raised", "depth", "travel"], &raw, [0.0; 4], [1.0; 4]);
    let plane = head.mask_pixels(Tensor::<3>::zeros([1, 1, 16], &Device::flex()), (1, 1)).unwrap().try_into_vec_as::<f32>().unwrap();
    assert_eq!(plane, vec![0.0, 1.0, 0.0, 0.0]);
    // The weights' record names the colour it grouped by, and no labels.
    let dir = tempfile::tempdir().unwrap();
    train_backbone(&moving_frames(), &BackboneTrainConfig { steps: 2, affinity_weight: 1.0, ..config }, dir.path(), false, &Device::flex(), |_| {}).unwrap();
    let supervision = Supervision::of(&StateDict::load(&dir.path().join("backbone.safetensors")).unwrap()).unwrap().unwrap();
    assert!(!supervision.labels && supervision.method.contains("stands above the table"), "{supervision:?}");
}

/// [`frames`] with the object cue's 4 maps: the square is the "robot", nothing else is shown.
fn object_frames() -> CueFrames {
    let mut frames = frames();
    frames.maps = frames.maps.iter().map(|m| [m.clone(), vec![0.0; 3 * 24]].concat()).collect();
    frames.background = None;
    frames
}

#[test]
fn with_the_object_cue_tokens_cluster_by_their_objects_and_the_file_says_labels_went_in() {
    let config = BackboneTrainConfig { cues: vec![Cue::Objects], ..tiny() };
    let cues = object_frames().cues(&config, 0).unwrap();
    assert_eq!(cues.len(), 4 * 24);
    assert!(cues[..24].iter().enumerate().all(|(i, &v)| v == f32::from(u8::from([6usize, 7, 12, 13].contains(&i)))) && cues[24..].iter().all(|&v| v == 0.0));
    let backbone = CueBuilt::new(&config, None, &Device::flex()).unwrap().backbone_dict();
    // Pixels: robot, robot, cup, stage -> the token's object fractions (1/2, 1/4, 0, 0), raw.
    let (mean, std) = ([0.2f32, 0.1, 0.05, 0.0], [0.4f32, 0.3, 0.2, 1.0]);
    let raw = [[1.0f32, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [0.0; 4], [0.0; 4]].concat();
    let head = constant_head(&backbone, &["objects"], &raw, mean, std);
    let got = head.clustering_values(Tensor::<3>::zeros([1, 1, 16], &Device::flex())).try_into_vec_as::<f32>().unwrap();
    assert!(got.iter().zip([0.5, 0.25, 0.0, 0.0]).all(|(g, e)| (g - e).abs() < 1e-5), "{got:?}");
    assert!(!head.gives_colours());
    // With the moving cues too, the objects are what tokens group by.
    let mut dict = StateDict::default();
    for (cues, channels) in [(serde_json::json!(["moving", "objects", "moving_chromaticity"]), 4), (serde_json::json!(["moving", "moving_chromaticity"]), 3)] {
        dict.info.insert("cues".into(), cues);
        assert_eq!(CueHead::value_channels_in(&dict).unwrap(), channels);
    }
    // The weights' record: labels went in.
    let dir = tempfile::tempdir().unwrap();
    train_backbone(&object_frames(), &BackboneTrainConfig { steps: 2, affinity_weight: 1.0, ..config }, dir.path(), false, &Device::flex(), |_| {}).unwrap();
    let supervision = Supervision::of(&StateDict::load(&dir.path().join("backbone.safetensors")).unwrap()).unwrap().unwrap();
    assert!(supervision.labels && supervision.summary().starts_with("with labels: objects"), "{supervision:?}");
    assert!(supervision.method.contains("object ids"), "{}", supervision.method);
}

#[test]
fn every_gradient_matches_finite_differences() {
    check_gradients(&tiny(), &frames());
}

#[test]
fn every_gradient_matches_finite_differences_with_the_feature_affinity_loss() {
    check_gradients(&BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], affinity_weight: 2.0, ..tiny() }, &moving_frames());
}

#[test]
fn every_gradient_matches_finite_differences_with_the_affinity_by_what_stands_above_the_table() {
    check_gradients(&BackboneTrainConfig { cues: vec![Cue::Raised, Cue::RaisedChromaticity], affinity_weight: 2.0, ..tiny() }, &moving_frames());
}

#[test]
fn every_gradient_matches_finite_differences_with_the_affinity_by_objects() {
    check_gradients(&BackboneTrainConfig { cues: vec![Cue::Objects], affinity_weight: 2.0, ..tiny() }, &object_frames());
}

#[test]
fn features_should_correlate_as_the_colour_of_what_moves_in_their_tokens_agrees() {
    let d = Device::flex();
    let t2 = |v: Vec<f32>, shape: [usize; 2]| Tensor::<2>::from_data(TensorData::new(v, shape), &d);
    // Tokens 0 and 1 alike (correlation 1), token 2 their opposite (-1).
    let features = t2(vec![1.0, -1.0, 1.0, -1.0, -1.0, 1.0], [3, 2]);
    // Values: 0 and 1 the same, 2 far (target exp(-3 / 0.09), nought): the four pairs with
    // token 2 miss their target by 1. Weights: 1/2 for tokens 0 and 1 (two alike), 1 for 2, so
    // the errors weigh 4 x 1/2 of (1/2 + 1/2 + 1)^2.
    let loss = |values: Vec<f32>| affinity_loss(features.clone(), t2(values, [3, 3])).into_scalar::<f32>();
    let far = loss(vec![0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
    assert!((far - 2.0 / 4.0).abs() < 1e-5, "{far}");
    // Token 1 one AFFINITY_SCALE from token 0: their target is a = 1/e, missed by 1 - a twice,
    // and tokens 0 and 1 weigh w = 1 / (1 + a) each.
    let near = loss(vec![0.0, 0.0, 0.0, AFFINITY_SCALE, 0.0, 0.0, 1.0, 1.0, 1.0]);
    let (a, w) = ((-1.0f32).exp(), 1.0 / (1.0 + (-1.0f32).exp()));
    let expected = (2.0 * w * w * (1.0 - a).powi(2) + 4.0 * w) / (2.0 * w + 1.0).powi(2);
    assert!((near - expected).abs() < 1e-5, "{near} vs {expected}");
    // Features alike within a thing and uncorrelated between things cost nothing.
    let orthogonal = t2(vec![1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0, 1.0, 1.0, -1.0, -1.0], [3, 4]);
    let aligned = affinity_loss(orthogonal, t2(vec![0.0; 6].into_iter().chain([2.0; 3]).collect(), [3, 3])).into_scalar::<f32>();
    assert!(aligned < 1e-5, "{aligned}");
}

#[test]
fn the_feature_affinity_loss_adds_to_the_cue_loss_and_needs_the_moving_cues() {
    let frames = moving_frames();
    let config = BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], ..tiny() };
    let with = BackboneTrainConfig { affinity_weight: 1.0, ..config.clone() };
    let built = CueBuilt::new(&config, None, &Device::flex()).unwrap();
    let at = |c: &BackboneTrainConfig| step_loss(&built, &frames, &progress_for(c, &frames), 1, &Device::flex()).unwrap().into_scalar::<f32>();
    let added = at(&with) - at(&config);
    // A mean of squared differences between a correlation and a target in [0, 1].
    assert!(added > 1e-4 && added <= 4.0, "{added}");
    let dir = tempfile::tempdir().unwrap();
    let err = train_backbone(&self::frames(), &BackboneTrainConfig { affinity_weight: 1.0, ..tiny() }, dir.path(), false, &Device::flex(), |_| {}).unwrap_err().to_string();
    assert!(err.contains("needs the cues moving and moving_chromaticity"), "{err}");
}

fn check_gradients(config: &BackboneTrainConfig, frames: &CueFrames) {
    let progress = progress_for(config, frames);
    let ad = Device::flex().autodiff();
    let mut built = CueBuilt::new(config, None, &ad).unwrap();
    built.model = built.model.freeze().set_require_grad(true);
    let grads = GradientsParams::from_grads(step_loss(&built, frames, &progress, 3, &ad).unwrap().backward(), &built.model);
    let dict = built.combined();
    let loss_at = |d: &StateDict| -> f64 {
        let b = CueBuilt::new(config, Some(d), &Device::flex()).unwrap();
        step_loss(&b, frames, &progress, 3, &Device::flex()).unwrap().into_scalar::<f32>() as f64
    };
    let mut checked = 0;
    for r in built.records() {
        // The head reads the tokens before the final norm.
        if matches!(r.name.as_str(), "norm.weight" | "norm.bias") {
            continue;
        }
        let rank = if r.transposed { 2 } else { r.shape.len() };
        let g: Vec<f32> = match rank {
            1 => grads.get::<1>(r.id).map(|t: Tensor<1>| t.try_into_vec_as::<f32>().unwrap()),
            2 => grads.get::<2>(r.id).map(|t: Tensor<2>| t.try_into_vec_as::<f32>().unwrap()),
            3 => grads.get::<3>(r.id).map(|t: Tensor<3>| t.try_into_vec_as::<f32>().unwrap()),
            _ => None,
        }
        .unwrap_or_else(|| panic!("{} got no gradient", r.name));
        let g = if r.transposed { transposed(&g, g.len() / r.shape[0], r.shape[0]) } else { g };
        let name = if r.name.starts_with("cue_head") { r.name.clone() } else { format!("backbone.{}", r.name) };
        let largest = (0..g.len()).max_by(|&a, &b| g[a].abs().total_cmp(&g[b].abs())).unwrap();
        let values = match &dict.get(&name).unwrap().data {
            HostData::F32(v) => v.clone(),
            HostData::I64(_) => unreachable!(),
        };
        let rms = (values.iter().map(|x| x * x).sum::<f32>() / values.len() as f32).sqrt();
        let eps = 1e-2 * rms.clamp(0.1, 1.0);
        let central = |h: f32| {
            let shifted = |delta: f32| {
                let mut d = dict.clone();
                if let HostData::F32(v) = &mut d.tensors.get_mut(&name).unwrap().data {
                    v[largest] += delta;
                }
                loss_at(&d)
            };
            let (lp, lm) = (shifted(h), shifted(-h));
            ((lp - lm) / (2.0 * h as f64), lp.abs().max(lm.abs()))
        };
        // Richardson's extrapolation, as the slot model's gradient test does.
        let ((near, loss), (far, _)) = (central(eps), central(2.0 * eps));
        let fd = (4.0 * near - far) / 3.0;
        let resolution = 1.5 * 2.0 * f64::from(f32::EPSILON) * loss / eps as f64;
        let a = g[largest] as f64;
        assert!((fd - a).abs() <= 0.05 * a.abs().max(fd.abs()) + resolution, "{name}[{largest}]: autodiff {a:.6}, finite differences {fd:.6}");
        checked += 1;
    }
    assert!(checked >= 12, "{checked} parameters checked");
}

#[test]
fn a_killed_run_resumes_to_the_same_weights_and_the_file_says_what_supervised_it() {
    let config = tiny();
    let frames = frames();
    let device = Device::flex();
    let whole = tempfile::tempdir().unwrap();
    let full = train_backbone(&frames, &config, whole.path(), false, &device, |_| {}).unwrap();
    let first: f32 = full.losses[..5].iter().sum::<f32>() / 5.0;
    let last: f32 = full.losses[35..].iter().sum::<f32>() / 5.0;
    assert!(last < 0.8 * first, "loss {first} -> {last}");

    let killed = tempfile::tempdir().unwrap();
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        train_backbone(&frames, &config, killed.path(), false, &device, |s| assert!(s.step < 11, "killed at step 11"))
    }));
    assert!(run.is_err(), "the run was interrupted");
    let again = train_backbone(&frames, &config, killed.path(), false, &device, |_| {});
    assert!(matches!(again, Err(EncoderError::Checkpoint { .. })), "an existing run is not overwritten without --resume");
    let resumed = train_backbone(&frames, &config, killed.path(), true, &device, |_| {}).unwrap();
    assert_eq!(resumed.losses, full.losses);
    let (a, b) = (StateDict::load(&whole.path().join("backbone.safetensors")).unwrap(), StateDict::load(&killed.path().join("backbone.safetensors")).unwrap());
    assert_eq!(a.tensors, b.tensors, "the backbone differs after resuming");
    assert!(a.tensors.keys().all(|k| !k.starts_with("cue_head")), "the cue head is not part of the backbone");
    let other = BackboneTrainConfig { lr: 1e-3, ..config.clone() };
    assert!(matches!(train_backbone(&frames, &other, killed.path(), true, &device, |_| {}), Err(EncoderError::Checkpoint { .. })));

    let supervision = Supervision::of(&a).unwrap().expect("the file records its supervision");
    assert_eq!(supervision.cues, config.cues);
    assert!(!supervision.labels);
    assert_eq!((supervision.steps, supervision.data.as_str()), (40, frames.fingerprint().as_str()));
    assert_eq!(supervision.summary(), "label-free: chromaticity, travel (40 steps)");
    assert_eq!(DinoV2Config::of(&a).unwrap(), config.backbone);
    // A file without the record has none; a malformed record is an error naming the key.
    let mut bare = a.clone();
    bare.info.remove(Supervision::KEY);
    assert_eq!(Supervision::of(&bare).unwrap(), None);
    bare.info.insert(Supervision::KEY.into(), serde_json::json!({"cues": 3}));
    assert!(Supervision::of(&bare).unwrap_err().contains("supervision"));
}

#[test]
fn frames_of_the_wrong_size_or_without_their_maps_are_errors() {
    let config = tiny();
    let mut frames = frames();
    frames.maps[2].pop();
    let err = cue_statistics(&frames, &config).unwrap_err().to_string();
    assert!(err.contains("frame 2 has 23 cue values"), "{err}");
    let mut frames = self::frames();
    frames.images[1] = RgbImage::new(8, 4);
    let err = cue_statistics(&frames, &config).unwrap_err().to_string();
    assert!(err.contains("frame 1 is 4x8"), "{err}");
    let mut frames = self::frames();
    frames.maps[0][3] = f32::NAN;
    assert!(matches!(cue_statistics(&frames, &config), Err(EncoderError::NonFinite(_))));
}

#[test]
fn a_cue_head_trained_on_a_frozen_backbone_leaves_it_bit_for_bit_and_reads_it() {
    let device = Device::flex();
    let config = BackboneTrainConfig { cues: vec![Cue::Moving, Cue::MovingChromaticity], ..tiny() };
    let frames = moving_frames();
    let pretrained = tempfile::tempdir().unwrap();
    train_backbone(&frames, &BackboneTrainConfig { steps: 8, ..config.clone() }, pretrained.path(), false, &device, |_| {}).unwrap();
    let backbone = StateDict::load(&pretrained.path().join("backbone.safetensors")).unwrap();
    let probe = tempfile::tempdir().unwrap();
    let progress = train_cue_head(&frames, &config, &backbone, probe.path(), false, &device, |_| {}).unwrap();
    let (first, last) = (progress.losses[..5].iter().sum::<f32>() / 5.0, progress.losses[35..].iter().sum::<f32>() / 5.0);
    assert!(last < 0.9 * first, "the head learns: loss {first} -> {last}");
    assert_eq!(progress.config.frozen_backbone.as_deref(), Some(asolv_formats::tensor_digest(&backbone).as_str()));
    // The head records the digest of the backbone as it was after training, and loads only for
    // a backbone of that digest: the frozen one, unchanged.
    assert!(!probe.path().join("backbone.safetensors").exists(), "a head-only run writes no backbone");
    let head = StateDict::load(&probe.path().join(CUE_HEAD_FILE)).unwrap();
    assert!(CueHead::from_dict(&head, &backbone, 16, 2, &device).unwrap().predicts_mask());
    // Its killed run resumes to the same head.
    let killed = tempfile::tempdir().unwrap();
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| train_cue_head(&frames, &config, &backbone, killed.path(), false, &device, |s| assert!(s.step < 7, "killed at step 7"))));
    assert!(run.is_err());
    let resumed = train_cue_head(&frames, &config, &backbone, killed.path(), true, &device, |_| {}).unwrap();
    assert_eq!(resumed.losses, progress.losses);
    assert_eq!(StateDict::load(&killed.path().join(CUE_HEAD_FILE)).unwrap().tensors, head.tensors);
    // The affinity loss shapes the backbone's features: with a frozen one it is refused, as is
    // a frozen configuration given to train_backbone.
    let err = train_cue_head(&frames, &BackboneTrainConfig { affinity_weight: 1.0, ..config.clone() }, &backbone, tempfile::tempdir().unwrap().path(), false, &device, |_| {}).unwrap_err().to_string();
    assert!(err.contains("frozen backbone has none to train"), "{err}");
    let frozen = BackboneTrainConfig { frozen_backbone: Some("x".into()), ..config };
    let err = train_backbone(&frames, &frozen, tempfile::tempdir().unwrap().path(), false, &device, |_| {}).unwrap_err().to_string();
    assert!(err.contains("train_cue_head"), "{err}");
}

#[test]
fn the_heads_moving_mask_lies_at_its_pixels_places() {
    // A 2x3 token grid of 2x2 patches; a head with weight 0 predicts its bias, the same for
    // every token: moving pixel (row 0, column 1) of each patch, the rest static.
    let config = BackboneTrainConfig { cues: vec![Cue::Chromaticity, Cue::Moving], ..tiny() };
    let backbone = CueBuilt::new(&config, None, &Device::flex()).unwrap().backbone_dict();
    let (mean, std) = ([0.0f32, 0.0, 0.0, 0.25], [1.0f32, 1.0, 1.0, 0.5]);
    let raw: Vec<f32> = (0..4).flat_map(|ch| (0..4).map(move |px| if ch == 3 && px == 1 { 1.0 } else if ch == 3 { 0.0 } else { 1.0 })).collect();
    let head = constant_head(&backbone, &["chromaticity", "moving"], &raw, mean, std);
    let plane = head.mask_pixels(Tensor::<3>::zeros([1, 6, 16], &Device::flex()), (2, 3)).unwrap();
    assert_eq!(plane.dims(), [1, 4, 6]);
    let got = plane.try_into_vec_as::<f32>().unwrap();
    // Rows 0 and 2 of the 4x6 image start each token's patch; its column 1 is moving.
    let expected: Vec<f32> = (0..24).map(|i| if (i / 6) % 2 == 0 && (i % 6) % 2 == 1 { 1.0 } else { 0.0 }).collect();
    assert!(got.iter().zip(&expected).all(|(g, e)| (g - e).abs() < 1e-5), "{got:?}");
}

/// A cue head on the tiny config's 16-d tokens of 2x2 patches with 4 cue channels, whose
/// weight is 0: every token gets `raw` (channel-major, 4 pixels each), stored standardised
/// by `mean` and `std` in its bias.
fn constant_head(backbone: &StateDict, cues: &[&str], raw: &[f32], mean: [f32; 4], std: [f32; 4]) -> CueHead {
    let bias: Vec<f32> = raw.iter().enumerate().map(|(i, v)| (v - mean[i / 4]) / std[i / 4]).collect();
    let mut head = StateDict::default();
    head.insert("cue_head.weight", asolv_formats::HostTensor::f32(vec![16, 16], vec![0.0; 256]));
    head.insert("cue_head.bias", asolv_formats::HostTensor::f32(vec![16], bias));
    head.info.insert("cues".into(), serde_json::json!(cues));
    head.info.insert("cue_mean".into(), serde_json::json!(mean));
    head.info.insert("cue_std".into(), serde_json::json!(std));
    head.info.insert("backbone_digest".into(), serde_json::json!(asolv_formats::tensor_digest(backbone)));
    CueHead::from_dict(&head, backbone, 16, 2, &Device::flex()).unwrap()
}
