//! Reflectance models the fit can use, written as the paintings paper's normalised sensor
//! response (§4.1): for a light n, p_{c,n} = d_n * t_c + s_n, where t_c is the diffuse
//! albedo of channel c, d_n the diffuse shading factor and s_n the (white) specular
//! response. Linear in t_c, so the albedo is always solved in closed form (Eq. 15).
//!
//! - [`Model::Paper`]: Eq. 7 / Eqs. 10–12, Lambert diffuse with (1 - F0) and the simplified
//!   Torrance–Sparrow lobe F0 exp(-(α/σ)²) / (4σ² n·v), G = 1, F constant.
//! - [`Model::Microfacet`]: Beckmann lobe with the unpolarised dielectric Fresnel
//!   reflectance at the half vector (the index of refraction implied by F0) and separable
//!   Smith shadowing-masking, and a Lambert diffuse attenuated by Fresnel transmission in
//!   and out, (1 - F(n·l))(1 - F(n·v)) / (1 - F0), so that at normal incidence both models
//!   have the same diffuse term and σ means the same slope spread.
//! - [`Model::Ward`]: the roughness-to-displacements paper's isotropic Ward model (its
//!   Eqs. 5–6), Lambert diffuse with the albedo as ρd and the lobe
//!   ρs exp(-tan²δ/α²) / (4πα² √(cos θi cos θr)); F0 stands for ρs and σ for α. The
//!   `ward-bump` method fits it to a whole sample; results relight with it. (Schlick's
//!   approximation was measured too: on the simulated painting it left the matte region's
//!   mean normal error at 0.23° against 0.17° with the exact Fresnel term.)

use glam::DVec3;
use serde::Serialize;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Model {
    /// The paintings paper's simplified Torrance–Sparrow model (Eq. 7).
    Paper,
    /// Beckmann + dielectric Fresnel + Smith shadowing, Fresnel-attenuated diffuse.
    Microfacet,
    /// The isotropic Ward model (roughness-to-displacements paper, Eqs. 5–6).
    Ward,
}

impl std::fmt::Display for Model {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl Model {
    pub fn name(self) -> &'static str {
        match self {
            Model::Paper => "paper",
            Model::Microfacet => "microfacet",
            Model::Ward => "ward",
        }
    }
}

/// Diffuse shading factor and specular response of one light (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Terms {
    pub diffuse: f64,
    pub specular: f64,
}

/// Evaluate `model` for unit normal `n`, unit light direction `l` and view direction `v`.
/// Lights behind the surface, or a surface facing away from the camera, give zero.
#[inline]
pub fn terms(model: Model, n: DVec3, l: DVec3, v: DVec3, f0: f64, sigma: f64) -> Terms {
    match Facing::of(n, l, v) {
        None => Terms {
            diffuse: 0.0,
            specular: 0.0,
        },
        Some(at) => Terms {
            diffuse: at.diffuse(model, f0),
            specular: at.specular(model, v, f0, sigma),
        },
    }
}

/// [`terms`]' specular response alone (what ranks lights by their highlight, without the
/// diffuse factor's Fresnel terms).
#[inline]
pub fn specular(model: Model, n: DVec3, l: DVec3, v: DVec3, f0: f64, sigma: f64) -> f64 {
    Facing::of(n, l, v).map_or(0.0, |at| at.specular(model, v, f0, sigma))
}

/// [`terms`]' diffuse factor alone.
#[inline]
pub fn diffuse(model: Model, n: DVec3, l: DVec3, v: DVec3, f0: f64) -> f64 {
    Facing::of(n, l, v).map_or(0.0, |at| at.diffuse(model, f0))
}

/// A light and a view both in front of the surface: their cosines and half vector.
struct Facing {
    cos_l: f64,
    cos_v: f64,
    h: DVec3,
    cos_h: f64,
}

impl Facing {
    #[inline]
    fn of(n: DVec3, l: DVec3, v: DVec3) -> Option<Facing> {
        let cos_l = n.dot(l);
        let cos_v = n.dot(v);
        if cos_l <= 0.0 || cos_v <= 0.0 {
            return None;
        }
        let h = (l + v).normalize();
        let cos_h = n.dot(h).clamp(-1.0, 1.0);
        Some(Facing {
            cos_l,
            cos_v,
            h,
            cos_h,
        })
    }

    #[inline]
    fn diffuse(&self, model: Model, f0: f64) -> f64 {
        let Facing { cos_l, cos_v, .. } = *self;
        match model {
            Model::Paper => (1.0 - f0) * cos_l,
            Model::Microfacet => {
                let fl = dielectric(cos_l, f0);
                let fv = dielectric(cos_v, f0);
                (1.0 - fl) * (1.0 - fv) / (1.0 - f0) * cos_l
            }
            Model::Ward => cos_l,
        }
    }

