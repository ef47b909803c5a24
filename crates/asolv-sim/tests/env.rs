//! The environment on asolv's scene and on TOTO's original one, against the figures measured
//! on the original (see toto-sim's README). TOTO's files are not in the repository: the tests on
//! its scene are ignored unless asked for (see tests/support/reference_files.rs).

use asolv_sim::checks::{self, Check};
use asolv_sim::env::action_for_targets;
use asolv_sim::{InitialState, PourEnv, Scene, SimError};

#[path = "../../../tests/support/reference_files.rs"]
mod reference_files;

fn asolv_scene() -> PourEnv {
    PourEnv::new(&Scene::Asolv).unwrap_or_else(|e| panic!("asolv's scene: {e}"))
}

fn totos_scene() -> PourEnv {
    PourEnv::new(&Scene::Toto(reference_files::toto_sim_dir())).unwrap_or_else(|e| panic!("TOTO's scene: {e}"))
}

/// Runs a library check on a scene and asserts it passed, printing what it measured.
fn passes(name: &str, mut env: PourEnv, f: impl Fn(&mut PourEnv) -> Result<Check, SimError>) {
    let c = f(&mut env).unwrap_or_else(|e| panic!("{name}: {e}"));
    eprintln!("{name}: {} = {} (expected {})", c.name, c.value, c.expected);
    assert!(c.ok, "{name}: {} = {}, expected {}", c.name, c.value, c.expected);
}

/// One test on asolv's scene and one, ignored unless asked for, on TOTO's, for each
/// `fn(scene name, environment)`.
macro_rules! on_both_scenes {
    ($($name:ident: $test:expr;)*) => {
        $(mod $name {
            use super::*;

            #[test]
            fn asolv() {
                ($test)("asolv", asolv_scene());
            }

            #[test]
            #[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
            fn toto() {
                ($test)("toto", totos_scene());
            }
        })*
    };
}

on_both_scenes! {
    scenes_have_totos_sizes: has_totos_sizes;
    spheres_dropped_into_the_container_settle_inside_for_full_reward: |n, e| passes(n, e, checks::drop_in);
    reward_counts_exactly_the_spheres_inside: |n, e| passes(n, e, checks::reward_counting);
    holding_the_reset_pose_keeps_most_spheres_in_the_cup: |n, e| passes(n, e, checks::hold);
    servo_step_responses_match_the_original: |n, e| passes(n, e, checks::servo);
    same_seed_same_trajectory_bit_for_bit_and_state_round_trips: |n, e| passes(n, e, checks::determinism);
    an_exploding_simulation_is_an_error_not_a_crash: exploding_simulation_is_an_error;
    rendered_frames_agree_with_ray_cast_object_ids: rendered_frames_agree_with_ray_cast_object_ids;
    bodies_map_to_the_objects_of_the_scene: bodies_map_to_the_objects_of_the_scene;
    control_mapping_is_the_models_ctrlrange_and_the_experts_constants: control_mapping_is_the_models_ctrlrange_and_the_experts_constants;
}

/// 7 arm joints, 2 fingers, 12 spheres x 3 slides; 7 servos.
fn has_totos_sizes(name: &str, env: PourEnv) {
    let m = env.model();
    assert_eq!((m.nq(), m.nv(), m.nu()), (45, 45, 7), "{name}");
}

#[test]
#[ignore = "needs TOTO's original files: set ASOLV_TOTO_SIM (default ../shared/toto-sim) and run with --include-ignored"]
fn asolv_scene_responds_like_totos() {
    let asolv = checks::step_responses(&mut asolv_scene()).unwrap();
    let toto = checks::step_responses(&mut totos_scene()).unwrap();
    // Same MuJoCo, same dynamics: within 15% both directions (the spheres bursting out of
    // differently shaped cups load j6 differently).
    for j in 0..7 {
        for d in 0..2 {
            match (asolv[j][d], toto[j][d]) {
                (Some(a), Some(t)) => assert!((a - t).abs() <= 0.15 * t + 0.02, "joint {}: asolv {a:.2} s, TOTO {t:.2} s", j + 1),
                (a, t) => assert_eq!(a.is_some(), t.is_some(), "joint {}: asolv {a:?}, TOTO {t:?}", j + 1),
            }
        }
    }
}

#[test]
fn reset_samples_stay_in_totos_ranges() {
    let c = checks::reset_ranges();
    assert!(c.ok, "{}", c.value);
    assert_ne!(InitialState::from_seed(1), InitialState::from_seed(2));
}

fn exploding_simulation_is_an_error(name: &str, mut env: PourEnv) {
    let q = env.reset(3).unwrap();
    let mut s = env.state();
    let nq = env.model().nq() as usize;
    // State layout: time, qpos (nq), qvel (nv), ...; a sphere moving at 1e12 m/s.
    s.physics[1 + nq + 9] = 1e12;
    env.set_state(&s).unwrap();
    let err = (0..10).map(|_| env.step(&action_for_targets(&q))).find_map(Result::err).expect("instability is reported");
    assert!(matches!(err, SimError::Unstable { .. }), "{name}: {err}");
    assert!(env.step(&[f64::NAN; 7]).is_err(), "{name}");
    let short = asolv_sim::env::SimState { physics: vec![0.0; 3], ..env.state() };
    assert!(env.set_state(&short).is_err(), "{name}");
}

