//! IQL: its losses and target update on tiny inputs, chunk transitions, a task where it must
//! prefer the rewarded behaviour that BC would average away, and resumption.

use asolv_encoders::weights::ParamLoader;
use asolv_policy::iql::{IqlConfig, expectile_loss, iql_transitions, train_iql};
use asolv_policy::mlp::{Mlp, WeightInit};
use asolv_policy::{Policy, Trajectory, load_policy};
use burn::tensor::{Device, Tensor, TensorData};

#[test]
fn expectile_loss_weights_positive_and_negative_errors() {
    let d = Device::flex();
    let diff = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -2.0, 0.5], [3, 1]), &d);
    let loss: f32 = expectile_loss(diff.clone(), 0.7).into_scalar();
    // (0.7 * 1 + 0.3 * 4 + 0.7 * 0.25) / 3
    assert!((loss - (0.7 + 1.2 + 0.175) / 3.0).abs() < 1e-6, "{loss}");
    let sym: f32 = expectile_loss(diff, 0.5).into_scalar();
    assert!((sym - 0.5 * (1.0 + 4.0 + 0.25) / 3.0).abs() < 1e-6, "expectile 0.5 is half the MSE");
}

#[test]
fn the_target_update_is_polyak_averaging() {
    let d = Device::flex();
    let a = Mlp::build(&mut ParamLoader::random(1, &d), 3, 4, 2, WeightInit::TorchDefault, 1);
    let b = Mlp::build(&mut ParamLoader::random(2, &d), 3, 4, 2, WeightInit::TorchDefault, 1);
    let c = a.soft_update(&b, 0.25);
    for ((pa, pb), pc) in a.named_params().iter().zip(b.named_params()).zip(c.named_params()) {
        assert_eq!(pa.0, pc.0);
        for ((x, y), z) in pa.2.iter().zip(&pb.2).zip(&pc.2) {
            assert!((z - (0.75 * x + 0.25 * y)).abs() < 1e-6, "{}", pa.0);
        }
    }
}

fn traj(obs: &[f32], actions: &[f32], rewards: &[f32]) -> Trajectory {
    Trajectory {
        obs_dim: 1,
        stride: 1,
        observations: obs.to_vec(),
        actions: actions.iter().map(|&a| [a; 7]).collect(),
        rewards: rewards.to_vec(),
        success: rewards.last().is_some_and(|&r| r > 0.0),
    }
}

#[test]
fn transitions_chain_chunks_stop_at_success_and_drop_time_outs() {
    // H = 2, T = 5, success (reward 100) at step 3: chunks [0,2) -> 2, [2,4) terminal.
    let t = traj(&[0.0, 1.0, 2.0, 3.0, 4.0], &[0.1, 0.2, 0.3, 0.4, 0.5], &[0.0, 8.0, 50.0, 100.0, 100.0]);
    // T = 5 without success: [0,2) -> 2, [2,4) -> 4, [4,6) does not fit.
    let u = traj(&[0.0, 1.0, 2.0, 3.0, 4.0], &[0.0; 5], &[0.0; 5]);
    // T = 4 without success: [0,2) -> 2; [2,4) ends at the horizon (time-out): dropped.
    let v = traj(&[5.0, 6.0, 7.0, 8.0], &[0.0; 4], &[0.0; 4]);
    let tr = iql_transitions(&[t, u, v], 2).unwrap();
    assert_eq!(tr.len(), 5);
    assert_eq!(tr.obs, vec![0.0, 2.0, 0.0, 2.0, 5.0]);
    assert_eq!(tr.next_obs[..2], [2.0, 2.0]);
    assert_eq!(tr.next_obs[2..], [2.0, 4.0, 7.0]);
    assert_eq!(tr.rewards, vec![0.08, 1.0, 0.0, 0.0, 0.0]);
    assert_eq!(tr.dones, vec![0.0, 1.0, 0.0, 0.0, 0.0]);
    assert_eq!(tr.actions[..14], [[0.1f32; 7], [0.2; 7]].concat()[..]);
    // The stride must divide H.
    let mut w = traj(&[0.0, 2.0], &[0.0; 4], &[0.0; 4]);
    w.stride = 2;
    assert!(iql_transitions(&[w], 3).is_err());
}

/// From observation 0, half the data takes +0.5 (reward 100, done), half -0.5 into a state
/// (observation 1) that never pays. BC's answer at 0 would be the average, 0.0.
fn fork() -> Vec<Trajectory> {
    (0..40)
        .map(|i| if i % 2 == 0 { traj(&[0.0], &[0.5], &[100.0]) } else { traj(&[0.0, 1.0, 1.0], &[-0.5, 0.0, 0.0], &[0.0, 0.0, 0.0]) })
        .collect()
}

fn config() -> IqlConfig {
    IqlConfig { horizon: 1, hidden: 32, actor_lr: 3e-3, critic_lr: 3e-3, batch_size: 32, steps: 1500, checkpoint_every: 500, ..Default::default() }
}

#[test]
fn iql_prefers_the_rewarded_action_that_bc_would_average_away() {
    let data = iql_transitions(&fork(), 1).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let (policy, progress) = train_iql(&data, &config(), serde_json::json!({"kind": "test"}), None, &Device::flex(), |_| {}).unwrap();
    assert_eq!(progress.steps_done, 1500);
    let a = policy.predict(&[0.0]).unwrap();
    assert_eq!(a.len(), 7);
    assert!(a.iter().all(|&x| x > 0.3), "IQL's chunk at the fork: {a:?}");
    // Saved and loaded through the common loader, it acts the same.
    policy.save(dir.path()).unwrap();
    let back = load_policy(dir.path(), &Device::flex()).unwrap();
    assert_eq!(back.predict(&[0.0]).unwrap(), a);
    assert_eq!((back.horizon(), back.in_dim(), back.meta()["kind"].as_str()), (1, 1, Some("test")));
}

#[test]
fn a_resumed_run_ends_with_the_weights_of_an_uninterrupted_one() {
    let data = iql_transitions(&fork(), 1).unwrap();
    let cfg = IqlConfig { steps: 40, checkpoint_every: 20, ..config() };
    let dev = Device::flex();
    let (full, pf) = train_iql(&data, &cfg, serde_json::json!({}), None, &dev, |_| {}).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let half = IqlConfig { steps: 20, ..cfg.clone() };
    train_iql(&data, &half, serde_json::json!({}), Some(dir.path()), &dev, |_| {}).unwrap();
    let p = dir.path().join("progress.json");
    let text = std::fs::read_to_string(&p).unwrap().replace("\"steps\": 20", "\"steps\": 40");
    std::fs::write(&p, text).unwrap();
    let mut blocks = 0;
    let (resumed, pr) = train_iql(&data, &cfg, serde_json::json!({}), Some(dir.path()), &dev, |_| blocks += 1).unwrap();
    assert_eq!(blocks, 1);
    assert_eq!(pr.losses, pf.losses);
    assert_eq!(resumed.predict(&[0.0, 1.0]).unwrap(), full.predict(&[0.0, 1.0]).unwrap());
}