    #[inline]
    fn specular(&self, model: Model, v: DVec3, f0: f64, sigma: f64) -> f64 {
        let Facing {
            cos_l,
            cos_v,
            h,
            cos_h,
        } = *self;
        match model {
            Model::Paper => {
                let alpha = cos_h.acos();
                let x = alpha / sigma;
                f0 * (-x * x).exp() / (4.0 * sigma * sigma * cos_v)
            }
            Model::Microfacet => {
                if cos_h > 0.0 {
                    let f = dielectric(v.dot(h).max(0.0), f0);
                    let g = smith_g1(cos_l, sigma) * smith_g1(cos_v, sigma);
                    // pi * F D G / (4 (n.l)(n.v)) * (n.l)
                    std::f64::consts::PI * f * beckmann(cos_h, sigma) * g / (4.0 * cos_v)
                } else {
                    0.0
                }
            }
            Model::Ward => {
                // π f_s cos θi with f_s of Eq. 5: ρs e^(-tan²δ/α²) / (4α²) √(cos θi / cos θr).
                if cos_h > 0.0 {
                    let c2 = cos_h * cos_h;
                    let tan2 = (1.0 - c2) / c2;
                    f0 * (-tan2 / (sigma * sigma)).exp() / (4.0 * sigma * sigma)
                        * (cos_l / cos_v).sqrt()
                } else {
                    0.0
                }
            }
        }
    }
}

/// Unpolarised Fresnel reflectance of a dielectric with normal-incidence reflectance f0.
#[inline]
pub fn dielectric(cos: f64, f0: f64) -> f64 {
    let r = f0.clamp(0.0, 0.999_999).sqrt();
    let eta = (1.0 + r) / (1.0 - r);
    let c = cos.clamp(0.0, 1.0);
    let g2 = eta * eta - 1.0 + c * c;
    let g = g2.sqrt();
    let a = (g - c) / (g + c);
    let b = (c * (g + c) - 1.0) / (c * (g - c) + 1.0);
    0.5 * a * a * (1.0 + b * b)
}

/// Beckmann distribution exp(-tan²θ/m²) / (π m² cos⁴θ), normalised over projected area.
#[inline]
pub fn beckmann(cos_h: f64, m: f64) -> f64 {
    let c2 = cos_h * cos_h;
    let tan2 = (1.0 - c2) / c2;
    (-tan2 / (m * m)).exp() / (std::f64::consts::PI * m * m * c2 * c2)
}

/// Smith shadowing for Beckmann, the rational approximation of Walter et al. (2007).
#[inline]
pub fn smith_g1(cos: f64, m: f64) -> f64 {
    let sin = (1.0 - cos * cos).max(0.0).sqrt();
    if sin == 0.0 {
        return 1.0;
    }
    let a = cos / (m * sin);
    if a >= 1.6 {
        1.0
    } else {
        (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_model_is_eq_7_at_the_mirror_direction() {
        // l = v = n: alpha = 0, so s = F0 / (4 sigma^2), d = 1 - F0.
        let t = terms(Model::Paper, DVec3::Z, DVec3::Z, DVec3::Z, 0.05, 0.1);
        assert!((t.specular - 0.05 / (4.0 * 0.01)).abs() < 1e-12);
        assert!((t.diffuse - 0.95).abs() < 1e-12);
        // 10 degrees off the half vector: exp(-(alpha/sigma)^2).
        let tilt = 20f64.to_radians();
        let l = DVec3::new(tilt.sin(), 0.0, tilt.cos());
        let t = terms(Model::Paper, DVec3::Z, l, DVec3::Z, 0.05, 0.1);
        let alpha = 10f64.to_radians();
        let expected = 0.05 * (-(alpha / 0.1f64).powi(2)).exp() / (4.0 * 0.01);
        assert!((t.specular - expected).abs() < 1e-9 * expected.max(1e-12));
    }

    #[test]
    fn the_models_agree_near_normal_incidence_and_part_at_grazing() {
        let n = DVec3::Z;
        let v = DVec3::Z;
        let near = DVec3::new(0.05, 0.0, 1.0).normalize();
        let (p, m) = (
            terms(Model::Paper, n, near, v, 0.04, 0.3),
            terms(Model::Microfacet, n, near, v, 0.04, 0.3),
        );
        assert!((p.diffuse - m.diffuse).abs() < 1e-3, "{p:?} {m:?}");
        assert!((p.specular / m.specular - 1.0).abs() < 0.02, "{p:?} {m:?}");
        let grazing = DVec3::new(1.0, 0.0, 0.2).normalize();
        let (p, m) = (
            terms(Model::Paper, n, grazing, v, 0.04, 0.3),
            terms(Model::Microfacet, n, grazing, v, 0.04, 0.3),
        );
        assert!(
            m.diffuse < p.diffuse * 0.9,
            "Fresnel transmission darkens grazing light"
        );
    }

    #[test]
    fn dielectric_fresnel_limits() {
        assert!((dielectric(1.0, 0.04) - 0.04).abs() < 1e-12);
        assert!((dielectric(0.0, 0.04) - 1.0).abs() < 1e-12);
        // Glass-like (eta 1.5, F0 0.04) at 60 degrees: 0.0892 (textbook value).
        assert!((dielectric(60f64.to_radians().cos(), 0.04) - 0.0892).abs() < 5e-4);
    }

    #[test]
    fn lights_behind_the_surface_give_nothing() {
        let l = DVec3::new(0.0, 0.0, -1.0);
        for model in [Model::Paper, Model::Microfacet] {
            let t = terms(model, DVec3::Z, l, DVec3::Z, 0.05, 0.2);
            assert_eq!((t.diffuse, t.specular), (0.0, 0.0));
        }
    }
}