#[test]
fn scene_names_parse_or_fail_clearly() {
    assert_eq!(Scene::parse("asolv").unwrap(), Scene::Asolv);
    assert_eq!(Scene::parse("toto:/x").unwrap(), Scene::Toto("/x".into()));
    assert_eq!(Scene::parse("toto-as-loaded:/x").unwrap(), Scene::TotoAsLoaded("/x".into()));
    assert!(Scene::parse("toto:").is_err());
    let unknown = Scene::parse("totoo:/x").unwrap_err().to_string();
    assert!(unknown.contains("toto-as-loaded:DIR"), "{unknown}");
    let missing = PourEnv::new(&Scene::Toto("/nonexistent".into())).err().unwrap().to_string();
    assert!(missing.contains("franka_panda_pouring_expanded.xml"), "{missing}");
}

fn rendered_frames_agree_with_ray_cast_object_ids(name: &str, mut env: PourEnv) {
    env.reset(4).unwrap();
    let mut r = asolv_sim::Renderer::task_camera(&env).unwrap_or_else(|e| panic!("{name}: {e}"));
    let frame = r.render(&env).unwrap();
    assert_eq!((frame.width, frame.height, frame.rgb.len()), (320, 240, 320 * 240 * 3));
    let ids = r.object_ids(&env).unwrap();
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

#[test]
fn the_depth_buffer_matches_ray_cast_depth() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    env.reset(4).unwrap();
    let mut r = asolv_sim::Renderer::task_camera(&env).unwrap();
    let plain = r.render(&env).unwrap();
    let (frame, depth) = r.render_with_depth(&env).unwrap();
    assert_eq!(frame, plain, "the depth pass does not change the colours");
    let rays = r.cast_rays(&env).unwrap();
    assert_eq!(depth.len(), rays.len());
    // Away from silhouettes (where a pixel centre's ray and the rasteriser may disagree on the
    // surface), the two agree to a millimetre.
    let hits: Vec<(f64, f64)> = rays.iter().zip(&depth).filter_map(|(hit, &d)| hit.map(|(_, z)| (z, d as f64))).collect();
    let close = hits.iter().filter(|(z, d)| (z - d).abs() < 1e-3).count();
    eprintln!("{close} of {} pixels within 1 mm", hits.len());
    assert!(hits.len() > 60_000 && close as f64 > 0.97 * hits.len() as f64, "{close} of {} pixels within 1 mm", hits.len());
    // The table top recedes from the camera over tens of centimetres, at metre-scale distances.
    let table = env.model().body("table").unwrap().id;
    let table_depth: Vec<f64> = rays.iter().flatten().filter(|(b, _)| *b == table).map(|(_, z)| *z).collect();
    let (near, far) = table_depth.iter().fold((f64::MAX, 0.0f64), |(a, b), &z| (a.min(z), b.max(z)));
    eprintln!("table from {near:.3} to {far:.3} m");
    assert!(near > 0.3 && far < 5.0 && far - near > 0.2, "table from {near:.2} to {far:.2} m");
}

fn bodies_map_to_the_objects_of_the_scene(name: &str, mut env: PourEnv) {
    use asolv_sim::SceneObject;
    env.reset(4).unwrap();
    let body = |n: &str| env.model().body(n).unwrap().id;
    assert_eq!(env.object_of_body(body("water_tank")), SceneObject::Container, "{name}");
    assert_eq!(env.object_of_body(body("mug_0")), SceneObject::Cup, "{name}");
    assert_eq!(env.object_of_body(body("panda0_link3")), SceneObject::Robot, "{name}");
    assert_eq!(env.object_of_body(body("table")), SceneObject::Background, "{name}");
    assert_eq!(env.object_of_body(0), SceneObject::Background, "{name}");
    let spheres = (0..env.model().nbody() as usize).filter(|&b| env.object_of_body(b) == SceneObject::Spheres).count();
    assert_eq!(spheres, 12, "{name}");
    // Halfway through an expert episode, the camera sees the robot, the cup, the container
    // and the table.
    let mut expert = asolv_sim::expert::Expert::plan(&env, &Default::default(), 4).unwrap();
    for _ in 0..700 {
        env.step(&expert.act()).unwrap();
    }
    let mut r = asolv_sim::Renderer::task_camera(&env).unwrap();
    let seen: std::collections::HashSet<SceneObject> = r.object_ids(&env).unwrap().into_iter().flatten().map(|b| env.object_of_body(b)).collect();
    for o in [SceneObject::Background, SceneObject::Robot, SceneObject::Cup, SceneObject::Container] {
        assert!(seen.contains(&o), "{name}: {o:?} not seen");
    }
}

fn control_mapping_is_the_models_ctrlrange_and_the_experts_constants(name: &str, env: PourEnv) {
    use asolv_sim::env::{ACTION_MID, ACTION_RANGE};
    let (mid, range) = env.control_map();
    for i in 0..7 {
        let [lo, hi] = env.model().actuator_ctrlrange()[i];
        assert_eq!((mid[i], range[i]), ((lo + hi) / 2.0, 0.5 * (hi - lo)), "{name} actuator {i}");
        assert!((mid[i] - ACTION_MID[i]).abs() < 1e-12 && (range[i] - ACTION_RANGE[i]).abs() < 1e-12, "{name} actuator {i}: {mid:?} {range:?}");
    }
}
