//! The fast path of the per-pixel fit: the Eq. 16 cost with its analytic Jacobian, and a
//! Levenberg–Marquardt solver on it. The scalar reference is [`super::fit::Problem::cost`]
//! (evaluated through [`super::model::terms`]); this module computes the same numbers with
//! everything that does not depend on the parameters done once per pixel (half vectors,
//! v·h), everything that depends on the parameters but not on the light done once per
//! evaluation (the index of refraction, the view's Fresnel and shadowing terms), and the
//! derivatives of each light's diffuse factor and specular response in closed form.
//!
//! The albedo stays eliminated (variable projection): for each candidate the RGB albedo is
//! the closed-form least-squares one (Eq. 15), and the Jacobian is Kaufman's, the
//! derivative of the residuals with the albedo held, projected off the diffuse direction,
//! which reduces the 7-parameter normal equations to 4 x 4 (normal slopes, F0, σ).

pub mod simd;

use glam::DVec3;

use super::model::Model;
use super::observation::{F0_RANGE, LightMask, MAX_LIGHTS, Observation, SIGMA_RANGE, SurfaceFrame};

/// The parameters: the normal's slopes (a, b) in the surface frame, F0, σ.
pub type Params = [f64; 4];

/// One pixel's data with the parameter-free geometry done.
pub struct Pixel {
    len: usize,
    light: [DVec3; MAX_LIGHTS],
    half: [DVec3; MAX_LIGHTS],
    /// v·h per light: the Fresnel angle of the specular term, the same for every normal.
    view_half: [f64; MAX_LIGHTS],
    response: [[f64; 3]; MAX_LIGHTS],
    view: DVec3,
}

impl Pixel {
    /// The lights of `obs` in `mask`.
    pub fn new(obs: &Observation<'_>, mask: LightMask) -> Pixel {
        let mut pixel = Pixel {
            len: 0,
            light: [DVec3::ZERO; MAX_LIGHTS],
            half: [DVec3::ZERO; MAX_LIGHTS],
            view_half: [0.0; MAX_LIGHTS],
            response: [[0.0; 3]; MAX_LIGHTS],
            view: obs.view,
        };
        for (n, l) in obs.lights.iter().enumerate().take(MAX_LIGHTS) {
            if mask & (1 << n) == 0 {
                continue;
            }
            let k = pixel.len;
            let h = (*l + obs.view).normalize();
            pixel.light[k] = *l;
            pixel.half[k] = h;
            pixel.view_half[k] = obs.view.dot(h).max(0.0);
            for c in 0..3 {
                pixel.response[k][c] = obs.responses[n * 3 + c] as f64;
            }
            pixel.len += 1;
        }
        pixel
    }

    /// Sum of the squared responses (the scale a cost is compared with).
    pub fn signal(&self) -> f64 {
        self.response[..self.len]
            .iter()
            .flatten()
            .map(|p| p * p)
            .sum()
    }
}

/// The cost at some parameters, its albedo, and the Gauss–Newton normal equations there.
#[derive(Clone, Copy, Debug)]
pub struct Evaluation {
    pub cost: f64,
    pub albedo: [f64; 3],
    /// JᵀJ and Jᵀr over (a, b, F0, σ).
    pub jtj: [[f64; 4]; 4],
    pub jtr: [f64; 4],
}

/// A light's diffuse factor and specular response, with their gradients in
/// (a, b, F0, σ).
#[derive(Clone, Copy, Default)]
struct LightTerms {
    d: f64,
    s: f64,
    dd: [f64; 4],
    ds: [f64; 4],
}

/// The normal at slopes (a, b) and its derivatives in a and b.
struct Normal {
    n: DVec3,
    dn: [DVec3; 2],
}

fn normal_at(frame: &SurfaceFrame, a: f64, b: f64) -> Normal {
    let m = a * frame.t1 + b * frame.t2 + frame.n;
    let len = m.length();
    let n = m / len;
    Normal {
        n,
        dn: [
            (frame.t1 - n * n.dot(frame.t1)) / len,
            (frame.t2 - n * n.dot(frame.t2)) / len,
        ],
    }
}

