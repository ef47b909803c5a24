//! The pouring environment with TOTO's semantics (`toto_benchmark/sim`): normalised absolute
//! joint targets, 5 physics steps per action, reset distribution, reward and termination.

use mujoco_rs::prelude::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::scene::Scene;
use crate::SimError;

/// `ctrl = MID + action * RANGE` (the actuators' ctrlrange centres and half-widths; the
/// environment computes them from its model's `actuator_ctrlrange` as TOTO does, these are the
/// values for the expert's planning).
pub const ACTION_MID: [f64; 7] = [0.0, 0.25, 0.0, -1.555, 0.0, 0.295, -0.785];
pub const ACTION_RANGE: [f64; 7] = [1.0, 0.75, 2.88, 1.505, 2.88, 1.875, 2.875];
/// Reset distribution of the arm joints, U(low, high) per joint (TOTO's; j6's bounds are given
/// high-first there, so it is sampled in (1.5, 2.0]).
pub const JOINT_LOW: [f64; 7] = [-0.18, -0.2, -0.3, -2.1, -0.5, 2.0, 0.7 - std::f64::consts::FRAC_PI_4];
pub const JOINT_HIGH: [f64; 7] = [0.18, 0.2, 0.3, -1.8, 0.0, 1.5, 0.7 - std::f64::consts::FRAC_PI_4];
pub const TANK_LOW: [f64; 3] = [0.3, -0.25, 0.55];
pub const TANK_HIGH: [f64; 3] = [0.5, 0.25, 0.55];
/// A sphere counts when strictly inside `tank_pos +- TANK_HALF_EXTENT`.
pub const TANK_HALF_EXTENT: [f64; 3] = [0.075, 0.075, 0.03];
pub const FRAME_SKIP: usize = 5;
pub const HORIZON: usize = 2000;
pub const ARM_JOINTS: [&str; 7] =
    ["panda0_joint1", "panda0_joint2", "panda0_joint3", "panda0_joint4", "panda0_joint5", "panda0_joint6", "panda0_joint7"];
pub const FINGER_JOINTS: [&str; 2] = ["panda0_finger_joint1", "panda0_finger_joint2"];
const FINGER_OPEN: f64 = 0.04;

/// The normalised action that sends the servos to joint targets `q` (inverse of TOTO's
/// `ctrl = mid + a * range`), clipped to [-1, 1].
pub fn action_for_targets(q: &[f64; 7]) -> [f64; 7] {
    std::array::from_fn(|i| ((q[i] - ACTION_MID[i]) / ACTION_RANGE[i]).clamp(-1.0, 1.0))
}

/// Where an episode starts: what TOTO's `_reset_with_states` takes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct InitialState {
    pub tank_pos: [f64; 3],
    pub joints: [f64; 7],
    #[serde(default)]
    pub joint_vel: [f64; 7],
}

impl InitialState {
    /// TOTO's reset draw: 7 joint uniforms, then 3 container uniforms.
    pub fn sample(rng: &mut impl Rng) -> Self {
        let joints = std::array::from_fn(|i| uniform(rng, JOINT_LOW[i], JOINT_HIGH[i]));
        let tank_pos = std::array::from_fn(|i| uniform(rng, TANK_LOW[i], TANK_HIGH[i]));
        InitialState { tank_pos, joints, joint_vel: [0.0; 7] }
    }

    /// The draw for an episode seed.
    pub fn from_seed(seed: u64) -> Self {
        Self::sample(&mut ChaCha8Rng::seed_from_u64(seed))
    }
}

/// numpy's `uniform(low, high)`: `low + (high - low) * u`, u in [0, 1), also when high < low.
fn uniform(rng: &mut impl Rng, low: f64, high: f64) -> f64 {
    low + (high - low) * rng.random::<f64>()
}

/// What one action returns.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub joints: [f64; 7],
    pub reward: f64,
    pub done: bool,
}

