//! Replay on TOTO's original scene against TOTO's environment semantics run by MuJoCo's Python
//! bindings (`scripts/make_replay_reference.py`, committed output in tests/fixtures/replay/):
//! the same library and model, so every step must agree. Both of asolv's readings of TOTO's
//! files are checked: `toto:DIR` (the mug's 2.3.7 inertial pinned) and `toto-as-loaded:DIR`.
//! TOTO's files are not in the repository: these tests are ignored unless asked for (see
//! tests/support/reference_files.rs).

use std::path::Path;

use asolv_sim::replay::{ReplayEpisode, ReplayResult, replay};
use asolv_sim::{PourEnv, Scene};
use serde::Deserialize;

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;
use reference_files::toto_sim_dir as toto_dir;

#[derive(Deserialize)]
struct Input {
    episodes: Vec<ReplayEpisode>,
}

#[derive(Deserialize)]
struct Reference {
    mujoco: String,
    episodes: Vec<ReplayResult>,
}

fn fixture<T: serde::de::DeserializeOwned>(name: &str) -> T {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/replay").join(name);
    serde_json::from_slice(&std::fs::read(&path).unwrap_or_else(|e| panic!("{}: {e}", path.display()))).unwrap()
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn replay_matches_totos_environment_step_for_step() {
    replay_matches(&Scene::Toto(toto_dir()), "reference.json");
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn replay_on_totos_files_as_loaded_matches_mujocos_own_reading_step_for_step() {
    replay_matches(&Scene::TotoAsLoaded(toto_dir()), "reference_as_loaded.json");
    // The pin matters: the two readings' references part (the second episode ends with 12 of
    // 12 spheres in the container pinned, 11 as loaded).
    let (pinned, loaded): (Reference, Reference) = (fixture("reference.json"), fixture("reference_as_loaded.json"));
    assert_ne!(pinned.episodes[1].rewards.last(), loaded.episodes[1].rewards.last());
}

fn replay_matches(scene: &Scene, reference: &str) {
    let input: Input = fixture("input.json");
    let reference: Reference = fixture(reference);
    assert_eq!(reference.mujoco, asolv_sim::mujoco_version(), "the reference was made with another MuJoCo");
    assert!(input.episodes.len() >= 3);
    let mut env = PourEnv::new(scene).unwrap();
    let mut landed = false;
    for (i, (episode, want)) in input.episodes.iter().zip(&reference.episodes).enumerate() {
        let got = replay(&mut env, episode, |_, _| Ok(())).unwrap();
        assert_eq!(got.joints.len(), episode.actions.len());
        let mut largest = 0.0f64;
        for (t, (a, b)) in got.joints.iter().zip(&want.joints).enumerate() {
            let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
            assert!(worst <= 1e-6, "episode {i} step {t}: joints differ by {worst:e}");
            largest = largest.max(worst);
        }
        eprintln!("episode {i}: {} steps, largest joint difference {largest:e}, final reward {}", got.rewards.len(), got.rewards.last().unwrap());
        assert_eq!(got.rewards, want.rewards, "episode {i}: rewards");
        for (a, b) in got.final_particles.iter().zip(&want.final_particles) {
            assert!(a.iter().zip(b).all(|(x, y)| (x - y).abs() <= 1e-6), "episode {i}: final particles {a:?} vs {b:?}");
        }
        landed |= want.rewards.iter().any(|&r| r > 0.0);
    }
    assert!(landed, "no reference episode puts spheres in the container");
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn replay_does_not_depend_on_what_ran_before() {
    // Episodes replayed in another order, and after a normal reset, give the same results: a
    // TOTO-style reset moves the sphere bodies, and the normal reset must put them back.
    let input: Input = fixture("input.json");
    let mut env = PourEnv::new(&Scene::Toto(toto_dir())).unwrap();
    let short = |e: &ReplayEpisode| ReplayEpisode { actions: e.actions[..50].to_vec(), ..e.clone() };
    let first = replay(&mut env, &short(&input.episodes[0]), |_, _| Ok(())).unwrap();
    let _ = replay(&mut env, &short(&input.episodes[1]), |_, _| Ok(())).unwrap();
    let mut fresh = PourEnv::new(&Scene::Toto(toto_dir())).unwrap();
    fresh.reset(3).unwrap();
    let held = fresh.sphere_positions();
    assert_eq!(replay(&mut env, &short(&input.episodes[0]), |_, _| Ok(())).unwrap(), first);
    // A normal reset after a replay is the same as on a fresh environment.
    env.reset(3).unwrap();
    assert_eq!(env.sphere_positions(), held);
}