/// The unpolarised dielectric Fresnel reflectance at cosine `c` for index of refraction
/// `eta` (η² - 1 given as `eta2m1`), and its derivatives in `c` and in `eta` (the same
/// formula as [`super::model::dielectric`]; three divisions, the kernel's bottleneck).
#[inline(always)]
fn fresnel(c: f64, eta: f64, eta2m1: f64) -> (f64, f64, f64) {
    let c = c.clamp(0.0, 1.0);
    let g = (eta2m1 + c * c).sqrt();
    let inv_g = 1.0 / g;
    let (gp, gm) = (g + c, g - c);
    let inv_gp = 1.0 / gp;
    let a = gm * inv_gp;
    let (num, den) = (c * gp - 1.0, c * gm + 1.0);
    let inv_den = 1.0 / den;
    let b = num * inv_den;
    let f = 0.5 * a * a * (1.0 + b * b);
    let da_dc = -2.0 * a * inv_g;
    let da_de = 2.0 * c * eta * inv_g * inv_gp * inv_gp;
    let k = g + c * c * inv_g;
    let inv_den2 = inv_den * inv_den;
    let db_dc = ((k + 2.0 * c) * den - num * (k - 2.0 * c)) * inv_den2;
    let db_de = c * eta * inv_g * (den - num) * inv_den2;
    let (wa, wb) = (a * (1.0 + b * b), a * a * b);
    (f, wa * da_dc + wb * db_dc, wa * da_de + wb * db_de)
}

/// Smith G1 (Walter et al.'s rational approximation, as [`super::model::smith_g1`]) and
/// its derivatives in the cosine and in the roughness m (given as 1/m).
#[inline(always)]
fn smith(c: f64, inv_m: f64) -> (f64, f64, f64) {
    let s2 = 1.0 - c * c;
    if s2 <= 0.0 {
        return (1.0, 0.0, 0.0);
    }
    let sin = s2.sqrt();
    let inv_sin = 1.0 / sin;
    let a = c * inv_m * inv_sin;
    if a >= 1.6 {
        return (1.0, 0.0, 0.0);
    }
    let num = 3.535 * a + 2.181 * a * a;
    let den = 1.0 + 2.276 * a + 2.577 * a * a;
    let inv_den = 1.0 / den;
    let dg_da = ((3.535 + 4.362 * a) * den - num * (2.276 + 5.154 * a)) * inv_den * inv_den;
    (
        num * inv_den,
        dg_da * inv_m * inv_sin * inv_sin * inv_sin,
        -dg_da * a * inv_m,
    )
}

/// Beyond exp(-200) (1e-87) a lobe is taken as zero: its squares in the normal equations
/// would be subnormal numbers, which cost the CPU a hundred times a normal operation.
const LOBE_CUTOFF: f64 = 200.0;

/// What a model needs per evaluation, light-independent (reciprocals included: the
/// per-light work is bound by divisions).
struct AtParams {
    normal: Normal,
    cos_v: f64,
    /// d cos_v / d(a, b).
    dcos_v: [f64; 2],
    f0: f64,
    inv_sigma: f64,
    /// 1 / (1 - F0).
    inv_transmit: f64,
    /// 1 / (4 σ² cos_v) (paper) or π / (4 cos_v) (microfacet): the lobe's scale.
    lobe_scale: f64,
    /// Microfacet only: index of refraction, η² - 1 and dη/dF0.
    eta: f64,
    eta2m1: f64,
    deta: f64,
    /// Microfacet only: the view's Fresnel term and its derivatives (cos, η), and its
    /// shadowing term and derivatives (cos, σ).
    fv: (f64, f64, f64),
    gv: (f64, f64, f64),
}

impl AtParams {
    fn new(model: Model, frame: &SurfaceFrame, view: DVec3, x: &Params) -> AtParams {
        let normal = normal_at(frame, x[0], x[1]);
        let cos_v = normal.n.dot(view);
        let dcos_v = [view.dot(normal.dn[0]), view.dot(normal.dn[1])];
        let f0 = x[2];
        let inv_sigma = 1.0 / x[3];
        let mut at = AtParams {
            normal,
            cos_v,
            dcos_v,
            f0,
            inv_sigma,
            inv_transmit: 1.0 / (1.0 - f0),
            lobe_scale: 0.25 * inv_sigma * inv_sigma / cos_v,
            eta: 1.0,
            eta2m1: 0.0,
            deta: 0.0,
            fv: (0.0, 0.0, 0.0),
            gv: (1.0, 0.0, 0.0),
        };
        if model == Model::Microfacet {
            // F0 = 0 makes η = 1, where dη/dF0 is infinite (and F stays linear in F0).
            let r = f0.clamp(1e-10, 0.999_999).sqrt();
            let eta = (1.0 + r) / (1.0 - r);
            at.eta = eta;
            at.eta2m1 = eta * eta - 1.0;
            at.deta = 1.0 / (r * (1.0 - r) * (1.0 - r));
            at.fv = fresnel(cos_v, eta, at.eta2m1);
            at.gv = smith(cos_v, inv_sigma);
            at.lobe_scale = 0.25 * std::f64::consts::PI / cos_v;
        }
        at
    }

