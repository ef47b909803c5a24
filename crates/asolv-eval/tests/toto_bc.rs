//! BC's windows and statistics against TOTO's own computation: `scripts/toto_bc_stats.py
//! --fixture` wrote a small TOTO-format pickle and the statistics that TOTO's windowing
//! (`range(T - H + 1)`, short trajectories padded) and its unbiased `get_stats` give on it.

use std::path::PathBuf;

use asolv_data::toto::load_dataset;
use asolv_policy::norm::Stats;
use asolv_policy::{Trajectory, Windows, bc_samples};

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/toto_bc").join(name)
}

#[test]
fn windows_and_statistics_match_totos_on_its_pickle() {
    let expected: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(fixture("stats.json")).unwrap()).unwrap();
    let horizon = expected["horizon"].as_u64().unwrap() as usize;
    let trajectories: Vec<Trajectory> = load_dataset(&fixture("dataset.pickle"))
        .unwrap()
        .iter()
        .map(|t| Trajectory {
            obs_dim: 7,
            stride: 1,
            observations: t.observations.iter().flatten().map(|&x| x as f32).collect(),
            actions: t.actions.iter().map(|a| a.map(|x| x as f32)).collect(),
            rewards: t.rewards.iter().map(|&r| r as f32).collect(),
            success: t.final_reward() > 0.0,
        })
        .collect();
    let samples = bc_samples(&trajectories, horizon, Windows::Toto).unwrap();
    assert_eq!(samples.len() as u64, expected["windows"].as_u64().unwrap());
    let (inp, out) = (Stats::of(&samples.inputs, samples.in_dim, true), Stats::of(&samples.labels, samples.out_dim, true));
    let mut worst = 0f64;
    for (name, ours) in [("inp_mean", &inp.mean), ("inp_std", &inp.std), ("out_mean", &out.mean), ("out_std", &out.std)] {
        let theirs: Vec<f64> = expected[name].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        assert_eq!(ours.len(), theirs.len(), "{name}");
        for (o, t) in ours.iter().zip(&theirs) {
            worst = worst.max((*o as f64 - t).abs() / t.abs().max(1e-3));
        }
    }
    assert!(worst <= 1e-6, "largest relative difference from TOTO's statistics {worst:.3e}");
    // asolv's earlier choices differ from TOTO's: fewer windows, the population std.
    let interior = bc_samples(&trajectories, horizon, Windows::Interior).unwrap();
    assert!(interior.len() < samples.len());
    assert_ne!(Stats::of(&samples.labels, samples.out_dim, false).std, out.std);
}
