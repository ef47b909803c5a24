//! Collection keeps the asked-for successes and failures, is deterministic, resumes after a
//! kill without changing the result, and stores what replays and re-renders exactly.

use std::path::Path;

use asolv_data::{CollectConfig, DatasetIndex, collect};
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
        for f in ["actions.npy", "joints.npy", "rewards.npy", "qpos.npy", "episode.json"] {
            assert_eq!(std::fs::read(a.join(&e.dir).join(f)).unwrap(), std::fs::read(b.join(&e.dir).join(f)).unwrap(), "{} {f}", e.dir);
        }
    }
    // A finished dataset is left alone; other settings are refused.
    assert_eq!(collect(&a, &config(), |_, _, _| {}).unwrap().tried, 0);
    let other = CollectConfig { seed: 1, ..config() };
    assert!(collect(&a, &other, |_, _, _| {}).is_err());
}

#[test]
fn stored_episodes_replay_exactly() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("d");
    let config = CollectConfig { successes: 1, failures: 0, ..config() };
    let index = collect(&dir, &config, |_, _, _| {}).unwrap().index;
    let e = &index.episodes[0];
    let ep = dir.join(&e.dir);
    let (ashape, actions) = npy::read_f64(&ep.join("actions.npy")).unwrap();
    let (jshape, joints) = npy::read_f64(&ep.join("joints.npy")).unwrap();
    let (_, rewards) = npy::read_f64(&ep.join("rewards.npy")).unwrap();
    let (qshape, qpos) = npy::read_f64(&ep.join("qpos.npy")).unwrap();
    assert_eq!((ashape.clone(), jshape[0], qshape[0]), (vec![e.length, 7], e.length + 1, e.length + 1));
    assert_eq!(*rewards.last().unwrap(), e.final_reward);
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    env.reset_to(&e.initial_state).unwrap();
    let nq = qshape[1];
    assert_eq!(env.data().qpos(), &qpos[..nq]);
    for t in 0..e.length {
        let a: [f64; 7] = actions[t * 7..t * 7 + 7].try_into().unwrap();
        let s = env.step(&a).unwrap();
        assert_eq!(&s.joints[..], &joints[(t + 1) * 7..(t + 2) * 7], "step {t}");
        assert_eq!(s.reward, rewards[t]);
    }
    assert_eq!(env.data().qpos(), &qpos[e.length * nq..]);
}
