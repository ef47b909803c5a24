//! The three ways to hand `asolv replay` its episodes give the same episodes; bad ones are errors.

use asolv_data::replay_input::load_replay_input;
use asolv_data::{CollectConfig, collect};
use asolv_formats::numpy_pickle::{NdArray, NdData};
use asolv_formats::pickle_write::{Pickled, to_bytes};
use asolv_sim::replay::ReplayEpisode;

fn episode() -> ReplayEpisode {
    ReplayEpisode {
        tank_pos: [0.4, 0.1, 0.55],
        init_joints: [0.1, 0.0, 0.2, -2.0, -0.2, 1.8, -0.085],
        init_qvel: [0.0, 0.01, 0.0, 0.0, 0.0, 0.0, 0.0],
        actions: vec![[0.1; 7], [-0.2; 7], [0.3; 7]],
    }
}

fn array(shape: Vec<usize>, v: Vec<f64>) -> Pickled {
    Pickled::Array(NdArray { shape, data: NdData::F64(v) })
}

#[test]
fn json_pickle_and_dataset_inputs_are_read() {
    let dir = tempfile::tempdir().unwrap();
    let e = episode();
    let json = dir.path().join("in.json");
    std::fs::write(&json, serde_json::to_vec(&serde_json::json!({ "episodes": [e] })).unwrap()).unwrap();
    assert_eq!(load_replay_input(&json).unwrap(), vec![e.clone()]);
    // init_qvel may be left out: zero velocities.
    let mut value = serde_json::to_value(&e).unwrap();
    value.as_object_mut().unwrap().remove("init_qvel");
    std::fs::write(&json, serde_json::to_vec(&serde_json::json!({ "episodes": [value] })).unwrap()).unwrap();
    assert_eq!(load_replay_input(&json).unwrap()[0].init_qvel, [0.0; 7]);

    // A TOTO-style pickle: NumPy arrays, the start as the first observation.
    let mut observations = e.init_joints.to_vec();
    observations.extend([9.0; 14]);
    let item = Pickled::Dict(vec![
        ("tank_pos".into(), array(vec![3], e.tank_pos.to_vec())),
        ("observations".into(), array(vec![3, 7], observations)),
        ("init_qvel".into(), Pickled::List(e.init_qvel.iter().map(|&x| Pickled::Float(x)).collect())),
        ("actions".into(), array(vec![3, 7], e.actions.concat())),
    ]);
    let pkl = dir.path().join("in.pkl");
    std::fs::write(&pkl, to_bytes(&Pickled::List(vec![item]))).unwrap();
    assert_eq!(load_replay_input(&pkl).unwrap(), vec![e]);

    // An asolv dataset: each episode's recorded start and actions.
    let data = dir.path().join("data");
    let index = collect(&data, &CollectConfig { successes: 1, failures: 0, max_noise: 0.0, ..Default::default() }, |_, _, _| {}).unwrap().index;
    let episodes = load_replay_input(&data).unwrap();
    assert_eq!(episodes.len(), 1);
    assert_eq!(episodes[0].init_joints, index.episodes[0].initial_state.joints);
    assert_eq!(episodes[0].actions.len(), index.episodes[0].length);
}

#[test]
fn malformed_inputs_are_errors_that_say_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x");
    let check = |bytes: &[u8], expect: &str| {
        std::fs::write(&path, bytes).unwrap();
        let e = load_replay_input(&path).unwrap_err().to_string();
        assert!(e.contains(expect), "{e}");
    };
    check(br#"{"episodes": [{"tank_pos": [0, 0], "init_joints": [0,0,0,0,0,0,0], "actions": []}]}"#, "neither a pickle nor the replay JSON");
    check(br#"{"episodes": []}"#, "no episodes");
    check(b"garbage", "neither a pickle nor the replay JSON");
    let wide = Pickled::List(vec![Pickled::Dict(vec![
        ("tank_pos".into(), array(vec![3], vec![0.0; 3])),
        ("init_joints".into(), array(vec![7], vec![0.0; 7])),
        ("actions".into(), array(vec![2, 6], vec![0.0; 12])),
    ])]);
    check(&to_bytes(&wide), "'actions' has shape [2, 6], expected (T, 7)");
    check(&to_bytes(&Pickled::List(vec![Pickled::Dict(vec![])])), "episode 0: no 'tank_pos'");
    let nan = Pickled::List(vec![Pickled::Dict(vec![
        ("tank_pos".into(), array(vec![3], vec![0.0; 3])),
        ("init_joints".into(), array(vec![7], vec![0.0; 7])),
        ("actions".into(), array(vec![1, 7], vec![0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0])),
    ])]);
    check(&to_bytes(&nan), "episode 0: non-finite values");
    // Python's `pickle.dumps(..., protocol=2)` of [{'tank_pos': [0.4, 0.1, 0.55], 'init_joints':
    // [0.0] * 7, 'actions': X}], X an object whose __reduce__ is (posix.system, ('touch PWNED',)):
    // refused, and the error names the callable.
    let hostile = b"\x80\x02]q\x00}q\x01(X\x08\x00\x00\x00tank_posq\x02]q\x03(G?\xd9\x99\x99\x99\x99\x99\x9aG?\xb9\x99\x99\x99\x99\x99\x9aG?\xe1\x99\x99\x99\x99\x99\x9aeX\x0b\x00\x00\x00init_jointsq\x04]q\x05(G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00G\x00\x00\x00\x00\x00\x00\x00\x00eX\x07\x00\x00\x00actionsq\x06cposix\nsystem\nq\x07X\x0b\x00\x00\x00touch PWNEDq\x08\x85q\tRq\nua.";
    check(hostile, "episode 0: 'actions': not an ndarray: the file asks to call posix.system, which asolv refuses");
    // The same call in place of the whole list (protocol 4).
    let hostile = b"\x80\x04\x95)\x00\x00\x00\x00\x00\x00\x00\x8c\x05posix\x94\x8c\x06system\x94\x93\x94\x8c\x0btouch PWNED\x94\x85\x94R\x94.";
    check(hostile, "asks to call posix.system");
}
