//! The environment on asolv's scene and on TOTO's original one (`../shared/toto-sim`, or
//! `$ASOLV_TOTO_SIM`, when present), against the figures measured on the original (see that
//! folder's README).

use std::path::PathBuf;

use asolv_sim::env::{ACTION_MID, ACTION_RANGE, JOINT_HIGH, JOINT_LOW, TANK_HIGH, TANK_LOW};
use asolv_sim::{InitialState, PourEnv, Scene, SimError};

fn toto_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("ASOLV_TOTO_SIM")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../../../shared/toto-sim")));
    if dir.join("franka_panda_pouring_expanded.xml").is_file() {
        Some(dir)
    } else {
        eprintln!("SKIPPED: TOTO's files are not at {} (set ASOLV_TOTO_SIM)", dir.display());
        None
    }
}

/// Every scene to check: asolv's always, TOTO's when its files are there.
fn scenes() -> Vec<(&'static str, PourEnv)> {
    let mut out = vec![("asolv", PourEnv::new(&Scene::Asolv).unwrap_or_else(|e| panic!("asolv's scene: {e}")))];
    if let Some(d) = toto_dir() {
        out.push(("toto", PourEnv::new(&Scene::Toto(d)).unwrap_or_else(|e| panic!("TOTO's scene: {e}"))));
    }
    out
}

/// The action that holds `joints` as servo targets.
fn hold(joints: &[f64; 7]) -> [f64; 7] {
    std::array::from_fn(|i| (joints[i] - ACTION_MID[i]) / ACTION_RANGE[i])
}

#[test]
fn scenes_have_totos_sizes() {
    for (name, env) in scenes() {
        let m = env.model();
        // 7 arm joints, 2 fingers, 12 spheres x 3 slides; 7 servos.
        assert_eq!((m.nq(), m.nv(), m.nu()), (45, 45, 7), "{name}");
    }
}

#[test]
fn spheres_dropped_into_the_container_settle_inside_for_full_reward() {
    for (name, mut env) in scenes() {
        let q = env.reset(1).unwrap();
        let t = env.tank_pos();
        for i in 0..12 {
            let (x, y) = ((i % 4) as f64 * 0.03 - 0.045, (i / 4) as f64 * 0.03 - 0.03);
            env.place_sphere(i, [t[0] + x, t[1] + y, t[2] + 0.04]).unwrap();
        }
        for _ in 0..200 {
            env.step(&hold(&q)).unwrap();
        }
        assert_eq!(env.reward(), 100.0, "{name}");
        for p in env.sphere_positions() {
            assert!((p[2] - 0.5746).abs() < 0.002, "{name}: sphere settled at z = {}", p[2]);
        }
    }
}

#[test]
fn reward_counts_exactly_the_spheres_inside() {
    for (name, mut env) in scenes() {
        env.reset(2).unwrap();
        let t = env.tank_pos();
        for k in 0..=12 {
            for i in 0..12 {
                let inside = [t[0] + (i % 4) as f64 * 0.03 - 0.045, t[1], t[2]];
                let outside = [t[0] + 0.3, t[1], 1.0 + i as f64 * 0.03];
                env.place_sphere(i, if i < k { inside } else { outside }).unwrap();
            }
            assert_eq!(env.spheres_in_tank(), k, "{name}");
            assert_eq!(env.reward(), 100.0 * k as f64 / 12.0, "{name}");
        }
        // On the boundary is not inside (strict inequality): 11 of 12 remain.
        env.place_sphere(0, [t[0] + 0.075, t[1], t[2]]).unwrap();
        assert_eq!(env.spheres_in_tank(), 11, "{name}");
    }
}

