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
/// would cost 32 bytes a pixel). What is the same for a whole row, column or frame is
/// computed once, by the same operations as [`CameraModel::ray_direction`] and
/// [`Plane::intersect`], so the points are theirs to the bit.
#[derive(Clone, Debug)]
pub struct SurfacePoints {
    origin: DVec3,
    basis: CameraBasis,
    /// (u - cx) / fx at each column's pixel centre, and (v - cy) / fy at each row's.
    across: Vec<f64>,
    down: Vec<f64>,
    /// The plane's unit normal, and the distance along it from the camera to the plane.
    normal: DVec3,
    offset: f64,
}

impl SurfacePoints {
    /// None when the camera pose is degenerate.
    pub fn new(camera: &CameraModel, surface: &Plane) -> Option<SurfacePoints> {
        let k = &camera.intrinsics;
        let origin = camera.pose.position;
        let normal = surface.normal.normalize_or_zero();
        Some(SurfacePoints {
            origin,
            basis: camera.basis()?,
            across: (0..camera.width)
                .map(|i| (i as f64 + 0.5 - k.cx) / k.fx)
                .collect(),
            down: (0..camera.height)
                .map(|j| (j as f64 + 0.5 - k.cy) / k.fy)
                .collect(),
            normal,
            offset: (surface.point - origin).dot(normal),
        })
    }

    pub fn len(&self) -> usize {
        self.across.len() * self.down.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Where pixel `pixel`'s centre ray meets the plane (None if it misses, or the pixel
    /// is outside the frame).
    pub fn get(&self, pixel: usize) -> Option<DVec3> {
        let w = self.across.len().max(1);
        let (across, down) = (self.across.get(pixel % w)?, self.down.get(pixel / w)?);
        let b = &self.basis;
        let dir = (b.forward + *across * b.right + *down * b.down).normalize();
        let denom = dir.dot(self.normal);
        if denom.abs() < 1e-12 {
            return None;
        }
        let t = self.offset / denom;
        (t > 0.0).then(|| self.origin + t * dir)
    }
}

/// Where a positioner holds its lamp: angles around the centre of its circles, and the
/// distance from it. Zenith is measured from the surface normal; azimuth from the world x
/// axis (projected into the surface plane) toward y.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LampPose {
    pub azimuth_deg: f64,
    pub zenith_deg: f64,
    pub distance_m: f64,
}

/// An arm's or light ring's circles: centred on `centre`, with zenith measured from the
/// normal of the artwork's plane `surface`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmGeometry {
    pub centre: DVec3,
    pub surface: Plane,
}

impl ArmGeometry {
    /// The lamp's position in the world frame at `pose`.
    pub fn lamp_position(&self, pose: &LampPose) -> DVec3 {
        let up = self.surface.normal.normalize_or_zero();
        // x in the surface plane: the world x axis, or y where the plane faces along x.
        let x = (DVec3::X - DVec3::X.dot(up) * up)
            .try_normalize()
            .unwrap_or_else(|| (DVec3::Y - DVec3::Y.dot(up) * up).normalize());
        let y = up.cross(x);
        let (a, z) = (pose.azimuth_deg.to_radians(), pose.zenith_deg.to_radians());
        self.centre + pose.distance_m * (z.sin() * (a.cos() * x + a.sin() * y) + z.cos() * up)
    }

    /// How far in front of the artwork's plane the lamp is at `pose`, metres. The artwork
    /// lies in that plane, so no point of it is nearer the lamp than this.
    pub fn clearance_m(&self, pose: &LampPose) -> f64 {
        self.surface.signed_distance(self.lamp_position(pose))
    }
}

/// Where an arm may take its lamp: the machine's travel on each axis (its soft limits)
/// and the keep-out, a least clearance from the artwork's plane.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ArmLimits {
    pub geometry: ArmGeometry,
    pub azimuth_travel_deg: [f64; 2],
    pub zenith_travel_deg: [f64; 2],
    pub min_clearance_m: f64,
}