/// Everything needed to put the simulation back exactly: MuJoCo's integration state, the
/// container's position (a model parameter) and the step counter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimState {
    pub physics: Vec<f64>,
    pub tank_pos: [f64; 3],
    pub steps: usize,
}

#[derive(Clone, Copy)]
struct Sphere {
    body: usize,
    qpos: usize,
    dof: usize,
    /// Body position in the model (world frame: sphere bodies hang off the world).
    origin: [f64; 3],
}

/// What a body belongs to, for ground-truth segmentation. The discriminants are the ids that
/// segmentation maps use (`as u8`), in the order of [`SceneObject::ALL`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
pub enum SceneObject {
    /// World, floor, table: scenery.
    Background = 0,
    Robot = 1,
    Cup = 2,
    Container = 3,
    Spheres = 4,
}

impl SceneObject {
    pub const ALL: [SceneObject; 5] = [SceneObject::Background, SceneObject::Robot, SceneObject::Cup, SceneObject::Container, SceneObject::Spheres];

    /// The lower-case name reports use ("robot", "cup", ...).
    pub fn name(self) -> &'static str {
        match self {
            SceneObject::Background => "background",
            SceneObject::Robot => "robot",
            SceneObject::Cup => "cup",
            SceneObject::Container => "container",
            SceneObject::Spheres => "spheres",
        }
    }
}

pub struct PourEnv {
    data: MjData<Box<MjModel>>,
    arm_qpos: [usize; 7],
    arm_dof: [usize; 7],
    /// The first arm joint (its body's kinematic tree is the robot).
    arm_joint0: usize,
    finger_qpos: [usize; 2],
    tank_body: usize,
    mug_body: usize,
    spheres: Vec<Sphere>,
    /// TOTO's `act_mid` and `act_rng`, from the model's `actuator_ctrlrange`.
    ctrl_mid: [f64; 7],
    ctrl_range: [f64; 7],
    steps: usize,
}

const UNSTABLE_WARNINGS: [MjtWarning; 3] = [MjtWarning::mjWARN_BADQACC, MjtWarning::mjWARN_BADQPOS, MjtWarning::mjWARN_BADQVEL];

impl PourEnv {
    pub fn new(scene: &Scene) -> Result<Self, SimError> {
        quiet_mujoco_log();
        let model = Box::new(scene.load()?);
        let joint = |name: &str| model.joint(name).map(|j| j.id).ok_or_else(|| SimError::Missing(format!("joint {name}")));
        let body = |name: &str| model.body(name).map(|b| b.id).ok_or_else(|| SimError::Missing(format!("body {name}")));
        let arm: Vec<usize> = ARM_JOINTS.iter().map(|n| joint(n)).collect::<Result<_, _>>()?;
        let fingers: Vec<usize> = FINGER_JOINTS.iter().map(|n| joint(n)).collect::<Result<_, _>>()?;
        let qposadr = |j: usize| model.jnt_qposadr()[j] as usize;
        let dofadr = |j: usize| model.jnt_dofadr()[j] as usize;
        // Spheres: bodies moved by exactly three slide joints (x, y, z), children of the world.
        let mut spheres = Vec::new();
        for b in 0..model.nbody() as usize {
            let (n, first) = (model.body_jntnum()[b], model.body_jntadr()[b]);
            let slides = n == 3
                && (0..3).all(|k| model.jnt_type()[(first + k) as usize] == MjtJoint::mjJNT_SLIDE)
                && model.body_parentid()[b] == 0;
            if slides {
                spheres.push(Sphere {
                    body: b,
                    qpos: qposadr(first as usize),
                    dof: dofadr(first as usize),
                    origin: model.body_pos()[b],
                });
            }
        }
        if spheres.len() != 12 {
            return Err(SimError::Invalid(format!("the scene has {} spheres (bodies with x/y/z slide joints), expected 12", spheres.len())));
        }
        if model.nu() != 7 {
            return Err(SimError::Invalid(format!("the scene has {} actuators, expected 7 arm servos", model.nu())));
        }
        // numpy's `mean(ctrlrange, axis=1)` and `0.5 * (high - low)`, operation for operation.
        let range = |i: usize| model.actuator_ctrlrange()[i];
        let ctrl_mid = std::array::from_fn(|i| (range(i)[0] + range(i)[1]) / 2.0);
        let ctrl_range = std::array::from_fn(|i| 0.5 * (range(i)[1] - range(i)[0]));
        let env = PourEnv {
            ctrl_mid,
            ctrl_range,
            arm_joint0: arm[0],
            arm_qpos: std::array::from_fn(|i| qposadr(arm[i])),
            arm_dof: std::array::from_fn(|i| dofadr(arm[i])),
            finger_qpos: [qposadr(fingers[0]), qposadr(fingers[1])],
            tank_body: body("water_tank")?,
            mug_body: body("mug_0")?,
            spheres,
            steps: 0,
            data: MjData::new(model),
        };
        Ok(env)
    }

