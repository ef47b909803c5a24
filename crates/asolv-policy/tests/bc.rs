//! TOTO's BC: it fits a small synthetic task, is reproducible for a seed, resumes after a kill
//! to the same weights, and its checkpoints round-trip and refuse damaged files.

use asolv_policy::bc::{BcConfig, BcPolicy, train_bc};
use asolv_policy::Policy;
use asolv_policy::samples::{Trajectory, bc_samples};
use burn::tensor::Device;

/// Two "container positions" c in {-1, 1} seen in the observation: the right chunk depends on
/// c, so a policy must read its input to fit.
fn dataset() -> Vec<Trajectory> {
    (0..8)
        .map(|k| {
            let c = if k % 2 == 0 { 1.0 } else { -1.0 };
            let t_len = 30;
            let observations = (0..t_len).flat_map(|t| [t as f32 / 30.0, c]).collect();
            let actions = (0..t_len).map(|t| std::array::from_fn(|j| c * (t as f32 / 30.0 + j as f32 * 0.1))).collect();
            Trajectory { obs_dim: 2, stride: 1, observations, actions, rewards: vec![0.0; t_len], success: true }
        })
        .collect()
}

fn config() -> BcConfig {
    BcConfig { horizon: 3, hidden: 64, dropout: 0.1, lr: 1e-3, batch_size: 16, epochs: 60, seed: 7 }
}

#[test]
fn fits_a_task_that_needs_its_input() {
    let samples = bc_samples(&dataset(), 3).unwrap();
    let labels_var = {
        let m = samples.labels.iter().sum::<f32>() / samples.labels.len() as f32;
        samples.labels.iter().map(|y| (y - m).powi(2)).sum::<f32>() / samples.labels.len() as f32
    };
    let (policy, progress) = train_bc(&samples, &config(), serde_json::json!({}), None, &Device::flex(), |_| {}).unwrap();
    assert_eq!(progress.losses.len(), 60);
    let last = *progress.losses.last().unwrap();
    assert!(last < 0.02 * labels_var, "training loss {last} vs label variance {labels_var}");
    // Predictions on held-out times, both containers.
    let obs = [0.5f32, 1.0, 0.5, -1.0];
    let out = policy.predict(&obs).unwrap();
    for (row, c) in [(0, 1.0f32), (1, -1.0)] {
        for j in 0..7 {
            let want = c * (0.5 + j as f32 * 0.1);
            let got = out[row * 21 + j];
            assert!((got - want).abs() < 0.1, "c {c} joint {j}: {got} vs {want}");
        }
    }
}

#[test]
fn same_seed_same_policy_and_a_resumed_run_matches_an_uninterrupted_one() {
    let samples = bc_samples(&dataset(), 3).unwrap();
    let cfg = BcConfig { epochs: 4, ..config() };
    let dev = Device::flex();
    let obs = [0.2f32, 1.0, 0.7, -1.0];
    let (a, pa) = train_bc(&samples, &cfg, serde_json::json!({}), None, &dev, |_| {}).unwrap();
    let (b, _) = train_bc(&samples, &cfg, serde_json::json!({}), None, &dev, |_| {}).unwrap();
    assert_eq!(a.predict(&obs).unwrap(), b.predict(&obs).unwrap());

    // A run "killed" after 2 epochs (its checkpoint folder as the first call left it), resumed.
    let dir = tempfile::tempdir().unwrap();
    let half = BcConfig { epochs: 2, ..cfg.clone() };
    train_bc(&samples, &half, serde_json::json!({}), Some(dir.path()), &dev, |_| {}).unwrap();
    let progress = dir.path().join("progress.json");
    let text = std::fs::read_to_string(&progress).unwrap().replace("\"epochs\": 2", "\"epochs\": 4");
    std::fs::write(&progress, text).unwrap();
    let mut epochs_run = vec![];
    let (c, pc) = train_bc(&samples, &cfg, serde_json::json!({}), Some(dir.path()), &dev, |r| epochs_run.push(r.epoch)).unwrap();
    assert_eq!(epochs_run, vec![3, 4]);
    assert_eq!(pc.losses, pa.losses);
    assert_eq!(c.predict(&obs).unwrap(), a.predict(&obs).unwrap());
    // Other settings in the same folder are refused.
    let other = BcConfig { seed: 8, ..cfg };
    assert!(train_bc(&samples, &other, serde_json::json!({}), Some(dir.path()), &dev, |_| {}).is_err());
}

#[test]
fn checkpoints_round_trip_and_damaged_ones_are_errors() {
    let samples = bc_samples(&dataset(), 3).unwrap();
    let cfg = BcConfig { epochs: 1, ..config() };
    let dev = Device::flex();
    let meta = serde_json::json!({"encoder": "joints"});
    let (p, _) = train_bc(&samples, &cfg, meta.clone(), None, &dev, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path()).unwrap();
    let q = BcPolicy::load(dir.path(), &dev).unwrap();
    let obs = [0.3f32, -1.0];
    assert_eq!(p.predict(&obs).unwrap(), q.predict(&obs).unwrap());
    assert_eq!((q.meta.clone(), q.config.clone(), q.inp.clone(), q.out.clone()), (meta, cfg.clone(), p.inp.clone(), p.out.clone()));
    // Bad input to predict.
    assert!(p.predict(&[0.1, 0.2, 0.3]).is_err());
    assert!(p.predict(&[f32::NAN, 0.0]).is_err());
    // A policy.json claiming another input size: every mis-shaped key is listed.
    let json = dir.path().join("policy.json");
    let text = std::fs::read_to_string(&json).unwrap();
    std::fs::write(&json, text.replace("\"in_dim\": 2", "\"in_dim\": 5")).unwrap();
    let e = BcPolicy::load(dir.path(), &dev).err().unwrap().to_string();
    assert!(e.contains("fc1.fc.weight") && e.contains("inp_mean") && e.contains("[64, 5]"), "{e}");
    std::fs::write(&json, &text).unwrap();
    // Truncated weights.
    let w = dir.path().join("policy.safetensors");
    let bytes = std::fs::read(&w).unwrap();
    std::fs::write(&w, &bytes[..bytes.len() / 2]).unwrap();
    assert!(BcPolicy::load(dir.path(), &dev).is_err());
}

#[test]
fn parameters_carry_totos_names_and_xavier_normal_scale() {
    let samples = bc_samples(&dataset(), 3).unwrap();
    let cfg = BcConfig { epochs: 0, hidden: 512, ..config() };
    let (p, _) = train_bc(&samples, &cfg, serde_json::json!({}), None, &Device::flex(), |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    p.save(dir.path()).unwrap();
    let dict = asolv_formats::StateDict::load(&dir.path().join("policy.safetensors")).unwrap();
    let names: Vec<&str> = dict.tensors.keys().map(String::as_str).collect();
    assert_eq!(names, ["fc1.fc.bias", "fc1.fc.weight", "fc2.fc.bias", "fc2.fc.weight", "final.bias", "final.weight", "inp_mean", "inp_std", "out_mean", "out_std"]);
    let w = dict.get("fc2.fc.weight").unwrap();
    assert_eq!(w.shape, vec![512, 512]);
    let v = w.as_f32().unwrap();
    let std = (v.iter().map(|x| x * x).sum::<f32>() / v.len() as f32).sqrt();
    let xavier = (2.0f32 / 1024.0).sqrt();
    assert!((std / xavier - 1.0).abs() < 0.02, "weight std {std}, Xavier-normal {xavier}");
}
