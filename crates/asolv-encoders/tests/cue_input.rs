//! The cue input (`cue_input`): what it appends to the features, by hand, and its round trip
//! through a slot file, refused on another backbone.

use std::collections::HashMap;

use asolv_encoders::burn::tensor::{Device, Tensor, TensorData};
use asolv_encoders::cue_input::{CUE_INPUT_KEY, CueInput};
use asolv_encoders::dinov2::DinoV2Config;
use asolv_encoders::training::backbone::{BackboneTrainConfig, Cue, CueBuilt, CueHead};
use asolv_formats::{HostTensor, StateDict, safetensors_io, tensor_digest};

fn backbone(seed: u64) -> StateDict {
    // The default's cues (the raised ones) on a tiny backbone.
    let backbone = DinoV2Config { embed_dim: 16, depth: 1, num_heads: 2, mlp_ratio: 2, patch_size: 2, pos_grid: 4, ..DinoV2Config::vit_s14() };
    let config = BackboneTrainConfig { backbone, input: (4, 6), seed, ..BackboneTrainConfig::sim_default() };
    assert_eq!(config.cues, vec![Cue::Raised, Cue::RaisedChromaticity]);
    CueBuilt::new(&config, None, &Device::flex()).unwrap().backbone_dict()
}

/// A head of the raised cues whose weight is 0: every token wholly raised, of colour `colour`
/// (raw units; the head predicts them standardised).
fn head_file(backbone: &StateDict, colour: [f32; 3]) -> StateDict {
    let (mean, std) = ([0.1f32, 0.2, 0.2, 0.1], [0.3f32, 0.5, 0.5, 0.4]);
    let raw = [1.0, colour[0], colour[1], colour[2]];
    let bias: Vec<f32> = (0..16).map(|i| (raw[i / 4] - mean[i / 4]) / std[i / 4]).collect();
    let mut head = StateDict::default();
    head.insert("cue_head.weight", HostTensor::f32(vec![16, 16], vec![0.0; 256]));
    head.insert("cue_head.bias", HostTensor::f32(vec![16], bias));
    head.info.insert("cues".into(), serde_json::json!(["raised", "raised_chromaticity"]));
    head.info.insert("cue_mean".into(), serde_json::json!(mean));
    head.info.insert("cue_std".into(), serde_json::json!(std));
    head.info.insert("backbone_digest".into(), serde_json::json!(tensor_digest(backbone)));
    head
}

fn features() -> Tensor<3> {
    let values: Vec<f32> = (0..32).map(|i| (i as f32 * 0.37).sin()).collect();
    Tensor::<3>::from_data(TensorData::new(values, [1, 2, 16]), &Device::flex())
}

#[test]
fn the_cue_input_appends_each_tokens_scaled_colour_and_travels_in_the_slot_file() {
    let d = Device::flex();
    let bb = backbone(0);
    let file = head_file(&bb, [1.5, 1.2, 0.3]);
    let cues = CueInput::new(CueHead::from_dict(&file, &bb, 16, 2, &d).unwrap(), 2.0);
    assert_eq!(cues.channels(), 3);
    let out = cues.append(features());
    assert_eq!(out.dims(), [1, 2, 19]);
    let got = out.try_into_vec_as::<f32>().unwrap();
    let given = features().try_into_vec_as::<f32>().unwrap();
    for t in 0..2 {
        assert_eq!(&got[t * 19..t * 19 + 16], &given[t * 16..t * 16 + 16], "the features come first, unchanged");
        let colour = &got[t * 19 + 16..t * 19 + 19];
        assert!(colour.iter().zip([3.0, 2.4, 0.6]).all(|(g, e)| (g - e).abs() < 1e-4), "twice the colour: {colour:?}");
    }

    // Written into a slot file beside the slot model's tensors, and read back.
    let mut slots = StateDict::default();
    slots.insert("s_bind.slots", HostTensor::f32(vec![1, 2, 4], vec![0.5; 8]));
    let mut meta = HashMap::from([("format".to_string(), "\"asolv-solv\"".to_string())]);
    CueInput::embed(&file, 2.0, &mut slots, &mut meta);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("slots.safetensors");
    safetensors_io::write(&path, &slots, meta).unwrap();
    let read = StateDict::load(&path).unwrap();
    let back = CueInput::from_slot_dict(&read, &bb, 16, 2, &d).unwrap().expect("the file has a cue input");
    let again = back.append(features()).try_into_vec_as::<f32>().unwrap();
    assert_eq!(again, got, "the same input from the file");
    let solv_only = CueInput::without(read.clone());
    assert_eq!(solv_only.tensors.keys().collect::<Vec<_>>(), vec!["s_bind.slots"], "SOLV's loader sees its own tensors only");
    let mut plain = read.clone();
    plain.info.remove(CUE_INPUT_KEY);
    assert!(CueInput::from_slot_dict(&plain, &bb, 16, 2, &d).unwrap().is_none(), "SOLV's files have none");

    // Bad files are refused, saying why.
    let err = |dict: &StateDict, backbone: &StateDict| CueInput::from_slot_dict(dict, backbone, 16, 2, &d).err().expect("refused").to_string();
    let e = err(&read, &backbone(1));
    assert!(e.contains("cue input") && e.contains("another backbone"), "{e}");
    let mut unscaled = read.clone();
    unscaled.info.get_mut(CUE_INPUT_KEY).unwrap().as_object_mut().unwrap().remove("scale");
    let e = err(&unscaled, &bb);
    assert!(e.contains("no numeric \"scale\""), "{e}");
    let mut headless = read.clone();
    headless.tensors.remove("cue_input.cue_head.bias");
    let e = err(&headless, &bb);
    assert!(e.contains("no tensor cue_head.bias"), "{e}");
}