    #[inline(always)]
    fn light(&self, model: Model, l: DVec3, h: DVec3, view_half: f64) -> LightTerms {
        let cos_l = self.normal.n.dot(l);
        let cos_v = self.cos_v;
        if cos_l <= 0.0 || cos_v <= 0.0 {
            return LightTerms::default();
        }
        let dn = &self.normal.dn;
        let dcos_l = [l.dot(dn[0]), l.dot(dn[1])];
        let cos_h = self.normal.n.dot(h).clamp(-1.0, 1.0);
        let dcos_h = [h.dot(dn[0]), h.dot(dn[1])];
        let (f0, inv_sigma) = (self.f0, self.inv_sigma);
        // Partial derivatives in (cos_l, cos_v, cos_h, F0, σ), then chained to (a, b).
        let (d, d_l, d_v, d_f0);
        let (s, s_l, s_v, s_h, s_f0, s_sigma);
        match model {
            Model::Paper => {
                d = (1.0 - f0) * cos_l;
                (d_l, d_v, d_f0) = (1.0 - f0, 0.0, -cos_l);
                let alpha = cos_h.acos();
                let x = alpha * inv_sigma;
                let lobe = if x * x < LOBE_CUTOFF {
                    (-x * x).exp() * self.lobe_scale
                } else {
                    0.0
                };
                s = f0 * lobe;
                s_f0 = lobe;
                s_sigma = s * inv_sigma * (2.0 * x * x - 2.0);
                s_v = -s / cos_v;
                s_l = 0.0;
                let sin = (1.0 - cos_h * cos_h).max(0.0).sqrt();
                let alpha_over_sin = if sin > 1e-8 { alpha / sin } else { 1.0 };
                s_h = s * 2.0 * alpha_over_sin * inv_sigma * inv_sigma;
            }
            Model::Microfacet => {
                let (fl, fl_c, fl_e) = fresnel(cos_l, self.eta, self.eta2m1);
                let (fv, fv_c, fv_e) = self.fv;
                let t = self.inv_transmit;
                let shade = (1.0 - fl) * (1.0 - fv) * t;
                d = shade * cos_l;
                d_l = (1.0 - fv) * t * ((1.0 - fl) - cos_l * fl_c);
                d_v = -(1.0 - fl) * fv_c * t * cos_l;
                d_f0 = cos_l
                    * (-(fl_e * self.deta) * (1.0 - fv) * t - (1.0 - fl) * fv_e * self.deta * t
                        + shade * t);
                let c2 = cos_h * cos_h;
                let inv_m2 = inv_sigma * inv_sigma;
                let exponent = (1.0 - c2) * inv_m2;
                if cos_h > 0.0 && exponent < LOBE_CUTOFF * c2 {
                    let (fh, _, fh_e) = fresnel(view_half, self.eta, self.eta2m1);
                    let (gl, gl_c, gl_m) = smith(cos_l, inv_sigma);
                    let (gv, gv_c, gv_m) = self.gv;
                    let inv_cos_h = 1.0 / cos_h;
                    let inv_c2 = inv_cos_h * inv_cos_h;
                    let tan2 = (1.0 - c2) * inv_c2;
                    // π D / (4 cos_v): the specular response without F and G.
                    let base = (-tan2 * inv_m2).exp()
                        * inv_m2
                        * inv_c2
                        * inv_c2
                        * std::f64::consts::FRAC_1_PI
                        * self.lobe_scale;
                    s = base * fh * gl * gv;
                    s_h = s * (2.0 * inv_cos_h * inv_c2 * inv_m2 - 4.0 * inv_cos_h);
                    s_l = base * fh * gv * gl_c;
                    s_v = base * fh * gl * (gv_c - gv / cos_v);
                    s_sigma = s * inv_sigma * (2.0 * tan2 * inv_m2 - 2.0)
                        + base * fh * (gl_m * gv + gl * gv_m);
                    s_f0 = base * gl * gv * fh_e * self.deta;
                } else {
                    (s, s_l, s_v, s_h, s_f0, s_sigma) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                }
            }
            Model::Ward => {
                d = cos_l;
                (d_l, d_v, d_f0) = (1.0, 0.0, 0.0);
                let c2 = cos_h * cos_h;
                let inv_a2 = inv_sigma * inv_sigma;
                let tan2 = (1.0 - c2) / c2.max(1e-300);
                if cos_h > 0.0 && tan2 * inv_a2 < LOBE_CUTOFF {
                    // s = ρs e^(-tan²/α²) / (4α²) √(cos_l / cos_v)
                    let base = (-tan2 * inv_a2).exp() * 0.25 * inv_a2 * (cos_l / cos_v).sqrt();
                    s = f0 * base;
                    s_f0 = base;
                    s_l = 0.5 * s / cos_l;
                    s_v = -0.5 * s / cos_v;
                    // d tan² / d cos_h = -2 / cos_h³.
                    s_h = s * 2.0 * inv_a2 / (c2 * cos_h);
                    s_sigma = s * inv_sigma * (2.0 * tan2 * inv_a2 - 2.0);
                } else {
                    (s, s_l, s_v, s_h, s_f0, s_sigma) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                }
            }
        }
        let dv = self.dcos_v;
        LightTerms {
            d,
            s,
            dd: [
                d_l * dcos_l[0] + d_v * dv[0],
                d_l * dcos_l[1] + d_v * dv[1],
                d_f0,
                0.0,
            ],
            ds: [
                s_h * dcos_h[0] + s_l * dcos_l[0] + s_v * dv[0],
                s_h * dcos_h[1] + s_l * dcos_l[1] + s_v * dv[1],
                s_f0,
                s_sigma,
            ],
        }
    }
}

