//! The forward reflectance model of the simulated painting.
//!
//! This is deliberately a *fuller* physical model than the simplified
//! Torrance–Sparrow model that the reconstruction fits (the paper's Eq. 7,
//! constant Fresnel `F0`, `G = 1`, Gaussian-in-angle distribution). A
//! reconstruction tested against its own model would meet no model error; this
//! one differs from Eq. 7 in every place where the paper simplified:
//!
//! * **Fresnel**: the exact unpolarised dielectric reflectance at the true
//!   angle, with the refractive index implied by `F0` (Eq. 7 uses `F0` at every
//!   angle).
//! * **Microfacet distribution**: Beckmann, `exp(-tan²α/m²) / (π m² cos⁴α)`,
//!   which equals the paper's `exp(-(α/σ)²) / (π σ²)` to first order in `α`
//!   but not in the tails.
//! * **Shadowing-masking**: separable Smith `G1(l) G1(v)` for Beckmann, with
//!   the rational approximation of Walter et al. 2007 (Eq. 7 takes `G = 1`).
//! * **Diffuse**: Lambert attenuated by Fresnel *transmission* in and out of
//!   the paint layer, `(1 - F(n·l)) (1 - F(n·v))`, divided by `(1 - F0)`.
//!   The division is our choice: at normal incidence and normal viewing the
//!   diffuse BRDF is then exactly `(1 - F0) A / π`, the paper's diffuse term,
//!   so the fitted albedo `t_d` of a perfectly modelled pixel viewed head-on
//!   equals the ground-truth albedo; away from normal the diffuse term falls
//!   off with the Fresnel transmission, which Eq. 7 does not model.
//!
//! The transmission factors use the macroscopic normal, not the microfacets:
//! the diffuse light leaves the paint body through the (rough) interface, and
//! for the slope spreads of paint (`m ≤ 0.45`) the difference is second order.
//! The specular term is white (the same for every channel): the interface of
//! a dielectric reflects all wavelengths alike, as in the dichromatic model.

use glam::DVec3;
use std::f64::consts::PI;

/// Refractive index of a dielectric from its normal-incidence reflectance,
/// inverting `F0 = ((η - 1) / (η + 1))²`.
pub fn eta_from_f0(f0: f64) -> f64 {
    let r = f0.clamp(0.0, 0.999_999).sqrt();
    (1.0 + r) / (1.0 - r)
}

/// Exact unpolarised Fresnel reflectance of a dielectric interface, for light
/// arriving from air at `cos_theta` to the (micro)facet normal.
/// `fresnel_dielectric(1, f0) == f0` and `fresnel_dielectric(0, f0) == 1`.
pub fn fresnel_dielectric(cos_theta: f64, f0: f64) -> f64 {
    let eta = eta_from_f0(f0);
    let c = cos_theta.clamp(0.0, 1.0);
    // Snell: sin²θt = sin²θi / η²; from air into paint there is no total
    // internal reflection, the guard only protects against rounding.
    let sin2_t = (1.0 - c * c) / (eta * eta);
    if sin2_t >= 1.0 {
        return 1.0;
    }
    let cos_t = (1.0 - sin2_t).sqrt();
    let rs = (c - eta * cos_t) / (c + eta * cos_t);
    let rp = (eta * c - cos_t) / (eta * c + cos_t);
    0.5 * (rs * rs + rp * rp)
}

/// Beckmann microfacet distribution for slope parameter `m` (RMS slope),
/// normalised so that `∫ D(h) (n·h) dω_h = 1` over the hemisphere.
pub fn beckmann_d(n_dot_h: f64, m: f64) -> f64 {
    if n_dot_h <= 0.0 {
        return 0.0;
    }
    let c2 = (n_dot_h * n_dot_h).min(1.0);
    let tan2 = (1.0 - c2) / c2;
    let m2 = m * m;
    (-tan2 / m2).exp() / (PI * m2 * c2 * c2)
}

/// Smith shadowing (or masking) term of a Beckmann surface for a direction at
/// `n_dot_x` to the normal, in the rational approximation of Walter et al.
/// 2007, "Microfacet models for refraction through rough surfaces", Eq. 27.
pub fn smith_g1_beckmann(n_dot_x: f64, m: f64) -> f64 {
    if n_dot_x <= 0.0 {
        return 0.0;
    }
    if n_dot_x >= 1.0 {
        return 1.0;
    }
    let tan = (1.0 - n_dot_x * n_dot_x).sqrt() / n_dot_x;
    let a = 1.0 / (m * tan);
    if a >= 1.6 {
        1.0
    } else {
        (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a)
    }
}

