//! Optical flow from the simulator's states (`Surface::flow_to`) on a scripted rollout: a
//! pixel's surface point, carried by its body to the next frame, lands where the next frame's
//! ray cast sees the same body; what does not move has no flow. And which bodies move at all
//! over episodes (`moving_bodies`).

use asolv_sim::expert::{Expert, ExpertConfig};
use asolv_sim::motion::moving_bodies;
use asolv_sim::{PourEnv, Renderer, Scene, SceneObject};

#[test]
fn flow_carries_pixels_onto_the_same_body_in_the_next_frame() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    env.reset(7_000_000).unwrap();
    let mut expert = Expert::plan(&env, &ExpertConfig::default(), 7_000_000).unwrap();
    let mut renderer = Renderer::new(&env, "newerview", 128, 96).unwrap();
    // Into the carry, where the arm moves fastest.
    // 150 steps in, the arm moves about 0.1 m in 50 steps.
    for _ in 0..150 {
        env.step(&expert.act()).unwrap();
    }
    let now = renderer.surface(&env).unwrap();
    let objects = renderer.object_map(&env).unwrap();
    for _ in 0..50 {
        env.step(&expert.act()).unwrap();
    }
    let later = renderer.surface(&env).unwrap();
    let flow = now.flow_to(&later.poses);
    let (mut moving, mut landed, mut static_px) = (0, 0, 0);
    for (i, (f, p)) in flow.iter().zip(&now.points).enumerate() {
        let Some(p) = p else { continue };
        let speed = (f[0] * f[0] + f[1] * f[1]).sqrt();
        match objects[i] {
            SceneObject::Background | SceneObject::Container => {
                assert!(speed < 1e-3, "pixel {i} of the static scene flows {f:?}");
                static_px += 1;
            }
            _ if speed > 0.5 => {
                moving += 1;
                let (u, v) = ((i % 128) as f32 + f[0], (i / 128) as f32 + f[1]);
                let (u, v) = (u.round() as i64, v.round() as i64);
                if (0..128).contains(&u) && (0..96).contains(&v) {
                    let hit = later.points[v as usize * 128 + u as usize];
                    landed += usize::from(hit.is_some_and(|h| env.object_of_body(h.body) == env.object_of_body(p.body)));
                }
            }
            _ => {}
        }
    }
    assert!(static_px > 5000 && moving > 100, "{static_px} static and {moving} moving pixels");
    // Occlusion and silhouettes aside, moved pixels land on their object.
    let share = landed as f64 / moving as f64;
    assert!(share > 0.9, "{landed} of {moving} moving pixels land on their object");
    let travel = now.travel(std::slice::from_ref(&later.poses));
    assert!(flow.iter().zip(&travel).all(|(f, &t)| (f[0] != 0.0 || f[1] != 0.0) || t < 1e-6), "a point that travels has flow");
}

/// Over two expert episodes (the container placed anew in each), what moves is the robot's
/// moving links, the cup and the container, never the table or the floor; and every object
/// the camera sees moves somewhere, so a `moving` mask covers it but for the robot's fixed base.
#[test]
fn over_two_episodes_the_objects_move_and_the_stage_does_not() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let mut renderer = Renderer::new(&env, "newerview", 128, 96).unwrap();
    let (mut tracks, mut seen) = (Vec::new(), Vec::new());
    for seed in [7_000_001, 7_000_002] {
        env.reset(seed).unwrap();
        let mut expert = Expert::plan(&env, &ExpertConfig::default(), seed).unwrap();
        for t in 0..400 {
            if t % 50 == 0 {
                let surface = renderer.surface(&env).unwrap();
                seen.extend(surface.points.iter().flatten().map(|p| p.body));
                tracks.push(surface.poses);
            }
            env.step(&expert.act()).unwrap();
        }
    }
    let moving = moving_bodies(&tracks, 1e-3);
    seen.sort_unstable();
    seen.dedup();
    let mut robot_still = 0;
    for body in seen {
        match env.object_of_body(body) {
            SceneObject::Background => assert!(!moving[body], "stage body {body} moved"),
            SceneObject::Cup | SceneObject::Container | SceneObject::Spheres => assert!(moving[body], "{:?} body {body} never moved", env.object_of_body(body)),
            SceneObject::Robot => robot_still += usize::from(!moving[body]),
        }
    }
    assert!(robot_still <= 1, "{robot_still} visible robot bodies never moved (only the base is fixed)");
}

/// `Surface::raised` on real frames (the reset pose and mid-pour): the whole robot, its fixed
/// base included (which `moving` misses), the cup and the container stand above the table top;
/// the table and the floor do not. Object ids only check it here.
#[test]
fn the_objects_and_the_robots_base_stand_above_the_table_and_the_stage_does_not() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let mut renderer = Renderer::new(&env, "newerview", 128, 96).unwrap();
    let seed = 7_000_003;
    env.reset(seed).unwrap();
    let mut expert = Expert::plan(&env, &ExpertConfig::default(), seed).unwrap();
    for t in 0..=600 {
        if t % 300 == 0 {
            let (surface, objects) = (renderer.surface(&env).unwrap(), renderer.object_map(&env).unwrap());
            let raised = surface.raised();
            let share = |of: &dyn Fn(SceneObject) -> bool| {
                let (n, up) = objects.iter().zip(&raised).filter(|(o, _)| of(**o)).fold((0, 0), |(n, up), (_, &r)| (n + 1, up + usize::from(r)));
                (up as f64 / n.max(1) as f64, n)
            };
            let (robot, n) = share(&|o| o == SceneObject::Robot);
            let (objects_up, m) = share(&|o| matches!(o, SceneObject::Cup | SceneObject::Container));
            let (stage, _) = share(&|o| o == SceneObject::Background);
            assert!(n > 200 && m > 20, "step {t}: {n} robot and {m} cup or container pixels");
            assert!(robot > 0.95 && objects_up > 0.8, "step {t}: raised robot {robot:.3}, cup and container {objects_up:.3}");
            assert!(stage < 0.01, "step {t}: {stage:.4} of the stage raised");
        }
        env.step(&expert.act()).unwrap();
    }
}
