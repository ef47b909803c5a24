//! The scripted pouring expert. Privileged: it knows where the container is. Inverse kinematics
//! on MuJoCo's Jacobians gives two arm poses: the cup carried above the container with the tilt
//! it had at reset (so the spheres stay in), and the cup tipped over by the wrist with its
//! pouring lip above the container. The expert moves there, tips, holds while the spheres pour,
//! and returns.
//! Noise augmentation perturbs the poses it aims for and the targets it sends, so that some
//! demonstrations fail, like TOTO's teleoperated set.


use mujoco_rs::prelude::*;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::env::{ACTION_MID, ACTION_RANGE, ARM_JOINTS, action_for_targets};
use crate::{PourEnv, SimError};

/// The cup's opening in the mug frame (its axis is +z; rim at z = 0.042, radius about 4 cm).
const CUP_TOP: [f64; 3] = [0.0, 0.0, 0.042];
const CUP_RADIUS: f64 = 0.04;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ExpertConfig {
    /// Height of the cup's opening above the container's base while pouring (m).
    pub pour_height: f64,
    /// Tilt of the cup's axis from vertical while pouring (rad), reached by turning the wrist.
    pub tilt: f64,
    /// Noise scale: 0 = the clean expert; 1 = pour point off by 3 cm (std, per axis) and joint
    /// targets jittered by 0.03 rad (std, every step); linear in between and beyond.
    pub noise: f64,
    /// Durations in control steps (10 ms): approach, settle, tilt, hold, return.
    pub phases: [usize; 5],
}

impl Default for ExpertConfig {
    fn default() -> Self {
        ExpertConfig { pour_height: 0.17, tilt: 2.0, noise: 0.0, phases: [250, 100, 150, 250, 150] }
    }
}

/// A planned demonstration: a joint-target per control step.
pub struct Expert {
    targets: Vec<[f64; 7]>,
    t: usize,
}

impl Expert {
    /// Plans from the environment's current (just reset) state.
    pub fn plan(env: &PourEnv, config: &ExpertConfig, seed: u64) -> Result<Self, SimError> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut ik = Ik::new(env)?;
        let start = env.joints();
        let tank = env.tank_pos();
        let noise = |rng: &mut ChaCha8Rng, std: f64| rng.sample::<f64, _>(StandardNormal) * std * config.noise;
        let aim = [tank[0] + noise(&mut rng, 0.03), tank[1] + noise(&mut rng, 0.03), tank[2] + config.pour_height];

        // Carry the cup over the container keeping its tilt as at reset (the spheres stay in),
        // turned with the base: the cup's axis rotates about the vertical with joint 1.
        let (_, axis0) = ik.pose(&start);
        let yaw = ik.base_yaw_to(aim) - start[0];
        let carry_axis = [axis0[0] * yaw.cos() - axis0[1] * yaw.sin(), axis0[0] * yaw.sin() + axis0[1] * yaw.cos(), axis0[2]];
        let carry = ik.solve(&start, aim, carry_axis)?;
        // Pour by turning the wrist (joint 7) the way that tips the cup over, as far as needed to
        // bring its axis `tilt` from vertical, then put the lip the spheres leave by over the aim.
        let mut tilted_guess = carry;
        let mut best_gap = f64::INFINITY;
        for k in 1..=24 {
            let mut q = carry;
            q[6] = (carry[6] + if k % 2 == 0 { 1.0 } else { -1.0 } * 0.15 * ((k + 1) / 2) as f64).clamp(ik.ranges[6][0], ik.ranges[6][1]);
            let (_, z) = ik.pose(&q);
            let gap = (z[2].clamp(-1.0, 1.0).acos() - config.tilt).abs();
            if gap < best_gap {
                best_gap = gap;
                tilted_guess = q;
            }
        }
        let (_, tip_axis) = ik.pose(&tilted_guess);
        let h = (tip_axis[0].powi(2) + tip_axis[1].powi(2)).sqrt().max(1e-9);
        let lip = [CUP_RADIUS * tip_axis[0] / h, CUP_RADIUS * tip_axis[1] / h];
        let top = [aim[0] - lip[0], aim[1] - lip[1], aim[2]];
        let tilted = ik.solve(&tilted_guess, top, tip_axis)?;
        let [approach, settle, tilt, hold, back] = config.phases;
        let mut targets = Vec::new();
        ramp(&mut targets, start, carry, approach);
        targets.extend(std::iter::repeat_n(carry, settle));
        ramp(&mut targets, carry, tilted, tilt);
        targets.extend(std::iter::repeat_n(tilted, hold));
        ramp(&mut targets, tilted, carry, back);
        for q in &mut targets {
            for x in q.iter_mut() {
                *x += noise(&mut rng, 0.03);
            }
        }
        Ok(Expert { targets, t: 0 })
    }

    /// The next action (normalised joint targets); after the plan, the last target is held.
    pub fn act(&mut self) -> [f64; 7] {
        let q = self.targets[self.t.min(self.targets.len() - 1)];
        self.t += 1;
        action_for_targets(&q)
    }

    pub fn len(&self) -> usize {
        self.targets.len()
    }

    /// Whether every planned target has been sent (the cup is back at the carry pose).
    pub fn finished(&self) -> bool {
        self.t >= self.targets.len()
    }

    pub fn is_empty(&self) -> bool {
        self.targets.is_empty()
    }
}