/// The two parts of the BRDF at one geometry: the diffuse factor (multiply
/// by the albedo of a channel) and the white specular term, both in 1/sr.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BrdfTerms {
    pub diffuse: f64,
    pub specular: f64,
}

/// The diffuse factor and the specular term of [`brdf`] separately; both are
/// zero when the light or the viewer is at or below the tangent plane.
pub fn brdf_terms(n: DVec3, l: DVec3, v: DVec3, f0: f64, m: f64) -> BrdfTerms {
    let nl = n.dot(l);
    let nv = n.dot(v);
    if nl <= 0.0 || nv <= 0.0 {
        return BrdfTerms {
            diffuse: 0.0,
            specular: 0.0,
        };
    }
    let fl = fresnel_dielectric(nl, f0);
    let fv = fresnel_dielectric(nv, f0);
    let diffuse = (1.0 - fl) * (1.0 - fv) / ((1.0 - f0) * PI);

    let sum = l + v;
    let len = sum.length();
    let specular = if len > 1e-12 {
        let h = sum / len;
        let f = fresnel_dielectric(v.dot(h), f0);
        let d = beckmann_d(n.dot(h), m);
        let g = smith_g1_beckmann(nl, m) * smith_g1_beckmann(nv, m);
        f * d * g / (4.0 * nl * nv)
    } else {
        0.0
    };
    BrdfTerms { diffuse, specular }
}

