//! `eval-seg`'s ground truth (a ray cast per pixel centre, bodies grouped by
//! `PourEnv::object_of_body`) against MuJoCo's own segmentation renderer on the same stored
//! states of asolv's scene, its geoms grouped by body names
//! (`scripts/make_segmentation_reference.py`, committed output in
//! tests/fixtures/segmentation/).

use std::path::Path;

use asolv_sim::env::SimState;
use asolv_sim::{PourEnv, Renderer, Scene, SceneObject};
use serde::Deserialize;

#[derive(Deserialize)]
struct Stored {
    episode: String,
    step: usize,
    tank_pos: [f64; 3],
    physics: Vec<f64>,
}

#[derive(Deserialize)]
struct States {
    mujoco: String,
    states: Vec<Stored>,
}

#[test]
fn ray_cast_objects_agree_with_mujocos_segmentation_renderer() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/segmentation");
    let states: States = serde_json::from_slice(&std::fs::read(dir.join("states.json")).unwrap()).unwrap();
    assert_eq!(states.mujoco, asolv_sim::mujoco_version(), "the reference was made with another MuJoCo");
    let (shape, reference) = asolv_formats::npy::read_u8(&dir.join("objects.npy")).unwrap();
    assert_eq!(shape, vec![states.states.len(), 240, 320]);
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let mut renderer = Renderer::task_camera(&env).unwrap();
    let mut seen = [0usize; 5];
    for (s, want) in states.states.iter().zip(reference.chunks_exact(240 * 320)) {
        env.set_state(&SimState { physics: s.physics.clone(), tank_pos: s.tank_pos, steps: s.step }).unwrap();
        let got: Vec<u8> = renderer.object_map(&env).unwrap().into_iter().map(|o| o as u8).collect();
        let agree = got.iter().zip(want).filter(|(a, b)| a == b).count() as f64 / got.len() as f64;
        // Per object, the IoU of the two maps: they may disagree on silhouette pixels only (a
        // pixel centre's ray and the rasteriser's coverage rule), so large objects agree
        // closely and small ones (the spheres, a few pixels each) at least in part.
        let mut line = format!("{} step {}: {:.4} of pixels agree", s.episode, s.step, agree);
        for o in SceneObject::ALL {
            let id = o as u8;
            let (inter, union) = got.iter().zip(want).fold((0, 0), |(i, u), (&a, &b)| (i + usize::from(a == id && b == id), u + usize::from(a == id || b == id)));
            if union == 0 {
                continue;
            }
            let iou = inter as f64 / union as f64;
            line += &format!(", {} {iou:.3} ({union} px)", o.name());
            seen[id as usize] += 1;
            let bound = match o {
                SceneObject::Spheres => 0.3,
                _ if union < 500 => 0.8,
                _ => 0.95,
            };
            assert!(iou >= bound, "{} step {}: {} IoU {iou:.3} between the ray cast and MuJoCo's renderer", s.episode, s.step, o.name());
        }
        eprintln!("{line}");
        assert!(agree >= 0.99, "{} step {}: only {agree:.4} of pixels agree", s.episode, s.step);
    }
    // The reference shows every object somewhere.
    assert!(seen.iter().all(|&n| n > 0), "objects seen in how many states: {seen:?}");
}
