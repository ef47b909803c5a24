//! Collection keeps the asked-for successes and failures, is deterministic, resumes after a
//! kill without changing the result, and stores what replays and re-renders exactly.

use std::path::Path;

use asolv_data::{CollectConfig, DatasetIndex, Episode, collect};
use asolv_formats::npy;
use asolv_sim::{PourEnv, Scene};

fn config() -> CollectConfig {
    CollectConfig { successes: 2, failures: 1, max_noise: 8.0, max_candidates: 60, ..Default::default() }
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
    }
}

#[test]
fn collects_counts_deterministically_and_resumes_to_the_same_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    let full = collect(&a, &config(), |_, _, _| {}).unwrap().index;
    assert_eq!((full.successes(), full.failures()), (2, 1));
    assert!(full.episodes.iter().all(|e| e.success == (e.final_reward > 0.0)));
    // Each demonstration ends with the expert's plan, or earlier when all 12 spheres are in.
    let plan: usize = asolv_sim::expert::ExpertConfig::default().phases.iter().sum();
    assert!(full.episodes.iter().all(|e| if e.final_reward == 100.0 { e.length <= plan } else { e.length == plan }), "{:?}", full.episodes.iter().map(|e| (e.length, e.final_reward)).collect::<Vec<_>>());

    // A kill after the first kept episode: its folder and the index as they were then, plus
    // the next kept episode's folder written but not yet indexed.
    let first = &full.episodes[0];
    let partial = DatasetIndex { next_candidate: first.candidate + 1, episodes: vec![first.clone()], ..full.clone() };
    std::fs::create_dir_all(&b).unwrap();
    std::fs::write(b.join("dataset.json"), serde_json::to_string(&partial).unwrap()).unwrap();
    copy_dir(&a.join(&first.dir), &b.join(&first.dir));
    copy_dir(&a.join(&full.episodes[1].dir), &b.join(&full.episodes[1].dir));
    let resumed = collect(&b, &config(), |_, _, _| {}).unwrap();
    assert_eq!(resumed.index, full);
    assert_eq!(resumed.tried, full.next_candidate - first.candidate - 1);
    for e in &full.episodes {
        for f in ["actions.npy", "joints.npy", "rewards.npy", "states.npy", "episode.json"] {
            assert_eq!(std::fs::read(a.join(&e.dir).join(f)).unwrap(), std::fs::read(b.join(&e.dir).join(f)).unwrap(), "{} {f}", e.dir);
        }
    }
    // A finished dataset is left alone; other settings are refused.
    assert_eq!(collect(&a, &config(), |_, _, _| {}).unwrap().tried, 0);
    let other = CollectConfig { seed: 1, ..config() };
    assert!(collect(&a, &other, |_, _, _| {}).is_err());
    // A v2 dataset (demonstrations to the horizon) is still read, but not continued.
    let old = DatasetIndex { version: 2, ..full.clone() };
    std::fs::write(a.join("dataset.json"), serde_json::to_string(&old).unwrap()).unwrap();
    assert_eq!(DatasetIndex::load(&a).unwrap(), old);
    let err = collect(&a, &config(), |_, _, _| {}).err().expect("a v2 collection is not continued").to_string();
    assert!(err.contains("v2 collection"), "{err}");
}

#[test]
fn stored_episodes_replay_exactly_from_the_start_or_any_stored_state() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let config = CollectConfig { successes: 1, failures: 0, ..config() };
    let index = collect(&dir, &config, |_, _, _| {}).unwrap().index;
    let e = &index.episodes[0];
    let episode = Episode::load(&dir, e).unwrap();
    assert_eq!((episode.len(), episode.joints.len()), (e.length, e.length + 1));
    assert_eq!(*episode.rewards.last().unwrap(), e.final_reward);
    assert!(episode.frames.is_none());
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    env.reset_to(&e.initial_state).unwrap();
    assert_eq!(env.state(), episode.sim_state(0));
    let replay = |env: &mut PourEnv, from: usize| {
        for t in from..e.length {
            let s = env.step(&episode.actions[t]).unwrap();
            assert_eq!(s.joints, episode.joints[t + 1], "step {t}");
            assert_eq!(s.reward, episode.rewards[t]);
            assert_eq!(env.state(), episode.sim_state(t + 1), "state after step {t}");
        }
    };
    replay(&mut env, 0);
    // Restarting from a stored state halfway continues identically.
    let half = e.length / 2;
    let mut fresh = PourEnv::new(&Scene::Asolv).unwrap();
    fresh.set_state(&episode.sim_state(half)).unwrap();
    replay(&mut fresh, half);
}

#[test]
fn damaged_episode_files_are_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let config = CollectConfig { successes: 1, failures: 0, ..config() };
    let index = collect(&dir, &config, |_, _, _| {}).unwrap().index;
    let e = &index.episodes[0];
    npy::write(&dir.join(&e.dir).join("rewards.npy"), &[3], &[0.0f64; 3]).unwrap();
    let err = Episode::load(&dir, e).err().unwrap().to_string();
    assert!(err.contains("rewards.npy") && err.contains("shape [3]"), "{err}");
    std::fs::write(dir.join(&e.dir).join("states.npy"), b"garbage").unwrap();
    assert!(Episode::load(&dir, e).is_err());
}

#[test]
fn candidates_whose_noisy_plan_is_out_of_reach_are_skipped_not_fatal() {
    let tmp = tempfile::tempdir().unwrap();
    // Noise this large pushes many targets out of the arm's reach.
    let config = CollectConfig { successes: 1, failures: 1, max_noise: 40.0, max_candidates: 12, ..config() };
    match collect(&tmp.path().join("d"), &config, |_, _, _| {}) {
        Ok(done) => assert_eq!((done.index.successes(), done.index.failures()), (1, 1)),
        Err(e) => assert!(e.to_string().contains("candidates gave"), "{e}"),
    }
}
