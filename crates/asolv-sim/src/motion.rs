//! Motion seen by the camera, computed from the simulator's states rather than estimated from
//! pixels: where each pixel's surface point goes (optical flow) and how far it travels. These
//! are label-free training signals (no object ids reach the learner; the body a ray hits only
//! carries its point from one pose to the next).

use mujoco_rs::prelude::{MjData, MjModel};

/// A pinhole camera as MuJoCo poses it: `rotation` is `cam_xmat` (row-major; columns are the
/// camera's right, up and backward axes), the vertical field of view given by its half-angle's
/// tangent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub position: [f64; 3],
    pub rotation: [f64; 9],
    pub tan_half_fovy: f64,
    pub width: usize,
    pub height: usize,
}

impl Camera {
    /// The world-frame direction through the centre of pixel (u, v), not normalised: its
    /// component along the viewing axis is 1.
    fn direction(&self, u: usize, v: usize) -> [f64; 3] {
        let (t, r) = (self.tan_half_fovy, &self.rotation);
        let aspect = self.width as f64 / self.height as f64;
        let x = (2.0 * (u as f64 + 0.5) / self.width as f64 - 1.0) * t * aspect;
        let y = (1.0 - 2.0 * (v as f64 + 0.5) / self.height as f64) * t;
        [r[0] * x + r[1] * y - r[2], r[3] * x + r[4] * y - r[5], r[6] * x + r[7] * y - r[8]]
    }

    /// The unit ray through the centre of pixel (u, v).
    pub fn ray(&self, u: usize, v: usize) -> [f64; 3] {
        let d = self.direction(u, v);
        let n = norm(d);
        d.map(|c| c / n)
    }

    /// Per pixel (row-major), the cosine between its ray and the viewing axis: a hit's depth
    /// is its distance along the ray times this.
    pub fn cosines(&self) -> impl Iterator<Item = f64> + '_ {
        (0..self.height).flat_map(move |v| (0..self.width).map(move |u| 1.0 / norm(self.direction(u, v))))
    }

    /// Where a world point appears, in pixel coordinates (pixel (u, v)'s centre is (u, v)), or
    /// None behind the camera.
    pub fn project(&self, world: [f64; 3]) -> Option<[f64; 2]> {
        let r = &self.rotation;
        let d = [0, 1, 2].map(|k| world[k] - self.position[k]);
        let c = [0, 1, 2].map(|axis| r[axis] * d[0] + r[3 + axis] * d[1] + r[6 + axis] * d[2]);
        if c[2] >= 0.0 {
            return None;
        }
        let aspect = self.width as f64 / self.height as f64;
        let (x, y) = (c[0] / -c[2] / (self.tan_half_fovy * aspect), c[1] / -c[2] / self.tan_half_fovy);
        Some([(x + 1.0) / 2.0 * self.width as f64 - 0.5, (1.0 - y) / 2.0 * self.height as f64 - 0.5])
    }
}

/// Every body's pose: MuJoCo's `xpos` and `xmat` (row-major; world = mat * local + pos).
#[derive(Debug, Clone, PartialEq)]
pub struct BodyPoses {
    pub position: Vec<[f64; 3]>,
    pub rotation: Vec<[f64; 9]>,
}

impl BodyPoses {
    pub(crate) fn of(data: &MjData<Box<MjModel>>) -> Self {
        BodyPoses { position: data.xpos().to_vec(), rotation: data.xmat().to_vec() }
    }

    /// A world point in `body`'s frame.
    pub fn to_local(&self, body: usize, world: [f64; 3]) -> [f64; 3] {
        let (p, r) = (self.position[body], self.rotation[body]);
        let d = [0, 1, 2].map(|k| world[k] - p[k]);
        [0, 1, 2].map(|col| r[col] * d[0] + r[3 + col] * d[1] + r[6 + col] * d[2])
    }

    /// A point of `body`'s frame in the world.
    pub fn to_world(&self, body: usize, local: [f64; 3]) -> [f64; 3] {
        let (p, r) = (self.position[body], self.rotation[body]);
        [0, 1, 2].map(|row| p[row] + r[3 * row] * local[0] + r[3 * row + 1] * local[1] + r[3 * row + 2] * local[2])
    }
}

/// The body a pixel's ray hits and where: in the world and in that body's frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SurfacePoint {
    pub body: usize,
    pub world: [f64; 3],
    pub local: [f64; 3],
}

/// What a camera sees of the scene's surfaces at one instant (see
/// [`crate::Renderer::surface`]): per pixel (row-major) its surface point or None for the sky,
/// every body's pose, and the camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Surface {
    pub points: Vec<Option<SurfacePoint>>,
    pub poses: BodyPoses,
    pub camera: Camera,
}

