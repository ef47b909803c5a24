//! The scripted expert must be good without noise, and noise must make it worse.

use asolv_sim::expert::{Expert, ExpertConfig, run_episode};
use asolv_sim::{PourEnv, Scene};

fn evaluate(env: &mut PourEnv, config: &ExpertConfig, seeds: std::ops::Range<u64>) -> (f64, f64) {
    let n = seeds.end - seeds.start;
    let (mut successes, mut total) = (0, 0.0);
    for seed in seeds {
        env.reset(seed).unwrap();
        let (reward, _) = run_episode(env, config, seed).unwrap();
        successes += (reward > 0.0) as u32;
        total += reward;
    }
    (successes as f64 / n as f64, total / n as f64)
}

#[test]
fn clean_expert_pours_and_noise_degrades_it() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let (rate, mean) = evaluate(&mut env, &ExpertConfig::default(), 100..116);
    eprintln!("clean expert, 16 seeds: success {rate:.2}, mean reward {mean:.1}");
    assert!(rate >= 0.9 && mean >= 75.0, "success {rate}, mean reward {mean}");
    let noisy = ExpertConfig { noise: 3.0, ..Default::default() };
    let (_, noisy_mean) = evaluate(&mut env, &noisy, 100..116);
    eprintln!("noise 3: mean reward {noisy_mean:.1}");
    assert!(noisy_mean < mean - 10.0, "noise 3 gives {noisy_mean}, clean {mean}");
}

#[test]
fn plans_are_deterministic_for_a_seed() {
    let mut env = PourEnv::new(&Scene::Asolv).unwrap();
    let config = ExpertConfig { noise: 1.0, ..Default::default() };
    let mut actions = |seed| {
        env.reset(seed).unwrap();
        let mut e = Expert::plan(&env, &config, seed).unwrap();
        (0..e.len()).map(|_| e.act()).collect::<Vec<_>>()
    };
    let a = actions(3);
    assert_eq!(a, actions(3));
    assert_ne!(a, actions(4));
    assert!(a.iter().flatten().all(|x| (-1.0..=1.0).contains(x)));
}