/// Smooth (cosine) interpolation from `a` to `b` over `n` steps.
fn ramp(out: &mut Vec<[f64; 7]>, a: [f64; 7], b: [f64; 7], n: usize) {
    for k in 1..=n {
        let s = 0.5 - 0.5 * (std::f64::consts::PI * k as f64 / n as f64).cos();
        out.push(std::array::from_fn(|i| a[i] + (b[i] - a[i]) * s));
    }
}

/// Damped least squares on a private copy of the model, so planning never touches the
/// environment's physics.
struct Ik {
    data: MjData<Box<MjModel>>,
    qpos: [usize; 7],
    dof: [usize; 7],
    ranges: [[f64; 2]; 7],
    mug: usize,
    base: usize,
}

impl Ik {
    fn new(env: &PourEnv) -> Result<Self, SimError> {
        let model = env.model().clone();
        let joint = |n: &str| model.joint(n).map(|j| j.id).ok_or_else(|| SimError::Missing(format!("joint {n}")));
        let ids: Vec<usize> = ARM_JOINTS.iter().map(|n| joint(n)).collect::<Result<_, _>>()?;
        let qpos = std::array::from_fn(|i| model.jnt_qposadr()[ids[i]] as usize);
        let dof = std::array::from_fn(|i| model.jnt_dofadr()[ids[i]] as usize);
        // Targets the servos can be sent: joint limits within the actuators' ctrl ranges (the
        // environment clips actions to them).
        let ranges = std::array::from_fn(|i| {
            let r = model.jnt_range()[ids[i]];
            let (lo, hi) = (ACTION_MID[i] - ACTION_RANGE[i], ACTION_MID[i] + ACTION_RANGE[i]);
            [r[0].max(lo), r[1].min(hi)]
        });
        let mug = model.body("mug_0").ok_or_else(|| SimError::Missing("body mug_0".into()))?.id;
        let base = model.body("panda0_link0").ok_or_else(|| SimError::Missing("body panda0_link0".into()))?.id;
        let mut data = MjData::new(Box::new(model));
        data.forward();
        Ok(Ik { data, qpos, dof, ranges, mug, base })
    }

    /// World position of the cup's opening and the cup's axis for arm joints `q`.
    fn pose(&mut self, q: &[f64; 7]) -> ([f64; 3], [f64; 3]) {
        for i in 0..7 {
            self.data.qpos_mut()[self.qpos[i]] = q[i];
        }
        self.data.forward();
        let p = self.data.xpos()[self.mug];
        let m = self.data.xmat()[self.mug];
        let top = std::array::from_fn(|r| p[r] + m[3 * r] * CUP_TOP[0] + m[3 * r + 1] * CUP_TOP[1] + m[3 * r + 2] * CUP_TOP[2]);
        (top, [m[2], m[5], m[8]])
    }

    /// Joint 1's angle facing `target` from the robot's base, within its range.
    fn base_yaw_to(&self, target: [f64; 3]) -> f64 {
        let base = self.data.xpos()[self.base];
        (target[1] - base[1]).atan2(target[0] - base[0]).clamp(self.ranges[0][0], self.ranges[0][1])
    }

    /// Joints placing the cup's opening at `target` (within 1 cm) with its axis as close to
    /// `axis` as the arm allows, starting from `q0` with the base turned to face the target;
    /// the axis is a soft goal whose weight is lowered when the position is out of reach.
    fn solve(&mut self, q0: &[f64; 7], target: [f64; 3], axis: [f64; 3]) -> Result<[f64; 7], SimError> {
        let mut start = *q0;
        start[0] = self.base_yaw_to(target);
        let mut best = (f64::INFINITY, start);
        for weight in [0.3, 0.1, 0.03, 0.0] {
            let q = self.descend(start, target, axis, weight);
            let (p, _) = self.pose(&q);
            let miss = ((target[0] - p[0]).powi(2) + (target[1] - p[1]).powi(2) + (target[2] - p[2]).powi(2)).sqrt();
            if miss < 0.01 {
                return Ok(q);
            }
            if miss < best.0 {
                best = (miss, q);
            }
        }
        Err(SimError::Unreachable(format!("inverse kinematics did not reach {target:?} (off by {:.3} m)", best.0)))
    }