#[test]
fn holding_the_reset_pose_keeps_most_spheres_in_the_cup() {
    for (name, mut env) in scenes() {
        let mug_body = env.model().body("mug_0").unwrap().id;
        let mut kept = Vec::new();
        for seed in 0..5 {
            let q = env.reset(seed).unwrap();
            for _ in 0..300 {
                env.step(&hold(&q)).unwrap();
            }
            let mug = env.data().xpos()[mug_body];
            let near = env
                .sphere_positions()
                .iter()
                .filter(|p| (0..3).map(|k| (p[k] - mug[k]).powi(2)).sum::<f64>().sqrt() < 0.1)
                .count();
            kept.push(near);
        }
        eprintln!("{name}: spheres near the cup after 3 s, seeds 0-4: {kept:?}");
        assert!(kept.iter().all(|&k| k >= 6), "{name}: {kept:?}");
        assert!(kept.iter().sum::<usize>() as f64 / kept.len() as f64 >= 8.0, "{name}: {kept:?}");
    }
}

/// Time to 90% of a 0.3 rad target step per joint, measured on the original model in MuJoCo
/// 2.3.7 (toto-sim/README.md; start pose and direction unstated).
const STEP_RESPONSE_90: [f64; 7] = [0.44, 1.44, 0.40, 0.67, 0.69, 1.12, 0.28];

/// Seconds until joint `j` covers 90% of a `delta` target step from the reset pose of seed 0
/// (None: not within 4 s).
fn step_response(env: &mut PourEnv, j: usize, delta: f64) -> Option<f64> {
    let q0 = env.reset(0).unwrap();
    let mut target = q0;
    target[j] += delta;
    (1..=400).find(|_| (env.step(&hold(&target)).unwrap().joints[j] - q0[j]) / delta >= 0.9).map(|n| n as f64 * 0.01)
}

#[test]
fn servo_step_responses_match_the_original() {
    let mut measured = Vec::new();
    for (name, mut env) in scenes() {
        let times: Vec<[Option<f64>; 2]> = (0..7).map(|j| [step_response(&mut env, j, 0.3), step_response(&mut env, j, -0.3)]).collect();
        eprintln!("{name}: time to 90% of +0.3 / -0.3 rad per joint: {times:?}");
        for (j, t) in times.iter().enumerate() {
            // Against gravity and the springs some joints stall short of 90% (steady-state
            // error); the other direction is compared with the original's figure.
            let fastest = t.iter().flatten().copied().fold(f64::INFINITY, f64::min);
            let want = STEP_RESPONSE_90[j];
            assert!((fastest - want).abs() <= 0.3 * want, "{name}: joint {}: {fastest:.2} s, original {want:.2} s", j + 1);
        }
        measured.push(times);
    }
    // Same MuJoCo, same dynamics: asolv's scene responds as TOTO's does, both directions
    // (within 15%: the spheres bursting out of differently shaped cups load j6 differently).
    if let [asolv, toto] = &measured[..] {
        for j in 0..7 {
            for d in 0..2 {
                match (asolv[j][d], toto[j][d]) {
                    (Some(a), Some(t)) => assert!((a - t).abs() <= 0.15 * t + 0.02, "joint {}: asolv {a:.2} s, TOTO {t:.2} s", j + 1),
                    (a, t) => assert_eq!(a.is_some(), t.is_some(), "joint {}: asolv {a:?}, TOTO {t:?}", j + 1),
                }
            }
        }
    }
}

#[test]
fn reset_samples_stay_in_totos_ranges() {
    for seed in 0..2000 {
        let s = InitialState::from_seed(seed);
        for i in 0..7 {
            let (lo, hi) = (JOINT_LOW[i].min(JOINT_HIGH[i]), JOINT_LOW[i].max(JOINT_HIGH[i]));
            assert!(s.joints[i] >= lo && s.joints[i] <= hi, "joint {i}: {}", s.joints[i]);
        }
        // j6 is drawn in (1.5, 2.0]: TOTO gives its bounds high-first.
        assert!(s.joints[5] > 1.5);
        for k in 0..3 {
            assert!(s.tank_pos[k] >= TANK_LOW[k] && s.tank_pos[k] <= TANK_HIGH[k]);
        }
    }
    assert_ne!(InitialState::from_seed(1), InitialState::from_seed(2));
}

