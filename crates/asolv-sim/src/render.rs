//! Headless rendering of the task camera (MuJoCo's renderer on EGL; Mesa's llvmpipe on a
//! CPU-only machine) and ground-truth object ids per pixel by ray casting.

use mujoco_rs::prelude::*;
use mujoco_rs::renderer::MjRenderer;

use crate::motion::{BodyPoses, Camera, Surface, SurfacePoint};
use crate::{PourEnv, SceneObject, SimError};

/// TOTO's observation camera and image size.
pub const CAMERA: &str = "newerview";
pub const WIDTH: usize = 320;
pub const HEIGHT: usize = 240;

/// An RGB image, rows top to bottom, 3 bytes a pixel.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub width: usize,
    pub height: usize,
    pub rgb: Vec<u8>,
}

/// A pixel's ray: the body it hits first and the distance along the unit ray, or None.
type Hit = Option<(usize, f64)>;

/// One renderer for one camera; creating it costs 0.25-0.7 s, so keep it.
pub struct Renderer {
    inner: MjRenderer,
    /// The environment's model and data, posed for drawing (see [`PourEnv::pose_into`]).
    posed: MjData<Box<MjModel>>,
    camera: usize,
    width: usize,
    height: usize,
}

impl Renderer {
    pub fn new(env: &PourEnv, camera: &str, width: usize, height: usize) -> Result<Self, SimError> {
        let model = env.model();
        let camera_id = model.camera(camera).ok_or_else(|| SimError::Missing(format!("camera {camera}")))?.id;
        let (w, h) = (model.vis().global.offwidth as usize, model.vis().global.offheight as usize);
        if width == 0 || height == 0 || width > w || height > h {
            return Err(SimError::Invalid(format!("image {width}x{height} outside the scene's offscreen buffer {w}x{h}")));
        }
        let inner = MjRenderer::builder()
            .width(width as u32)
            .height(height as u32)
            .camera(MjvCamera::new_fixed(camera_id))
            .build(model)
            .map_err(|e| SimError::Render(format!("cannot create a renderer (EGL): {e}")))?;
        Ok(Renderer { inner, posed: env.posed_copy(), camera: camera_id, width, height })
    }

    /// TOTO's camera at 320x240.
    pub fn task_camera(env: &PourEnv) -> Result<Self, SimError> {
        Self::new(env, CAMERA, WIDTH, HEIGHT)
    }

    /// The current state as seen by the camera, drawn from the poses recomputed from the state
    /// ([`PourEnv::posed_copy`]): a frame is the same whether rendered live or re-rendered from
    /// a stored state, and rendering does not change the simulation.
    pub fn render(&mut self, env: &PourEnv) -> Result<Frame, SimError> {
        env.pose_into(&mut self.posed)?;
        self.inner.sync_data(&mut self.posed).map_err(|e| SimError::Render(e.to_string()))?;
        self.inner.render().map_err(|e| SimError::Render(e.to_string()))?;
        let rgb = self.inner.rgb_flat().ok_or_else(|| SimError::Render("no RGB buffer".into()))?.to_vec();
        Ok(Frame { width: self.width, height: self.height, rgb })
    }

    /// The current state as seen by the camera, with each pixel's depth: the distance in metres
    /// from the camera plane along its viewing axis (row-major, top row first), from the same
    /// draw as the colours. The depth buffer is allocated on first use.
    pub fn render_with_depth(&mut self, env: &PourEnv) -> Result<(Frame, Vec<f32>), SimError> {
        if !self.inner.depth_enabled() {
            self.inner.set_depth_rendering(true);
        }
        let frame = self.render(env)?;
        let depth = self.inner.depth_flat().ok_or_else(|| SimError::Render("no depth buffer".into()))?.to_vec();
        Ok((frame, depth))
    }

    /// Ground-truth segmentation without GL: one ray per pixel centre from the camera through
    /// the visible geom groups (0-2), giving the body hit at each pixel (row-major, top row
    /// first), or None for the sky. Cast in the posed copy, like [`Self::render`].
    pub fn object_ids(&mut self, env: &PourEnv) -> Result<Vec<Option<usize>>, SimError> {
        Ok(self.cast_rays(env)?.into_iter().map(|hit| hit.map(|(body, _)| body)).collect())
    }

    /// Ground-truth objects per pixel (row-major, top row first): the ray cast's bodies grouped
    /// by [`PourEnv::object_of_body`]; the sky is background. What `eval-seg` scores against.
    pub fn object_map(&mut self, env: &PourEnv) -> Result<Vec<SceneObject>, SimError> {
        Ok(self.object_ids(env)?.into_iter().map(|b| b.map_or(SceneObject::Background, |b| env.object_of_body(b))).collect())
    }

    /// Per pixel centre, the body its ray hits first and that hit's depth along the camera's
    /// viewing axis (what [`Self::render_with_depth`] reports), or None for the sky.
    pub fn cast_rays(&mut self, env: &PourEnv) -> Result<Vec<Option<(usize, f64)>>, SimError> {
        let (hits, camera) = self.hits(env)?;
        Ok(hits.into_iter().zip(camera.cosines()).map(|(hit, cos)| hit.map(|(body, dist)| (body, dist * cos))).collect())
    }

    /// What the camera sees of the scene's surfaces now: per pixel centre the body hit and the
    /// hit point in the world and in that body's frame, every body's pose, and the camera.
    pub fn surface(&mut self, env: &PourEnv) -> Result<Surface, SimError> {
        let (hits, camera) = self.hits(env)?;
        let poses = BodyPoses::of(&self.posed);
        let points = hits
            .into_iter()
            .enumerate()
            .map(|(i, hit)| {
                hit.map(|(body, dist)| {
                    let ray = camera.ray(i % camera.width, i / camera.width);
                    let world = [0, 1, 2].map(|k| camera.position[k] + dist * ray[k]);
                    SurfacePoint { body, world, local: poses.to_local(body, world) }
                })
            })
            .collect();
        Ok(Surface { points, poses, camera })
    }

    /// Per pixel centre, the body its unit ray hits first and the distance along the ray; with
    /// the camera it was cast from. Cast in the posed copy, like [`Self::render`].
    fn hits(&mut self, env: &PourEnv) -> Result<(Vec<Hit>, Camera), SimError> {
        env.pose_into(&mut self.posed)?;
        let model = env.model();
        let camera = Camera {
            position: self.posed.cam_xpos()[self.camera],
            rotation: self.posed.cam_xmat()[self.camera],
            tan_half_fovy: (model.cam_fovy()[self.camera].to_radians() / 2.0).tan(),
            width: self.width,
            height: self.height,
        };
        let rays: Vec<[f64; 3]> = (0..self.height).flat_map(|v| (0..self.width).map(move |u| (u, v))).map(|(u, v)| camera.ray(u, v)).collect();
        let groups = [1, 1, 1, 0, 0, 0];
        let geom_body: Vec<usize> = model.geom_bodyid().iter().map(|&b| b as usize).collect();
        let (geoms, distances) = self.posed.multi_ray(&camera.position, &rays, Some(&groups), true, None, 100.0, None);
        Ok((geoms.into_iter().zip(distances).map(|(g, dist)| g.map(|g| (geom_body[g], dist))).collect(), camera))
    }
}