    pub fn model(&self) -> &MjModel {
        self.data.model()
    }

    pub fn data(&self) -> &MjData<Box<MjModel>> {
        &self.data
    }

    /// A copy of the model and data with every pose recomputed from the state (`mj_forward`),
    /// for drawing and ray casting: after `mj_step` MuJoCo's poses are those of the last
    /// substep's start. The copy leaves the simulation alone: `mj_forward` on the running data
    /// between steps changes its course (measured on TOTO's scene: spheres 4 mm apart after 40
    /// steps, with the integration state restored), so an episode would depend on whether it was
    /// filmed.
    pub(crate) fn posed_copy(&self) -> MjData<Box<MjModel>> {
        let mut copy = self.data.clone();
        copy.forward();
        copy
    }

    /// [`Self::posed_copy`] into an earlier copy, which saves copying the model (27 ms a frame
    /// on TOTO's scene): the body offsets an episode changes (container, TOTO-placed spheres)
    /// and the data are copied over.
    pub(crate) fn pose_into(&self, copy: &mut MjData<Box<MjModel>>) -> Result<(), SimError> {
        // SAFETY: only body offsets change; the copy's layout and sizes stay the same.
        unsafe { copy.model_mut() }.body_pos_mut().copy_from_slice(self.model().body_pos());
        self.data.copy_to(copy).map_err(|e| SimError::Render(format!("copying the state to draw it: {e}")))?;
        copy.forward();
        Ok(())
    }

    /// Resets to the initial state drawn for `seed`; returns the joint angles.
    pub fn reset(&mut self, seed: u64) -> Result<[f64; 7], SimError> {
        self.reset_to(&InitialState::from_seed(seed))
    }

    /// TOTO's `_reset_with_states`: reset the data, set joints and velocities, open the
    /// fingers, move the container, forward; then put all 12 spheres at the mug's origin
    /// (they burst apart; some may spill, as in TOTO), forward.
    pub fn reset_to(&mut self, s: &InitialState) -> Result<[f64; 7], SimError> {
        let mug = self.reset_arm_and_tank(s)?;
        for i in 0..self.spheres.len() {
            // Undo a TOTO-style reset's moved bodies.
            let sp = self.spheres[i];
            self.set_body_pos(sp.body, sp.origin);
            for k in 0..3 {
                self.data.qpos_mut()[sp.qpos + k] = mug[k] - sp.origin[k];
                self.data.qvel_mut()[sp.dof + k] = 0.0;
            }
        }
        Ok(self.finish_reset())
    }

    /// `_reset_with_states` to the letter, for replaying TOTO's recordings step for step: the
    /// spheres are moved by setting their *bodies'* positions to the mug's (their joints stay
    /// at 0), which changes the model. [`Self::reset_to`] puts them at the same place through
    /// their joints instead, so that an episode's stored states alone re-create it; after this
    /// reset, [`Self::state`] does not describe the episode (the sphere bodies have moved).
    pub fn reset_like_toto(&mut self, s: &InitialState) -> Result<[f64; 7], SimError> {
        let mug = self.reset_arm_and_tank(s)?;
        for i in 0..self.spheres.len() {
            self.set_body_pos(self.spheres[i].body, mug);
        }
        Ok(self.finish_reset())
    }

