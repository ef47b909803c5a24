//! The `asolv` binary as a user runs it.

use std::path::Path;
use std::process::{Command, Output};

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;

fn asolv(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_asolv")).args(args).output().expect("run asolv")
}

/// A small scripted-expert dataset in `data` (noise up to 8, so that failures come quickly).
fn collect(data: &Path, successes: u32, failures: u32) {
    let o = asolv(&["collect", "--out", data.to_str().unwrap(), "--successes", &successes.to_string(), "--failures", &failures.to_string(), "--max-noise", "8"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

fn frames(dir: &Path, n: u8) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        let img = image::RgbImage::from_fn(80, 60, |x, y| image::Rgb([(x * 3) as u8, (y * 4) as u8, i * 40]));
        img.save(dir.join(format!("f{i}.png"))).unwrap();
    }
}

#[test]
fn encode_writes_representations_sidecar_and_masks_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    frames(&inputs, 3);
    let run = |out: &str| {
        let out = dir.path().join(out);
        let masks = dir.path().join("masks");
        let o = asolv(&[
            "encode", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--random-init", "3",
            "--backbone", "vits14", "--batch", "2", "--save-masks", masks.to_str().unwrap(), "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (out, serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("--json prints JSON"))
    };
    let (a, sidecar) = run("a.npy");
    let t = asolv_formats::npy::read_f32(&a).unwrap();
    assert_eq!(t.shape, vec![3, 912]);
    assert_eq!(sidecar["shape"], serde_json::json!([3, 912]));
    assert_eq!(sidecar["weights"]["random_init"]["seed"], 3);
    assert_eq!(sidecar["inputs"].as_array().unwrap().len(), 3);
    let on_disk: serde_json::Value = serde_json::from_slice(&std::fs::read(a.with_extension("json")).unwrap()).unwrap();
    assert_eq!(on_disk, sidecar);
    for i in 0..3 {
        let m = image::open(dir.path().join(format!("masks/f{i}_masks.png"))).unwrap();
        assert_eq!((m.width(), m.height()), (80, 60));
    }
    // Each slot's "where" part is a distribution over the 10x10 grid.
    let v = t.as_f32().unwrap();
    for slot in 0..4 {
        let w = &v[slot * 228 + 128..slot * 228 + 228];
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
    let (b, _) = run("b.npy");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "same seed, same output");
}

#[test]
fn matmul_bf16_is_recorded_in_the_sidecar_and_close_to_f32() {
    // Scene frames: on synthetic gradients the 12 slots have no objects to find, and bf16's
    // rounding can flip which of them merge (a 78% difference, against 0.7% here).
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    std::fs::create_dir_all(&inputs).unwrap();
    for seed in ["2", "3"] {
        let o = asolv(&["render", "--seed", seed, "--out", inputs.join(format!("f{seed}.png")).to_str().unwrap()]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    }
    let encode = |matmul: &str| {
        let out = dir.path().join(format!("{matmul}.npy"));
        let o = asolv(&["--matmul", matmul, "encode", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        (asolv_formats::npy::read_f32(&out).unwrap().as_f32().unwrap().to_vec(), sidecar["matmul"].as_str().unwrap().to_string())
    };
    let (exact, how) = encode("f32");
    assert_eq!(how, "f32 (FMA)");
    let (reduced, how) = encode("bf16");
    assert!(how.starts_with("bf16"), "{how}");
    let diff: f32 = exact.iter().zip(&reduced).map(|(a, b)| (a - b).powi(2)).sum::<f32>().sqrt();
    let norm: f32 = exact.iter().map(|a| a * a).sum::<f32>().sqrt();
    assert!(diff > 0.0 && diff < 0.05 * norm, "bf16 differs from f32 by {diff} (norm {norm})");
    let bad = asolv(&["--matmul", "f16", "encoders"]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("f32 or bf16"));
}

#[test]
fn encode_without_weights_uses_the_embedded_default_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    frames(dir.path(), 1);
    let out = dir.path().join("x.npy");
    let o = asolv(&["encode", dir.path().to_str().unwrap(), "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("embedded default encoder"));
    let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(sidecar["shape"], serde_json::json!([1, 912]));
    assert!(sidecar["weights"]["embedded_default"]["slots_sha256"].is_string(), "{sidecar}");
    // What taught its backbone, label-free, from the weight file's metadata.
    let supervision = &sidecar["weights"]["embedded_default"]["supervision"];
    assert_eq!(supervision["labels"], false, "{sidecar}");
    assert!(supervision["method"].as_str().unwrap().contains("colour of what stands above the table"), "{supervision}");
    // Its slot model's checkpoint was chosen on labelled validation frames, and the sidecar says so.
    let selection = &sidecar["weights"]["embedded_default"]["checkpoint_selection"];
    assert_eq!((selection["labels"].as_bool(), selection["metric"].as_str()), (Some(true), Some("miou")), "{sidecar}");
    assert!(selection["step"].as_u64() <= selection["of_steps"].as_u64(), "{selection}");
    let half = asolv(&["encode", dir.path().to_str().unwrap(), "--out", out.to_str().unwrap(), "--backbone-weights", "b.pth"]);
    assert!(!half.status.success());
    assert!(String::from_utf8_lossy(&half.stderr).contains("--slot-weights"));
}

#[test]
fn train_slots_trains_on_frame_folders_resumes_and_gives_an_encoder() {
    let dir = tempfile::tempdir().unwrap();
    for v in 0..2 {
        frames(&dir.path().join(format!("videos/video_{v}")), 4);
    }
    let (videos, out) = (dir.path().join("videos"), dir.path().join("trained"));
    let train = |extra: &[&str]| {
        let mut args = vec!["train-slots", "--preset", "sim-scratch", "--videos", videos.to_str().unwrap(), "--epochs", "2", "--steps-per-epoch", "1", "--batch-size", "2", "--out", out.to_str().unwrap(), "--json"];
        args.extend_from_slice(extra);
        asolv(&args)
    };
    let o = train(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((report["steps"].as_u64(), report["videos"].as_u64(), report["frames"].as_u64()), (Some(2), Some(2), Some(8)));
    for f in ["backbone.safetensors", "slots.safetensors", "loss.png", "train.json", "checkpoint/progress.json"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let again = train(&[]);
    assert!(!again.status.success());
    assert!(String::from_utf8_lossy(&again.stderr).contains("--resume"));
    let resumed = train(&["--resume"]);
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));

    let seg = dir.path().join("seg");
    let o = asolv(&[
        "eval-seg", "--backbone-weights", out.join("backbone.safetensors").to_str().unwrap(), "--slot-weights",
        out.join("slots.safetensors").to_str().unwrap(), "--frames", "1", "--out", seg.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// The object cue is the ray-cast ids, one plane per object, and the file records labels.
#[test]
fn train_backbone_with_the_object_cue_says_labels_went_in() {
    let dir = tempfile::tempdir().unwrap();
    let o = asolv(&["train-backbone", "--sim-episodes", "1", "--frame-step", "50", "--cues", "objects", "--steps", "1", "--batch-size", "1", "--out", dir.path().to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let backbone = asolv_formats::StateDict::load(&dir.path().join("backbone.safetensors")).unwrap();
    let supervision = &backbone.info["supervision"];
    assert_eq!((&supervision["labels"], &supervision["cues"]), (&serde_json::json!(true), &serde_json::json!(["objects"])), "{supervision}");
    // Each frame's fraction of robot, cup, container and spheres pixels, averaged: the robot
    // and the container are in view in every frame, the spheres in the cup.
    let head = asolv_formats::StateDict::load(&dir.path().join("cue_head.safetensors")).unwrap();
    let mean: Vec<f64> = serde_json::from_value(head.info["cue_mean"].clone()).unwrap();
    assert_eq!(mean.len(), 4);
    assert!((0.05..0.5).contains(&mean[0]) && (0.001..0.1).contains(&mean[1]) && (0.001..0.1).contains(&mean[2]) && mean[3] < mean[1], "{mean:?}");
}

#[test]
fn train_backbone_then_train_slots_on_its_frozen_features_gives_an_encoder_that_names_its_backbone() {
    let dir = tempfile::tempdir().unwrap();
    let (bb, slots) = (dir.path().join("bb"), dir.path().join("slots"));
    let o = asolv(&[
        "train-backbone", "--sim-episodes", "1", "--frame-step", "50", "--cues", "chromaticity,flow,travel,depth,moving,moving_chromaticity", "--steps", "2", "--batch-size", "2",
        "--affinity-weight", "0.5", "--out", bb.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["steps"], 2);
    let cues = serde_json::json!(["chromaticity", "flow", "travel", "depth", "moving", "moving_chromaticity"]);
    assert_eq!(report["config"]["cues"], cues);
    assert_eq!(report["config"]["affinity_weight"], 0.5);
    assert!(report["final_loss"].as_f64().unwrap().is_finite());
    let backbone = bb.join("backbone.safetensors");
    let o = asolv(&[
        "train-slots", "--sim-episodes", "1", "--frame-step", "50", "--backbone-weights", backbone.to_str().unwrap(), "--epochs", "1", "--steps-per-epoch", "2",
        "--batch-size", "2", "--slot-value-weight", "0.5", "--slot-value-scale", "4", "--merge-distance", "0", "--cluster-balanced", "false", "--out", slots.to_str().unwrap(),
        "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let config = &report["config"];
    assert_eq!(config["target"], "backbone_features", "SOLV's target on a pretrained backbone");
    assert_eq!(config["slots"]["grid"], serde_json::json!([24, 32]), "the backbone's token grid at its 192x256 input");
    assert_eq!(report["frame_size"], serde_json::json!([192, 256]), "videos rendered at the backbone's input, not upsampled to it");
    assert_eq!(config["backbone_supervision"]["cues"], cues);
    assert_eq!(config["cluster_on"], "backbone_cues", "clustered by the cues its head (beside the backbone) predicts");
    assert_eq!((config["slot_value_weight"].as_f64(), config["slot_value_scale"].as_f64(), config["merge_distance"].as_f64()), (Some(0.5), Some(4.0), Some(0.0)));
    assert_eq!(config["backbone_supervision"]["labels"], false);
    assert!(config["backbone_supervision"]["method"].as_str().unwrap().contains("feature affinity"), "{}", config["backbone_supervision"]);
    assert_eq!(config["cluster_balanced"].as_bool(), Some(false), "the preset's balancing turned off by the flag");
    assert_eq!((config["slots"]["num_slots"].as_u64(), config["slots"]["seeded_starts"].as_bool()), (Some(12), Some(true)), "12 seeded slots: the preset's");
    // The slot file names its backbone: on the one it was trained on it segments, on another
    // it is refused.
    let seg = |backbone: &std::path::Path| {
        asolv(&[
            "eval-seg", "--backbone-weights", backbone.to_str().unwrap(), "--slot-weights", slots.join("slots.safetensors").to_str().unwrap(), "--frames", "1",
            "--out", dir.path().join("seg").to_str().unwrap(), "--json",
        ])
    };
    let o = seg(&slots.join("backbone.safetensors"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // With the cue input the binder reads the head's 3 colour values beside the 128 features,
    // and the slot file carries the head, so the encoder built from it reads them too.
    let cued = dir.path().join("cued");
    let o = asolv(&[
        "train-slots", "--sim-episodes", "1", "--frame-step", "50", "--backbone-weights", backbone.to_str().unwrap(), "--epochs", "1", "--steps-per-epoch", "1",
        "--batch-size", "2", "--cue-input-scale", "3", "--out", cued.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((report["config"]["cue_input_scale"].as_f64(), report["config"]["slots"]["input_dim"].as_u64()), (Some(3.0), Some(131)));
    let file = asolv_formats::StateDict::load(&cued.join("slots.safetensors")).unwrap();
    assert!(file.get("cue_input.cue_head.weight").is_some() && file.info["cue_input"]["scale"] == 3.0, "{:?}", file.info.keys());
    let o = asolv(&[
        "eval-seg", "--backbone-weights", cued.join("backbone.safetensors").to_str().unwrap(), "--slot-weights", cued.join("slots.safetensors").to_str().unwrap(), "--frames", "1",
        "--out", dir.path().join("seg").to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // What the backbone's features separate before any slot model: k-means of its tokens.
    let o = asolv(&[
        "eval-seg", "--backbone-weights", slots.join("backbone.safetensors").to_str().unwrap(), "--slot-weights", slots.join("slots.safetensors").to_str().unwrap(),
        "--kmeans", "4", "--kmeans-features", "--frames", "1", "--out", dir.path().join("seg").to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["encoder"], "kmeans-backbone-features (K = 4, 24x32 tokens, not learned)");
    assert!(v["weights"]["backbone"].is_string() && v["segmentation"].is_null());
    // Or of the cues its head predicts, read beside the backbone it was trained with.
    let kmeans_cues = |backbone: &std::path::Path| {
        asolv(&[
            "eval-seg", "--backbone-weights", backbone.to_str().unwrap(), "--slot-weights", slots.join("slots.safetensors").to_str().unwrap(), "--kmeans", "4",
            "--kmeans-features", "--kmeans-cues", "--frames", "1", "--out", dir.path().join("seg").to_str().unwrap(), "--json",
        ])
    };
    let o = kmeans_cues(&backbone);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["encoder"], "kmeans-backbone-cues (K = 4, 24x32 tokens, not learned)");
    // The slot run keeps the head beside its copy of the backbone; a backbone alone has none.
    assert!(kmeans_cues(&slots.join("backbone.safetensors")).status.success());
    let alone = dir.path().join("alone");
    std::fs::create_dir_all(&alone).unwrap();
    std::fs::copy(slots.join("backbone.safetensors"), alone.join("backbone.safetensors")).unwrap();
    let o = kmeans_cues(&alone.join("backbone.safetensors"));
    assert!(!o.status.success(), "no cue head beside a backbone alone");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("cue_head.safetensors"), "{err}");
    // Reading pixels by the colour of what moves needs the head: refused without it, and a
    // head trained alone on the frozen backbone serves, the backbone copied unchanged.
    let moving_seg = |backbone: &std::path::Path| {
        asolv(&[
            "eval-seg", "--backbone-weights", backbone.to_str().unwrap(), "--slot-weights", slots.join("slots.safetensors").to_str().unwrap(), "--pixels", "moving_colour",
            "--frames", "1", "--out", dir.path().join("seg").to_str().unwrap(), "--json",
        ])
    };
    let o = moving_seg(&alone.join("backbone.safetensors"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("needs the backbone's cue head") && err.contains("no cue_head.safetensors beside"), "{err}");
    let probe = dir.path().join("probe");
    let o = asolv(&[
        "train-backbone", "--frozen-backbone", alone.join("backbone.safetensors").to_str().unwrap(), "--sim-episodes", "1", "--frame-step", "50", "--steps", "2",
        "--batch-size", "2", "--out", probe.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(report["config"]["frozen_backbone"].is_string() && report["config"]["affinity_weight"] == 0.0, "{report}");
    assert_eq!(std::fs::read(probe.join("backbone.safetensors")).unwrap(), std::fs::read(alone.join("backbone.safetensors")).unwrap());
    let o = moving_seg(&probe.join("backbone.safetensors"));
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["pixels"], "moving_colour");
    let o = asolv(&["train-backbone", "--frozen-backbone", slots.join("slots.safetensors").to_str().unwrap(), "--sim-episodes", "1", "--out", dir.path().join("p2").to_str().unwrap()]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("no backbone_config metadata"), "{err}");
    let other = dir.path().join("other");
    let o = asolv(&["train-backbone", "--sim-episodes", "1", "--frame-step", "50", "--steps", "1", "--batch-size", "1", "--seed", "1", "--out", other.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let o = seg(&other.join("backbone.safetensors"));
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("was trained on another backbone"), "{err}");

    // A backbone without the record of what trained it is refused by the sim-default preset.
    let mut bare = asolv_formats::StateDict::load(&backbone).unwrap();
    let meta: std::collections::HashMap<String, String> = bare.info.iter().filter(|(k, _)| k.as_str() != "supervision").map(|(k, v)| (k.clone(), v.to_string())).collect();
    bare.info.clear();
    asolv_formats::safetensors_io::write(&dir.path().join("bare.safetensors"), &bare, meta).unwrap();
    let o = asolv(&[
        "train-slots", "--sim-episodes", "1", "--frame-step", "50", "--backbone-weights", dir.path().join("bare.safetensors").to_str().unwrap(), "--out",
        dir.path().join("s2").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("has no `supervision` metadata"), "{err}");
    // The sim-default preset needs such a backbone, and says where to get one.
    let o = asolv(&["train-slots", "--sim-episodes", "1", "--out", dir.path().join("s3").to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("asolv train-backbone") && err.contains("--backbone-weights") && err.contains("sim-scratch"), "{err}");
    let o = asolv(&["train-backbone", "--cues", "chromaticity,edges", "--out", dir.path().join("e").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown cue \"edges\""));
}

#[test]
fn train_slots_keeps_the_checkpoint_best_on_validation_frames_resumes_to_it_and_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let (bb, out) = (dir.path().join("bb"), dir.path().join("slots"));
    let o = asolv(&["train-backbone", "--sim-episodes", "1", "--frame-step", "50", "--steps", "1", "--batch-size", "1", "--out", bb.to_str().unwrap()]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let backbone = bb.join("backbone.safetensors");
    let train_into = |out: &Path, select: &str, extra: &[&str]| {
        let mut args = vec![
            "train-slots", "--sim-episodes", "1", "--frame-step", "50", "--backbone-weights", backbone.to_str().unwrap(), "--epochs", "1",
            "--steps-per-epoch", "3", "--batch-size", "2", "--checkpoint-every", "1", "--select-frames", select, "--out", out.to_str().unwrap(), "--json",
        ];
        args.extend_from_slice(extra);
        asolv(&args)
    };
    let train = |select: &str, extra: &[&str]| train_into(&out, select, extra);
    let o = train("2", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let record = &report["checkpoint_selection"];
    let scores: Vec<(u64, f64)> = serde_json::from_value(record["scores"].clone()).unwrap();
    assert_eq!(scores.iter().map(|s| s.0).collect::<Vec<_>>(), vec![1, 2, 3], "every checkpoint scored");
    let best = scores.iter().fold(scores[0], |b, &s| if s.1 > b.1 { s } else { b });
    assert_eq!((record["step"].as_u64(), record["score"].as_f64()), (Some(best.0), Some(best.1)));
    assert_eq!((record["labels"].as_bool(), record["metric"].as_str(), record["of_steps"].as_u64()), (Some(true), Some("miou"), Some(3)));
    // slots.safetensors is the kept checkpoint, and its metadata holds the same record.
    let slots = asolv_formats::StateDict::load(&out.join("slots.safetensors")).unwrap();
    let kept = asolv_formats::StateDict::load(&out.join("best_slots.safetensors")).unwrap();
    assert_eq!(slots.tensors, kept.tensors);
    assert_eq!(slots.info["checkpoint_selection"], *record);
    // The score is eval-seg's mIoU on the validation frames.
    let o = asolv(&[
        "eval-seg", "--backbone-weights", out.join("backbone.safetensors").to_str().unwrap(), "--slot-weights", out.join("slots.safetensors").to_str().unwrap(),
        "--frames", "2", "--first-seed", "3500000", "--out", dir.path().join("seg").to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let seg: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!((seg["miou"].as_f64().unwrap() - best.1).abs() < 1e-12, "{} against {}", seg["miou"], best.1);

    // A finished selection's slot file is the kept checkpoint: a missing score is not taken from it.
    let path = out.join("selection.json");
    let mut state: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    state["scores"].as_array_mut().unwrap().pop();
    std::fs::write(&path, state.to_string()).unwrap();
    let o = train("2", &["--resume"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("already the kept checkpoint"), "{}", String::from_utf8_lossy(&o.stderr));
    // Killed after the last checkpoint but before its score (slots.safetensors is that step's
    // model, as training wrote it): resuming scores it and keeps the same one.
    let last = asolv_formats::StateDict::load(&out.join("checkpoint/step_0000003.safetensors")).unwrap().sub("slots.");
    let meta: std::collections::HashMap<String, String> = kept.info.iter().map(|(k, v)| (k.clone(), v.to_string())).collect();
    asolv_formats::safetensors_io::write(&out.join("slots.safetensors"), &last, meta).unwrap();
    let o = train("2", &["--resume"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let again: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(again["checkpoint_selection"], *record);
    assert_eq!(asolv_formats::StateDict::load(&out.join("slots.safetensors")).unwrap().tensors, kept.tensors);
    let o = train("1", &["--resume"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("scored checkpoints by miou on 2 frames"), "{}", String::from_utf8_lossy(&o.stderr));

    // Chosen without labels: by the agreement of each checkpoint's segmentation with the k-means
    // of its backbone's cue values; its mIoU is recorded beside, not used.
    let free = dir.path().join("free");
    let label_free = |by: &str, extra: &[&str]| train_into(&free, "2", &[&["--select-by", by], extra].concat());
    let o = label_free("cue_agreement", &[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let record = &report["checkpoint_selection"];
    assert_eq!((record["labels"].as_bool(), record["metric"].as_str()), (Some(false), Some("cue_agreement")));
    let agreement: Vec<(u64, f64)> = serde_json::from_value(record["scores"].clone()).unwrap();
    let miou: Vec<(u64, f64)> = serde_json::from_value(record["validation_miou"].clone()).unwrap();
    assert_eq!((agreement.iter().map(|s| s.0).collect::<Vec<_>>(), miou.iter().map(|s| s.0).collect::<Vec<_>>()), (vec![1, 2, 3], vec![1, 2, 3]));
    assert!(agreement.iter().all(|s| (-1.0..=1.0).contains(&s.1)), "Rand indices: {agreement:?}");
    let best = agreement.iter().fold(agreement[0], |b, &s| if s.1 > b.1 { s } else { b });
    assert_eq!((record["step"].as_u64(), record["score"].as_f64()), (Some(best.0), Some(best.1)));
    assert_eq!(miou, scores, "the same model and frames as the labelled run: the same mIoU");
    let o = label_free("miou", &["--resume"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("scored checkpoints by cue_agreement"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = label_free("luck", &[]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown --select-by \"luck\""), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn train_slots_renders_depth_and_the_background_for_the_targets_that_need_them() {
    let dir = tempfile::tempdir().unwrap();
    for (target, starts) in [("pixel_patches_and_depth", None), ("foreground_patches", Some("--centred-slot-starts"))] {
        let out = dir.path().join(target);
        let mut args = vec![
            "train-slots", "--preset", "sim-scratch", "--sim-episodes", "1", "--frame-step", "50", "--target", target, "--epochs", "1", "--steps-per-epoch", "2",
            "--batch-size", "2", "--out", out.to_str().unwrap(), "--json",
        ];
        args.extend(starts);
        let o = asolv(&args);
        assert!(o.status.success(), "{target}: {}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(report["config"]["target"], target);
        assert_eq!(report["config"]["learned_slot_starts"], starts.is_none());
        assert_eq!(report["steps"], 2);
        assert!(report["final_loss"].as_f64().unwrap().is_finite());
    }
    // Recorded videos have neither depth nor, in general, a fixed camera.
    frames(&dir.path().join("videos/video_0"), 3);
    for target in ["pixel_patches_and_depth", "foreground_patches"] {
        let o = asolv(&["train-slots", "--preset", "sim-scratch", "--videos", dir.path().join("videos").to_str().unwrap(), "--target", target, "--out", dir.path().join("v").to_str().unwrap()]);
        assert!(!o.status.success());
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("depth maps") || err.contains("background"), "{target}: {err}");
    }
    let o = asolv(&["train-slots", "--sim-episodes", "1", "--target", "edges", "--out", dir.path().join("e").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown target"));
}

#[test]
fn train_slots_clusters_by_chromaticity_and_paints_a_background_on_request() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("c");
    let o = asolv(&[
        "train-slots", "--preset", "sim-scratch", "--sim-episodes", "1", "--frame-step", "50", "--epochs", "1", "--steps-per-epoch", "2", "--batch-size", "2",
        "--patch-size", "4", "--cluster-weight", "1", "--background-layer", "--motion-mask-weight", "0.5", "--out", out.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let config = &report["config"];
    assert_eq!((config["cluster_weight"].as_f64(), config["motion_mask_weight"].as_f64()), (Some(1.0), Some(0.5)));
    assert_eq!(config["slots"]["segmentation"], "binder", "a clustered model segments by its binder");
    assert_eq!(config["slots"]["pixels"], "chromaticity", "and reads its pixels by the same clustering");
    assert_eq!(config["slots"]["background_layer"], true);
    assert_eq!((config["slots"]["grid"].clone(), config["backbone"]["patch_size"].clone()), (serde_json::json!([24, 32]), serde_json::json!(4)));
    assert!(report["final_loss"].as_f64().unwrap().is_finite());
    // The files carry all of it: eval-seg reads the model back and segments with it.
    let o = asolv(&[
        "eval-seg", "--backbone-weights", out.join("backbone.safetensors").to_str().unwrap(), "--slot-weights",
        out.join("slots.safetensors").to_str().unwrap(), "--frames", "1", "--out", dir.path().join("seg").to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let seg: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((seg["frames"].clone(), seg["segmentation"].clone(), seg["pixels"].clone()), (serde_json::json!(1), serde_json::json!("binder"), serde_json::json!("chromaticity")));
    // The same weights read as SOLV reads them, on request.
    let o = asolv(&[
        "eval-seg", "--backbone-weights", out.join("backbone.safetensors").to_str().unwrap(), "--slot-weights",
        out.join("slots.safetensors").to_str().unwrap(), "--frames", "1", "--segmentation", "decoder", "--pixels", "upsampled", "--out",
        dir.path().join("seg2").to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let seg: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((seg["segmentation"].clone(), seg["pixels"].clone()), (serde_json::json!("decoder"), serde_json::json!("upsampled")));
    let o = asolv(&["eval-seg", "--random-init", "0", "--backbone", "demo", "--image-size", "112x112", "--pixels", "edges", "--out", dir.path().join("seg3").to_str().unwrap()]);
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown pixel readout"), "{}", String::from_utf8_lossy(&o.stderr));

    // Without the clustering loss, SOLV's decoder masks, upsampled.
    let plain = dir.path().join("p");
    let o = asolv(&[
        "train-slots", "--preset", "sim-scratch", "--sim-episodes", "1", "--frame-step", "50", "--epochs", "1", "--steps-per-epoch", "1", "--batch-size", "2", "--cluster-weight", "0",
        "--out", plain.to_str().unwrap(), "--json",
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let slots = serde_json::from_slice::<serde_json::Value>(&o.stdout).unwrap()["config"]["slots"].clone();
    assert_eq!((slots["segmentation"].clone(), slots["pixels"].clone()), (serde_json::json!("decoder"), serde_json::json!("upsampled")));

    let bad = dir.path().join("bad");
    for (extra, expected) in [(["--patch-size", "5"], "must divide"), (["--motion-mask-weight", "1"], "only with the decoder's background layer")] {
        let mut args = vec!["train-slots", "--preset", "sim-scratch", "--sim-episodes", "1", "--frame-step", "50", "--out", bad.to_str().unwrap()];
        args.extend(extra);
        let o = asolv(&args);
        assert!(!o.status.success());
        assert!(String::from_utf8_lossy(&o.stderr).contains(expected), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

#[test]
fn encode_reports_undecodable_images_by_name() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.jpg"), b"not a jpeg").unwrap();
    let out = dir.path().join("o.npy");
    let o = asolv(&["encode", dir.path().to_str().unwrap(), "--out", out.to_str().unwrap(), "--random-init", "0", "--backbone", "vits14"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.jpg"));
    assert!(!out.exists(), "no output on failure");
}

#[test]
fn every_subcommand_has_help() {
    for sub in ["encode", "demo", "bench", "render", "collect", "expert", "sim-check", "bench-sim", "export-toto", "train-bc", "train-iql", "eval", "bench-table", "eval-seg", "train-baseline"] {
        let o = asolv(&[sub, "--help"]);
        assert!(o.status.success() && !o.stdout.is_empty(), "{sub} --help");
    }
}

/// `bench` alternates its runs with a PyTorch side that speaks the script's protocol; here a
/// stand-in for python that answers every run with 0.25 s, so the ratio is known exactly.
#[test]
fn bench_alternates_with_the_pytorch_side_and_prints_json() {
    use std::os::unix::fs::PermissionsExt;
    let dir = tempfile::tempdir().unwrap();
    let python = dir.path().join("python");
    let script = dir.path().join("server.py");
    std::fs::write(&script, "").unwrap();
    // `-c "import torch"` is the availability check; otherwise serve one reply per request.
    let serve = r#"#!/bin/sh
[ "$1" = "-c" ] && exit 0
while read -r line; do
  case "$line" in
    *config*) echo '{"ready": true}' ;;
    *) echo "$line" >> "$0.runs"; echo '{"seconds": 0.25}' ;;
  esac
done
"#;
    std::fs::write(&python, serve).unwrap();
    std::fs::set_permissions(&python, std::fs::Permissions::from_mode(0o755)).unwrap();
    let o = asolv(&[
        "bench", "--only", "baseline byol", "--runs", "3", "--warmup", "1", "--json", "--peak-gflops", "100",
        "--python", python.to_str().unwrap(), "--pytorch-script", script.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rows: serde_json::Value = serde_json::from_slice(&o.stdout).expect("--json prints JSON");
    let row = &rows.as_array().expect("a list of rows")[..];
    assert_eq!(row.len(), 1);
    assert_eq!(row[0]["name"], "baseline byol 224x224 batch 8");
    assert_eq!(row[0]["pytorch_seconds"], 0.25);
    let seconds = row[0]["asolv_seconds"].as_f64().unwrap();
    assert!(seconds > 0.0);
    assert!((row[0]["speed_ratio"].as_f64().unwrap() - 0.25 / seconds).abs() < 1e-9);
    // ResNet-18's 3.63 GFLOP a frame (tests/flop_count.rs), over the run's time and the peak.
    let flops = row[0]["flops"].as_u64().expect("a baseline row counts its FLOPs");
    assert!((flops as f64 / 8.0 / 3.628e9 - 1.0).abs() < 1e-3, "{flops}");
    let gflops = row[0]["asolv_gflops_per_second"].as_f64().unwrap();
    assert!((gflops - flops as f64 / seconds / 1e9).abs() < 1e-6 * gflops);
    assert!((row[0]["fraction_of_peak"].as_f64().unwrap() - gflops / 100.0).abs() < 1e-9);
    // One warm-up and three timed runs on the PyTorch side too.
    assert_eq!(std::fs::read_to_string(dir.path().join("python.runs")).unwrap().lines().count(), 4);
    // Without the script: a clear error, not a broken pipe.
    let o = asolv(&["bench", "--only", "baseline byol", "--python", python.to_str().unwrap(), "--pytorch-script", "/nonexistent/bench.py"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no PyTorch script at /nonexistent/bench.py"));
    let o = asolv(&["bench", "--only", "baseline byol", "--no-pytorch", "--peak-gflops", "0"]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--peak-gflops must be a positive"));
}

#[test]
fn sim_check_passes_on_asolvs_scene_and_prints_json() {
    let o = asolv(&["sim-check", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ok"], true);
    let names: Vec<_> = v["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(names, ["drop_in", "hold", "servo_step_response", "reward_counting", "reset_ranges", "determinism"]);
}

#[test]
fn render_writes_a_png_of_the_task_camera() {
    let dir = tempfile::tempdir().unwrap();
    let (img, ids) = (dir.path().join("f.png"), dir.path().join("ids.png"));
    let o = asolv(&["render", "--seed", "2", "--out", img.to_str().unwrap(), "--ids", ids.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for p in [&img, &ids] {
        let i = image::open(p).unwrap();
        assert_eq!((i.width(), i.height()), (320, 240));
    }
    let bad = asolv(&["render", "--scene", "toto:/nonexistent"]);
    assert!(!bad.status.success());
}

/// collect -> bench-table (joints and a random demo-sized A-SOLV, 2 agents x 2 rollouts) ->
/// the reports; a second run resumes from the agents' folders; `eval` of a stored policy agrees
/// with the table's evaluation.
#[test]
fn bench_table_writes_the_reports_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let (data, out) = (dir.path().join("data"), dir.path().join("table"));
    collect(&data, 2, 1);
    let table_in = |out: &Path| {
        asolv(&[
            "bench-table", "--dataset", data.to_str().unwrap(), "--rows", "joints,asolv-k4", "--random-init", "0",
            "--backbone", "demo", "--image-size", "112x112", "--stride", "100", "--epochs", "1", "--hidden", "64",
            "--agents", "2", "--rollouts", "2", "--cache", dir.path().join("cache").to_str().unwrap(),
            "--out", out.to_str().unwrap(), "--json",
        ])
    };
    let table = || table_in(&out);
    let o = table();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).expect("--json prints report.json");
    let rows = report["rows"].as_array().unwrap();
    assert_eq!(rows.len(), 2);
    assert_eq!((rows[0]["encoder"].as_str(), rows[0]["repr_dim"].as_u64()), (Some("joints-only"), Some(0)));
    assert_eq!((rows[1]["encoder"].as_str(), rows[1]["repr_dim"].as_u64()), (Some("asolv-k4"), Some(912)));
    for r in rows {
        for key in ["agents", "rollouts", "success_rate_mean", "success_rate_std", "reward_mean", "reward_std"] {
            assert!(r[key].is_number(), "{key}");
        }
        assert_eq!((r["agents"].as_u64(), r["rollouts"].as_u64()), (Some(2), Some(2)));
    }
    assert_eq!(report["weights"]["asolv-k4"]["weights"]["random_init"], 0);
    assert!(report["wall_seconds"].is_number());
    for f in ["table.md", "table.csv", "report.json", "success_rate.png", "reward.png", "rollout.gif", "masks.png", "agents/joints/seed_0/loss.png"] {
        assert!(out.join(f).is_file(), "{f}");
    }
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("| asolv-k4 | 912 | 2 x 2 |"), "{md}");

    // Resumed: the agents' policies are reused, the table is the same.
    let policy = out.join("agents/asolv-k4/seed_1/policy.safetensors");
    let before = std::fs::metadata(&policy).unwrap().modified().unwrap();
    let again = table();
    assert!(again.status.success());
    let report2: serde_json::Value = serde_json::from_slice(&again.stdout).unwrap();
    assert_eq!(report2["rows"], report["rows"]);
    assert_eq!(std::fs::metadata(&policy).unwrap().modified().unwrap(), before);
    // Resumed with other settings (here all windows trained on), the agents are not reused.
    let o = asolv(&[
        "bench-table", "--dataset", data.to_str().unwrap(), "--rows", "joints", "--stride", "100", "--epochs", "1", "--hidden", "64",
        "--agents", "1", "--rollouts", "2", "--holdout-fraction", "0", "--out", out.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success() && err.contains("trained with other settings") && err.contains("holdout_fraction"), "{err}");
    assert_eq!(std::fs::metadata(&policy).unwrap().modified().unwrap(), before);

    // The same seeds in another folder give the same table (timings aside).
    let other = table_in(&dir.path().join("other"));
    assert!(other.status.success());
    let without_timings = |v: &serde_json::Value| {
        let mut rows = v["rows"].clone();
        for r in rows.as_array_mut().unwrap() {
            for a in r["per_agent"].as_array_mut().unwrap() {
                a.as_object_mut().unwrap().retain(|k, _| !k.ends_with("_seconds"));
            }
        }
        rows
    };
    assert_eq!(without_timings(&serde_json::from_slice(&other.stdout).unwrap()), without_timings(&report));

    // `eval` of one stored agent reproduces its row entry.
    let o = asolv(&["eval", "--policy", out.join("agents/joints/seed_0").to_str().unwrap(), "--rollouts", "2", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(e["success_rate"], rows[0]["per_agent"][0]["success_rate"]);
    assert_eq!(e["mean_reward"], rows[0]["per_agent"][0]["mean_reward"]);
    assert_eq!(e["rollouts"].as_array().unwrap().len(), 2);
}

/// IQL end to end on a tiny dataset: `train-iql`, `eval` of the stored policy, and the same
/// agent as a `bench-table --algo iql` row, which must reproduce it.
#[test]
fn iql_trains_evaluates_and_makes_a_table_row() {
    let dir = tempfile::tempdir().unwrap();
    let (data, policy, table, cache) = (dir.path().join("data"), dir.path().join("iql"), dir.path().join("table"), dir.path().join("cache"));
    collect(&data, 1, 1);
    let iql = ["--stride", "10", "--iql-steps", "20", "--iql-hidden", "32", "--iql-batch-size", "16", "--cache", cache.to_str().unwrap()];
    let mut args = vec!["train-iql", "--dataset", data.to_str().unwrap(), "--repr", "privileged", "--checkpoint-every", "10", "--out", policy.to_str().unwrap(), "--json"];
    args.extend(iql);
    let o = asolv(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let trained: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((trained["algo"].as_str(), trained["trained"].as_u64(), trained["repr_dim"].as_u64()), (Some("iql"), Some(20), Some(3)), "{trained}");
    // The value, critic and actor losses of the last step.
    let losses = trained["final_loss"].as_array().unwrap();
    assert!(losses.len() == 3 && losses.iter().all(|l| l.as_f64().is_some_and(f64::is_finite)), "{trained}");

    let o = asolv(&["eval", "--policy", policy.to_str().unwrap(), "--rollouts", "2", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(e["rollouts"].as_array().unwrap().len(), 2);
    assert!((0.0..=1.0).contains(&e["success_rate"].as_f64().unwrap()), "{e}");

    let mut args = vec!["bench-table", "--algo", "iql", "--dataset", data.to_str().unwrap(), "--rows", "privileged", "--agents", "1", "--rollouts", "2", "--out", table.to_str().unwrap(), "--json"];
    args.extend(iql);
    let o = asolv(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(report["settings"]["algo"], "iql");
    assert_eq!(report["settings"]["training"]["steps"], 20, "{}", report["settings"]);
    let row = &report["rows"][0];
    assert_eq!((row["encoder"].as_str(), row["agents"].as_u64(), row["rollouts"].as_u64()), (Some("privileged (container position)"), Some(1), Some(2)));
    // Seed 0 with the same settings: the table's agent is the policy trained above.
    assert_eq!((&row["per_agent"][0]["success_rate"], &row["per_agent"][0]["mean_reward"]), (&e["success_rate"], &e["mean_reward"]), "{row}");
}

#[test]
fn eval_seg_prints_its_scores_and_writes_overlays() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("seg");
    let o = asolv(&["eval-seg", "--random-init", "0", "--backbone", "demo", "--image-size", "112x112", "--frames", "2", "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((v["frames"].as_u64(), v["encoder"].as_str()), (Some(2), Some("asolv-k4")));
    for key in ["fg_ari", "miou"] {
        let x = v[key].as_f64().unwrap();
        assert!((-1.0..=1.0).contains(&x), "{key} {x}");
    }
    assert_eq!(v["weights"]["random_init"], 0);
    // Each object's matched IoU, averaged over the frames it is in view in; mIoU is their mean
    // frame by frame.
    let objects = v["per_object"].as_object().unwrap();
    assert_eq!(objects.keys().collect::<Vec<_>>(), ["container", "cup", "robot", "spheres"]);
    assert_eq!(objects["robot"]["frames"], 2, "the robot is in every frame");
    for (name, s) in objects {
        if let Some(iou) = s["iou"].as_f64() {
            assert!((0.0..=1.0).contains(&iou), "{name} {iou}");
        }
    }
    // Each matched slot's "where" centroid against its object's, within the 10x10 grid.
    for (name, s) in objects {
        let placed = &s["where_error"];
        assert!(placed.is_null() || (0.0..=10.0 * 2f64.sqrt()).contains(&placed.as_f64().unwrap()), "{name} {placed}");
    }
    assert!(v["per_frame"][0]["where_error"].as_object().unwrap().keys().all(|k| objects.contains_key(k)));
    for f in v["per_frame"].as_array().unwrap() {
        let ious: Vec<f64> = f["per_object"].as_object().unwrap().values().map(|x| x.as_f64().unwrap()).collect();
        let mean = ious.iter().sum::<f64>() / ious.len() as f64;
        assert!((mean - f["miou"].as_f64().unwrap()).abs() < 1e-12);
    }
    for i in 0..2 {
        let img = image::open(out.join(format!("frame_{i:03}.png"))).unwrap();
        assert_eq!((img.width(), img.height()), (320, 240));
    }
    // The non-learned reference: k-means of chromaticity, scored the same way.
    let o = asolv(&["eval-seg", "--kmeans", "4", "--kmeans-grid", "96x128", "--frames", "2", "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["encoder"], "kmeans-chromaticity (K = 4, 96x128 blocks, not learned)");
    assert!(v["weights"].is_null() && v["segmentation"].is_null() && v["pixels"].is_null(), "no encoder, no masks");
    assert!(v["per_object"]["robot"]["where_error"].is_null(), "no \"where\" without an encoder");
    // Colour alone finds the cup and the container (the probe's figure at 96x128: 0.71 and 0.70).
    assert!(v["per_object"]["container"]["iou"].as_f64().unwrap() > 0.3, "{}", v["per_object"]);
    // Objects left out count as background: FG-ARI and mIoU then score the others alone.
    let o = asolv(&["eval-seg", "--kmeans", "4", "--kmeans-grid", "96x128", "--frames", "2", "--objects", "cup,container", "--out", out.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["per_object"].as_object().unwrap().keys().collect::<Vec<_>>(), ["container", "cup"]);
    let o = asolv(&["eval-seg", "--kmeans", "4", "--frames", "1", "--objects", "robot,mug", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no object \"mug\" in the scene; its objects are robot, cup, container, spheres"), "{err}");
    let o = asolv(&["eval-seg", "--kmeans", "0", "--frames", "1", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--kmeans 0: 1 to 255 clusters"), "{}", String::from_utf8_lossy(&o.stderr));
    let o = asolv(&["eval-seg", "--kmeans", "4", "--kmeans-grid", "96", "--frames", "1", "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--kmeans-grid \"96\" is not HxW"), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn the_embedded_default_finds_the_robot_the_container_and_the_cup_in_held_out_frames() {
    // The issue's bars for the robot (0.7), the container (0.5), the cup (0.3), FG-ARI (0.8) and
    // the container's "where" (within one grid cell), on the first 3 of eval-seg's held-out
    // frames: a regression check of the shipped weights and their readout, not a benchmark
    // (docs/results.md has the 20-frame figures).
    let dir = tempfile::tempdir().unwrap();
    let o = asolv(&["eval-seg", "--frames", "3", "--out", dir.path().join("seg").to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert!(v["weights"]["embedded_default"].is_object(), "{}", v["weights"]);
    assert_eq!((v["segmentation"].as_str(), v["pixels"].as_str()), (Some("binder"), Some("moving_colour")), "the default reads pixels by the colour of what stands out");
    let object = |name: &str, field: &str| v["per_object"][name][field].as_f64().unwrap();
    assert!(object("robot", "iou") >= 0.7 && object("container", "iou") >= 0.5 && object("cup", "iou") >= 0.3, "{}", v["per_object"]);
    assert!(object("container", "where_error") <= 1.0, "{}", v["per_object"]);
    let fg_ari = v["fg_ari"].as_f64().unwrap();
    assert!(fg_ari >= 0.8, "FG-ARI {fg_ari}");
}

/// Narrow random-weight baseline files in the official formats (scripts/make_baseline_fixtures.py).
fn baseline_fixture(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../asolv-encoders/tests/fixtures/baselines").join(name).to_string_lossy().into_owned()
}

#[test]
fn encoders_lists_the_baselines_with_their_sizes_and_files() {
    let o = asolv(&["encoders", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let list: Vec<serde_json::Value> = serde_json::from_slice(&o.stdout).expect("--json prints a list");
    for (name, dim, file) in [
        ("resnet50", 2048, "resnet50-19c8e357.pth"),
        ("moco", 2048, "moco_v2_800ep_pretrain.pth.tar"),
        ("byol", 512, "BYOL_18_pour_100.pt"),
        ("clip", 512, "ViT-B-32.pt"),
        ("dinov2", 768, "dinov2_vitb14_pretrain.pth"),
        ("asolv-k4", 912, "embedded default"),
        ("asolv-k8-what", 1024, "embedded default"),
        ("backbone-global", 128, "patch tokens averaged"),
    ] {
        let e = list.iter().find(|e| e["name"] == name).unwrap_or_else(|| panic!("{name} not listed"));
        assert_eq!(e["dim"], dim, "{name}");
        assert!(e["weights"].as_str().unwrap().contains(file), "{name}: {}", e["weights"]);
        // The embedded default says what taught its backbone; the baselines have no such record.
        let own = name.starts_with("asolv") || name == "backbone-global";
        assert_eq!(e["supervision"]["labels"].as_bool(), own.then_some(false), "{name}: {}", e["supervision"]);
        // And how its slot checkpoint was chosen (with labels), where it was.
        assert_eq!(e["checkpoint_selection"]["labels"].as_bool(), name.starts_with("asolv").then_some(true), "{name}: {}", e["checkpoint_selection"]);
    }
}

#[test]
fn encode_with_a_baseline_loads_its_file_or_says_it_is_random() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    frames(&inputs, 2);
    let out = dir.path().join("x.npy");
    let encode = |extra: &[&str]| {
        let mut args = vec!["encode", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--json"];
        args.extend_from_slice(extra);
        asolv(&args)
    };
    let byol = baseline_fixture("byol_basic.pt");
    let o = encode(&["--baseline", "byol", "--baseline-weights", &format!("byol={byol}")]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // The fixture is a ResNet-18 of width 8: 64 features per frame.
    assert_eq!((sidecar["encoder"].as_str(), &sidecar["shape"]), (Some("byol"), &serde_json::json!([2, 64])));
    assert_eq!(sidecar["weights"]["files"][0]["sha256"].as_str().unwrap().len(), 64);
    assert_eq!(asolv_formats::npy::read_f32(&out).unwrap().shape, vec![2, 64]);

    let o = encode(&["--baseline", "clip", "--baseline-seed", "5"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("RANDOM"));
    let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((sidecar["encoder"].as_str(), &sidecar["shape"]), (Some("clip (random init)"), &serde_json::json!([2, 512])));

    // The embedded default's backbone without its slots: one 128-d mean of its tokens.
    let o = encode(&["--baseline", "backbone-global"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!((sidecar["encoder"].as_str(), &sidecar["shape"]), (Some("backbone-global"), &serde_json::json!([2, 128])));
    assert!(sidecar["layout"].as_str().unwrap().contains("mean of the backbone's patch tokens"), "{sidecar}");
    let o = encode(&["--baseline", "backbone-global", "--save-masks", dir.path().join("m").to_str().unwrap()]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("needs slot masks"), "{}", String::from_utf8_lossy(&o.stderr));

    let o = encode(&["--baseline", "resnet"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("backbone-global, resnet50, moco, byol, clip or dinov2"), "{}", String::from_utf8_lossy(&o.stderr));
    // A file of another baseline is refused with what is wrong with it.
    let o = encode(&["--baseline", "resnet50", "--baseline-weights", &format!("resnet50={byol}")]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("holds BasicBlocks"), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `train-baseline byol|moco` on one rollout's frames, a few steps at 32x32: the file it
/// writes is the baseline's, encoding frames at the size it was trained at.
#[test]
fn train_baseline_writes_weights_the_baseline_reads() {
    // A batch of 2 cannot split into MoCo's 4 norm groups: MoCo runs it with shuffle BN off.
    for (method, groups, loss_bound) in [("byol", &[][..], 8.0), ("moco", &["--bn-groups", "1"][..], 2.0 * 5.0 + 1025f64.ln())] {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join(method);
        let train = |extra: &[&str]| {
            let mut args = vec!["train-baseline", method, "--sim-episodes", "1", "--frame-step", "100", "--steps", "2", "--batch-size", "2", "--image-side", "32", "--checkpoint-every", "1", "--out", out.to_str().unwrap()];
            args.extend_from_slice(groups);
            args.extend_from_slice(extra);
            asolv(&args)
        };
        let o = train(&["--json"]);
        assert!(o.status.success(), "{method}: {}", String::from_utf8_lossy(&o.stderr));
        let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!((report["method"].as_str(), &report["steps"]), (Some(method), &serde_json::json!(2)));
        assert!(report["final_loss"].as_f64().is_some_and(|l| (0.0..=loss_bound).contains(&l)), "{report}");
        assert!(out.join("loss.png").is_file() && out.join("train.json").is_file());
        let inputs = dir.path().join("in");
        frames(&inputs, 2);
        let npy = dir.path().join("x.npy");
        let weights = format!("{method}={}", out.join(format!("{method}.safetensors")).display());
        let o = asolv(&["encode", inputs.to_str().unwrap(), "--out", npy.to_str().unwrap(), "--baseline", method, "--baseline-weights", &weights, "--json"]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let sidecar: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!((sidecar["encoder"].as_str(), &sidecar["shape"]), (Some(method), &serde_json::json!([2, 512])));
        // Killed runs resume; a finished folder is not overwritten without --resume.
        let o = train(&[]);
        assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("--resume"), "{}", String::from_utf8_lossy(&o.stderr));
    }
}

/// Norm groups the batch does not split into are refused before any frame is rendered, not
/// quietly turned off; BYOL has no such option.
#[test]
fn train_baseline_refuses_norm_groups_the_batch_cannot_hold() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("run");
    for (method, extra, expected) in [
        ("moco", &["--batch-size", "6"][..], "a batch of 6 must split into 4 batch-norm groups"),
        ("moco", &["--batch-size", "8", "--bn-groups", "8"][..], "a batch of 8 must split into 8 batch-norm groups"),
        ("byol", &["--bn-groups", "2"][..], "--bn-groups applies to moco only"),
    ] {
        let mut args = vec!["train-baseline", method, "--out", out.to_str().unwrap()];
        args.extend_from_slice(extra);
        let o = asolv(&args);
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && stderr.contains(expected), "{method} {extra:?}: {stderr}");
    }
    assert!(!out.exists(), "a refused run must not start");
}

/// The shared tiny DINOv2 with its configuration as metadata (its 24-wide heads cannot be read
/// off the tensors), in `dir`.
fn tiny_dinov2(dir: &Path) -> String {
    let weights = asolv_formats::StateDict::load(&reference_files::fixtures_dir().join("dinov2_tiny.pth")).unwrap();
    let config = r#"{"embed_dim":96,"depth":2,"num_heads":4,"mlp_ratio":4,"patch_size":14,"pos_grid":37,"interpolate_offset":0.1,"layernorm_eps":1e-6}"#;
    let path = dir.join("dinov2_tiny.safetensors");
    asolv_formats::safetensors_io::write(&path, &weights, [("backbone_config".to_string(), config.to_string())].into()).unwrap();
    path.to_string_lossy().into_owned()
}

/// Every baseline as a table row: the narrow fixtures where the test has them (the full-size
/// random networks cost minutes on 2 cores), BYOL randomly initialised and labelled so.
#[test]
fn bench_table_runs_every_baseline_and_labels_random_ones() {
    let dir = tempfile::tempdir().unwrap();
    let (data, out) = (dir.path().join("data"), dir.path().join("table"));
    collect(&data, 1, 1);
    let weights = [
        format!("resnet50={}", baseline_fixture("resnet_bottleneck.pth")),
        format!("moco={}", baseline_fixture("moco_bottleneck.pth.tar")),
        format!("clip={}", baseline_fixture("clip_visual_jit.pt")),
        format!("dinov2={}", tiny_dinov2(dir.path())),
    ];
    let cache = dir.path().join("cache");
    let mut args = vec![
        "bench-table", "--dataset", data.to_str().unwrap(), "--rows", "joints,baselines",
        "--stride", "100", "--epochs", "1", "--hidden", "32", "--agents", "1", "--rollouts", "1",
        "--cache", cache.to_str().unwrap(), "--out", out.to_str().unwrap(), "--json",
    ];
    // Weight files that name no row, or no baseline, are refused before any training.
    for (rows, weight) in [("joints,clip", weights[0].as_str()), ("joints,baselines", "resnet=x.pth"), ("joints,baselines", "clip.pt")] {
        let mut bad = args.clone();
        bad[4] = rows;
        bad.extend(["--baseline-weights", weight]);
        let o = asolv(&bad);
        assert!(!o.status.success(), "{rows} {weight}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("not in --rows") || err.contains("unknown encoder") || err.contains("NAME=FILE"), "{err}");
        assert!(!out.join("agents").exists(), "nothing trained");
    }
    for w in &weights {
        args.extend(["--baseline-weights", w.as_str()]);
    }
    args.push("--random-baselines");
    let o = asolv(&args);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let rows: Vec<(String, u64)> =
        report["rows"].as_array().unwrap().iter().map(|r| (r["encoder"].as_str().unwrap().to_string(), r["repr_dim"].as_u64().unwrap())).collect();
    let expected = [("joints-only", 0), ("resnet50", 256), ("moco", 256), ("byol (random init)", 512), ("clip", 32), ("dinov2", 96)];
    assert_eq!(rows, expected.map(|(n, d)| (n.to_string(), d)));
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("| byol (random init) | 512 |"), "{md}");
    // A stored agent records its baseline and weights: `eval` rebuilds both and reproduces it.
    let o = asolv(&["eval", "--policy", out.join("agents/clip/seed_0").to_str().unwrap(), "--rollouts", "1", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let e: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let clip = &report["rows"][4]["per_agent"][0];
    assert_eq!((&e["success_rate"], &e["mean_reward"]), (&clip["success_rate"], &clip["mean_reward"]));
    // Without --random-baselines a baseline given no weights gets no figures, only the reason
    // (the finished joints agent is reused). The embedded default's backbone without slots is
    // a row of its own.
    let mut no_weights = args[..20].to_vec(); // the settings above, without the weight files
    no_weights[4] = "joints,byol,backbone-global";
    let o = asolv(&no_weights);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let byol = &report["rows"][1];
    assert_eq!((byol["encoder"].as_str(), byol["agents"].as_u64(), byol["repr_dim"].as_u64()), (Some("byol"), Some(0), Some(512)), "{byol}");
    assert!(byol["not_run"].as_str().unwrap().contains("weights needed: --baseline-weights byol=FILE"), "{byol}");
    let md = std::fs::read_to_string(out.join("table.md")).unwrap();
    assert!(md.contains("| byol | 512 | - | weights needed"), "{md}");
    let global = &report["rows"][2];
    assert_eq!((global["encoder"].as_str(), global["agents"].as_u64(), global["repr_dim"].as_u64()), (Some("backbone-global"), Some(1), Some(128)), "{global}");
    assert!(report["weights"]["backbone-global"]["weights"]["embedded_default"]["backbone"].is_string(), "{}", report["weights"]);
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn replay_prints_totos_steps_and_writes_frames_without_changing_them() {
    let toto = reference_files::toto_sim_dir().display().to_string();
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../asolv-sim/tests/fixtures/replay");
    // The first episode of the committed input, cut to 40 steps.
    let input: serde_json::Value = serde_json::from_slice(&std::fs::read(fixtures.join("input.json")).unwrap()).unwrap();
    let mut first = input["episodes"][0].clone();
    first["actions"] = serde_json::json!(first["actions"].as_array().unwrap()[..40]);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("in.json");
    std::fs::write(&path, serde_json::to_vec(&serde_json::json!({ "episodes": [first] })).unwrap()).unwrap();
    let scene = format!("toto:{toto}");
    let frames = dir.path().join("frames");
    let run = |extra: &[&str]| {
        let mut args = vec!["replay", "--scene", &scene, "--input", path.to_str().unwrap(), "--json"];
        args.extend_from_slice(extra);
        let o = asolv(&args);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("--json prints JSON")
    };
    let plain = run(&[]);
    let reference: serde_json::Value = serde_json::from_slice(&std::fs::read(fixtures.join("reference.json")).unwrap()).unwrap();
    assert_eq!(plain["mujoco"], reference["mujoco"]);
    let e = &plain["episodes"][0];
    assert_eq!(e["joints"].as_array().unwrap()[..], reference["episodes"][0]["joints"].as_array().unwrap()[..40]);
    assert_eq!(e["rewards"].as_array().unwrap()[..], reference["episodes"][0]["rewards"].as_array().unwrap()[..40]);
    assert_eq!(e["final_particles"].as_array().unwrap().len(), 12);
    // Rendering each step leaves the simulation as it was.
    let with_frames = run(&["--frames", frames.to_str().unwrap()]);
    assert_eq!(with_frames, plain);
    let pngs = std::fs::read_dir(frames.join("episode_000")).unwrap().count();
    assert_eq!(pngs, 40);
    let img = image::open(frames.join("episode_000/step_00039.png")).unwrap();
    assert_eq!((img.width(), img.height()), (320, 240));
    // TOTO's files as this MuJoCo reads them (no pinned mug inertial): MuJoCo's own replay of
    // that model, step for step, and not the pinned one's.
    let scene = format!("toto-as-loaded:{toto}");
    let o = asolv(&["replay", "--scene", &scene, "--input", path.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let loaded: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let reference: serde_json::Value = serde_json::from_slice(&std::fs::read(fixtures.join("reference_as_loaded.json")).unwrap()).unwrap();
    let e = &loaded["episodes"][0];
    assert_eq!(e["joints"].as_array().unwrap()[..], reference["episodes"][0]["joints"].as_array().unwrap()[..40]);
    assert_eq!(e["rewards"].as_array().unwrap()[..], reference["episodes"][0]["rewards"].as_array().unwrap()[..40]);
    assert_ne!(e["joints"], plain["episodes"][0]["joints"]);
}

/// `replay --frames --frame-every K --frame-format jpg` on a collected dataset: steps 0, K, 2K
/// ... of each episode as 320x240 JPEGs in YouTube-VIS's layout; K = 0 is refused.
#[test]
fn replay_writes_every_kth_frame_in_the_format_asked() {
    let dir = tempfile::tempdir().unwrap();
    let (data, frames) = (dir.path().join("data"), dir.path().join("frames"));
    collect(&data, 1, 0);
    let replay = |every: &str| asolv(&["replay", "--input", data.to_str().unwrap(), "--frames", frames.to_str().unwrap(), "--frame-every", every, "--frame-format", "jpg", "--json"]);
    let o = replay("0");
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--frame-every must be at least 1"));
    let o = replay("100");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let steps = report["episodes"][0]["rewards"].as_array().unwrap().len();
    let mut names: Vec<String> = std::fs::read_dir(frames.join("episode_000")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    names.sort();
    let expected: Vec<String> = (0..steps).step_by(100).map(|t| format!("step_{t:05}.jpg")).collect();
    assert_eq!(names, expected);
    let img = image::open(frames.join("episode_000").join(&expected[1])).unwrap();
    assert_eq!((img.width(), img.height()), (320, 240));
}

/// `asolv ... | head`: the reader closes the pipe before asolv writes. The command ends quietly
/// with status 0, even with RUST_BACKTRACE set (as it is on many machines): no panic, no trace.
#[test]
fn a_closed_stdout_ends_the_command_quietly() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    frames(&inputs, 2);
    let out = dir.path().join("r.npy");
    let encode = ["encode", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--random-init", "1", "--backbone", "demo", "--json"];
    for args in [&["encoders", "--json"][..], &["encoders"][..], &encode[..]] {
        let (reader, writer) = std::io::pipe().unwrap();
        drop(reader);
        let o = Command::new(env!("CARGO_BIN_EXE_asolv")).args(args).env("RUST_BACKTRACE", "1").stdout(writer).output().unwrap();
        let stderr = String::from_utf8_lossy(&o.stderr);
        assert!(o.status.success(), "{args:?}: {:?} {stderr}", o.status);
        assert!(!stderr.contains("panicked") && !stderr.contains("Broken pipe") && !stderr.contains("backtrace"), "{args:?}: {stderr}");
    }
    // The work was done: only its report had nowhere to go.
    assert_eq!(asolv_formats::npy::read_f32(&out).unwrap().shape, vec![2, 912]);
}

/// An error is one line of what went wrong, with no backtrace unless RUST_BACKTRACE asks for one.
#[test]
fn errors_carry_no_backtrace_unless_asked() {
    let o = Command::new(env!("CARGO_BIN_EXE_asolv"))
        .args(["encode", "/nonexistent/frames", "--out", "/nonexistent/r.npy", "--random-init", "1"])
        .env_remove("RUST_BACKTRACE")
        .env_remove("RUST_LIB_BACKTRACE")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(stderr.contains("error: ") && stderr.contains("/nonexistent/frames"), "{stderr}");
    assert!(!stderr.contains("backtrace") && !stderr.contains("panicked"), "{stderr}");
}