/// What a fit holds fixed and how it is regularised.
#[derive(Clone, Copy, Debug)]
pub struct Setup {
    pub model: Model,
    /// Eq. 16's penalty on albedo outside [0, 1].
    pub albedo_penalty: bool,
    /// A weak pull of F0 and σ toward these values (weights per unit): where no light
    /// falls in the lobe, the data leaves F0 and σ free along a flat valley, and this
    /// keeps them at the start instead of wherever the steps wander. The weights are far
    /// below the noise: 1e-2 on F0 costs 2.5e-7 for a 0.05 shift, against a data cost of
    /// order 1e-4 at 1 % noise.
    pub prior: Option<Prior>,
}

#[derive(Clone, Copy, Debug)]
pub struct Prior {
    pub f0: f64,
    pub sigma: f64,
    pub f0_weight: f64,
    pub sigma_weight: f64,
}

/// The cost of Eq. 16 (plus the prior, if any) and its normal equations at `x`, over the
/// first `K` parameters (the rest of `jtj` and `jtr` is left zero).
pub fn evaluate<const K: usize>(
    setup: &Setup,
    frame: &SurfaceFrame,
    pixel: &Pixel,
    x: &Params,
) -> Evaluation {
    let at = AtParams::new(setup.model, frame, pixel.view, x);
    let mut dsum = 0.0;
    let (mut cross, mut resid2) = ([0.0; 3], [0.0; 3]);
    // Sums over lights of products of the gradients, upper triangles (see below).
    let mut sss = [[0.0; K]; K];
    let mut ssd = [[0.0; K]; K];
    let mut sdd = [[0.0; K]; K];
    let (mut vs, mut vd) = ([0.0; K], [0.0; K]);
    let (mut rs, mut rd) = ([[0.0; K]; 3], [[0.0; K]; 3]);
    for k in 0..pixel.len {
        let t = at.light(
            setup.model,
            pixel.light[k],
            pixel.half[k],
            pixel.view_half[k],
        );
        dsum += t.d * t.d;
        for c in 0..3 {
            let r = pixel.response[k][c] - t.s;
            resid2[c] += r * r;
            cross[c] += r * t.d;
            for p in 0..K {
                rs[c][p] += r * t.ds[p];
                rd[c][p] += r * t.dd[p];
            }
        }
        for p in 0..K {
            vs[p] += t.d * t.ds[p];
            vd[p] += t.d * t.dd[p];
            for q in p..K {
                sss[p][q] += t.ds[p] * t.ds[q];
                // Both orders of the mixed product: ssd[p][q] holds ds_p dd_q + dd_p ds_q.
                ssd[p][q] += t.ds[p] * t.dd[q] + t.dd[p] * t.ds[q];
                sdd[p][q] += t.dd[p] * t.dd[q];
            }
        }
    }
    let mut e = Evaluation {
        cost: 0.0,
        albedo: [0.0; 3],
        jtj: [[0.0; 4]; 4],
        jtr: [0.0; 4],
    };
    if dsum <= 1e-12 {
        // No light reaches this normal (as the reference: nothing explains the data).
        e.cost = resid2.iter().sum::<f64>() + 1.0;
        return e;
    }
    for c in 0..3 {
        let t = cross[c] / dsum;
        e.albedo[c] = t;
        e.cost += (resid2[c] - cross[c] * cross[c] / dsum).max(0.0);
        // Residuals r = (p - s) - d t; with the albedo held, dr = -(ds + t dd), and the
        // projection off d subtracts (vs + t vd)(vs + t vd)ᵀ / Σd².
        for p in 0..K {
            let up = vs[p] + t * vd[p];
            // Σ u r = -Σ (ds + t dd)((p - s) - d t).
            e.jtr[p] -= rs[c][p] - t * vs[p] + t * rd[c][p] - t * t * vd[p];
            for q in p..K {
                let uq = vs[q] + t * vd[q];
                e.jtj[p][q] += sss[p][q] + t * ssd[p][q] + t * t * sdd[p][q] - up * uq / dsum;
            }
        }
        let excess = ((t - 0.5).abs() - 0.5).max(0.0);
        if setup.albedo_penalty && excess > 0.0 {
            // The penalty's residual moves with the albedo:
            // dt = (Σ(p - s) dd - vs - 2 t vd) / Σd².
            e.cost += excess * excess;
            let sign = (t - 0.5).signum();
            let dt: [f64; K] =
                std::array::from_fn(|p| sign * (rd[c][p] - vs[p] - 2.0 * t * vd[p]) / dsum);
            for p in 0..K {
                e.jtr[p] += excess * dt[p];
                for q in p..K {
                    e.jtj[p][q] += dt[p] * dt[q];
                }
            }
        }
    }
    for p in 0..K {
        for q in 0..p {
            e.jtj[p][q] = e.jtj[q][p];
        }
    }
    if let Some(prior) = setup.prior.filter(|_| K == 4) {
        let rf = prior.f0_weight * (x[2] - prior.f0);
        let rs = prior.sigma_weight * (x[3] - prior.sigma);
        e.cost += rf * rf + rs * rs;
        e.jtr[2] += prior.f0_weight * rf;
        e.jtr[3] += prior.sigma_weight * rs;
        e.jtj[2][2] += prior.f0_weight * prior.f0_weight;
        e.jtj[3][3] += prior.sigma_weight * prior.sigma_weight;
    }
    e
}