impl Surface {
    /// Optical flow to the instant of `later` (the same camera): per pixel (row-major) how far
    /// its surface point moves in the image, (du, dv) in pixels; zero for the sky and for points
    /// that pass behind the camera. Occlusion is not modelled: a point that becomes hidden still
    /// has the flow of where it went.
    pub fn flow_to(&self, later: &BodyPoses) -> Vec<[f32; 2]> {
        let w = self.camera.width;
        self.points
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let moved = p.and_then(|p| self.camera.project(later.to_world(p.body, p.local)));
                moved.map_or([0.0; 2], |[u, v]| [(u - (i % w) as f64) as f32, (v - (i / w) as f64) as f32])
            })
            .collect()
    }

    /// Per pixel (row-major), the farthest its surface point gets (metres) from where it is now
    /// over the instants of `later`; zero for the sky.
    pub fn travel(&self, later: &[BodyPoses]) -> Vec<f32> {
        self.points
            .iter()
            .map(|p| {
                p.map_or(0.0, |p| later.iter().map(|poses| distance(poses.to_world(p.body, p.local), p.world)).fold(0.0, f64::max) as f32)
            })
            .collect()
    }
}

/// The height bands, in metres, that [`Surface::raised`] counts points in.
const LEVEL_M: f64 = 0.01;

/// A height band holding at least this fraction of a frame's surface points is a support
/// surface (the table top, the floor): no object covers that much of the view at one height.
const SUPPORT_FRACTION: f64 = 0.1;

impl Surface {
    /// Per pixel (row-major), whether its surface point stands above the highest support
    /// surface in view by more than one band (1 cm): the highest 1 cm height band holding at
    /// least a tenth of the frame's points is the support (the table top), and whatever rises
    /// above it (the robot with its static base, the container, the cup) is raised, while the
    /// table, its legs and the floor are not. Geometry alone (the points' world heights, which
    /// unprojecting the depth buffer gives as well), no body ids. The sky is not raised; a frame
    /// with no such band has nothing raised.
    pub fn raised(&self) -> Vec<bool> {
        let band = |z: f64| (z / LEVEL_M).floor() as i64;
        let mut counts = std::collections::HashMap::<i64, usize>::new();
        let heights: Vec<Option<f64>> = self.points.iter().map(|p| p.map(|p| p.world[2])).collect();
        heights.iter().flatten().for_each(|&z| *counts.entry(band(z)).or_default() += 1);
        let seen = heights.iter().flatten().count();
        let support = counts.iter().filter(|&(_, &n)| n as f64 >= SUPPORT_FRACTION * seen as f64).map(|(&b, _)| b).max();
        // Above the support's band and the one over it.
        let Some(support) = support else { return vec![false; heights.len()] };
        heights.iter().map(|z| z.is_some_and(|z| band(z) > support + 1)).collect()
    }
}

/// Per body, whether its pose changes anywhere over `tracks` (every instant of a set of videos,
/// in any order): more than `tolerance` in position (metres) or in any rotation-matrix entry.
/// A point on a rigid body moves iff its body does (up to points on a rotation axis), so this is
/// whether a surface point ever travels, without tracking each one through every instant.
pub fn moving_bodies<'a>(tracks: impl IntoIterator<Item = &'a BodyPoses>, tolerance: f64) -> Vec<bool> {
    let mut tracks = tracks.into_iter();
    let Some(first) = tracks.next() else { return Vec::new() };
    let mut moving = vec![false; first.position.len()];
    for poses in tracks {
        for (b, m) in moving.iter_mut().enumerate() {
            let moved = (0..3).any(|k| (poses.position[b][k] - first.position[b][k]).abs() > tolerance)
                || (0..9).any(|k| (poses.rotation[b][k] - first.rotation[b][k]).abs() > tolerance);
            *m |= moved;
        }
    }
    moving
}

