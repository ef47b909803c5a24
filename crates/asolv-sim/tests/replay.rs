//! Replay on TOTO's original scene against TOTO's environment semantics run by MuJoCo's Python
//! bindings (`scripts/make_replay_reference.py`, committed output in tests/fixtures/replay/):
//! the same library and model, so every step must agree.

use std::path::{Path, PathBuf};

use asolv_sim::replay::{ReplayEpisode, ReplayResult, replay};
use asolv_sim::{PourEnv, Scene};
use serde::Deserialize;

fn toto_dir() -> PathBuf {
    let dir = std::env::var_os("ASOLV_TOTO_SIM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/toto-sim")));
    assert!(dir.join("franka_panda_pouring_expanded.xml").is_file(), "TOTO's files are not at {} (set ASOLV_TOTO_SIM)", dir.display());
    dir
}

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
fn replay_matches_totos_environment_step_for_step() {
    let input: Input = fixture("input.json");
    let reference: Reference = fixture("reference.json");
    assert_eq!(reference.mujoco, asolv_sim::mujoco_version(), "the reference was made with another MuJoCo");
    assert!(input.episodes.len() >= 3);
    let mut env = PourEnv::new(&Scene::Toto(toto_dir())).unwrap();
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