/// Where a Levenberg–Marquardt fit ended.
#[derive(Clone, Copy, Debug)]
pub struct Minimum {
    pub x: Params,
    pub cost: f64,
    pub albedo: [f64; 3],
    pub evals: usize,
    /// False when it stopped at `max_evals` still making progress (a curved valley, as
    /// a narrow lobe makes, can take Gauss–Newton many short steps).
    pub converged: bool,
}

/// Box bounds of the parameters: slopes within ±20 (87° from the plane's normal).
pub const LOWER: Params = [-20.0, -20.0, F0_RANGE.0, SIGMA_RANGE.0];
pub const UPPER: Params = [20.0, 20.0, F0_RANGE.1, SIGMA_RANGE.1];

/// When a Levenberg–Marquardt fit stops: after an accepted step that lowered the cost by
/// less than `gain` (relative) or moved no parameter by more than `step`, after a
/// rejected one that was predicted to do no more, or after `max_evals` evaluations.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stop {
    pub gain: f64,
    pub step: f64,
    pub max_evals: usize,
}

impl Stop {
    /// Enough for one pixel's maps: a slope step of 1e-5 is 0.0006°, and a gain of 1e-4
    /// of the cost is a χ² change of about 0.004 at the noise (16 lights x 3 channels):
    /// far inside the parameters' own uncertainty. (Stopping at 1e-6 took a fifth more
    /// evaluations for the same maps: the tail zigzags along the F0/σ valley.) Up to 150
    /// evaluations: a narrow lobe's curved valley can take many short steps, and each
    /// is cheaper than handing the pixel to the simplex.
    pub const PIXEL: Stop = Stop {
        gain: 1e-4,
        step: 1e-5,
        max_evals: 150,
    };
    /// For costs that are summed and compared across candidates (§5.3's pooled lobe),
    /// where a loose stop makes the sum jagged.
    pub const TIGHT: Stop = Stop {
        gain: 1e-12,
        step: 1e-9,
        max_evals: 100,
    };
}

