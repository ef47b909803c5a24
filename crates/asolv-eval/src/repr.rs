//! What a policy observes besides the 7 joint angles: nothing (joints only), the container's
//! position (privileged: the scripted expert's knowledge, an upper bound), or a frame encoder's
//! representation of the camera image.

use asolv_encoders::Encoder;
use asolv_sim::{PourEnv, Renderer};
use image::RgbImage;

use crate::EvalError;

pub enum Representation<'a> {
    JointsOnly,
    /// Joints + the container's (x, y, z).
    Privileged,
    Encoded(&'a dyn Encoder),
}

impl Representation<'_> {
    pub fn name(&self) -> String {
        match self {
            Representation::JointsOnly => "joints-only".into(),
            Representation::Privileged => "privileged (container position)".into(),
            Representation::Encoded(e) => e.name(),
        }
    }

    /// Floats beside the joints.
    pub fn dim(&self) -> usize {
        match self {
            Representation::JointsOnly => 0,
            Representation::Privileged => 3,
            Representation::Encoded(e) => e.dim(),
        }
    }

    pub fn needs_frames(&self) -> bool {
        matches!(self, Representation::Encoded(_))
    }

    pub fn identity(&self) -> serde_json::Value {
        match self {
            Representation::Encoded(e) => e.identity(),
            other => serde_json::json!({ "encoder": other.name() }),
        }
    }

    /// Observations `[joints(7), representation]` of several environments, one row each;
    /// with `record_first`, also the first frame and, for slot encoders, its pixels' slots (for
    /// rollout videos).
    pub fn observe(&self, envs: &mut [&mut PourEnv], renderer: Option<&mut Renderer>, record_first: bool) -> Result<Observed, EvalError> {
        let extra = match self {
            Representation::JointsOnly => vec![vec![]; envs.len()],
            Representation::Privileged => envs.iter().map(|e| e.tank_pos().iter().map(|&x| x as f32).collect()).collect(),
            Representation::Encoded(encoder) => {
                let renderer = renderer.ok_or_else(|| EvalError::Invalid("an image encoder needs a renderer".into()))?;
                let frames: Vec<RgbImage> = envs.iter_mut().map(|e| render(renderer, e)).collect::<Result<_, _>>()?;
                let (rows, first_labels) = if record_first { encoder.encode_with_first_labels(&frames)? } else { (encoder.encode(&frames)?, None) };
                let d = encoder.dim();
                let rows = join(envs, rows.chunks_exact(d).map(<[f32]>::to_vec).collect());
                let first_frame = record_first.then(|| frames.into_iter().next()).flatten();
                return Ok(Observed { rows, first_frame, first_labels });
            }
        };
        let first_frame = match (record_first, renderer) {
            (true, Some(r)) if !envs.is_empty() => Some(render(r, envs[0])?),
            _ => None,
        };
        Ok(Observed { rows: join(envs, extra), first_frame, first_labels: None })
    }
}

/// Observation rows and, when asked for, the first environment's frame and its pixels' slots.
pub struct Observed {
    pub rows: Vec<Vec<f32>>,
    pub first_frame: Option<RgbImage>,
    pub first_labels: Option<asolv_encoders::PixelLabels>,
}

fn join(envs: &[&mut PourEnv], extra: Vec<Vec<f32>>) -> Vec<Vec<f32>> {
    envs.iter().zip(extra).map(|(e, x)| e.joints().iter().map(|&q| q as f32).chain(x).collect()).collect()
}

pub fn render(renderer: &mut Renderer, env: &mut PourEnv) -> Result<RgbImage, EvalError> {
    let f = renderer.render(env)?;
    RgbImage::from_raw(f.width as u32, f.height as u32, f.rgb).ok_or_else(|| EvalError::Invalid("frame size".into()))
}
