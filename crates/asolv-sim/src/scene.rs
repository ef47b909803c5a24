//! Which scene to simulate, and the named parts of it the task needs.

use std::path::{Path, PathBuf};

use mujoco_rs::prelude::*;

use crate::SimError;

/// TOTO's original files, as saved expanded by MuJoCo 2.3.7 (MuJoCo >= 3.3 rejects the
/// original `<composite type="particle">`).
pub const TOTO_XML: &str = "franka_panda_pouring_expanded.xml";

/// The mug's inertial as MuJoCo 2.3.7 computed it from TOTO's meshes; MuJoCo 3.x computes
/// 1.007 kg, which changes how the arm sags. Pinned to keep TOTO's 2023 behaviour.
pub const MUG_MASS: f64 = 0.78067;
pub const MUG_INERTIAL_POS: [f64; 3] = [0.00018, 0.00042, -0.00232];
pub const MUG_INERTIAL_QUAT: [f64; 4] = [0.03085, 0.69227, -0.02681, 0.72048];
pub const MUG_DIAG_INERTIA: [f64; 3] = [1.0379e-3, 9.642e-4, 8.797e-4];

#[derive(Debug, Clone, PartialEq, Default)]
pub enum Scene {
    /// asolv's own scene: TOTO's kinematics and dynamics, its own geometry (see `mjcf`).
    #[default]
    Asolv,
    /// TOTO's original files from a folder holding `franka_panda_pouring_expanded.xml`, with
    /// the mug's MuJoCo-2.3.7 inertial pinned as TOTO's 2023 runs had it.
    Toto(PathBuf),
    /// TOTO's original files exactly as this MuJoCo reads them: the mug's inertial computed from
    /// its meshes (1.007 kg instead of 0.781), which changes how the arm sags (up to 2e-2 rad
    /// over 400 replayed steps).
    TotoAsLoaded(PathBuf),
}

impl Scene {
    /// `asolv`, `toto:DIR` or `toto-as-loaded:DIR`.
    pub fn parse(spec: &str) -> Result<Self, SimError> {
        match spec.split_once(':') {
            None if spec == "asolv" => Ok(Scene::Asolv),
            Some(("toto", dir)) if !dir.is_empty() => Ok(Scene::Toto(PathBuf::from(dir))),
            Some(("toto-as-loaded", dir)) if !dir.is_empty() => Ok(Scene::TotoAsLoaded(PathBuf::from(dir))),
            _ => Err(SimError::Invalid(format!("unknown scene {spec:?}: expected asolv, toto:DIR or toto-as-loaded:DIR"))),
        }
    }

    pub fn load(&self) -> Result<MjModel, SimError> {
        let mut model = self.load_as_authored()?;
        // Neither scene's lights cast shadows; without the shadow map and multisampling a CPU
        // renders a frame in ~50 ms instead of ~500.
        model.vis_mut().quality.shadowsize = 0;
        model.vis_mut().quality.offsamples = 0;
        Ok(model)
    }

    /// The MJCF file of this scene for other tools (e.g. MuJoCo's Python bindings): asolv's
    /// scene is written to `scratch`, TOTO's is its own file.
    pub fn xml_file(&self, scratch: &Path) -> Result<PathBuf, SimError> {
        match self {
            Scene::Asolv => {
                let path = scratch.join("asolv_pouring.xml");
                std::fs::write(&path, crate::mjcf::pouring_scene())
                    .map_err(|e| SimError::Load { what: path.display().to_string(), reason: e.to_string() })?;
                Ok(path)
            }
            Scene::Toto(dir) | Scene::TotoAsLoaded(dir) => Ok(dir.join(TOTO_XML)),
        }
    }

    fn load_as_authored(&self) -> Result<MjModel, SimError> {
        match self {
            Scene::Asolv => MjModel::from_xml_string(&crate::mjcf::pouring_scene())
                .map_err(|e| SimError::Load { what: "asolv's pouring scene".into(), reason: e.to_string() }),
            Scene::Toto(dir) => {
                let mut model = load_toto(dir)?;
                pin_mug_inertial(&mut model)?;
                Ok(model)
            }
            Scene::TotoAsLoaded(dir) => load_toto(dir),
        }
    }
}

fn load_toto(dir: &Path) -> Result<MjModel, SimError> {
    let xml = dir.join(TOTO_XML);
    if !xml.is_file() {
        return Err(SimError::Load { what: xml.display().to_string(), reason: "no such file".into() });
    }
    MjModel::from_xml(&xml).map_err(|e| SimError::Load { what: xml.display().to_string(), reason: e.to_string() })
}

fn pin_mug_inertial(model: &mut MjModel) -> Result<(), SimError> {
    let mug = model.body("mug_0").ok_or_else(|| SimError::Missing("body mug_0".into()))?.id;
    model.body_mass_mut()[mug] = MUG_MASS;
    model.body_ipos_mut()[mug] = MUG_INERTIAL_POS;
    model.body_iquat_mut()[mug] = normalised(MUG_INERTIAL_QUAT);
    model.body_inertia_mut()[mug] = MUG_DIAG_INERTIA;
    Ok(())
}

fn normalised(q: [f64; 4]) -> [f64; 4] {
    let n = q.iter().map(|x| x * x).sum::<f64>().sqrt();
    q.map(|x| x / n)
}
