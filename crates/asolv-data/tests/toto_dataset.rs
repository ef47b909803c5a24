//! TOTO's dataset pickles: files written by Python (scripts/make_toto_fixtures.py, protocols 2
//! and 4) read correctly, asolv's own pickles read back unchanged, damaged or hostile files are
//! errors, and an asolv dataset exports to the format.

use std::path::{Path, PathBuf};

use asolv_data::toto::{Images, Trajectory, export_dataset, load_dataset, save_dataset};
use asolv_data::{CollectConfig, Episode, collect};

fn fixture(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures").join(name)
}

#[test]
fn pickles_written_by_python_read_with_values_and_types() {
    for name in ["toto_dataset_p2.pickle", "toto_dataset_p4.pickle"] {
        let trajs = load_dataset(&fixture(name)).unwrap();
        assert_eq!(trajs.iter().map(Trajectory::len).collect::<Vec<_>>(), vec![5, 3], "{name}");
        for (i, tr) in trajs.iter().enumerate() {
            assert_eq!(tr.traj_id, format!("traj_{i}"));
            for t in 0..tr.len() {
                for j in 0..7 {
                    let o = t as f64 + j as f64 / 10.0;
                    assert_eq!(tr.observations[t][j], o);
                    assert_eq!(tr.actions[t][j], -o as f32 as f64, "float32 actions widen exactly");
                }
            }
            let last = tr.len() - 1;
            assert_eq!(tr.final_reward(), 100.0 / 12.0 * 3.0 * (1 - i) as f64);
            assert!(tr.rewards[..last].iter().all(|&r| r == 0.0));
            assert_eq!(tr.terminated[last], 1.0);
            let im = tr.images.as_ref().unwrap();
            assert_eq!((im.len(), im.height, im.width), (tr.len(), 4, 6));
            for t in 0..tr.len() {
                let f = im.frame(t);
                assert_eq!(f[(2 * 6 + 5) * 3 + 1] as usize, (t * 31 + 2 * 7 + 5 * 3 + 1) % 256);
            }
        }
    }
}

fn sample() -> Vec<Trajectory> {
    let rows = |n: usize, s: f64| (0..n).map(|t| std::array::from_fn(|j| s * (t * 7 + j) as f64 + 0.1)).collect::<Vec<[f64; 7]>>();
    vec![
        Trajectory {
            traj_id: "a".into(),
            observations: rows(3, 1.0),
            actions: rows(3, -0.5),
            rewards: vec![0.0, 0.0, 50.0],
            terminated: vec![0.0, 0.0, 1.0],
            images: Some(Images { height: 2, width: 2, rgb: (0..36).collect() }),
        },
        Trajectory { traj_id: "b".into(), observations: rows(1, 2.0), actions: rows(1, 3.0), rewards: vec![0.0], terminated: vec![1.0], images: None },
    ]
}

#[test]
fn asolvs_pickles_read_back_unchanged() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.pickle");
    save_dataset(&p, &sample()).unwrap();
    assert_eq!(load_dataset(&p).unwrap(), sample());
}

#[test]
fn damaged_and_hostile_pickles_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("d.pickle");
    save_dataset(&p, &sample()).unwrap();
    let good = std::fs::read(&p).unwrap();
    let q = dir.path().join("bad.pickle");
    for cut in (1..good.len()).step_by(7) {
        std::fs::write(&q, &good[..cut]).unwrap();
        assert!(load_dataset(&q).is_err(), "{cut} of {} bytes loaded", good.len());
    }
    // A file that asks Python to run `os.system('echo pwned')`: recorded, never called, refused.
    std::fs::write(&q, b"\x80\x02cos\nsystem\nq\x00X\x0a\x00\x00\x00echo pwnedq\x01\x85q\x02Rq\x03.").unwrap();
    let e = load_dataset(&q).unwrap_err().to_string();
    assert!(e.contains("not a list") && e.contains("asks to call os.system"), "{e}");
    // A list whose trajectory is the hostile call.
    std::fs::write(&q, b"\x80\x02]q\x00cos\nsystem\nX\x02\x00\x00\x00lsq\x01\x85Ra.").unwrap();
    let e = load_dataset(&q).unwrap_err().to_string();
    assert!(e.contains("trajectory 0") && e.contains("asks to call os.system"), "{e}");
    // Mismatched lengths.
    let mut bad = sample();
    bad[0].rewards.pop();
    save_dataset(&q, &bad).unwrap();
    let e = load_dataset(&q).unwrap_err().to_string();
    assert!(e.contains("lengths differ"), "{e}");
    // Non-finite values.
    let mut bad = sample();
    bad[1].actions[0][3] = f64::NAN;
    save_dataset(&q, &bad).unwrap();
    assert!(load_dataset(&q).unwrap_err().to_string().contains("non-finite"));
}

#[test]
fn an_asolv_dataset_exports_to_totos_format_with_re_rendered_frames() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let config = CollectConfig { successes: 1, failures: 0, max_noise: 0.0, frame_every: 400, ..Default::default() };
    let index = collect(&data, &config, |_, _, _| {}).unwrap().index;
    let out = dir.path().join("toto.pickle");
    let mut calls = 0;
    assert_eq!(export_dataset(&data, &out, true, |_, _| calls += 1).unwrap(), 1);
    assert_eq!(calls, 1);
    let back = load_dataset(&out).unwrap();
    let episode = Episode::load(&data, &index.episodes[0]).unwrap();
    let tr = &back[0];
    assert_eq!(tr.len(), episode.len());
    assert_eq!(tr.observations[..], episode.joints[..episode.len()]);
    assert_eq!((tr.actions.clone(), tr.rewards.clone()), (episode.actions.clone(), episode.rewards.clone()));
    // Frames kept during collection equal the exported re-rendered ones, bit for bit.
    let kept = episode.frames.as_ref().unwrap();
    let images = tr.images.as_ref().unwrap();
    assert_eq!(kept.len(), episode.len() / 400 + 1);
    for k in (0..kept.len()).filter(|k| k * 400 < tr.len()) {
        let differing = kept.frame(k).iter().zip(images.frame(k * 400)).filter(|(a, b)| a != b).count();
        assert_eq!(differing, 0, "frame of step {}: {differing} bytes differ", k * 400);
    }
    // Rendering while collecting changes nothing in the trajectory.
    let plain = collect(&dir.path().join("plain"), &CollectConfig { frame_every: 0, ..config }, |_, _, _| {}).unwrap().index;
    let again = Episode::load(&dir.path().join("plain"), &plain.episodes[0]).unwrap();
    assert_eq!((again.actions.clone(), again.rewards.clone()), (episode.actions.clone(), episode.rewards.clone()));
    assert_eq!(again.sim_state(again.len()), episode.sim_state(episode.len()));
}

#[test]
fn an_export_that_fails_part_way_names_the_file_and_leaves_no_pickle() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let config = CollectConfig { successes: 2, failures: 0, max_noise: 0.0, frame_every: 0, ..Default::default() };
    let index = collect(&data, &config, |_, _, _| {}).unwrap().index;
    let broken = data.join(&index.episodes[1].dir).join("actions.npy");
    std::fs::remove_file(&broken).unwrap();
    let exported = dir.path().join("exported");
    std::fs::create_dir(&exported).unwrap();
    let err = export_dataset(&data, &exported.join("toto.pickle"), false, |_, _| {}).unwrap_err();
    assert!(err.to_string().contains(&broken.display().to_string()), "{err}");
    let left: Vec<_> = std::fs::read_dir(&exported).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert!(left.is_empty(), "left behind: {left:?}");
}
