//! TOTO's BC: it fits a small synthetic task, is reproducible for a seed, resumes after a kill
//! to the same weights, and its checkpoints round-trip and refuse damaged files.

use asolv_policy::bc::{BcConfig, BcPolicy, train_bc};
use asolv_policy::Policy;
use asolv_policy::samples::{Trajectory, Windows, bc_samples};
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
    BcConfig { horizon: 3, hidden: 64, dropout: 0.1, lr: 1e-3, batch_size: 16, epochs: 60, seed: 7, ..Default::default() }
}

#[test]
fn fits_a_task_that_needs_its_input() {
    let samples = bc_samples(&dataset(), 3, Windows::Toto).unwrap();
    let labels_var = {
        let m = samples.labels.iter().sum::<f32>() / samples.labels.len() as f32;
        samples.labels.iter().map(|y| (y - m).powi(2)).sum::<f32>() / samples.labels.len() as f32
    };
    let (policy, progress) = train_bc(&samples, &config(), serde_json::json!({}), None, &Device::flex(), |_| {}).unwrap();
    assert_eq!((progress.losses.len(), progress.holdout_losses.len()), (60, 60));
    let last = *progress.losses.last().unwrap();
    // Dropout keeps the training loss above 0; reading no input would leave about the whole
    // variance (the sign of c).
    assert!(last < 0.03 * labels_var, "training loss {last} vs label variance {labels_var}");
    // The held-out windows (20%, never trained on) are fitted too, and their loss falls.
    let held = &progress.holdout_losses;
    assert!(held[59] < 0.03 * labels_var && held[59] < held[0] / 5.0, "held-out loss {} -> {} vs label variance {labels_var}", held[0], held[59]);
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
    let samples = bc_samples(&dataset(), 3, Windows::Toto).unwrap();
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
    let samples = bc_samples(&dataset(), 3, Windows::Toto).unwrap();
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
    let samples = bc_samples(&dataset(), 3, Windows::Toto).unwrap();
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

#[test]
fn totos_split_holds_out_a_fifth_of_the_windows_and_fractions_outside_0_1_are_refused() {
    // TOTO: int(len * 0.8) training windows; the rest held out, drawn for the seed.
    let cfg = config();
    let (train, held) = cfg.split(87);
    assert_eq!((train.len(), held.len()), (69, 18));
    let mut all = [train.clone(), held].concat();
    all.sort_unstable();
    assert_eq!(all, (0..87).collect::<Vec<_>>(), "a partition of the windows");
    assert_eq!(cfg.split(87).0, train, "the same for the seed");
    assert_ne!(BcConfig { seed: 8, ..cfg.clone() }.split(87).0, train, "another for another seed");
    assert_eq!(BcConfig { holdout_fraction: 0.0, ..cfg.clone() }.split(87).1, Vec::<usize>::new());
    let samples = bc_samples(&dataset(), 3, Windows::Toto).unwrap();
    for f in [1.0, -0.1, f64::NAN] {
        let bad = BcConfig { holdout_fraction: f, epochs: 1, ..cfg.clone() };
        assert!(train_bc(&samples, &bad, serde_json::json!({}), None, &Device::flex(), |_| {}).is_err(), "{f}");
    }
    // Without held-out windows nothing is recorded for them.
    let all_in = BcConfig { holdout_fraction: 0.0, epochs: 2, ..cfg };
    let (_, progress) = train_bc(&samples, &all_in, serde_json::json!({}), None, &Device::flex(), |r| assert!(r.holdout_loss.is_none())).unwrap();
    assert!(progress.holdout_losses.is_empty());
}

#[test]
fn a_policy_file_from_before_totos_choices_reads_as_the_earlier_ones() {
    let old = r#"{"horizon": 10, "hidden": 2048, "dropout": 0.1, "lr": 0.001, "batch_size": 128, "epochs": 80, "seed": 0}"#;
    let cfg: BcConfig = serde_json::from_str(old).unwrap();
    assert_eq!((cfg.windows, cfg.unbiased_std, cfg.holdout_fraction), (Windows::Interior, false, 0.0));
    let now = BcConfig::default();
    assert_eq!((now.windows, now.unbiased_std, now.holdout_fraction), (Windows::Toto, true, 0.2));
}