    /// The last step of either reset, once the spheres are placed: forward, a fresh episode.
    fn finish_reset(&mut self) -> [f64; 7] {
        self.data.forward();
        self.clear_warnings();
        self.steps = 0;
        self.joints()
    }

    /// The first half of TOTO's reset: reset the data, set the arm's joints and velocities,
    /// open the fingers, move the container, forward. Returns the mug's position.
    fn reset_arm_and_tank(&mut self, s: &InitialState) -> Result<[f64; 3], SimError> {
        if s.joints.iter().chain(&s.joint_vel).chain(&s.tank_pos).any(|x| !x.is_finite()) {
            return Err(SimError::Invalid(format!("non-finite initial state {s:?}")));
        }
        self.data.reset();
        for i in 0..7 {
            self.data.qpos_mut()[self.arm_qpos[i]] = s.joints[i];
            self.data.qvel_mut()[self.arm_dof[i]] = s.joint_vel[i];
        }
        for &q in &self.finger_qpos {
            self.data.qpos_mut()[q] = FINGER_OPEN;
        }
        self.set_tank_pos(s.tank_pos);
        self.data.forward();
        Ok(self.data.xpos()[self.mug_body])
    }

    fn set_body_pos(&mut self, body: usize, pos: [f64; 3]) {
        // SAFETY: only a body offset changes; the model's layout and sizes stay the same.
        unsafe { self.data.model_mut() }.body_pos_mut()[body] = pos;
    }

    fn set_tank_pos(&mut self, pos: [f64; 3]) {
        self.set_body_pos(self.tank_body, pos);
    }

    /// TOTO's `act_mid` and `act_rng`: `ctrl = mid + clip(action, -1, 1) * rng`.
    pub fn control_map(&self) -> ([f64; 7], [f64; 7]) {
        (self.ctrl_mid, self.ctrl_range)
    }

    pub fn tank_pos(&self) -> [f64; 3] {
        self.model().body_pos()[self.tank_body]
    }

    fn clear_warnings(&mut self) {
        for w in UNSTABLE_WARNINGS {
            self.data.warning_mut()[w as usize].number = 0;
        }
    }

    /// One action: clipped to [-1, 1], `ctrl = MID + a * RANGE`, 5 physics steps.
    /// An unstable simulation (MuJoCo's bad-qacc/qpos/qvel warnings, NaN) is an error.
    pub fn step(&mut self, action: &[f64; 7]) -> Result<Step, SimError> {
        if action.iter().any(|a| !a.is_finite()) {
            return Err(SimError::Invalid(format!("non-finite action {action:?}")));
        }
        for i in 0..7 {
            self.data.ctrl_mut()[i] = self.ctrl_mid[i] + action[i].clamp(-1.0, 1.0) * self.ctrl_range[i];
        }
        for _ in 0..FRAME_SKIP {
            self.data.step();
            self.check_stable()?;
        }
        self.steps += 1;
        let reward = self.reward();
        Ok(Step { joints: self.joints(), reward, done: reward >= 100.0 || self.steps >= HORIZON })
    }

    fn check_stable(&self) -> Result<(), SimError> {
        for w in UNSTABLE_WARNINGS {
            let stat = &self.data.warning()[w as usize];
            if stat.number > 0 {
                return Err(SimError::Unstable { time: self.data.time(), reason: format!("MuJoCo warning {w:?} (dof {})", stat.lastinfo) });
            }
        }
        if self.data.qpos().iter().chain(self.data.qvel()).any(|x| !x.is_finite()) {
            return Err(SimError::Unstable { time: self.data.time(), reason: "NaN in the state".into() });
        }
        Ok(())
    }

    pub fn joints(&self) -> [f64; 7] {
        std::array::from_fn(|i| self.data.qpos()[self.arm_qpos[i]])
    }