impl ArmLimits {
    /// Why the lamp may not be sent to `pose`, or None.
    pub fn violation(&self, pose: &LampPose) -> Option<String> {
        if !(pose.azimuth_deg.is_finite()
            && pose.zenith_deg.is_finite()
            && pose.distance_m.is_finite())
        {
            return Some(format!("pose {pose:?} is not a number"));
        }
        for (name, value, [lo, hi]) in [
            ("azimuth", pose.azimuth_deg, self.azimuth_travel_deg),
            ("zenith", pose.zenith_deg, self.zenith_travel_deg),
        ] {
            if !(lo..=hi).contains(&value) {
                return Some(format!(
                    "{name} {value:.3} deg is outside the soft limits {lo} to {hi} deg"
                ));
            }
        }
        let clearance = self.geometry.clearance_m(pose);
        if clearance < self.min_clearance_m {
            return Some(format!(
                "keep-out: the lamp would be {clearance:.3} m from the artwork's plane; the profile allows no closer than {:.3} m",
                self.min_clearance_m
            ));
        }
        None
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

    /// The points a frame's rows, columns and plane are computed once for are each
    /// pixel's ray meeting the plane, to the bit; outside the frame, none.
    #[test]
    fn surface_points_are_the_rays_meeting_the_plane() {
        let cam = CameraModel {
            pose: Pose {
                position: DVec3::new(0.3, -0.2, 1.1),
                look_at: DVec3::new(0.02, 0.01, 0.0),
                up: DVec3::Y,
            },
            ..overhead()
        };
        let plane = Plane {
            point: DVec3::new(0.0, 0.0, 0.01),
            normal: DVec3::new(0.05, -0.02, 2.0),
        };
        let points = SurfacePoints::new(&cam, &plane).unwrap();
        let basis = cam.basis().unwrap();
        assert_eq!(points.len(), 200 * 100);
        for pixel in 0..points.len() {
            let (i, j) = (pixel % 200, pixel / 200);
            let ray = cam.ray_direction(&basis, i as f64 + 0.5, j as f64 + 0.5);
            let expected = plane.intersect(cam.pose.position, ray);
            assert!(expected.is_some());
            assert_eq!(points.get(pixel), expected, "pixel {pixel}");
        }
        assert_eq!(points.get(points.len()), None);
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
    fn a_lamp_pose_is_a_point_on_a_sphere_around_the_centre() {
        let arm = ArmGeometry {
            centre: DVec3::new(0.0, 0.0, 0.05),
            surface: Plane {
                point: DVec3::ZERO,
                normal: DVec3::Z,
            },
        };
        let pose = |azimuth_deg, zenith_deg| LampPose {
            azimuth_deg,
            zenith_deg,
            distance_m: 0.5,
        };
        let overhead = arm.lamp_position(&pose(123.0, 0.0));
        assert!((overhead - DVec3::new(0.0, 0.0, 0.55)).length() < 1e-12);
        let east = arm.lamp_position(&pose(0.0, 90.0));
        assert!((east - DVec3::new(0.5, 0.0, 0.05)).length() < 1e-12);
        let north = arm.lamp_position(&pose(90.0, 60.0));
        assert!((north - DVec3::new(0.0, 0.5 * 0.866_025_403_784_438_6, 0.3)).length() < 1e-12);
        assert!((arm.clearance_m(&pose(0.0, 60.0)) - 0.3).abs() < 1e-12);
    }

    #[test]
    fn the_arm_limits_refuse_poses_outside_travel_or_too_near_the_artwork() {
        let limits = ArmLimits {
            geometry: ArmGeometry {
                centre: DVec3::ZERO,
                surface: Plane {
                    point: DVec3::ZERO,
                    normal: DVec3::Z,
                },
            },
            azimuth_travel_deg: [0.0, 360.0],
            zenith_travel_deg: [0.0, 85.0],
            min_clearance_m: 0.1,
        };
        let pose = |azimuth_deg, zenith_deg| LampPose {
            azimuth_deg,
            zenith_deg,
            distance_m: 0.5,
        };
        assert_eq!(limits.violation(&pose(30.0, 60.0)), None);
        // cos 80 deg x 0.5 m = 0.087 m: inside travel, but too near.
        let near = limits.violation(&pose(30.0, 80.0)).unwrap();
        assert!(
            near.contains("0.087 m") && near.contains("0.100 m"),
            "{near}"
        );
        let far = limits.violation(&pose(-5.0, 30.0)).unwrap();
        assert_eq!(
            far,
            "azimuth -5.000 deg is outside the soft limits 0 to 360 deg"
        );
        assert!(limits.violation(&pose(f64::NAN, 30.0)).is_some());
    }

    #[test]
    fn degenerate_pose_has_no_basis() {
        let mut cam = overhead();
        cam.pose.up = DVec3::Z;
        assert!(cam.basis().is_none());
    }
}