/// BRDF value per RGB channel (1/sr) for unit vectors `n` (surface normal),
/// `l` (towards the light) and `v` (towards the camera): Fresnel-transmission
/// attenuated Lambert plus a white Beckmann/Smith/exact-Fresnel specular lobe
/// (see the module documentation for why each part is as it is).
pub fn brdf(n: DVec3, l: DVec3, v: DVec3, albedo: [f64; 3], f0: f64, m: f64) -> [f64; 3] {
    let t = brdf_terms(n, l, v, f0, m);
    albedo.map(|a| a * t.diffuse + t.specular)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn from_angles(theta: f64, phi: f64) -> DVec3 {
        DVec3::new(
            theta.sin() * phi.cos(),
            theta.sin() * phi.sin(),
            theta.cos(),
        )
    }

    #[test]
    fn fresnel_limits() {
        for f0 in [0.02, 0.04, 0.05, 0.1] {
            assert!((fresnel_dielectric(1.0, f0) - f0).abs() < 1e-12);
            assert!(fresnel_dielectric(1e-9, f0) > 0.999_99);
            assert!((fresnel_dielectric(0.0, f0) - 1.0).abs() < 1e-12);
            // Monotone from normal to grazing, and nearly constant up to 45°
            // (the paper's argument for its constant-F0 simplification).
            let mut last = 0.0;
            for k in 0..=100 {
                let f = fresnel_dielectric(1.0 - k as f64 / 100.0, f0);
                assert!(f >= last - 1e-15);
                last = f;
            }
            assert!(fresnel_dielectric(0.5f64.sqrt(), f0) < 1.5 * f0);
        }
        // Glass (η = 1.5): known value at 60° incidence, ≈ 0.0892.
        let f0_glass = (0.5f64 / 2.5).powi(2);
        assert!((fresnel_dielectric(0.5, f0_glass) - 0.0892).abs() < 5e-4);
        assert!((eta_from_f0(f0_glass) - 1.5).abs() < 1e-12);
    }

    #[test]
    fn beckmann_projected_area_is_one() {
        for m in [0.05, 0.4] {
            // ∫ D(θ) cosθ sinθ dθ dφ over the hemisphere, midpoint rule in θ.
            let n = 200_000;
            let dtheta = 0.5 * PI / n as f64;
            let mut sum = 0.0;
            for k in 0..n {
                let th = (k as f64 + 0.5) * dtheta;
                sum += beckmann_d(th.cos(), m) * th.cos() * th.sin();
            }
            let integral = 2.0 * PI * sum * dtheta;
            assert!((integral - 1.0).abs() < 0.01, "m={m}: {integral}");
        }
    }

    #[test]
    fn smith_g1_limits() {
        assert_eq!(smith_g1_beckmann(1.0, 0.3), 1.0);
        assert_eq!(smith_g1_beckmann(0.0, 0.3), 0.0);
        // Near grazing a rough surface shadows much more than a smooth one.
        let c = 0.1;
        assert!(smith_g1_beckmann(c, 0.4) < smith_g1_beckmann(c, 0.05));
        assert!(smith_g1_beckmann(c, 0.4) < 0.6);
        // Continuity at the a = 1.6 switch of the rational fit.
        let a: f64 = 1.6;
        let g = (3.535 * a + 2.181 * a * a) / (1.0 + 2.276 * a + 2.577 * a * a);
        assert!((g - 1.0).abs() < 2e-3);
    }

    #[test]
    fn reciprocity() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        for _ in 0..1000 {
            let n = from_angles(rng.random_range(0.0..0.6), rng.random_range(0.0..6.3));
            let l = from_angles(rng.random_range(0.0..1.5), rng.random_range(0.0..6.3));
            let v = from_angles(rng.random_range(0.0..1.5), rng.random_range(0.0..6.3));
            let a = [0.1, 0.5, 0.9];
            let m = rng.random_range(0.03..0.5);
            let x = brdf(n, l, v, a, 0.04, m);
            let y = brdf(n, v, l, a, 0.04, m);
            for c in 0..3 {
                assert!((x[c] - y[c]).abs() <= 1e-12 * x[c].abs().max(1e-300));
            }
        }
    }

    #[test]
    fn normal_incidence_matches_paper_diffuse() {
        let z = DVec3::Z;
        let t = brdf_terms(z, z, z, 0.05, 0.3);
        assert!((t.diffuse - 0.95 / PI).abs() < 1e-12);
        // Specular at the peak: F0 D(1) / 4 with D(1) = 1/(π m²), G = 1.
        assert!((t.specular - 0.05 / (4.0 * PI * 0.09)).abs() < 1e-12);
        // Below the horizon there is nothing.
        let below = DVec3::new(0.0, 0.6, -0.8);
        assert_eq!(brdf(z, below, z, [1.0; 3], 0.05, 0.3), [0.0; 3]);
    }

    /// Directional-hemispherical reflectance of the white (albedo 1) surface
    /// lit from `theta_i`, split into diffuse and specular parts.
    fn albedo_of(theta_i: f64, f0: f64, m: f64) -> (f64, f64) {
        let n = DVec3::Z;
        let l = from_angles(theta_i, 0.0);
        // Diffuse: cosine-weighted stratified grid, cosθ = sqrt(u).
        // The diffuse factor depends on n·v only, so one azimuth suffices.
        let nu = 2000;
        let mut diffuse = 0.0;
        for a in 0..nu {
            let mu = ((a as f64 + 0.5) / nu as f64).sqrt();
            let v = from_angles(mu.acos(), 0.0);
            diffuse += brdf_terms(n, l, v, f0, m).diffuse;
        }
        // ∫ f μ dμ dφ = π · mean(f) over the cosine-weighted grid.
        diffuse *= PI / nu as f64;
        // Specular: sample the half vector from D(h)(n·h), tan²θh = -m² ln(1-u),
        // on a stratified grid; the estimator of ∫ f_s (n·o) dω_o is
        // f_s (n·o) · 4 (o·h) / (D (n·h)).
        let (nt, np) = (800, 256);
        let mut spec = 0.0;
        for a in 0..nt {
            let u = (a as f64 + 0.5) / nt as f64;
            let th = (-(m * m) * (1.0 - u).ln()).sqrt().atan();
            for b in 0..np {
                let phi = 2.0 * PI * (b as f64 + 0.5) / np as f64;
                let h = from_angles(th, phi);
                let lh = l.dot(h);
                if lh <= 0.0 {
                    continue;
                }
                let o = 2.0 * lh * h - l;
                if o.z <= 0.0 {
                    continue;
                }
                let fs = brdf_terms(n, l, o, f0, m).specular;
                spec += fs * o.z * 4.0 * lh / (beckmann_d(h.z, m) * h.z);
            }
        }
        spec /= (nt * np) as f64;
        (diffuse, spec)
    }

    #[test]
    fn white_furnace() {
        for m in [0.05, 0.2, 0.45] {
            for f0 in [0.03, 0.05] {
                for deg in [0.0f64, 30.0, 60.0, 80.0] {
                    let (d, s) = albedo_of(deg.to_radians(), f0, m);
                    let total = d + s;
                    assert!(total <= 1.0, "m={m} f0={f0} θ={deg}: {d}+{s}");
                    assert!(d > 0.0 && s > 0.0);
                    if deg == 0.0 {
                        // Energy is mostly conserved at normal incidence:
                        // F0 reflected (minus a little shadowing), the rest
                        // diffusely, less the Fresnel loss on the way out.
                        assert!(total > 0.9, "m={m} f0={f0}: {total}");
                        assert!((s - f0).abs() < 0.01, "m={m} f0={f0}: spec {s}");
                    }
                }
            }
        }
    }
}
