//! Checks of a scene against the figures measured on TOTO's original (toto-sim/README.md),
//! shared by `asolv sim-check` and the tests.

use serde::Serialize;

use crate::env::{JOINT_HIGH, JOINT_LOW, TANK_HIGH, TANK_LOW, action_for_targets};
use crate::{InitialState, PourEnv, SimError};

#[derive(Debug, Clone, Serialize)]
pub struct Check {
    pub name: String,
    pub ok: bool,
    pub value: serde_json::Value,
    pub expected: String,
}

fn check(name: &str, ok: bool, value: serde_json::Value, expected: &str) -> Check {
    Check { name: name.into(), ok, value, expected: expected.into() }
}

/// 12 spheres released inside the container settle on its floor: reward 100, z about 0.5746.
pub fn drop_in(env: &mut PourEnv) -> Result<Check, SimError> {
    let q = env.reset(1)?;
    let t = env.tank_pos();
    for i in 0..12 {
        let (x, y) = ((i % 4) as f64 * 0.03 - 0.045, (i / 4) as f64 * 0.03 - 0.03);
        env.place_sphere(i, [t[0] + x, t[1] + y, t[2] + 0.04])?;
    }
    for _ in 0..200 {
        env.step(&action_for_targets(&q))?;
    }
    let z: Vec<f64> = env.sphere_positions().iter().map(|p| p[2]).collect();
    let ok = env.reward() == 100.0 && z.iter().all(|z| (z - 0.5746).abs() < 0.002);
    Ok(check("drop_in", ok, serde_json::json!({"reward": env.reward(), "sphere_z": z}), "reward 100, spheres at z 0.5746 +- 0.002"))
}

/// Holding the reset pose for 3 s keeps most spheres near the cup (TOTO: 8-12 of 12).
pub fn hold(env: &mut PourEnv) -> Result<Check, SimError> {
    let mug = env.model().body("mug_0").ok_or_else(|| SimError::Missing("body mug_0".into()))?.id;
    let mut kept = Vec::new();
    for seed in 0..5 {
        let q = env.reset(seed)?;
        for _ in 0..300 {
            env.step(&action_for_targets(&q))?;
        }
        let m = env.data().xpos()[mug];
        kept.push(env.sphere_positions().iter().filter(|p| (0..3).map(|k| (p[k] - m[k]).powi(2)).sum::<f64>().sqrt() < 0.1).count());
    }
    let mean = kept.iter().sum::<usize>() as f64 / kept.len() as f64;
    let ok = kept.iter().all(|&k| k >= 6) && mean >= 8.0;
    Ok(check("hold", ok, serde_json::json!({"spheres_near_cup_seeds_0_to_4": kept}), ">= 6 each, mean >= 8 (TOTO: 8-12)"))
}

/// Time to 90% of a 0.3 rad target step per joint, measured on the original model in MuJoCo
/// 2.3.7 (start pose and direction unstated there).
pub const STEP_RESPONSE_90: [f64; 7] = [0.44, 1.44, 0.40, 0.67, 0.69, 1.12, 0.28];

/// Seconds until joint `j` covers 90% of a `delta` step from seed 0's reset pose (None: not
/// within 4 s).
pub fn step_response(env: &mut PourEnv, j: usize, delta: f64) -> Result<Option<f64>, SimError> {
    let q0 = env.reset(0)?;
    let mut target = q0;
    target[j] += delta;
    for n in 1..=400 {
        if (env.step(&action_for_targets(&target))?.joints[j] - q0[j]) / delta >= 0.9 {
            return Ok(Some(n as f64 * 0.01));
        }
    }
    Ok(None)
}

/// Step responses of +0.3 and -0.3 rad per joint.
pub fn step_responses(env: &mut PourEnv) -> Result<Vec<[Option<f64>; 2]>, SimError> {
    (0..7).map(|j| Ok([step_response(env, j, 0.3)?, step_response(env, j, -0.3)?])).collect()
}