fn norm(d: [f64; 3]) -> f64 {
    (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt()
}

fn distance(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A camera at the origin looking down -z (MuJoCo's default orientation), 90 degrees
    /// vertical field of view, 4x2 pixels.
    fn camera() -> Camera {
        Camera { position: [0.0; 3], rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], tan_half_fovy: 1.0, width: 4, height: 2 }
    }

    #[test]
    fn a_pixels_ray_projects_back_onto_its_centre() {
        let c = camera();
        for (u, v) in [(0, 0), (3, 1), (2, 0)] {
            let r = c.ray(u, v);
            let [pu, pv] = c.project(r.map(|x| 2.5 * x)).unwrap();
            assert!((pu - u as f64).abs() < 1e-9 && (pv - v as f64).abs() < 1e-9, "({u}, {v}) -> ({pu}, {pv})");
        }
        // Hand-computed: pixel (3, 1) is at x = (2 * 3.5 / 4 - 1) * 2 = 1.5, y = (1 - 2 * 1.5 / 2) = -0.5.
        let d = c.direction(3, 1);
        assert!((d[0] - 1.5).abs() < 1e-12 && (d[1] + 0.5).abs() < 1e-12 && (d[2] + 1.0).abs() < 1e-12);
        assert_eq!(c.project([0.0, 0.0, 1.0]), None, "behind the camera");
    }

    #[test]
    fn flow_and_travel_follow_the_body_a_point_is_on() {
        let c = camera();
        // Body 0 static at the origin; body 1 at (0, 0, -2), turned 90 degrees about z.
        let now = BodyPoses { position: vec![[0.0; 3], [0.0, 0.0, -2.0]], rotation: vec![[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0]] };
        // Pixel (1, 0) sees body 0 and pixel (2, 0) body 1, both at depth 2.
        let at = |u: usize| c.direction(u, 0).map(|x| 2.0 * x);
        let point = |u: usize, body| Some(SurfacePoint { body, world: at(u), local: now.to_local(body, at(u)) });
        // Pixel (2, 0)'s point (1, 1, -2) is (1, -1, 0) in body 1's frame.
        let local = now.to_local(1, at(2));
        assert!((local[0] - 1.0).abs() < 1e-12 && (local[1] + 1.0).abs() < 1e-12 && local[2].abs() < 1e-12, "{local:?}");
        let surface = Surface { points: vec![None, point(1, 0), point(2, 1), None, None, None, None, None], poses: now.clone(), camera: c };
        // Later body 1 has moved 1 m to the left (-x); body 0 has not moved.
        let mut later = now.clone();
        later.position[1] = [-1.0, 0.0, -2.0];
        let flow = surface.flow_to(&later);
        assert!(flow[1][0].abs() < 1e-6 && flow[1][1].abs() < 1e-6, "a static body's point has no flow: {:?}", flow[1]);
        // At depth 2 the image's half-width spans 2 * tan * aspect = 4 m over 2 pixels: 1 m is 0.5 px.
        assert!((flow[2][0] + 0.5).abs() < 1e-6 && flow[2][1].abs() < 1e-6, "{:?}", flow[2]);
        assert_eq!(flow[0], [0.0; 2], "the sky has no flow");
        let travel = surface.travel(&[now.clone(), later.clone(), now.clone()]);
        assert!((travel[2] - 1.0).abs() < 1e-6, "{}", travel[2]);
        assert_eq!((travel[0], travel[1]), (0.0, 0.0));
        // Over both instants body 1 moves and body 0 does not.
        assert_eq!(moving_bodies([&now, &later], 1e-6), vec![false, true]);
        // A turn alone is a move; a change below the tolerance is not.
        let mut turned = now.clone();
        turned.rotation[0] = [0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
        let mut nudged = now.clone();
        nudged.position[1][2] += 1e-9;
        assert_eq!(moving_bodies([&now, &turned, &nudged], 1e-6), vec![true, false]);
        assert!(moving_bodies(std::iter::empty(), 1e-6).is_empty());
    }

    #[test]
    fn raised_points_stand_more_than_a_band_above_the_highest_support() {
        let poses = BodyPoses { position: vec![[0.0; 3]], rotation: vec![[1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]] };
        let at = |z: f64| Some(SurfacePoint { body: 0, world: [0.0, 0.0, z], local: [0.0; 3] });
        // 40 pixels: 30 on a table top at 0.755 m (band 75), 5 on the floor (band 0, also a
        // support but lower), one just over the top's band (band 76: not raised), one in band 77
        // (raised), two well above (raised: 2 of 39 points are too few to be a support), and
        // one sky pixel.
        let mut points = vec![at(0.755); 30];
        points.extend(vec![at(0.0); 5]);
        points.extend([at(0.7695), at(0.7705), at(0.9), at(1.2), None]);
        let surface = Surface { points, poses: poses.clone(), camera: camera() };
        let raised = surface.raised();
        let expected: Vec<bool> = (0..40).map(|i| (36..39).contains(&i)).collect();
        assert_eq!(raised, expected);
        // No band holds a tenth of the points: no support, nothing raised.
        let scattered = Surface { points: (0..20).map(|i| at(0.1 * i as f64)).collect(), poses, camera: camera() };
        assert_eq!(scattered.raised(), vec![false; 20]);
    }
}