    fn descend(&mut self, mut q: [f64; 7], target: [f64; 3], axis: [f64; 3], weight: f64) -> [f64; 7] {
        let nv = self.data.model().nv() as usize;
        for _ in 0..300 {
            let (p, z) = self.pose(&q);
            let ep = [target[0] - p[0], target[1] - p[1], target[2] - p[2]];
            let er = cross(z, axis).map(|x| weight * x);
            let err = [ep[0], ep[1], ep[2], er[0], er[1], er[2]];
            if err.iter().map(|x| x * x).sum::<f64>().sqrt() < 1e-5 {
                break;
            }
            let (jp, jr) = self.data.jac(true, true, &p, self.mug);
            // J: 6 x 7 over the arm's dofs; rotation rows weighted like their errors.
            let jac: Vec<[f64; 7]> = (0..6)
                .map(|r| std::array::from_fn(|c| if r < 3 { jp[r * nv + self.dof[c]] } else { weight * jr[(r - 3) * nv + self.dof[c]] }))
                .collect();
            let dq = damped_step(&jac, &err, 0.05);
            let scale = (0.2 / dq.iter().map(|x| x.abs()).fold(0.0, f64::max)).min(1.0);
            for i in 0..7 {
                q[i] = (q[i] + dq[i] * scale).clamp(self.ranges[i][0], self.ranges[i][1]);
            }
        }
        q
    }
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

/// Damped least squares: (JᵀJ + λ² I) dq = Jᵀ e, solved by Gaussian elimination (7 x 7).
fn damped_step(j: &[[f64; 7]], e: &[f64; 6], lambda: f64) -> [f64; 7] {
    let mut a = [[0.0f64; 8]; 7]; // augmented [A | b]
    for r in 0..7 {
        for c in 0..7 {
            a[r][c] = (0..6).map(|k| j[k][r] * j[k][c]).sum::<f64>() + if r == c { lambda * lambda } else { 0.0 };
        }
        a[r][7] = (0..6).map(|k| j[k][r] * e[k]).sum::<f64>();
    }
    for col in 0..7 {
        let pivot = (col..7).max_by(|&x, &y| a[x][col].abs().total_cmp(&a[y][col].abs())).expect("rows");
        a.swap(col, pivot);
        for r in 0..7 {
            if r != col {
                let f = a[r][col] / a[col][col];
                for c in col..8 {
                    a[r][c] -= f * a[col][c];
                }
            }
        }
    }
    std::array::from_fn(|r| a[r][7] / a[r][r])
}

/// Runs one expert episode on a reset environment; returns the final reward and the length
/// (the episode ends at reward 100 or the horizon, as TOTO's).
pub fn run_episode(env: &mut PourEnv, config: &ExpertConfig, seed: u64) -> Result<(f64, usize), SimError> {
    let mut expert = Expert::plan(env, config, seed)?;
    let budget = crate::env::HORIZON;
    for t in 0..budget {
        let step = env.step(&expert.act())?;
        if step.done {
            return Ok((step.reward, t + 1));
        }
    }
    Ok((env.reward(), budget))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Scene;

    #[test]
    fn inverse_kinematics_recovers_poses_the_arm_can_reach() {
        let env = PourEnv::new(&Scene::Asolv).unwrap();
        let mut ik = Ik::new(&env).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut worst: (f64, f64) = (0.0, 0.0);
        for _ in 0..10 {
            // A random reachable configuration, then IK for its cup pose from the reset pose.
            let q: [f64; 7] = std::array::from_fn(|i| {
                let [lo, hi] = ik.ranges[i];
                let mid = (lo + hi) / 2.0;
                mid + (hi - lo) * 0.3 * rng.random_range(-1.0..1.0)
            });
            let (top, axis) = ik.pose(&q);
            let start = env.joints();
            let sol = ik.solve(&start, top, axis).unwrap();
            let (p, z) = ik.pose(&sol);
            let miss = (0..3).map(|k| (p[k] - top[k]).powi(2)).sum::<f64>().sqrt();
            let angle = (z[0] * axis[0] + z[1] * axis[1] + z[2] * axis[2]).clamp(-1.0, 1.0).acos();
            worst = (worst.0.max(miss), worst.1.max(angle));
        }
        eprintln!("worst position miss {:.4} m, worst axis error {:.3} rad", worst.0, worst.1);
        assert!(worst.0 < 0.01, "{worst:?}");
        assert!(worst.1 < 0.1, "{worst:?}");
    }
}