#[test]
fn same_seed_same_trajectory_bit_for_bit_and_state_round_trips() {
    let actions: Vec<[f64; 7]> = (0..60).map(|t| std::array::from_fn(|i| ((t * 7 + i) as f64 * 0.37).sin() * 0.5)).collect();
    for (name, mut env) in scenes() {
        let run = |env: &mut PourEnv| {
            env.reset(11).unwrap();
            actions.iter().map(|a| env.step(a).unwrap().joints).collect::<Vec<_>>()
        };
        let a = run(&mut env);
        let b = run(&mut env);
        assert_eq!(a, b, "{name}");
        // Save mid-way, run on, restore, run on again: identical.
        env.reset(11).unwrap();
        for a in &actions[..30] {
            env.step(a).unwrap();
        }
        let saved = env.state();
        let first: Vec<_> = actions[30..].iter().map(|a| env.step(a).unwrap().joints).collect();
        env.set_state(&saved).unwrap();
        let second: Vec<_> = actions[30..].iter().map(|a| env.step(a).unwrap().joints).collect();
        assert_eq!(first, second, "{name}");
    }
}

#[test]
fn an_exploding_simulation_is_an_error_not_a_crash() {
    for (name, mut env) in scenes() {
        let q = env.reset(3).unwrap();
        let mut s = env.state();
        let nq = env.model().nq() as usize;
        // State layout: time, qpos (nq), qvel (nv), ...; a sphere moving at 1e12 m/s.
        s.physics[1 + nq + 9] = 1e12;
        env.set_state(&s).unwrap();
        let err = (0..10).map(|_| env.step(&hold(&q))).find_map(Result::err).expect("instability is reported");
        assert!(matches!(err, SimError::Unstable { .. }), "{name}: {err}");
        assert!(env.step(&[f64::NAN; 7]).is_err(), "{name}");
        let short = asolv_sim::env::SimState { physics: vec![0.0; 3], ..env.state() };
        assert!(env.set_state(&short).is_err(), "{name}");
    }
}

#[test]
fn scene_names_parse_or_fail_clearly() {
    assert_eq!(Scene::parse("asolv").unwrap(), Scene::Asolv);
    assert_eq!(Scene::parse("toto:/x").unwrap(), Scene::Toto("/x".into()));
    assert!(Scene::parse("toto:").is_err());
    let missing = PourEnv::new(&Scene::Toto("/nonexistent".into())).err().unwrap().to_string();
    assert!(missing.contains("franka_panda_pouring_expanded.xml"), "{missing}");
}

#[test]
fn rendered_frames_agree_with_ray_cast_object_ids() {
    for (name, mut env) in scenes() {
        env.reset(4).unwrap();
        let mut r = asolv_sim::Renderer::task_camera(&env).unwrap_or_else(|e| panic!("{name}: {e}"));
        let frame = r.render(&mut env).unwrap();
        assert_eq!((frame.width, frame.height, frame.rgb.len()), (320, 240, 320 * 240 * 3));
        let ids = r.object_ids(&mut env);
        let body = |n: &str| env.model().body(n).unwrap().id;
        let (tank, table) = (body("water_tank"), body("table"));
        let mean = |want: usize| {
            let px: Vec<usize> = ids.iter().enumerate().filter(|(_, b)| **b == Some(want)).map(|(i, _)| i).collect();
            let m: Vec<f64> = (0..3).map(|c| px.iter().map(|&i| frame.rgb[3 * i + c] as f64).sum::<f64>() / px.len() as f64).collect();
            (px.len(), m)
        };
        let (n_tank, tank_rgb) = mean(tank);
        let (n_table, table_rgb) = mean(table);
        eprintln!("{name}: {n_tank} container pixels, mean colour {tank_rgb:?}; {n_table} table pixels, {table_rgb:?}");
        assert!(n_tank > 100 && n_table > 5000, "{name}: the camera sees the container and the table");
        // Where the rays hit the container, the image shows something other than the table.
        assert!((0..3).any(|c| (tank_rgb[c] - table_rgb[c]).abs() > 30.0), "{name}: {tank_rgb:?} vs {table_rgb:?}");
        if name == "asolv" {
            // asolv's container is yellow (TOTO's grey collision boxes are drawn over its yellow).
            assert!(tank_rgb[0] > tank_rgb[2] + 40.0 && tank_rgb[1] > tank_rgb[2] + 40.0, "{name}: {tank_rgb:?}");
        }
    }
}
