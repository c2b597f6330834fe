//! What one pixel offers a per-pixel method: its responses under each light and the
//! directions to the lights and the camera ([`Observation`]), the surface plane's frame
//! its normal is parametrised in ([`SurfaceFrame`]), and the set of lights a fit uses
//! ([`LightMask`]). A leaf: the fit, its fast path, photometric stereo and the bands use
//! it, and it uses none of them.

use glam::DVec3;

/// Lights used at one pixel, one bit per light.
pub type LightMask = u128;
/// The most lights one fit can take (bits in a [`LightMask`]).
pub const MAX_LIGHTS: usize = 128;

pub const F0_RANGE: (f64, f64) = (0.0, 0.95);
pub const SIGMA_RANGE: (f64, f64) = (0.01, 1.5);

/// The plane's frame: the normal is parametrised as normalize(a t1 + b t2 + n).
#[derive(Clone, Copy, Debug)]
pub struct SurfaceFrame {
    pub t1: DVec3,
    pub t2: DVec3,
    pub n: DVec3,
}

impl SurfaceFrame {
    pub fn new(normal: DVec3) -> SurfaceFrame {
        let n = normal.normalize();
        let t1 = n.any_orthonormal_vector();
        SurfaceFrame {
            t1,
            t2: n.cross(t1),
            n,
        }
    }

    pub(crate) fn normal(&self, a: f64, b: f64) -> DVec3 {
        (a * self.t1 + b * self.t2 + self.n).normalize()
    }

    /// (a, b) of a normal; normals at or beyond 90 degrees from the plane's are pulled in.
    pub fn slopes(&self, normal: DVec3) -> (f64, f64) {
        let z = normal.dot(self.n).max(0.05);
        (normal.dot(self.t1) / z, normal.dot(self.t2) / z)
    }
}

/// One pixel's observations: `responses[n * 3 + c]` = p_{c,n}; unit directions to each
/// light and to the camera.
#[derive(Clone, Copy, Debug)]
pub struct Observation<'a> {
    pub responses: &'a [f32],
    pub lights: &'a [DVec3],
    pub view: DVec3,
}