/// The largest step in each parameter per iteration.
pub(crate) const MAX_STEP: Params = [0.1, 0.1, 0.05, 0.1];

/// Minimise over the first `K` parameters (4: all; 2: the normal, F0 and σ held at
/// `x0`'s), Levenberg–Marquardt with Marquardt's diagonal scaling and Nielsen's damping
/// update, steps clamped to the bounds. Each iteration is one evaluation with its
/// Jacobian.
pub fn minimize<const K: usize>(
    setup: &Setup,
    frame: &SurfaceFrame,
    pixel: &Pixel,
    x0: Params,
    stop: Stop,
) -> Minimum {
    let max_evals = stop.max_evals;
    let clamp = |mut x: Params| {
        for k in 0..4 {
            x[k] = x[k].clamp(LOWER[k], UPPER[k]);
        }
        x
    };
    let mut x = clamp(x0);
    let mut e = evaluate::<K>(setup, frame, pixel, &x);
    let mut evals = 1;
    let mut lambda = 1e-3;
    let mut nu = 2.0;
    let mut converged = false;
    while evals < max_evals {
        let mut accepted = false;
        while evals < max_evals {
            let mut a = [[0.0; K]; K];
            let mut g = [0.0; K];
            for p in 0..K {
                a[p].copy_from_slice(&e.jtj[p][..K]);
                a[p][p] += lambda * e.jtj[p][p] + 1e-18;
                g[p] = -e.jtr[p];
            }
            let Some(step) = cholesky_solve(a, g) else {
                lambda *= 10.0;
                evals += 1;
                continue;
            };
            // Steps are kept within the start's basin, as the simplex's first moves are: a
            // full Gauss–Newton step in σ can jump from a broad lobe to a narrow one.
            let shrink = (0..K)
                .map(|k| MAX_STEP[k] / step[k].abs().max(1e-300))
                .fold(1.0, f64::min);
            let mut xn = x;
            for k in 0..K {
                xn[k] += shrink * step[k];
            }
            let bounded = clamp(xn);
            let clamped = bounded != xn;
            let xn = bounded;
            let en = evaluate::<K>(setup, frame, pixel, &xn);
            evals += 1;
            let moved = (0..K).map(|k| (xn[k] - x[k]).abs()).fold(0.0, f64::max);
            // The reduction the linearised model predicts (with cost = Σr², g = Jᵀr:
            // -2 gᵀd - dᵀJᵀJd).
            let d: [f64; K] = std::array::from_fn(|k| xn[k] - x[k]);
            let mut predicted = 0.0;
            for p in 0..K {
                predicted -= 2.0 * e.jtr[p] * d[p];
                for q in 0..K {
                    predicted -= d[p] * e.jtj[p][q] * d[q];
                }
            }
            if en.cost < e.cost {
                let gain = e.cost - en.cost;
                // Nielsen's update from the gain ratio ρ, the actual reduction over the
                // predicted one. It rejected a third fewer steps than dividing by 3.
                let rho = if predicted > 0.0 {
                    gain / predicted
                } else {
                    0.0
                };
                x = xn;
                e = en;
                lambda = (lambda * (1.0 / 3.0f64).max(1.0 - (2.0 * rho - 1.0).powi(3))).max(1e-9);
                nu = 2.0;
                accepted = gain > stop.gain * e.cost.max(1e-20) && moved > stop.step;
                break;
            }
            // A rejected step that would not have been progress had it been taken ends the
            // fit (MINPACK's test on the predicted reduction): a smaller one, with more
            // damping, promises less still. (Near a minimum the rounding rejects steps
            // that gain nothing, and raising the damping until it gave up took several
            // evaluations more.) Not where a bound cut the step short: more damping
            // turns the step, and it may get away from the bound.
            let promising =
                clamped || (predicted > stop.gain * e.cost.max(1e-20) && moved > stop.step);
            if !promising {
                break;
            }
            lambda *= nu;
            nu *= 2.0;
            if lambda > 1e8 {
                break;
            }
        }
        if !accepted {
            converged = true;
            break;
        }
    }
    Minimum {
        x,
        cost: e.cost,
        albedo: e.albedo,
        evals,
        converged,
    }
}

