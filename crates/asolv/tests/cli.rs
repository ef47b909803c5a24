//! The `asolv` binary as a user runs it.

use std::path::Path;
use std::process::{Command, Output};

fn asolv(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_asolv")).args(args).output().expect("run asolv")
}

fn frames(dir: &Path, n: u8) {
    std::fs::create_dir_all(dir).unwrap();
    for i in 0..n {
        let img = image::RgbImage::from_fn(80, 60, |x, y| image::Rgb([(x * 3) as u8, (y * 4) as u8, i * 40]));
        img.save(dir.join(format!("f{i}.png"))).unwrap();
    }
}

#[test]
fn encode_writes_representations_sidecar_and_masks_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let inputs = dir.path().join("in");
    frames(&inputs, 3);
    let run = |out: &str| {
        let out = dir.path().join(out);
        let masks = dir.path().join("masks");
        let o = asolv(&[
            "encode", inputs.to_str().unwrap(), "--out", out.to_str().unwrap(), "--random-init", "3",
            "--backbone", "vits14", "--batch", "2", "--save-masks", masks.to_str().unwrap(), "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        (out, serde_json::from_slice::<serde_json::Value>(&o.stdout).expect("--json prints JSON"))
    };
    let (a, sidecar) = run("a.npy");
    let t = asolv_formats::npy::read_f32(&a).unwrap();
    assert_eq!(t.shape, vec![3, 912]);
    assert_eq!(sidecar["shape"], serde_json::json!([3, 912]));
    assert_eq!(sidecar["weights"]["random_init"]["seed"], 3);
    assert_eq!(sidecar["inputs"].as_array().unwrap().len(), 3);
    let on_disk: serde_json::Value = serde_json::from_slice(&std::fs::read(a.with_extension("json")).unwrap()).unwrap();
    assert_eq!(on_disk, sidecar);
    for i in 0..3 {
        let m = image::open(dir.path().join(format!("masks/f{i}_masks.png"))).unwrap();
        assert_eq!((m.width(), m.height()), (80, 60));
    }
    // Each slot's "where" part is a distribution over the 10x10 grid.
    let v = t.as_f32().unwrap();
    for slot in 0..4 {
        let w = &v[slot * 228 + 128..slot * 228 + 228];
        assert!((w.iter().sum::<f32>() - 1.0).abs() < 1e-4);
    }
    let (b, _) = run("b.npy");
    assert_eq!(std::fs::read(&a).unwrap(), std::fs::read(&b).unwrap(), "same seed, same output");
}

#[test]
fn encode_without_weights_explains_what_to_pass() {
    let dir = tempfile::tempdir().unwrap();
    frames(dir.path(), 1);
    let o = asolv(&["encode", dir.path().to_str().unwrap(), "--out", "x.npy"]);
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("--backbone-weights") && err.contains("--random-init"), "{err}");
}

#[test]
fn encode_reports_undecodable_images_by_name() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("bad.jpg"), b"not a jpeg").unwrap();
    let out = dir.path().join("o.npy");
    let o = asolv(&["encode", dir.path().to_str().unwrap(), "--out", out.to_str().unwrap(), "--random-init", "0", "--backbone", "vits14"]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("bad.jpg"));
    assert!(!out.exists(), "no output on failure");
}

#[test]
fn every_subcommand_has_help() {
    for sub in ["encode", "demo", "bench", "render", "collect", "expert", "sim-check", "bench-sim"] {
        let o = asolv(&[sub, "--help"]);
        assert!(o.status.success() && !o.stdout.is_empty(), "{sub} --help");
    }
}

#[test]
fn sim_check_passes_on_asolvs_scene_and_prints_json() {
    let o = asolv(&["sim-check", "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["ok"], true);
    let names: Vec<_> = v["checks"].as_array().unwrap().iter().map(|c| c["name"].as_str().unwrap().to_string()).collect();
    assert_eq!(names, ["drop_in", "hold", "servo_step_response", "reward_counting", "reset_ranges", "determinism"]);
}

#[test]
fn render_writes_a_png_of_the_task_camera() {
    let dir = tempfile::tempdir().unwrap();
    let (img, ids) = (dir.path().join("f.png"), dir.path().join("ids.png"));
    let o = asolv(&["render", "--seed", "2", "--out", img.to_str().unwrap(), "--ids", ids.to_str().unwrap(), "--json"]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for p in [&img, &ids] {
        let i = image::open(p).unwrap();
        assert_eq!((i.width(), i.height()), (320, 240));
    }
    let bad = asolv(&["render", "--scene", "toto:/nonexistent"]);
    assert!(!bad.status.success());
}