    /// Sphere centres in the world.
    pub fn sphere_positions(&self) -> Vec<[f64; 3]> {
        self.spheres.iter().map(|s| self.data.xpos()[s.body]).collect()
    }

    /// Spheres strictly inside the container's box, compared as TOTO does (`p < h + t` and
    /// `p > -h + t`), so that a sphere on the boundary counts the same.
    pub fn spheres_in_tank(&self) -> usize {
        let t = self.tank_pos();
        let h = TANK_HALF_EXTENT;
        self.sphere_positions()
            .iter()
            .filter(|p| (0..3).all(|k| p[k] < h[k] + t[k] && p[k] > -h[k] + t[k]))
            .count()
    }

    /// TOTO's reward: 100 x the fraction of the 12 spheres inside the container.
    pub fn reward(&self) -> f64 {
        100.0 * self.spheres_in_tank() as f64 / self.spheres.len() as f64
    }

    pub fn steps(&self) -> usize {
        self.steps
    }

    pub fn state(&self) -> SimState {
        SimState { physics: self.data.state(physics_spec()).into_vec(), tank_pos: self.tank_pos(), steps: self.steps }
    }

    pub fn set_state(&mut self, s: &SimState) -> Result<(), SimError> {
        let expected = self.model().state_size(physics_spec());
        if s.physics.len() != expected {
            return Err(SimError::Invalid(format!("state of {} values, this scene's has {expected}", s.physics.len())));
        }
        self.set_tank_pos(s.tank_pos);
        self.data.set_state(&s.physics, physics_spec()).map_err(|e| SimError::Invalid(e.to_string()))?;
        self.data.forward();
        self.clear_warnings();
        self.steps = s.steps;
        Ok(())
    }

    /// The object a body is part of: the spheres, the container, the cup (the mug body and
    /// everything attached below it), the robot (the rest of the arm's kinematic tree), or
    /// background.
    pub fn object_of_body(&self, body: usize) -> SceneObject {
        let m = self.model();
        let parent = |b: usize| m.body_parentid()[b] as usize;
        if self.spheres.iter().any(|s| s.body == body) {
            return SceneObject::Spheres;
        }
        let mut b = body;
        while b != 0 {
            if b == self.tank_body {
                return SceneObject::Container;
            }
            if b == self.mug_body {
                return SceneObject::Cup;
            }
            b = parent(b);
        }
        let arm_root = m.body_rootid()[m.jnt_bodyid()[self.arm_joint0] as usize];
        if body != 0 && m.body_rootid()[body] == arm_root { SceneObject::Robot } else { SceneObject::Background }
    }

    /// Places a sphere's centre (for tests and tools: e.g. dropping spheres into the container).
    pub fn place_sphere(&mut self, i: usize, pos: [f64; 3]) -> Result<(), SimError> {
        let s = self.spheres.get(i).ok_or_else(|| SimError::Invalid(format!("no sphere {i}")))?;
        let (qpos, dof, origin) = (s.qpos, s.dof, s.origin);
        for k in 0..3 {
            self.data.qpos_mut()[qpos + k] = pos[k] - origin[k];
            self.data.qvel_mut()[dof + k] = 0.0;
        }
        self.data.forward();
        Ok(())
    }
}

/// MuJoCo's default handler prints warnings and appends them to `MUJOCO_LOG.TXT` in the working
/// directory; the environment reports instability as errors instead, so both are switched off.
fn quiet_mujoco_log() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        use mujoco_rs::wrappers::mj_logging::{log_config, set_log_config};
        // SAFETY: runs once, before this process creates its first environment, so no other
        // MuJoCo call of ours runs concurrently.
        unsafe { set_log_config(log_config().with_logto_file(false).with_logto_console(false)) };
    });
}

/// Everything mj_step reads (MuJoCo's `mjSTATE_INTEGRATION`: time, positions, velocities,
/// activations, warm-start, controls, applied forces, mocap, ...), so that a restored state
/// steps on bit for bit.
fn physics_spec() -> u32 {
    MjtState::mjSTATE_INTEGRATION as u32
}