/// Solve a x = b for a symmetric positive definite `a`; None if it is not.
fn cholesky_solve<const K: usize>(a: [[f64; K]; K], b: [f64; K]) -> Option<[f64; K]> {
    let mut l = [[0.0; K]; K];
    for i in 0..K {
        for j in 0..=i {
            let sum = a[i][j] - (0..j).map(|k| l[i][k] * l[j][k]).sum::<f64>();
            if i == j {
                if sum <= 0.0 || !sum.is_finite() {
                    return None;
                }
                l[i][i] = sum.sqrt();
            } else {
                l[i][j] = sum / l[j][j];
            }
        }
    }
    let mut y = [0.0; K];
    for i in 0..K {
        let mut sum = b[i];
        for k in 0..i {
            sum -= l[i][k] * y[k];
        }
        y[i] = sum / l[i][i];
    }
    let mut x = [0.0; K];
    for i in (0..K).rev() {
        let mut sum = y[i];
        for k in i + 1..K {
            sum -= l[k][i] * x[k];
        }
        x[i] = sum / l[i][i];
    }
    Some(x)
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::fit::Problem;
    use crate::model::terms;

    /// Directions of the default rig's 16 LEDs from the patch centre (the kernels' tests
    /// share them).
    pub(crate) fn lights() -> Vec<DVec3> {
        reflectd_core::profile::Profile::embedded_default()
            .lights
            .leds
            .iter()
            .map(|l| l.position.normalize())
            .collect()
    }

    fn responses(
        model: Model,
        normal: DVec3,
        lights: &[DVec3],
        view: DVec3,
        gain: f64,
    ) -> Vec<f32> {
        lights
            .iter()
            .flat_map(|l| {
                let t = terms(model, normal, *l, view, 0.05, 0.25);
                [0.6, 0.4, 0.2].map(|a| ((a * t.diffuse + t.specular) * gain) as f32)
            })
            .collect()
    }

    #[test]
    fn the_cost_is_the_reference_cost() {
        let lights = lights();
        let view = DVec3::new(0.1, -0.05, 1.0).normalize();
        let frame = SurfaceFrame::new(DVec3::Z);
        for model in [Model::Paper, Model::Microfacet, Model::Ward] {
            let data = responses(
                model,
                DVec3::new(0.1, 0.2, 1.0).normalize(),
                &lights,
                view,
                1.01,
            );
            let obs = Observation {
                responses: &data,
                lights: &lights,
                view,
            };
            let mask = 0xffff & !(1 << 5);
            let pixel = Pixel::new(&obs, mask);
            let setup = Setup {
                model,
                albedo_penalty: true,
                prior: None,
            };
            let reference = Problem {
                model,
                obs: &obs,
                mask,
                albedo_penalty: true,
            };
            for x in [
                [0.05, 0.1, 0.04, 0.3],
                [0.3, -0.2, 0.2, 0.05],
                [0.0, 0.0, 0.0, 1.0],
            ] {
                let e = evaluate::<4>(&setup, &frame, &pixel, &x);
                let n = (x[0] * frame.t1 + x[1] * frame.t2 + frame.n).normalize();
                let (cost, albedo) = reference.cost(n, x[2], x[3]);
                assert!(
                    (e.cost - cost).abs() <= 1e-9 * cost.max(1e-9),
                    "{model:?} {x:?}: {} vs {cost}",
                    e.cost
                );
                for (fast, slow) in e.albedo.iter().zip(albedo) {
                    assert!((fast - slow).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        // Jᵀr is half the cost's gradient (the variable-projection gradient is exact).
        let lights = lights();
        let view = DVec3::new(-0.08, 0.04, 1.0).normalize();
        let frame = SurfaceFrame::new(DVec3::Z);
        for model in [Model::Paper, Model::Microfacet, Model::Ward] {
            // Gain 2.2 puts the red albedo at 1.3, where Eq. 16's penalty acts.
            let data = responses(
                model,
                DVec3::new(-0.1, 0.15, 1.0).normalize(),
                &lights,
                view,
                2.2,
            );
            let obs = Observation {
                responses: &data,
                lights: &lights,
                view,
            };
            let pixel = Pixel::new(&obs, 0xffff);
            let setup = Setup {
                model,
                albedo_penalty: true,
                prior: Some(Prior {
                    f0: 0.05,
                    sigma: 0.4,
                    f0_weight: 0.3,
                    sigma_weight: 0.2,
                }),
            };
            for x in [[0.05, 0.1, 0.04, 0.3], [-0.2, 0.3, 0.12, 0.15]] {
                let e = evaluate::<4>(&setup, &frame, &pixel, &x);
                for k in 0..4 {
                    let h = 1e-6;
                    let (mut up, mut down) = (x, x);
                    up[k] += h;
                    down[k] -= h;
                    let numeric = (evaluate::<4>(&setup, &frame, &pixel, &up).cost
                        - evaluate::<4>(&setup, &frame, &pixel, &down).cost)
                        / (2.0 * h);
                    let analytic = 2.0 * e.jtr[k];
                    assert!(
                        (numeric - analytic).abs() <= 1e-5 * numeric.abs().max(1e-3),
                        "{model:?} {x:?} parameter {k}: {analytic} vs {numeric}"
                    );
                }
            }
        }
    }

    #[test]
    fn fresnel_and_smith_derivatives() {
        let h = 1e-7;
        for (c, eta) in [(0.3, 1.5), (0.9, 1.2), (0.05, 1.01)] {
            let f_at = |c: f64, eta: f64| fresnel(c, eta, eta * eta - 1.0);
            let (f, dc, de) = f_at(c, eta);
            assert!(
                (f - crate::model::dielectric(c, ((eta - 1.0) / (eta + 1.0)).powi(2))).abs()
                    < 1e-12
            );
            let nc = (f_at(c + h, eta).0 - f_at(c - h, eta).0) / (2.0 * h);
            let ne = (f_at(c, eta + h).0 - f_at(c, eta - h).0) / (2.0 * h);
            assert!((dc - nc).abs() < 1e-6 * nc.abs().max(1.0), "{dc} {nc}");
            assert!((de - ne).abs() < 1e-6 * ne.abs().max(1.0), "{de} {ne}");
        }
        for (c, m) in [(0.3, 0.2), (0.1, 0.5), (0.5, 0.9)] {
            let g_at = |c: f64, m: f64| smith(c, 1.0 / m);
            let (g, dc, dm) = g_at(c, m);
            assert!((g - crate::model::smith_g1(c, m)).abs() < 1e-14);
            let nc = (g_at(c + h, m).0 - g_at(c - h, m).0) / (2.0 * h);
            let nm = (g_at(c, m + h).0 - g_at(c, m - h).0) / (2.0 * h);
            assert!((dc - nc).abs() < 1e-6 * nc.abs().max(1.0), "{dc} {nc}");
            assert!((dm - nm).abs() < 1e-6 * nm.abs().max(1.0), "{dm} {nm}");
        }
    }

    #[test]
    fn recovers_its_own_model_from_a_nearby_start() {
        let lights = lights();
        let view = DVec3::Z;
        let frame = SurfaceFrame::new(DVec3::Z);
        let truth = DVec3::new(0.12, -0.08, 1.0).normalize();
        for model in [Model::Paper, Model::Microfacet, Model::Ward] {
            let data: Vec<f32> = lights
                .iter()
                .flat_map(|l| {
                    let t = terms(model, truth, *l, view, 0.06, 0.3);
                    [0.6, 0.35, 0.15].map(|a| (a * t.diffuse + t.specular) as f32)
                })
                .collect();
            let obs = Observation {
                responses: &data,
                lights: &lights,
                view,
            };
            let pixel = Pixel::new(&obs, 0xffff);
            let setup = Setup {
                model,
                albedo_penalty: true,
                prior: None,
            };
            let m = minimize::<4>(&setup, &frame, &pixel, [0.1, -0.05, 0.05, 0.4], Stop::PIXEL);
            let n = (m.x[0] * frame.t1 + m.x[1] * frame.t2 + frame.n).normalize();
            assert!(
                n.angle_between(truth).to_degrees() < 1e-3,
                "{model:?} {m:?}"
            );
            assert!(
                (m.x[2] - 0.06).abs() < 1e-4 && (m.x[3] - 0.3).abs() < 1e-4,
                "{m:?}"
            );
            assert!(m.evals < 40, "{model:?}: {} evaluations", m.evals);
        }
    }
}