/// Against gravity and the springs some joints stall short of 90% (steady-state error), so
/// each joint's faster direction is compared with the original's figure, within 30%.
pub fn servo(env: &mut PourEnv) -> Result<Check, SimError> {
    let times = step_responses(env)?;
    let fastest: Vec<f64> = times.iter().map(|t| t.iter().flatten().copied().fold(f64::INFINITY, f64::min)).collect();
    let ok = fastest.iter().zip(STEP_RESPONSE_90).all(|(t, want)| (t - want).abs() <= 0.3 * want);
    Ok(check(
        "servo_step_response",
        ok,
        serde_json::json!({"seconds_to_90pct_plus_minus_0.3rad": times, "fastest": fastest}),
        &format!("faster direction within 30% of {STEP_RESPONSE_90:?} s"),
    ))
}

/// The reward counts exactly the spheres strictly inside the container.
pub fn reward_counting(env: &mut PourEnv) -> Result<Check, SimError> {
    env.reset(2)?;
    let t = env.tank_pos();
    let mut counted = Vec::new();
    for k in 0..=12 {
        for i in 0..12 {
            let inside = [t[0] + (i % 4) as f64 * 0.03 - 0.045, t[1], t[2]];
            let outside = [t[0] + 0.3, t[1], 1.0 + i as f64 * 0.03];
            env.place_sphere(i, if i < k { inside } else { outside })?;
        }
        counted.push((env.spheres_in_tank(), env.reward()));
    }
    // On the boundary is not inside (strict inequality): 11 of 12 remain.
    env.place_sphere(0, [t[0] + 0.075, t[1], t[2]])?;
    let boundary = env.spheres_in_tank();
    let ok = counted.iter().enumerate().all(|(k, &(n, r))| n == k && r == 100.0 * k as f64 / 12.0) && boundary == 11;
    Ok(check("reward_counting", ok, serde_json::json!({"inside_and_reward_for_k_0_to_12": counted, "boundary": boundary}), "k inside -> reward 100 k / 12; boundary not inside"))
}

/// Reset draws stay in TOTO's ranges (j6 in (1.5, 2.0]: TOTO gives its bounds high-first).
pub fn reset_ranges() -> Check {
    let mut outside = 0;
    for seed in 0..2000 {
        let s = InitialState::from_seed(seed);
        let joints_ok = (0..7).all(|i| s.joints[i] >= JOINT_LOW[i].min(JOINT_HIGH[i]) && s.joints[i] <= JOINT_LOW[i].max(JOINT_HIGH[i]));
        let tank_ok = (0..3).all(|k| s.tank_pos[k] >= TANK_LOW[k] && s.tank_pos[k] <= TANK_HIGH[k]);
        outside += (!joints_ok || !tank_ok || s.joints[5] <= 1.5) as usize;
    }
    check("reset_ranges", outside == 0, serde_json::json!({"samples": 2000, "outside": outside}), "0 of 2000 outside")
}

/// The same seed and actions give the same trajectory bit for bit, also across a state save
/// and restore.
pub fn determinism(env: &mut PourEnv) -> Result<Check, SimError> {
    let actions: Vec<[f64; 7]> = (0..60).map(|t| std::array::from_fn(|i| ((t * 7 + i) as f64 * 0.37).sin() * 0.5)).collect();
    let run = |env: &mut PourEnv| -> Result<Vec<[f64; 7]>, SimError> {
        env.reset(11)?;
        actions.iter().map(|a| env.step(a).map(|s| s.joints)).collect()
    };
    let same_seed = run(env)? == run(env)?;
    env.reset(11)?;
    for a in &actions[..30] {
        env.step(a)?;
    }
    let saved = env.state();
    let first: Vec<_> = actions[30..].iter().map(|a| env.step(a).map(|s| s.joints)).collect::<Result<_, _>>()?;
    env.set_state(&saved)?;
    let second: Vec<_> = actions[30..].iter().map(|a| env.step(a).map(|s| s.joints)).collect::<Result<_, _>>()?;
    let restored = first == second;
    Ok(check("determinism", same_seed && restored, serde_json::json!({"same_seed": same_seed, "state_round_trip": restored}), "both bit for bit"))
}

/// Every check on one scene.
pub fn run_all(env: &mut PourEnv) -> Result<Vec<Check>, SimError> {
    Ok(vec![drop_in(env)?, hold(env)?, servo(env)?, reward_counting(env)?, reset_ranges(), determinism(env)?])
}
