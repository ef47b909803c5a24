//! The representation cache computes each episode once, is reused, and is invalidated by any
//! change of its key; rollouts are deterministic, batched, and refuse a mismatched policy.

use std::cell::Cell;
use std::path::Path;

use asolv_data::{CollectConfig, DatasetIndex, Episode, collect};
use asolv_encoders::{Encoder, EncoderError};
use asolv_eval::cache::{Episodes, dataset_trajectories};
use asolv_eval::rollout::{EvalConfig, Start, evaluate};
use asolv_eval::Representation;
use asolv_policy::{BcConfig, bc_samples, train_bc};
use asolv_sim::{PourEnv, Renderer, Scene};
use asolv_encoders::burn::tensor::Device;
use image::RgbImage;

/// Mean colour of the frame, times a factor that stands for its "weights".
struct MeanColour {
    factor: f32,
    calls: Cell<usize>,
    frames: Cell<usize>,
}

impl Encoder for MeanColour {
    fn name(&self) -> String {
        "mean-colour".into()
    }
    fn dim(&self) -> usize {
        3
    }
    fn identity(&self) -> serde_json::Value {
        serde_json::json!({ "encoder": "mean-colour", "factor": self.factor })
    }
    fn encode(&self, frames: &[RgbImage]) -> Result<Vec<f32>, EncoderError> {
        self.calls.set(self.calls.get() + 1);
        self.frames.set(self.frames.get() + frames.len());
        Ok(frames.iter().flat_map(|f| mean_colour(f).map(|c| c * self.factor)).collect())
    }
}

fn mean_colour(f: &RgbImage) -> [f32; 3] {
    let n = (f.width() * f.height()) as f32;
    let mut s = [0f32; 3];
    f.pixels().for_each(|p| (0..3).for_each(|c| s[c] += p[c] as f32));
    s.map(|x| x / n / 255.0)
}

fn encoder(factor: f32) -> MeanColour {
    MeanColour { factor, calls: Cell::new(0), frames: Cell::new(0) }
}

fn small_dataset(dir: &Path) -> DatasetIndex {
    let config = CollectConfig { successes: 2, failures: 1, max_noise: 8.0, max_candidates: 60, ..Default::default() };
    collect(dir, &config, |_, _, _| {}).unwrap().index
}

