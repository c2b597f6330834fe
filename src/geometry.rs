//! Camera and surface geometry in the world frame of the design brief: metres, x to the
//! right of the image, y up the image, z toward the camera; pixel (i, j) has its centre at
//! continuous coordinates (i + 0.5, j + 0.5). Shared by rig profiles, stack manifests,
//! capture and reconstruction, so every one of them sees the same rays.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Camera pose: where it is, what it looks at, and which way is up in the image.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Pose {
    pub position: DVec3,
    pub look_at: DVec3,
    pub up: DVec3,
}

/// The plane an artwork roughly lies in.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Plane {
    pub point: DVec3,
    pub normal: DVec3,
}

impl Plane {
    /// Signed distance of `p` from the plane along its (normalised) normal.
    pub fn signed_distance(&self, p: DVec3) -> f64 {
        (p - self.point).dot(self.normal.normalize_or_zero())
    }

    /// Where the ray `origin + t dir` (t > 0) meets the plane.
    pub fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<DVec3> {
        let n = self.normal.normalize_or_zero();
        let denom = dir.dot(n);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = (self.point - origin).dot(n) / denom;
        (t > 0.0).then(|| origin + t * dir)
    }
}

/// A calibrated pinhole camera: the `camera` object of `stack.json`.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraModel {
    pub width: u32,
    pub height: u32,
    pub intrinsics: Intrinsics,
    pub pose: Pose,
}

/// Orthonormal camera axes in the world frame.
#[derive(Clone, Copy, Debug)]
pub struct CameraBasis {
    pub forward: DVec3,
    pub right: DVec3,
    /// Image rows grow along this direction.
    pub down: DVec3,
}

impl CameraModel {
    /// The camera's axes, or `None` when the pose is degenerate (look_at at the position,
    /// or up parallel to the viewing direction).
    pub fn basis(&self) -> Option<CameraBasis> {
        let forward = (self.pose.look_at - self.pose.position).try_normalize()?;
        let right = forward.cross(self.pose.up).try_normalize()?;
        let down = forward.cross(right);
        Some(CameraBasis {
            forward,
            right,
            down,
        })
    }

    /// Unit ray direction through continuous pixel coordinates (u, v).
    pub fn ray_direction(&self, basis: &CameraBasis, u: f64, v: f64) -> DVec3 {
        let k = &self.intrinsics;
        (basis.forward + (u - k.cx) / k.fx * basis.right + (v - k.cy) / k.fy * basis.down)
            .normalize()
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    /// The same camera seeing only image rows `rows` (a band of the frame): its pixel
    /// (i, j) is this camera's (i, rows.start + j), on the same ray.
    pub fn rows(&self, rows: std::ops::Range<u32>) -> CameraModel {
        CameraModel {
            height: rows.len() as u32,
            intrinsics: Intrinsics {
                cy: self.intrinsics.cy - rows.start as f64,
                ..self.intrinsics
            },
            ..*self
        }
    }
}

/// Per-pixel surface points: each pixel centre's ray intersected with the surface plane.
/// Pixels whose ray misses the plane get `None`.
pub fn surface_points(camera: &CameraModel, surface: &Plane) -> Option<Vec<Option<DVec3>>> {
    let rays = SurfacePoints::new(camera, surface)?;
    Some((0..rays.len()).map(|pixel| rays.get(pixel)).collect())
}

/// Each pixel's point on the surface plane, computed when asked (a stored frame of them
/// would cost 32 bytes a pixel).
#[derive(Clone, Copy, Debug)]
pub struct SurfacePoints {
    camera: CameraModel,
    basis: CameraBasis,
    surface: Plane,
}

impl SurfacePoints {
    /// None when the camera pose is degenerate.
    pub fn new(camera: &CameraModel, surface: &Plane) -> Option<SurfacePoints> {
        Some(SurfacePoints {
            camera: *camera,
            basis: camera.basis()?,
            surface: *surface,
        })
    }

    pub fn len(&self) -> usize {
        self.camera.pixel_count()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where pixel `pixel`'s centre ray meets the plane (None if it misses).
    pub fn get(&self, pixel: usize) -> Option<DVec3> {
        let w = self.camera.width as usize;
        let (i, j) = (pixel % w, pixel / w);
        let dir = self
            .camera
            .ray_direction(&self.basis, i as f64 + 0.5, j as f64 + 0.5);
        self.surface.intersect(self.camera.pose.position, dir)
    }
}

/// Whether unit light directions span 3-D well enough for a least-squares normal: the
/// determinant of sum(d d^T) (the product of its eigenvalues) against the cube of their mean.
/// Lights in a line, or all in one plane through the surface point, fail.
pub fn directions_span_3d(directions: &[DVec3]) -> bool {
    let m = directions.iter().fold(glam::DMat3::ZERO, |m, d| {
        m + glam::DMat3::from_cols(*d * d.x, *d * d.y, *d * d.z)
    });
    let mean_eigenvalue = (m.x_axis.x + m.y_axis.y + m.z_axis.z) / 3.0;
    mean_eigenvalue > 0.0 && m.determinant() > 1e-4 * mean_eigenvalue.powi(3)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn overhead() -> CameraModel {
        CameraModel {
            width: 200,
            height: 100,
            intrinsics: Intrinsics {
                fx: 1000.0,
                fy: 1000.0,
                cx: 100.0,
                cy: 50.0,
            },
            pose: Pose {
                position: DVec3::new(0.0, 0.0, 1.0),
                look_at: DVec3::ZERO,
                up: DVec3::Y,
            },
        }
    }

    #[test]
    fn a_band_of_rows_sees_the_same_rays() {
        let cam = overhead();
        let band = cam.rows(40..57);
        assert_eq!((band.width, band.height), (200, 17));
        let (b, bb) = (cam.basis().unwrap(), band.basis().unwrap());
        for (i, j) in [(0, 0), (199, 16), (73, 5)] {
            let (u, v) = (i as f64 + 0.5, j as f64 + 0.5);
            let full = cam.ray_direction(&b, u, v + 40.0);
            assert!((band.ray_direction(&bb, u, v) - full).length() < 1e-15);
        }
    }

    #[test]
    fn image_axes_follow_the_world_frame() {
        let cam = overhead();
        let b = cam.basis().unwrap();
        assert!((b.right - DVec3::X).length() < 1e-12);
        assert!((b.down + DVec3::Y).length() < 1e-12);
        let plane = Plane {
            point: DVec3::ZERO,
            normal: DVec3::Z,
        };
        // The top-left pixel centre looks at negative x, positive y.
        let p = plane
            .intersect(cam.pose.position, cam.ray_direction(&b, 0.5, 0.5))
            .unwrap();
        assert!((p.x - (-99.5 / 1000.0)).abs() < 1e-12);
        assert!((p.y - (49.5 / 1000.0)).abs() < 1e-12);
        assert!(p.z.abs() < 1e-12);
    }

    #[test]
    fn degenerate_pose_has_no_basis() {
        let mut cam = overhead();
        cam.pose.up = DVec3::Z;
        assert!(cam.basis().is_none());
    }
}
