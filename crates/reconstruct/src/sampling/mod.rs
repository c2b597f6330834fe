//! The photometric-sampling paper (`photometric-sampling-and-reflectance-transference.md`):
//! a lamp moved over concentric circles (azimuth x zenith), each pixel's luminance matrix
//! and its SVD (§2, Eq. 2), normal correspondence between a source and a target
//! (§3.1, Eqs. 3–6), reflectance transference by altered singular values (§3.2, Eqs. 7–8),
//! and the parametric eigenspace of whole databases (§4, Eq. 9).
//!
//! * [`luminance`]: the grid of light positions a stack's frames lie on.
//! * [`characterise`]: every pixel's luminance matrices decomposed, band by band: the
//!   stored triplets (`triplets.bin`), the error against k, Figs. 3 and 4.
//! * [`svd`]: the small dense kernels (a symmetric eigensolver, the per-pixel SVD), each
//!   with a plain reference it is tested against.
//! * [`correspond`]: the eight sectors, the windows and their Gaussian-weighted distance
//!   (Eq. 4), the minimum of Eq. 6, by a plain search and by a spatial index.
//! * [`target`]: target shapes as normal maps: an EXR normal map, or an OBJ / PLY mesh
//!   rendered from a given view.
//! * [`transfer`]: Eqs. 7–8 on a correspondence, directly or through the sphere (§3.3),
//!   and a transferred database written as a stack of its own.
//! * [`eigenspace`]: the parametric eigenspace of whole databases (§4, Eq. 9): singular
//!   values per channel, the retained variability, each image as v_iᵀΣ, their CSVs, a
//!   nearest-centroid measure of how databases separate by light, and (in [`plot`])
//!   Fig. 11's plots as PNG and SVG.

pub mod characterise;
pub mod correspond;
pub mod eigenspace;
pub mod luminance;
pub mod plot;
pub mod svd;
pub mod target;
pub mod transfer;

/// A normal map: unit normals per pixel in the camera's frame (x to the right of the image,
/// y up the image, z toward the camera), row-major from the top-left pixel. Pixels off the
/// object are `valid = false` and hold zeros.
#[derive(Clone, Debug, PartialEq)]
pub struct NormalMap {
    pub width: u32,
    pub height: u32,
    pub normals: Vec<[f32; 3]>,
    pub valid: Vec<bool>,
}

impl NormalMap {
    /// The paper's intermediate object (§3.3): a sphere seen head-on, filling a `size` x
    /// `size` image (orthographic, so a pixel at radius r from the centre has n_z =
    /// sqrt(1 - r²)).
    pub fn sphere(size: u32) -> NormalMap {
        let n = size as usize * size as usize;
        let (mut normals, mut valid) = (Vec::with_capacity(n), Vec::with_capacity(n));
        let half = size as f64 / 2.0;
        for j in 0..size {
            for i in 0..size {
                let x = (i as f64 + 0.5 - half) / half;
                let y = (half - (j as f64 + 0.5)) / half;
                let r2 = x * x + y * y;
                if r2 < 1.0 {
                    normals.push([x as f32, y as f32, (1.0 - r2).sqrt() as f32]);
                    valid.push(true);
                } else {
                    normals.push([0.0; 3]);
                    valid.push(false);
                }
            }
        }
        NormalMap {
            width: size,
            height: size,
            normals,
            valid,
        }
    }

    pub fn pixel_count(&self) -> usize {
        self.normals.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_sphere_faces_the_camera_with_unit_normals() {
        let s = NormalMap::sphere(150);
        assert_eq!(s.pixel_count(), 150 * 150);
        let inside = s.valid.iter().filter(|v| **v).count() as f64;
        // π/4 of the square, within the discretisation.
        assert!((inside / (150.0 * 150.0) - std::f64::consts::FRAC_PI_4).abs() < 0.005);
        for (n, v) in s.normals.iter().zip(&s.valid) {
            if *v {
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                assert!((len - 1.0).abs() < 1e-5 && n[2] > 0.0);
            }
        }
        // Top-right of the image is +x, +y.
        let k = 30 * 150 + 120;
        assert!(s.normals[k][0] > 0.0 && s.normals[k][1] > 0.0);
    }
}