#[test]
fn the_cache_is_computed_once_reused_and_invalidated_by_any_key_change() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, cache) = (tmp.path().join("data"), tmp.path().join("cache"));
    let index = small_dataset(&data);
    let stride = 500;
    let frames: usize = index.episodes.iter().map(|e| e.length.div_ceil(stride)).sum();

    // BC's view first: successes only, the failure neither rendered nor encoded.
    let enc = encoder(1.0);
    let (succ, used) = dataset_trajectories(&data, &Representation::Encoded(&enc), stride, Episodes::Successes, &cache, |_, _| {}).unwrap();
    let success_frames: usize = index.episodes.iter().filter(|e| e.success).map(|e| e.length.div_ceil(stride)).sum();
    assert_eq!((succ.len(), used.episodes_computed, used.frames_encoded), (2, 2, success_frames));
    assert!(succ.iter().all(|t| t.success));
    // Then every episode: the successes are read back, only the failure is computed.
    let (trajs, used) = dataset_trajectories(&data, &Representation::Encoded(&enc), stride, Episodes::All, &cache, |_, _| {}).unwrap();
    assert_eq!((used.episodes_computed, used.episodes_read, used.frames_encoded), (1, 2, frames - success_frames));
    assert_eq!(enc.frames.get(), frames);
    assert_eq!(trajs.iter().filter(|t| t.success).cloned().collect::<Vec<_>>(), succ);
    assert!(used.dir.as_ref().unwrap().join("key.json").is_file());

    // The cached rows are the encoder's output on the re-rendered frame, after the joints.
    let e = &index.episodes[1];
    let episode = Episode::load(&data, e).unwrap();
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let mut renderer = Renderer::task_camera(&env).unwrap();
    env.set_state(&episode.sim_state(stride)).unwrap();
    let frame = asolv_eval::repr::render(&mut renderer, &mut env).unwrap();
    let row = trajs[1].observation(stride);
    assert_eq!(row[..7], episode.joints[stride].map(|q| q as f32));
    assert_eq!(row[7..], mean_colour(&frame));
    assert_eq!(trajs.iter().map(|t| t.success).collect::<Vec<_>>(), index.episodes.iter().map(|e| e.success).collect::<Vec<_>>());

    // Reused: nothing encoded, identical trajectories.
    let again = encoder(1.0);
    let (trajs2, used2) = dataset_trajectories(&data, &Representation::Encoded(&again), stride, Episodes::All, &cache, |_, _| {}).unwrap();
    assert_eq!((used2.episodes_read, used2.episodes_computed, again.calls.get()), (3, 0, 0));
    assert_eq!(trajs2, trajs);

    // Each part of the key invalidates: the encoder's identity, the stride, the dataset.
    let other = encoder(2.0);
    let (_, u) = dataset_trajectories(&data, &Representation::Encoded(&other), stride, Episodes::All, &cache, |_, _| {}).unwrap();
    assert_eq!(u.episodes_computed, 3);
    assert_ne!(u.dir, used.dir);
    let (_, u) = dataset_trajectories(&data, &Representation::Encoded(&again), 700, Episodes::All, &cache, |_, _| {}).unwrap();
    assert_eq!(u.episodes_computed, 3);
    let mut index2 = DatasetIndex::load(&data).unwrap();
    index2.episodes.pop();
    std::fs::write(data.join("dataset.json"), serde_json::to_string(&index2).unwrap()).unwrap();
    let (t, u) = dataset_trajectories(&data, &Representation::Encoded(&again), stride, Episodes::All, &cache, |_, _| {}).unwrap();
    assert_eq!((t.len(), u.episodes_computed), (2, 2));
    assert_ne!(u.dir, used.dir);
}

#[test]
fn rollouts_are_deterministic_record_frames_and_check_the_policy_input() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    small_dataset(&data);
    let repr = Representation::Privileged;
    let (trajs, used) = dataset_trajectories(&data, &repr, 10, Episodes::All, &tmp.path().join("cache"), |_, _| {}).unwrap();
    assert_eq!(used.dir, None, "no frames, no cache");
    assert_eq!(trajs[0].obs_dim, 10);
    let cfg = BcConfig { hidden: 64, epochs: 2, batch_size: 64, ..Default::default() };
    let (policy, _) = train_bc(&bc_samples(&trajs, 10, asolv_policy::Windows::Toto).unwrap(), &cfg, serde_json::json!({}), None, &Device::flex(), |_| {}).unwrap();
    let starts = Start::from_seeds(1000, 3);
    let config = EvalConfig { workers: 2, record_first: true };
    let mut rounds = 0;
    let a = evaluate(&policy, &repr, &Scene::Asolv, &starts, &config, |r, _| rounds = r).unwrap();
    let b = evaluate(&policy, &repr, &Scene::Asolv, &starts, &EvalConfig { workers: 1, record_first: false }, |_, _| {}).unwrap();
    assert_eq!(a.rollouts, b.rollouts, "same results with 1 or 2 workers, recording or not");
    assert_eq!(a.rollouts.len(), 3);
    assert_eq!(a.first_frames.len(), a.rollouts[0].length.div_ceil(10));
    assert!(b.first_frames.is_empty());
    assert_eq!(rounds, a.rollouts.iter().map(|r| r.length).max().unwrap().div_ceil(10));
    for r in &a.rollouts {
        assert_eq!(r.success, r.final_reward > 0.0);
        assert!(r.length == 2000 || r.final_reward >= 100.0);
    }
    // A policy trained on another representation is refused.
    let e = evaluate(&policy, &Representation::JointsOnly, &Scene::Asolv, &starts, &config, |_, _| {}).err().unwrap();
    assert!(e.to_string().contains("10 inputs"), "{e}");
}
