//! The fast path's Levenberg–Marquardt fit, several pixels at once in f32 SIMD lanes: the
//! same cost, Jacobian and step rule as [`super::minimize`] (albedo eliminated by variable
//! projection, 4 x 4 normal equations over the normal's slopes, F0 and σ), one pixel per
//! lane. The vector width is chosen at run time by `pulp` ([`instruction_set`]): 16 lanes
//! with AVX-512, 8 with AVX2 + FMA, 4 with NEON, 1 on the portable fallback. The paper's
//! and the microfacet model are covered ([`supports`]); Ward stays on the f64 path.
//!
//! # Lane layout
//! A [`Batch`] holds each pixel's data in f32, pixel-major. The lockstep loop copies one
//! pixel into each lane of a structure-of-arrays buffer, `soa[q * lanes + lane]`, where
//! `q` is 0..3 for the view direction and then ten values per light (its direction, the
//! half vector, v·h, the three responses), so quantity `q` of every lane is one vector.
//! A light outside a pixel's mask is stored as the direction away from the camera with
//! zero response: it can light no normal that faces the camera, so it adds nothing to
//! any sum, and every pixel of a batch walks the same lights.
//!
//! # Masking
//! Every lane runs one evaluation per step: a fresh lane (a pixel just loaded) is
//! evaluated at its start, a stepping lane at its trial point. Each lane keeps its own
//! damping, evaluation count and state; lane-wise selects, never branches, apply the
//! accept and reject rules of [`super::minimize`], so a pixel's result does not depend on
//! which pixels share its vector, or when. A lane whose pixel has stopped (converged, at
//! its evaluation budget or out of damping) hands its result back and takes the next
//! pixel of the batch, so the vector stays full until the batch runs dry; then idle lanes
//! repeat a finished pixel's numbers, which nobody reads. Deciding what a stopped pixel
//! needs next (the simplex fallback, the shadow refit) is the caller's, in f64
//! (`fit::Accumulator::fit_some_pixels`).
//!
//! # Precision
//! f32 carries about 7 digits, so the sums are formed where nothing large cancels: the
//! residuals are computed explicitly in a second pass over the lights (not as
//! Σp² - (Σpd)²/Σd²), the Jacobian's columns are projected off the diffuse direction
//! before they are multiplied (not JᵀJ less a rank-one term), the half vector's angle to
//! the normal comes from the cross product (acos near 1 would quantise it to 0.02°), the
//! Fresnel term's g - c is (η² - 1) / (g + c), and the normal equations are solved after
//! scaling to a unit diagonal. Lobes below e^-40 of their peak are taken as zero (their
//! squares would leave f32's normal range).

use pulp::{Simd, WithSimd};

use super::{LOWER, MAX_STEP, Minimum, Params, Setup, Stop, UPPER};
use crate::model::Model;
use crate::observation::{LightMask, Observation, SurfaceFrame};

/// Values per light in a [`Batch`] and in the lane buffer: direction (3), half vector
/// (3), v·h, responses (3).
const PER_LIGHT: usize = 10;
/// Values before the first light: the view direction.
const VIEW: usize = 3;
/// The most lanes any instruction set gives (AVX-512's 16 f32).
const MAX_LANES: usize = 16;
/// A lobe below e^-LOBE_CUTOFF of its peak counts as zero (f32's normal range ends at
/// 1e-38; e^-40 is 4e-18, far below any response's noise).
const LOBE_CUTOFF: f32 = 40.0;

/// The instruction set the lanes run on, as chosen at run time.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct InstructionSet {
    /// "avx512", "avx2+fma", "neon" or "portable".
    pub name: &'static str,
    /// f32 lanes per vector: pixels fitted at once.
    pub lanes: usize,
}

struct Detect;

impl WithSimd for Detect {
    type Output = InstructionSet;

    #[inline(always)]
    fn with_simd<S: Simd>(self, _: S) -> InstructionSet {
        let ty = std::any::type_name::<S>();
        let name = match ty.rsplit("::").next().unwrap_or(ty) {
            "V4" => "avx512",
            "V3" => "avx2+fma",
            "Neon" => "neon",
            _ => "portable",
        };
        InstructionSet {
            name,
            lanes: S::F32_LANES,
        }
    }
}

/// What this CPU runs the lanes on.
pub fn instruction_set() -> InstructionSet {
    pulp::Arch::new().dispatch(Detect)
}

/// Whether the lanes cover `model` (the others keep the f64 fast path).
pub fn supports(model: Model) -> bool {
    matches!(model, Model::Paper | Model::Microfacet)
}

/// Pixels waiting for a lockstep fit, in f32: per pixel the view direction, then per
/// light its direction, half vector, v·h and responses (see the module doc).
#[derive(Clone, Debug)]
pub struct Batch {
    lights: usize,
    data: Vec<f32>,
    starts: Vec<Params>,
    /// Σ p² over each pixel's lights (what a cost is compared with).
    signals: Vec<f64>,
}

impl Batch {
    /// An empty batch of pixels with `lights` lights each.
    pub fn new(lights: usize) -> Batch {
        Batch::with_capacity(lights, 0)
    }

    /// [`Batch::new`], with room for `pixels` pixels.
    pub fn with_capacity(lights: usize, pixels: usize) -> Batch {
        Batch {
            lights,
            data: Vec::with_capacity(pixels * (VIEW + lights * PER_LIGHT)),
            starts: Vec::with_capacity(pixels),
            signals: Vec::with_capacity(pixels),
        }
    }

    fn stride(&self) -> usize {
        VIEW + self.lights * PER_LIGHT
    }

    pub fn len(&self) -> usize {
        self.starts.len()
    }

    pub fn is_empty(&self) -> bool {
        self.starts.is_empty()
    }

    /// Sum of the squared responses of pixel `i` over its lights.
    pub fn signal(&self, i: usize) -> f64 {
        self.signals[i]
    }

    /// Add a pixel: the lights of `obs` in `mask`, fitted from `start`.
    pub fn push(&mut self, obs: &Observation<'_>, mask: LightMask, start: Params) {
        let v = obs.view;
        self.data.extend([v.x, v.y, v.z].map(|c| c as f32));
        let mut signal = 0.0;
        for n in 0..self.lights {
            let used = n < obs.lights.len() && mask & (1 << n) != 0;
            if used {
                let l = obs.lights[n];
                let h = (l + v).normalize();
                let p = &obs.responses[n * 3..n * 3 + 3];
                signal += p.iter().map(|p| (*p as f64).powi(2)).sum::<f64>();
                self.data
                    .extend([l.x, l.y, l.z, h.x, h.y, h.z].map(|c| c as f32));
                self.data.push(v.dot(h).max(0.0) as f32);
                self.data.extend_from_slice(p);
            } else {
                self.data.extend(dark_light(v));
            }
        }
        self.starts.push(start);
        self.signals.push(signal);
    }
}

/// A light outside a pixel's mask, as a [`Batch`] stores it: away from the camera, dark
/// (no normal facing the camera sees it).
fn dark_light(view: glam::DVec3) -> [f32; PER_LIGHT] {
    let away = -view;
    let v = [away.x, away.y, away.z, view.x, view.y, view.z].map(|c| c as f32);
    [v[0], v[1], v[2], v[3], v[4], v[5], 1.0, 0.0, 0.0, 0.0]
}

/// Minimise every pixel of `batch` from its start (the f32 lanes' counterpart of
/// [`super::minimize`] over all four parameters), results in the batch's order.
///
/// Panics if `setup.model` is not one the lanes cover ([`supports`]).
pub fn minimize(setup: &Setup, frame: &SurfaceFrame, batch: &Batch, stop: Stop) -> Vec<Minimum> {
    lockstep(setup, frame, batch, stop, 4, None)
}

/// As [`minimize`] over the normal's two slopes only, F0 and σ held at each start's (the
/// counterpart of [`super::minimize`]`::<2>`: the §5.3 refits).
pub fn minimize_normal(
    setup: &Setup,
    frame: &SurfaceFrame,
    batch: &Batch,
    stop: Stop,
) -> Vec<Minimum> {
    lockstep(setup, frame, batch, stop, 2, None)
}

/// As [`minimize_normal`], each pixel stopping (as converged) once its cost is at most
/// `enough[i]`, from its start on: what a question of "can the held lobe explain this
/// pixel this well?" needs, and no more.
///
/// Panics as [`minimize`], or if `enough` is not one value per pixel of `batch`.
pub fn minimize_normal_until(
    setup: &Setup,
    frame: &SurfaceFrame,
    batch: &Batch,
    stop: Stop,
    enough: &[f64],
) -> Vec<Minimum> {
    assert_eq!(enough.len(), batch.len(), "one cost per pixel");
    lockstep(setup, frame, batch, stop, 2, Some(enough))
}

/// Eq. 16's cost (with `setup`'s penalty and prior), the albedo and every light's diffuse
/// factor and specular response at one point per pixel of `batch` (where its fit stopped):
/// what a fit reports besides its parameters, from one more evaluation in the lanes
/// instead of one in f64 per pixel.
///
/// Panics as [`minimize`], or if `points` is not one point per pixel of `batch`.
pub fn evaluate_at(
    setup: &Setup,
    frame: &SurfaceFrame,
    batch: &Batch,
    points: &[Params],
) -> Evaluated {
    assert!(
        supports(setup.model),
        "{:?} has no lane kernel",
        setup.model
    );
    assert_eq!(points.len(), batch.len(), "one point per pixel");
    pulp::Arch::new().dispatch(EvaluateAt {
        setup,
        frame,
        batch,
        points,
    })
}

/// [`evaluate_at`]'s values, in the batch's order.
#[derive(Clone, Debug)]
pub struct Evaluated {
    lights: usize,
    costs: Vec<f64>,
    albedos: Vec<[f64; 3]>,
    /// Each pixel's lights' (diffuse factor, specular response), pixel-major.
    terms: Vec<[f32; 2]>,
}

impl Evaluated {
    /// Pixel `i`'s values.
    pub fn get(&self, i: usize) -> EvaluatedAt<'_> {
        EvaluatedAt {
            cost: self.costs[i],
            albedo: self.albedos[i],
            terms: &self.terms[i * self.lights..(i + 1) * self.lights],
        }
    }
}

/// One pixel's [`Evaluated`] values.
#[derive(Clone, Copy, Debug)]
pub struct EvaluatedAt<'a> {
    pub cost: f64,
    pub albedo: [f64; 3],
    /// (diffuse factor, specular response) per light of the batch: zero for a light
    /// outside the pixel's mask or behind its normal.
    pub terms: &'a [[f32; 2]],
}

struct EvaluateAt<'a> {
    setup: &'a Setup,
    frame: &'a SurfaceFrame,
    batch: &'a Batch,
    points: &'a [Params],
}

impl WithSimd for EvaluateAt<'_> {
    type Output = Evaluated;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Evaluated {
        let EvaluateAt {
            setup,
            frame,
            batch,
            points,
        } = self;
        let lanes = S::F32_LANES;
        let (lights, count) = (batch.lights, batch.len());
        let frame = Frame::new(simd, frame);
        let mut soa = vec![0.0f32; batch.stride() * lanes];
        let mut scratch = vec![simd.splat_f32s(0.0); lights * SCRATCH];
        let mut out = Evaluated {
            lights,
            costs: Vec::with_capacity(count),
            albedos: Vec::with_capacity(count),
            terms: Vec::with_capacity(count * lights),
        };
        for first in (0..count).step_by(lanes) {
            let filled = lanes.min(count - first);
            let mut x = [F::splat(simd, 0.0); 4];
            for j in 0..lanes {
                // Lanes past the batch's end repeat its last pixel; nobody reads them.
                let i = first + j.min(filled - 1);
                load_lane(batch, i, &points[i], j, &mut soa, &mut x);
            }
            let soa_v = S::as_simd_f32s(&soa).0;
            // No free parameter: the terms alone, no derivatives.
            let e = evaluate::<S, 0>(setup, &frame, soa_v, lights, &x, &mut scratch);
            for j in 0..filled {
                out.costs.push(lane(e.cost, j) as f64);
                out.albedos.push([
                    lane(e.albedo[0], j) as f64,
                    lane(e.albedo[1], j) as f64,
                    lane(e.albedo[2], j) as f64,
                ]);
                for k in 0..lights {
                    let at = |q: usize| lanes_of::<f32>(&scratch[k * SCRATCH + q])[j];
                    out.terms.push([at(0), at(1)]);
                }
            }
        }
        out
    }
}

/// One pixel's Eq. 16 cost (with `setup`'s penalty and prior) at any parameters, its
/// lights in the lanes: for the simplex, which evaluates one pixel hundreds of times.
#[derive(Clone, Debug)]
pub struct PixelCost {
    arch: pulp::Arch,
    setup: Setup,
    frame: SurfaceFrame,
    view: [f32; 3],
    /// The pixel's lights, padded with dark ones (as a [`Batch`] stores a light outside
    /// the mask) to a multiple of any vector's lanes.
    lights: usize,
    /// Quantity-major: `data[q * lights + k]` is value `q` of light `k`, in a [`Batch`]'s
    /// per-light order.
    data: Vec<f32>,
    /// Each light's (d, s) between the two passes.
    scratch: Vec<f32>,
}

impl PixelCost {
    /// Panics as [`minimize`].
    pub fn new(
        setup: &Setup,
        frame: &SurfaceFrame,
        obs: &Observation<'_>,
        mask: LightMask,
    ) -> PixelCost {
        assert!(
            supports(setup.model),
            "{:?} has no lane kernel",
            setup.model
        );
        let mut batch = Batch::new(obs.lights.len());
        batch.push(obs, mask, [0.0; 4]);
        let lights = obs.lights.len().div_ceil(MAX_LANES).max(1) * MAX_LANES;
        let dark = dark_light(obs.view);
        let mut data = vec![0.0f32; PER_LIGHT * lights];
        for k in 0..lights {
            let values = match k < obs.lights.len() {
                true => &batch.data[VIEW + k * PER_LIGHT..VIEW + (k + 1) * PER_LIGHT],
                false => &dark[..],
            };
            for (q, value) in values.iter().enumerate() {
                data[q * lights + k] = *value;
            }
        }
        PixelCost {
            arch: pulp::Arch::new(),
            setup: *setup,
            frame: *frame,
            view: [batch.data[0], batch.data[1], batch.data[2]],
            lights,
            data,
            scratch: vec![0.0; 2 * lights],
        }
    }

    /// The cost at `x` (slopes, F0, σ; within the parameters' bounds).
    pub fn cost(&mut self, x: &[f64; 4]) -> f64 {
        self.arch.dispatch(CostAt { pixel: self, x })
    }
}

struct CostAt<'a> {
    pixel: &'a mut PixelCost,
    x: &'a [f64; 4],
}

impl WithSimd for CostAt<'_> {
    type Output = f64;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> f64 {
        let CostAt { pixel, x: params } = self;
        let (setup, lights) = (pixel.setup, pixel.lights);
        let splat = |v: f32| F::splat(simd, v);
        let frame = Frame::new(simd, &pixel.frame);
        let view = pixel.view.map(splat);
        let x = [
            splat(params[0] as f32),
            splat(params[1] as f32),
            splat(params[2] as f32),
            splat(params[3] as f32),
        ];
        let at = AtParams::new(setup.model, &frame, &view, &x);
        let data = S::as_simd_f32s(&pixel.data).0;
        let scratch = S::as_mut_simd_f32s(&mut pixel.scratch).0;
        let vectors = lights / S::F32_LANES;
        let f = |v: S::f32s| F { simd, v };
        let v = |q: usize, g: usize| f(data[q * vectors + g]);
        let zero = splat(0.0);
        // Pass 1, as `evaluate`'s: the terms, Σd² and Σ(p - s)d, over the lanes' lights.
        let (mut dsum, mut cross, mut raw2) = (zero, [zero; 3], [zero; 3]);
        for g in 0..vectors {
            let l = [v(0, g), v(1, g), v(2, g)];
            let h = [v(3, g), v(4, g), v(5, g)];
            let t = at.light(setup.model, &l, &h, v(6, g));
            dsum = t.d.mul_add(t.d, dsum);
            for c in 0..3 {
                let r = v(7 + c, g) - t.s;
                cross[c] = r.mul_add(t.d, cross[c]);
                raw2[c] = r.mul_add(r, raw2[c]);
            }
            scratch[2 * g] = t.d.v;
            scratch[2 * g + 1] = t.s.v;
        }
        let sum = |v: F<S>| simd.reduce_sum_f32s(v.v);
        let dsum = sum(dsum);
        if dsum <= 1e-12 {
            // No light reaches the normal (as `evaluate`: nothing explains the data).
            return (sum(raw2[0]) + sum(raw2[1]) + sum(raw2[2])) as f64 + 1.0;
        }
        let albedo = cross.map(|c| sum(c) / dsum);
        // Pass 2: the residuals with the albedo held.
        let mut cost = zero;
        for g in 0..vectors {
            let (d, s) = (f(scratch[2 * g]), f(scratch[2 * g + 1]));
            for (c, t) in albedo.iter().enumerate() {
                let r = v(7 + c, g) - s - d * splat(*t);
                cost = r.mul_add(r, cost);
            }
        }
        let mut cost = sum(cost) as f64;
        if setup.albedo_penalty {
            for t in albedo {
                let excess = ((t - 0.5).abs() - 0.5).max(0.0) as f64;
                cost += excess * excess;
            }
        }
        if let Some(prior) = setup.prior {
            let rf = prior.f0_weight * (params[2] - prior.f0);
            let rs = prior.sigma_weight * (params[3] - prior.sigma);
            cost += rf * rf + rs * rs;
        }
        cost
    }
}

fn lockstep(
    setup: &Setup,
    frame: &SurfaceFrame,
    batch: &Batch,
    stop: Stop,
    free: usize,
    enough: Option<&[f64]>,
) -> Vec<Minimum> {
    assert!(
        supports(setup.model),
        "{:?} has no lane kernel",
        setup.model
    );
    // A loop of its own for each count of free parameters (a dispatch each): a refit's
    // two build only their corner of the normal equations.
    match free {
        2 => pulp::Arch::new().dispatch(Lockstep::<2> {
            setup,
            frame,
            batch,
            stop,
            enough,
        }),
        _ => pulp::Arch::new().dispatch(Lockstep::<4> {
            setup,
            frame,
            batch,
            stop,
            enough,
        }),
    }
}

/// The parameters that move: the first `FREE` of (slope a, slope b, F0, σ).
struct Lockstep<'a, const FREE: usize> {
    setup: &'a Setup,
    frame: &'a SurfaceFrame,
    batch: &'a Batch,
    stop: Stop,
    /// Per pixel, a cost low enough to stop at (None: none is).
    enough: Option<&'a [f64]>,
}

impl<const FREE: usize> WithSimd for Lockstep<'_, FREE> {
    type Output = Vec<Minimum>;

    #[inline(always)]
    fn with_simd<S: Simd>(self, simd: S) -> Vec<Minimum> {
        run::<S, FREE>(simd, &self)
    }
}

// ---------------------------------------------------------------------------------------
// Lane arithmetic: thin wrappers so that the kernel reads as the scalar one does.

#[derive(Clone, Copy)]
struct F<S: Simd> {
    simd: S,
    v: S::f32s,
}

#[derive(Clone, Copy)]
struct M<S: Simd> {
    simd: S,
    m: S::m32s,
}

impl<S: Simd> F<S> {
    #[inline(always)]
    fn splat(simd: S, x: f32) -> Self {
        F {
            simd,
            v: simd.splat_f32s(x),
        }
    }
    #[inline(always)]
    fn of(&self, v: S::f32s) -> Self {
        F { simd: self.simd, v }
    }
    #[inline(always)]
    fn c(&self, x: f32) -> Self {
        F::splat(self.simd, x)
    }
    /// self * b + c, fused where the CPU can.
    #[inline(always)]
    fn mul_add(self, b: Self, c: Self) -> Self {
        self.of(self.simd.mul_add_e_f32s(self.v, b.v, c.v))
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        self.of(self.simd.sqrt_f32s(self.v))
    }
    #[inline(always)]
    fn abs(self) -> Self {
        self.of(self.simd.abs_f32s(self.v))
    }
    #[inline(always)]
    fn min(self, b: Self) -> Self {
        self.of(self.simd.min_f32s(self.v, b.v))
    }
    #[inline(always)]
    fn max(self, b: Self) -> Self {
        self.of(self.simd.max_f32s(self.v, b.v))
    }
    #[inline(always)]
    fn clamp(self, lo: f32, hi: f32) -> Self {
        self.max(self.c(lo)).min(self.c(hi))
    }
    #[inline(always)]
    fn recip(self) -> Self {
        self.c(1.0) / self
    }
    #[inline(always)]
    fn lt(self, b: Self) -> M<S> {
        M {
            simd: self.simd,
            m: self.simd.less_than_f32s(self.v, b.v),
        }
    }
    #[inline(always)]
    fn gt(self, b: Self) -> M<S> {
        b.lt(self)
    }
    #[inline(always)]
    fn le(self, b: Self) -> M<S> {
        M {
            simd: self.simd,
            m: self.simd.less_than_or_equal_f32s(self.v, b.v),
        }
    }
    #[inline(always)]
    fn ge(self, b: Self) -> M<S> {
        b.le(self)
    }
    /// e^self (Cephes' expf: 2^n times a degree-7 polynomial, relative error ~1e-7).
    #[inline(always)]
    fn exp(self) -> Self {
        let simd = self.simd;
        let x = self.clamp(-87.3, 88.3);
        // Adding 1.5 * 2^23 rounds x log2(e) to an integer held in the mantissa's low bits.
        let magic = self.c(12_582_912.0);
        let t = x.mul_add(self.c(std::f32::consts::LOG2_E), magic);
        let n = t - magic;
        let r = n.mul_add(self.c(-0.693_359_4), x);
        let r = n.mul_add(self.c(2.121_944_4e-4), r);
        let p = r
            .mul_add(self.c(1.987_569_1e-4), self.c(1.398_199_9e-3))
            .mul_add(r, self.c(8.333_452e-3))
            .mul_add(r, self.c(4.166_579_6e-2))
            .mul_add(r, self.c(1.666_666_5e-1))
            .mul_add(r, self.c(0.5));
        let y = p.mul_add(r * r, r) + self.c(1.0);
        // 2^n: n + 127 in the exponent field.
        let bits = simd.transmute_u32s_f32s(t.v);
        let biased = simd.add_u32s(
            simd.sub_u32s(bits, simd.splat_u32s(0x4B40_0000)),
            simd.splat_u32s(127),
        );
        let scale =
            simd.transmute_f32s_u32s(simd.wrapping_dyn_shl_u32s(biased, simd.splat_u32s(23)));
        y * self.of(scale)
    }
}

impl<S: Simd> std::ops::Add for F<S> {
    type Output = Self;
    #[inline(always)]
    fn add(self, b: Self) -> Self {
        self.of(self.simd.add_f32s(self.v, b.v))
    }
}
impl<S: Simd> std::ops::Sub for F<S> {
    type Output = Self;
    #[inline(always)]
    fn sub(self, b: Self) -> Self {
        self.of(self.simd.sub_f32s(self.v, b.v))
    }
}
impl<S: Simd> std::ops::Mul for F<S> {
    type Output = Self;
    #[inline(always)]
    fn mul(self, b: Self) -> Self {
        self.of(self.simd.mul_f32s(self.v, b.v))
    }
}
impl<S: Simd> std::ops::Div for F<S> {
    type Output = Self;
    #[inline(always)]
    fn div(self, b: Self) -> Self {
        self.of(self.simd.div_f32s(self.v, b.v))
    }
}
impl<S: Simd> std::ops::Neg for F<S> {
    type Output = Self;
    #[inline(always)]
    fn neg(self) -> Self {
        self.of(self.simd.xor_f32s(self.v, self.simd.splat_f32s(-0.0)))
    }
}
impl<S: Simd> std::ops::AddAssign for F<S> {
    #[inline(always)]
    fn add_assign(&mut self, b: Self) {
        *self = *self + b;
    }
}
impl<S: Simd> std::ops::SubAssign for F<S> {
    #[inline(always)]
    fn sub_assign(&mut self, b: Self) {
        *self = *self - b;
    }
}

impl<S: Simd> M<S> {
    /// `yes` where the mask is set, `no` elsewhere.
    #[inline(always)]
    fn select(self, yes: F<S>, no: F<S>) -> F<S> {
        yes.of(self.simd.select_f32s(self.m, yes.v, no.v))
    }
    /// `yes` where set, 0 elsewhere.
    #[inline(always)]
    fn or_zero(self, yes: F<S>) -> F<S> {
        self.select(yes, yes.c(0.0))
    }
    #[inline(always)]
    fn bits(self) -> u32 {
        let simd = self.simd;
        let u = simd.select_u32s(self.m, simd.splat_u32s(1), simd.splat_u32s(0));
        lanes_of::<u32>(&u)
            .iter()
            .enumerate()
            .fold(0, |bits, (j, x)| bits | (((*x != 0) as u32) << j))
    }
    #[inline(always)]
    fn from_bits(simd: S, bits: u32) -> Self {
        let mut u = simd.splat_u32s(0);
        for (j, x) in lanes_of_mut::<u32>(&mut u).iter_mut().enumerate() {
            *x = if bits & (1 << j) != 0 { u32::MAX } else { 0 };
        }
        M {
            simd,
            m: simd.equal_u32s(u, simd.splat_u32s(u32::MAX)),
        }
    }
}

impl<S: Simd> std::ops::BitAnd for M<S> {
    type Output = Self;
    #[inline(always)]
    fn bitand(self, b: Self) -> Self {
        M {
            simd: self.simd,
            m: self.simd.and_m32s(self.m, b.m),
        }
    }
}
impl<S: Simd> std::ops::BitOr for M<S> {
    type Output = Self;
    #[inline(always)]
    fn bitor(self, b: Self) -> Self {
        M {
            simd: self.simd,
            m: self.simd.or_m32s(self.m, b.m),
        }
    }
}
impl<S: Simd> std::ops::Not for M<S> {
    type Output = Self;
    #[inline(always)]
    fn not(self) -> Self {
        M {
            simd: self.simd,
            m: self.simd.not_m32s(self.m),
        }
    }
}

/// A vector's lanes as a slice.
#[inline(always)]
fn lanes_of<T: pulp::bytemuck::Pod>(v: &impl pulp::bytemuck::Pod) -> &[T] {
    pulp::bytemuck::cast_slice(std::slice::from_ref(v))
}

#[inline(always)]
fn lanes_of_mut<T: pulp::bytemuck::Pod>(v: &mut impl pulp::bytemuck::Pod) -> &mut [T] {
    pulp::bytemuck::cast_slice_mut(std::slice::from_mut(v))
}

#[inline(always)]
fn lane<S: Simd>(v: F<S>, j: usize) -> f32 {
    lanes_of::<f32>(&v.v)[j]
}

#[inline(always)]
fn set_lane<S: Simd>(v: &mut F<S>, j: usize, x: f32) {
    lanes_of_mut::<f32>(&mut v.v)[j] = x;
}

type V3<S> = [F<S>; 3];

#[inline(always)]
fn dot<S: Simd>(a: &V3<S>, b: &V3<S>) -> F<S> {
    a[0].mul_add(b[0], a[1].mul_add(b[1], a[2] * b[2]))
}

/// The unit normal n = m / |m|'s derivative along a tangent t of m: (t - n (n . t)) / |m|.
#[inline(always)]
fn normal_derivative<S: Simd>(n: &V3<S>, t: &V3<S>, inv_len: F<S>) -> V3<S> {
    let along = dot(n, t);
    [
        (t[0] - n[0] * along) * inv_len,
        (t[1] - n[1] * along) * inv_len,
        (t[2] - n[2] * along) * inv_len,
    ]
}

#[inline(always)]
fn cross<S: Simd>(a: &V3<S>, b: &V3<S>) -> V3<S> {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// atan2(y, x) for y ≥ 0 (the angle between two vectors from their sine and cosine): one
/// division into [-tan π/8, tan π/8], then Cephes' atanf polynomial.
#[inline(always)]
fn angle<S: Simd>(y: F<S>, x: F<S>) -> F<S> {
    let low = y.le(x * x.c(0.414_213_57));
    let mid = y.le(x * x.c(2.414_213_7));
    let num = low.select(y, mid.select(y - x, -x));
    let den = low.select(x, mid.select(y + x, y));
    let offset = low.select(
        x.c(0.0),
        mid.select(
            x.c(std::f32::consts::FRAC_PI_4),
            x.c(std::f32::consts::FRAC_PI_2),
        ),
    );
    let z = num / den;
    let z2 = z * z;
    let p = z2
        .mul_add(z.c(8.053_744_5e-2), z.c(-1.387_768_6e-1))
        .mul_add(z2, z.c(1.997_771_1e-1))
        .mul_add(z2, z.c(-3.333_295e-1));
    offset + (p * z2).mul_add(z, z)
}

// ---------------------------------------------------------------------------------------
// The model's terms in lanes (the same formulas as the f64 kernel's `AtParams`).

/// The unpolarised dielectric Fresnel reflectance at cosine `c` and its derivatives in
/// `c` and η (as the f64 kernel's `fresnel`, with g - c as (η² - 1)/(g + c)).
#[inline(always)]
fn fresnel<S: Simd>(c: F<S>, eta: F<S>, eta2m1: F<S>) -> (F<S>, F<S>, F<S>) {
    let one = c.c(1.0);
    let two = c.c(2.0);
    let c = c.clamp(0.0, 1.0);
    let g = c.mul_add(c, eta2m1).sqrt();
    let inv_g = g.recip();
    let gp = g + c;
    let inv_gp = gp.recip();
    let gm = eta2m1 * inv_gp;
    let a = gm * inv_gp;
    let num = c.mul_add(gp, -one);
    let den = c.mul_add(gm, one);
    let inv_den = den.recip();
    let b = num * inv_den;
    let b2p1 = b.mul_add(b, one);
    let f = c.c(0.5) * a * a * b2p1;
    let da_dc = -two * a * inv_g;
    let da_de = two * c * eta * inv_g * inv_gp * inv_gp;
    let k = (c * c).mul_add(inv_g, g);
    let inv_den2 = inv_den * inv_den;
    let db_dc = ((k + two * c) * den - num * (k - two * c)) * inv_den2;
    let db_de = c * eta * inv_g * (den - num) * inv_den2;
    let (wa, wb) = (a * b2p1, a * a * b);
    (
        f,
        wa.mul_add(da_dc, wb * db_dc),
        wa.mul_add(da_de, wb * db_de),
    )
}

/// Smith G1 (Walter et al.'s rational approximation) and its derivatives in the cosine
/// and in the roughness, given 1/m.
#[inline(always)]
fn smith<S: Simd>(c: F<S>, inv_m: F<S>) -> (F<S>, F<S>, F<S>) {
    let one = c.c(1.0);
    let s2 = one - c * c;
    let sin = s2.max(c.c(1e-30)).sqrt();
    let inv_sin = sin.recip();
    let a = c * inv_m * inv_sin;
    let curved = s2.gt(c.c(0.0)) & a.lt(c.c(1.6));
    let num = a * a.mul_add(c.c(2.181), c.c(3.535));
    let den = a.mul_add(a.mul_add(c.c(2.577), c.c(2.276)), one);
    let inv_den = den.recip();
    let dg_da = (a.mul_add(c.c(4.362), c.c(3.535)) * den - num * a.mul_add(c.c(5.154), c.c(2.276)))
        * inv_den
        * inv_den;
    (
        curved.select(num * inv_den, one),
        curved.or_zero(dg_da * inv_m * inv_sin * inv_sin * inv_sin),
        curved.or_zero(-dg_da * a * inv_m),
    )
}

/// What a model needs per evaluation, the same for every light.
struct AtParams<S: Simd> {
    n: V3<S>,
    dn: [V3<S>; 2],
    cos_v: F<S>,
    inv_cos_v: F<S>,
    dcos_v: [F<S>; 2],
    f0: F<S>,
    inv_sigma: F<S>,
    inv_transmit: F<S>,
    lobe_scale: F<S>,
    eta: F<S>,
    eta2m1: F<S>,
    deta: F<S>,
    fv: (F<S>, F<S>, F<S>),
    gv: (F<S>, F<S>, F<S>),
}

/// The surface frame's vectors, splatted.
struct Frame<S: Simd> {
    t1: V3<S>,
    t2: V3<S>,
    n: V3<S>,
}

impl<S: Simd> Frame<S> {
    #[inline(always)]
    fn new(simd: S, frame: &SurfaceFrame) -> Self {
        let v = |d: glam::DVec3| [d.x, d.y, d.z].map(|c| F::splat(simd, c as f32));
        Frame {
            t1: v(frame.t1),
            t2: v(frame.t2),
            n: v(frame.n),
        }
    }
}

impl<S: Simd> AtParams<S> {
    #[inline(always)]
    fn new(model: Model, frame: &Frame<S>, view: &V3<S>, x: &[F<S>; 4]) -> Self {
        // No `from_fn` or `map` here: the compiler left their closures out of line, where
        // they lose the vector instructions (every lane operation a call: measured at 7 %
        // of a paper-size reconstruction's time).
        let (t1, t2) = (&frame.t1, &frame.t2);
        let m: V3<S> = [
            x[0].mul_add(t1[0], x[1].mul_add(t2[0], frame.n[0])),
            x[0].mul_add(t1[1], x[1].mul_add(t2[1], frame.n[1])),
            x[0].mul_add(t1[2], x[1].mul_add(t2[2], frame.n[2])),
        ];
        let inv_len = dot(&m, &m).sqrt().recip();
        let n = [m[0] * inv_len, m[1] * inv_len, m[2] * inv_len];
        let dn = [
            normal_derivative(&n, &frame.t1, inv_len),
            normal_derivative(&n, &frame.t2, inv_len),
        ];
        let cos_v = dot(&n, view);
        let inv_cos_v = cos_v.recip();
        let dcos_v = [dot(view, &dn[0]), dot(view, &dn[1])];
        let f0 = x[2];
        let one = f0.c(1.0);
        let inv_sigma = x[3].recip();
        let mut at = AtParams {
            n,
            dn,
            cos_v,
            inv_cos_v,
            dcos_v,
            f0,
            inv_sigma,
            inv_transmit: (one - f0).recip(),
            lobe_scale: f0.c(0.25) * inv_sigma * inv_sigma * inv_cos_v,
            eta: one,
            eta2m1: f0.c(0.0),
            deta: f0.c(0.0),
            fv: (f0.c(0.0), f0.c(0.0), f0.c(0.0)),
            gv: (one, f0.c(0.0), f0.c(0.0)),
        };
        if model == Model::Microfacet {
            let r = f0.clamp(1e-10, 0.999_999).sqrt();
            let inv_omr = (one - r).recip();
            at.eta = (one + r) * inv_omr;
            // η² - 1 = 4r / (1 - r)², without the cancellation near η = 1.
            at.eta2m1 = f0.c(4.0) * r * inv_omr * inv_omr;
            at.deta = inv_omr * inv_omr / r;
            at.fv = fresnel(cos_v, at.eta, at.eta2m1);
            at.gv = smith(cos_v, inv_sigma);
            at.lobe_scale = f0.c(0.25 * std::f32::consts::PI) * inv_cos_v;
        }
        at
    }

    /// One light's diffuse factor d and specular response s, with their gradients in
    /// (a, b, F0, σ): (d, s, dd[..3], ds) (dd in σ is zero).
    #[inline(always)]
    fn light(&self, model: Model, l: &V3<S>, h: &V3<S>, view_half: F<S>) -> LightTerms<S> {
        let zero = view_half.c(0.0);
        let one = view_half.c(1.0);
        let two = view_half.c(2.0);
        let cos_l = dot(&self.n, l);
        let cos_v = self.cos_v;
        let lit = cos_l.gt(zero) & cos_v.gt(zero);
        let dn = &self.dn;
        let dcos_l = [dot(l, &dn[0]), dot(l, &dn[1])];
        let cos_h = dot(&self.n, h).clamp(-1.0, 1.0);
        let dcos_h = [dot(h, &dn[0]), dot(h, &dn[1])];
        let nh = cross(&self.n, h);
        let sin2 = dot(&nh, &nh);
        let (f0, inv_sigma) = (self.f0, self.inv_sigma);
        let (d, d_l, d_v, d_f0);
        let (s, s_l, s_v, s_h, s_f0, s_sigma);
        match model {
            Model::Microfacet => {
                let (fl, fl_c, fl_e) = fresnel(cos_l, self.eta, self.eta2m1);
                let (fv, fv_c, fv_e) = self.fv;
                let t = self.inv_transmit;
                let shade = (one - fl) * (one - fv) * t;
                d = shade * cos_l;
                d_l = (one - fv) * t * ((one - fl) - cos_l * fl_c);
                d_v = -(one - fl) * fv_c * t * cos_l;
                d_f0 = cos_l
                    * (shade * t
                        - fl_e * self.deta * (one - fv) * t
                        - (one - fl) * fv_e * self.deta * t);
                let c2 = cos_h * cos_h;
                let inv_m2 = inv_sigma * inv_sigma;
                let lobe = cos_h.gt(zero) & (sin2 * inv_m2).lt(c2 * c2.c(LOBE_CUTOFF)) & lit;
                let (fh, _, fh_e) = fresnel(view_half, self.eta, self.eta2m1);
                let (gl, gl_c, gl_m) = smith(cos_l, inv_sigma);
                let (gv, gv_c, gv_m) = self.gv;
                let inv_cos_h = lobe.select(cos_h, one).recip();
                let inv_c2 = inv_cos_h * inv_cos_h;
                let tan2 = sin2 * inv_c2;
                // π D / (4 cos_v): the specular response without F and G.
                let base = (-(tan2 * inv_m2)).exp()
                    * inv_m2
                    * inv_c2
                    * inv_c2
                    * one.c(std::f32::consts::FRAC_1_PI)
                    * self.lobe_scale;
                let sp = base * fh * gl * gv;
                s = lobe.or_zero(sp);
                s_h =
                    lobe.or_zero(sp * (two * inv_cos_h * inv_c2 * inv_m2 - one.c(4.0) * inv_cos_h));
                s_l = lobe.or_zero(base * fh * gv * gl_c);
                s_v = lobe.or_zero(base * fh * gl * (gv_c - gv * self.inv_cos_v));
                s_sigma = lobe.or_zero(
                    sp * inv_sigma * (two * tan2 * inv_m2 - two)
                        + base * fh * (gl_m * gv + gl * gv_m),
                );
                s_f0 = lobe.or_zero(base * gl * gv * fh_e * self.deta);
            }
            _ => {
                // The paper's model.
                d = (one - f0) * cos_l;
                (d_l, d_v, d_f0) = (one - f0, zero, -cos_l);
                let sin = sin2.sqrt();
                let alpha = angle(sin, cos_h);
                let x = alpha * inv_sigma;
                let x2 = x * x;
                let lobe = x2
                    .lt(x.c(LOBE_CUTOFF))
                    .or_zero((-x2).exp() * self.lobe_scale);
                s = f0 * lobe;
                s_f0 = lobe;
                s_sigma = s * inv_sigma * (two * x2 - two);
                s_v = -s * self.inv_cos_v;
                s_l = zero;
                let alpha_over_sin = sin
                    .gt(sin.c(1e-12))
                    .select(alpha / sin.max(sin.c(1e-30)), one);
                s_h = s * two * alpha_over_sin * inv_sigma * inv_sigma;
            }
        }
        let dv = self.dcos_v;
        LightTerms {
            d: lit.or_zero(d),
            s: lit.or_zero(s),
            dd: [
                lit.or_zero(d_l.mul_add(dcos_l[0], d_v * dv[0])),
                lit.or_zero(d_l.mul_add(dcos_l[1], d_v * dv[1])),
                lit.or_zero(d_f0),
            ],
            ds: [
                lit.or_zero(s_h.mul_add(dcos_h[0], s_l.mul_add(dcos_l[0], s_v * dv[0]))),
                lit.or_zero(s_h.mul_add(dcos_h[1], s_l.mul_add(dcos_l[1], s_v * dv[1]))),
                lit.or_zero(s_f0),
                lit.or_zero(s_sigma),
            ],
        }
    }
}

struct LightTerms<S: Simd> {
    d: F<S>,
    s: F<S>,
    dd: [F<S>; 3],
    ds: [F<S>; 4],
}

/// The index of (p, q), p ≤ q, in a symmetric 4 x 4 matrix's upper triangle.
const fn sym(p: usize, q: usize) -> usize {
    let (p, q) = if p <= q { (p, q) } else { (q, p) };
    [[0, 1, 2, 3], [1, 4, 5, 6], [2, 5, 7, 8], [3, 6, 8, 9]][p][q]
}

/// The cost, albedo and normal equations at one point per lane.
#[derive(Clone, Copy)]
struct Evaluation<S: Simd> {
    cost: F<S>,
    albedo: [F<S>; 3],
    jtj: [F<S>; 10],
    jtr: [F<S>; 4],
}

/// Scratch per light between the two passes: d, s, dd (3), ds (4).
const SCRATCH: usize = 9;

/// Eq. 16's cost (with the prior) and its Gauss–Newton normal equations at `x`, lane by
/// lane, as [`super::evaluate`] over all four parameters: the equations' rows and columns
/// of the first `FREE` (the rest left zero; each entry is summed alone, so those it has
/// are the same whatever `FREE`).
#[inline(always)]
fn evaluate<S: Simd, const FREE: usize>(
    setup: &Setup,
    frame: &Frame<S>,
    soa: &[S::f32s],
    lights: usize,
    x: &[F<S>; 4],
    scratch: &mut [S::f32s],
) -> Evaluation<S> {
    let simd = x[0].simd;
    let at_ = |q: usize| F { simd, v: soa[q] };
    let zero = F::splat(simd, 0.0);
    let view = [at_(0), at_(1), at_(2)];
    let at = AtParams::new(setup.model, frame, &view, x);
    // Pass 1: the terms, Σd², Σ(p - s)d, and the diffuse direction's overlaps.
    let mut dsum = zero;
    let mut cross = [zero; 3];
    let mut raw2 = [zero; 3];
    let mut vs = [zero; 4];
    let mut vd = [zero; 3];
    for k in 0..lights {
        let q = VIEW + k * PER_LIGHT;
        let l = [at_(q), at_(q + 1), at_(q + 2)];
        let h = [at_(q + 3), at_(q + 4), at_(q + 5)];
        let t = at.light(setup.model, &l, &h, at_(q + 6));
        dsum = t.d.mul_add(t.d, dsum);
        for c in 0..3 {
            let r = at_(q + 7 + c) - t.s;
            cross[c] = r.mul_add(t.d, cross[c]);
            raw2[c] = r.mul_add(r, raw2[c]);
        }
        for (v, ds) in vs.iter_mut().zip(&t.ds).take(FREE) {
            *v = t.d.mul_add(*ds, *v);
        }
        for (v, dd) in vd.iter_mut().zip(&t.dd).take(FREE) {
            *v = t.d.mul_add(*dd, *v);
        }
        let out = &mut scratch[k * SCRATCH..(k + 1) * SCRATCH];
        out[0] = t.d.v;
        out[1] = t.s.v;
        for p in 0..FREE.min(3) {
            out[2 + p] = t.dd[p].v;
        }
        for p in 0..FREE {
            out[5 + p] = t.ds[p].v;
        }
    }
    let degenerate = dsum.le(F::splat(simd, 1e-12));
    let inv_dsum = dsum.max(F::splat(simd, 1e-30)).recip();
    let albedo = [
        cross[0] * inv_dsum,
        cross[1] * inv_dsum,
        cross[2] * inv_dsum,
    ];
    let proj_s = [
        vs[0] * inv_dsum,
        vs[1] * inv_dsum,
        vs[2] * inv_dsum,
        vs[3] * inv_dsum,
    ];
    let proj_d = [vd[0] * inv_dsum, vd[1] * inv_dsum, vd[2] * inv_dsum];
    // Pass 2: the residuals with the albedo held, and the Jacobian's columns projected off
    // the diffuse direction (Kaufman's), w = (ds + t dd) - d (vs + t vd) / Σd².
    let mut cost = zero;
    let mut jtj = [zero; 10];
    let mut jtr = [zero; 4];
    let mut rdd = [[zero; 3]; 3];
    for k in 0..lights {
        let q = VIEW + k * PER_LIGHT;
        let sc = &scratch[k * SCRATCH..(k + 1) * SCRATCH];
        let f = |i: usize| F { simd, v: sc[i] };
        let (d, s) = (f(0), f(1));
        let dd = [f(2), f(3), f(4)];
        let ds = [f(5), f(6), f(7), f(8)];
        let a = [
            ds[0] - d * proj_s[0],
            ds[1] - d * proj_s[1],
            ds[2] - d * proj_s[2],
            ds[3] - d * proj_s[3],
        ];
        let b = [
            dd[0] - d * proj_d[0],
            dd[1] - d * proj_d[1],
            dd[2] - d * proj_d[2],
        ];
        for c in 0..3 {
            let t = albedo[c];
            let r = at_(q + 7 + c) - s - d * t;
            cost = r.mul_add(r, cost);
            let w = [
                t.mul_add(b[0], a[0]),
                t.mul_add(b[1], a[1]),
                t.mul_add(b[2], a[2]),
                a[3],
            ];
            for p in 0..FREE {
                jtr[p] -= w[p] * r;
                for q in p..FREE {
                    jtj[sym(p, q)] = w[p].mul_add(w[q], jtj[sym(p, q)]);
                }
            }
            if setup.albedo_penalty {
                for p in 0..FREE.min(3) {
                    rdd[c][p] = r.mul_add(dd[p], rdd[c][p]);
                }
            }
        }
    }
    if setup.albedo_penalty {
        for c in 0..3 {
            let t = albedo[c];
            let excess = ((t - t.c(0.5)).abs() - t.c(0.5)).max(zero);
            let penalised = excess.gt(zero);
            cost = excess.mul_add(excess, cost);
            let sign = t.ge(t.c(0.5)).select(t.c(1.0), t.c(-1.0));
            // dt = (Σ r dd - vs - t vd) / Σd², the albedo's own gradient.
            let mut dt = [zero; 4];
            for (p, dt) in dt.iter_mut().enumerate() {
                let along = if p < 3 { rdd[c][p] - t * vd[p] } else { zero };
                *dt = penalised.or_zero(sign * (along - vs[p]) * inv_dsum);
            }
            for p in 0..FREE {
                jtr[p] = excess.mul_add(dt[p], jtr[p]);
                for q in p..FREE {
                    jtj[sym(p, q)] = dt[p].mul_add(dt[q], jtj[sym(p, q)]);
                }
            }
        }
    }
    if let Some(prior) = setup.prior {
        let (wf, ws) = (prior.f0_weight as f32, prior.sigma_weight as f32);
        let rf = F::splat(simd, wf) * (x[2] - F::splat(simd, prior.f0 as f32));
        let rs = F::splat(simd, ws) * (x[3] - F::splat(simd, prior.sigma as f32));
        cost = rf.mul_add(rf, rs.mul_add(rs, cost));
        jtr[2] = rf.mul_add(F::splat(simd, wf), jtr[2]);
        jtr[3] = rs.mul_add(F::splat(simd, ws), jtr[3]);
        jtj[sym(2, 2)] += F::splat(simd, wf * wf);
        jtj[sym(3, 3)] += F::splat(simd, ws * ws);
    }
    // No light reaches the normal (as the reference: nothing explains the data).
    let nothing = raw2[0] + raw2[1] + raw2[2] + F::splat(simd, 1.0);
    let keep = !degenerate;
    let mut albedo = albedo;
    for v in albedo.iter_mut().chain(&mut jtj).chain(&mut jtr) {
        *v = keep.or_zero(*v);
    }
    Evaluation {
        cost: degenerate.select(nothing, cost),
        albedo,
        jtj,
        jtr,
    }
}

/// Solve (JᵀJ + λ diag(JᵀJ)) d = -Jᵀr per lane by Cholesky after scaling to a unit
/// diagonal; the mask is false where the matrix is not positive definite. Parameters from
/// `free` on are held: their rows and columns are the identity's, their step zero.
#[inline(always)]
fn damped_step<S: Simd>(e: &Evaluation<S>, lambda: F<S>, free: usize) -> ([F<S>; 4], M<S>) {
    let one = lambda.c(1.0);
    let zero = lambda.c(0.0);
    let mut diag = [zero; 4];
    for (p, d) in diag.iter_mut().enumerate() {
        *d = lambda.mul_add(e.jtj[sym(p, p)], e.jtj[sym(p, p)]) + lambda.c(1e-18);
    }
    let mut ok = diag[0].gt(zero) & diag[1].gt(zero);
    for d in &diag[2..free.max(2)] {
        ok = ok & d.gt(zero);
    }
    let mut scale = diag;
    for s in &mut scale {
        *s = s.max(s.c(1e-30)).sqrt().recip();
    }
    let mut g = [zero; 4];
    for p in 0..free {
        g[p] = -e.jtr[p] * scale[p];
    }
    let mut l = [[zero; 4]; 4];
    let mut inv = [zero; 4];
    for i in 0..4 {
        for j in 0..=i {
            let mut sum = if i == j {
                one
            } else if i >= free || j >= free {
                zero
            } else {
                e.jtj[sym(i, j)] * scale[i] * scale[j]
            };
            for (li, lj) in l[i].iter().zip(&l[j]).take(j) {
                sum -= *li * *lj;
            }
            if i == j {
                ok = ok & sum.gt(zero) & sum.lt(sum.c(f32::INFINITY));
                let root = sum.max(sum.c(1e-30)).sqrt();
                l[i][i] = root;
                inv[i] = root.recip();
            } else {
                l[i][j] = sum * inv[j];
            }
        }
    }
    let mut y = [zero; 4];
    for i in 0..4 {
        let mut sum = g[i];
        for k in 0..i {
            sum -= l[i][k] * y[k];
        }
        y[i] = sum * inv[i];
    }
    let mut x = [zero; 4];
    for i in (0..4).rev() {
        let mut sum = y[i];
        for k in i + 1..4 {
            sum -= l[k][i] * x[k];
        }
        x[i] = sum * inv[i];
    }
    for (x, scale) in x.iter_mut().zip(&scale) {
        *x = *x * *scale;
    }
    (x, ok)
}

/// Pixel `i` of `batch` into lane `j` of the lane buffer `soa`, at `point` (within the
/// parameters' bounds).
#[inline(always)]
fn load_lane<S: Simd>(
    batch: &Batch,
    i: usize,
    point: &Params,
    j: usize,
    soa: &mut [f32],
    x: &mut [F<S>; 4],
) {
    let (stride, lanes) = (batch.stride(), S::F32_LANES);
    for (q, value) in batch.data[i * stride..(i + 1) * stride].iter().enumerate() {
        soa[q * lanes + j] = *value;
    }
    for (k, x) in x.iter_mut().enumerate() {
        set_lane(x, j, point[k].clamp(LOWER[k], UPPER[k]) as f32);
    }
}

/// The lockstep Levenberg–Marquardt loop over the whole batch (see the module doc).
#[inline(always)]
fn run<S: Simd, const FREE: usize>(simd: S, job: &Lockstep<'_, FREE>) -> Vec<Minimum> {
    let (setup, batch, stop) = (job.setup, job.batch, job.stop);
    let lanes = S::F32_LANES;
    assert!(lanes <= MAX_LANES);
    let lights = batch.lights;
    let stride = batch.stride();
    let frame = Frame::new(simd, job.frame);
    let zero = F::splat(simd, 0.0);
    let mut out: Vec<Option<Minimum>> = vec![None; batch.len()];
    let mut soa = vec![0.0f32; stride * lanes];
    let mut scratch = vec![simd.splat_f32s(0.0); lights * SCRATCH];
    // Each lane's pixel (None: idle), and the lanes' state.
    let mut pixel: [Option<usize>; MAX_LANES] = [None; MAX_LANES];
    let mut x = [zero; 4];
    let mut e = Evaluation {
        cost: zero,
        albedo: [zero; 3],
        jtj: [zero; 10],
        jtr: [zero; 4],
    };
    let mut lambda = zero;
    let mut nu = zero;
    let mut enough = F::splat(simd, -1.0);
    let mut evals = zero;
    let mut fresh = 0u32;
    let mut next = 0;
    let max_evals = F::splat(simd, stop.max_evals as f32);
    let load = |j: usize,
                soa: &mut [f32],
                x: &mut [F<S>; 4],
                lambda: &mut F<S>,
                nu: &mut F<S>,
                enough: &mut F<S>,
                next: &mut usize|
     -> Option<usize> {
        if *next >= batch.len() {
            return None;
        }
        let i = *next;
        *next += 1;
        load_lane(batch, i, &batch.starts[i], j, soa, x);
        set_lane(lambda, j, 1e-3);
        set_lane(nu, j, 2.0);
        // A cost is never negative: -1 is never reached.
        set_lane(enough, j, job.enough.map_or(-1.0, |e| e[i] as f32));
        Some(i)
    };
    for (j, slot) in pixel.iter_mut().enumerate().take(lanes) {
        *slot = load(
            j,
            &mut soa,
            &mut x,
            &mut lambda,
            &mut nu,
            &mut enough,
            &mut next,
        );
        if slot.is_some() {
            fresh |= 1 << j;
        }
    }
    let live_bits = |pixel: &[Option<usize>; MAX_LANES]| {
        (0..lanes).fold(0u32, |bits, j| bits | ((pixel[j].is_some() as u32) << j))
    };
    let lower: [F<S>; 4] = std::array::from_fn(|k| F::splat(simd, LOWER[k] as f32));
    let upper: [F<S>; 4] = std::array::from_fn(|k| F::splat(simd, UPPER[k] as f32));
    let max_step: [F<S>; 4] = std::array::from_fn(|k| F::splat(simd, MAX_STEP[k] as f32));
    loop {
        let live = live_bits(&pixel);
        if live == 0 {
            break;
        }
        let fresh_m = M::from_bits(simd, fresh);
        let stepping = M::from_bits(simd, live & !fresh);
        // The damped Gauss–Newton step, no longer than MAX_STEP in any parameter.
        let (step, solved) = damped_step(&e, lambda, FREE);
        let mut shrink = F::splat(simd, 1.0);
        for (max, step) in max_step.iter().zip(&step) {
            shrink = shrink.min(*max / step.abs().max(F::splat(simd, 1e-30)));
        }
        let tried = stepping & solved;
        let mut trial = x;
        let mut clamped = M::from_bits(simd, 0);
        for k in 0..4 {
            let free = shrink.mul_add(step[k], x[k]);
            let moved = free.max(lower[k]).min(upper[k]);
            clamped = clamped | moved.lt(free) | moved.gt(free);
            trial[k] = tried.select(moved, x[k]);
        }
        let soa_v = S::as_simd_f32s(&soa).0;
        let en = evaluate::<S, FREE>(setup, &frame, soa_v, lights, &trial, &mut scratch);
        // What happened in each lane.
        let unsolved = stepping & !solved;
        let improved = tried & en.cost.lt(e.cost);
        let rejected = tried & !improved;
        let gain = e.cost - en.cost;
        let d = [
            trial[0] - x[0],
            trial[1] - x[1],
            trial[2] - x[2],
            trial[3] - x[3],
        ];
        let mut moved = zero;
        for v in &d {
            moved = moved.max(v.abs());
        }
        let mut predicted = zero;
        for p in 0..4 {
            predicted -= F::splat(simd, 2.0) * e.jtr[p] * d[p];
            for q in 0..4 {
                predicted -= d[p] * e.jtj[sym(p, q)] * d[q];
            }
        }
        let rho = predicted
            .gt(zero)
            .or_zero(gain / predicted.max(F::splat(simd, 1e-30)));
        let shape = F::splat(simd, 2.0) * rho - F::splat(simd, 1.0);
        let factor = (F::splat(simd, 1.0) - shape * shape * shape).max(F::splat(simd, 1.0 / 3.0));
        let lambda_after_gain = (lambda * factor).max(F::splat(simd, 1e-9));
        let progress = gain
            .gt(F::splat(simd, stop.gain as f32) * en.cost.max(F::splat(simd, 1e-20)))
            & moved.gt(F::splat(simd, stop.step as f32));
        // A rejected step that would not have been progress had it been taken ends the
        // fit, as in the f64 loop (unless a bound cut it short).
        let promising = clamped
            | (predicted.gt(F::splat(simd, stop.gain as f32) * e.cost.max(F::splat(simd, 1e-20)))
                & moved.gt(F::splat(simd, stop.step as f32)));
        // The state after this step.
        evals = fresh_m.select(
            F::splat(simd, 1.0),
            stepping.select(evals + F::splat(simd, 1.0), evals),
        );
        lambda = unsolved.select(
            lambda * F::splat(simd, 10.0),
            improved.select(lambda_after_gain, rejected.select(lambda * nu, lambda)),
        );
        nu = improved.select(
            F::splat(simd, 2.0),
            rejected.select(nu * F::splat(simd, 2.0), nu),
        );
        for k in 0..4 {
            x[k] = improved.select(trial[k], x[k]);
        }
        let take = improved | fresh_m;
        e.cost = take.select(en.cost, e.cost);
        for (kept, new) in (e.albedo.iter_mut().chain(&mut e.jtj).chain(&mut e.jtr))
            .zip(en.albedo.iter().chain(&en.jtj).chain(&en.jtr))
        {
            *kept = take.select(*new, *kept);
        }
        // Who stops, and whether as converged (the f64 loop's exits, lane by lane).
        let spent = evals.ge(max_evals);
        let out_of_damping = lambda.gt(F::splat(simd, 1e8));
        let reached = take & e.cost.le(enough);
        let converged = (unsolved & spent)
            | (improved & !progress)
            | (rejected & (out_of_damping | spent | !promising))
            | reached;
        let stopped = converged | (improved & progress & spent) | (fresh_m & spent);
        let (stopped, converged) = (stopped.bits() & live, converged.bits());
        fresh = 0;
        if stopped == 0 {
            continue;
        }
        for (j, slot) in pixel.iter_mut().enumerate().take(lanes) {
            if stopped & (1 << j) == 0 {
                continue;
            }
            let i = slot.expect("a stopped lane has a pixel");
            out[i] = Some(Minimum {
                x: std::array::from_fn(|k| lane(x[k], j) as f64),
                cost: lane(e.cost, j) as f64,
                albedo: std::array::from_fn(|c| lane(e.albedo[c], j) as f64),
                evals: lane(evals, j) as usize,
                converged: converged & (1 << j) != 0,
            });
            *slot = load(
                j,
                &mut soa,
                &mut x,
                &mut lambda,
                &mut nu,
                &mut enough,
                &mut next,
            );
            if slot.is_some() {
                fresh |= 1 << j;
            }
        }
    }
    out.into_iter()
        .map(|m| m.expect("every pixel is fitted"))
        .collect()
}

/// The lanes' evaluation at given points, one pixel per point, as f64 [`super::Evaluation`]s
/// (for the tests against the f64 kernel).
#[cfg(test)]
fn evaluate_batch(
    setup: &Setup,
    frame: &SurfaceFrame,
    batch: &Batch,
    points: &[Params],
) -> Vec<super::Evaluation> {
    struct Job<'a>(&'a Setup, &'a SurfaceFrame, &'a Batch, &'a [Params]);
    impl WithSimd for Job<'_> {
        type Output = Vec<super::Evaluation>;
        fn with_simd<S: Simd>(self, simd: S) -> Self::Output {
            let Job(setup, frame, batch, points) = self;
            let lanes = S::F32_LANES;
            let stride = batch.stride();
            let frame = Frame::new(simd, frame);
            let mut scratch = vec![simd.splat_f32s(0.0); batch.lights * SCRATCH];
            (0..batch.len())
                .map(|i| {
                    // The pixel in every lane.
                    let mut soa = vec![0.0f32; stride * lanes];
                    for q in 0..stride {
                        for j in 0..lanes {
                            soa[q * lanes + j] = batch.data[i * stride + q];
                        }
                    }
                    let x = points[i].map(|v| F::splat(simd, v as f32));
                    let e = evaluate::<S, 4>(
                        setup,
                        &frame,
                        S::as_simd_f32s(&soa).0,
                        batch.lights,
                        &x,
                        &mut scratch,
                    );
                    let mut jtj = [[0.0; 4]; 4];
                    for (p, row) in jtj.iter_mut().enumerate() {
                        for (q, v) in row.iter_mut().enumerate() {
                            *v = lane(e.jtj[sym(p, q)], 0) as f64;
                        }
                    }
                    super::Evaluation {
                        cost: lane(e.cost, 0) as f64,
                        albedo: e.albedo.map(|a| lane(a, 0) as f64),
                        jtj,
                        jtr: e.jtr.map(|v| lane(v, 0) as f64),
                    }
                })
                .collect()
        }
    }
    pulp::Arch::new().dispatch(Job(setup, frame, batch, points))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::kernel::tests::lights;
    use crate::kernel::{self, Pixel, Prior};
    use crate::model::terms;
    use glam::DVec3;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_lanes_evaluate_what_the_f64_kernel_does() {
        let lights = lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(17);
        for model in [Model::Paper, Model::Microfacet] {
            for penalty in [false, true] {
                let setup = Setup {
                    model,
                    albedo_penalty: penalty,
                    prior: Some(Prior {
                        f0: 0.05,
                        sigma: 0.4,
                        f0_weight: 1e-3,
                        sigma_weight: 1e-4,
                    }),
                };
                let mut batch = Batch::new(lights.len());
                let mut data = Vec::new();
                let mut points = Vec::new();
                // Not a multiple of any lane count: a last vector part full.
                for _ in 0..43 {
                    let normal = DVec3::new(
                        rng.random_range(-0.3..0.3),
                        rng.random_range(-0.3..0.3),
                        1.0,
                    )
                    .normalize();
                    let view = DVec3::new(
                        rng.random_range(-0.1..0.1),
                        rng.random_range(-0.1..0.1),
                        1.0,
                    )
                    .normalize();
                    let sigma = rng.random_range(0.05..0.6);
                    let gain = rng.random_range(0.5..2.0);
                    let responses: Vec<f32> = lights
                        .iter()
                        .flat_map(|l| {
                            let t = terms(model, normal, *l, view, 0.05, sigma);
                            [0.6, 0.4, 0.2].map(|a| ((a * t.diffuse + t.specular) * gain) as f32)
                        })
                        .collect();
                    let mask: LightMask = 0xffff & !(1 << rng.random_range(0..16));
                    let (a, b) = frame.slopes(normal);
                    let x = [
                        a + rng.random_range(-0.05..0.05),
                        b + rng.random_range(-0.05..0.05),
                        rng.random_range(0.01..0.2),
                        sigma * rng.random_range(0.7..1.4),
                    ];
                    data.push((responses, view, mask));
                    points.push(x);
                }
                for (responses, view, mask) in &data {
                    let obs = Observation {
                        responses,
                        lights: &lights,
                        view: *view,
                    };
                    batch.push(&obs, *mask, [0.0; 4]);
                }
                let lanes = evaluate_batch(&setup, &frame, &batch, &points);
                // Many pixels a vector, no derivatives: the same numbers, and the terms.
                let at = evaluate_at(&setup, &frame, &batch, &points);
                for (i, ((responses, view, mask), x)) in data.iter().zip(&points).enumerate() {
                    let obs = Observation {
                        responses,
                        lights: &lights,
                        view: *view,
                    };
                    let pixel = Pixel::new(&obs, *mask);
                    let f = kernel::evaluate::<4>(&setup, &frame, &pixel, x);
                    let e = &lanes[i];
                    let scale = pixel.signal();
                    assert!(
                        (e.cost - f.cost).abs() <= 1e-4 * f.cost + 1e-7 * scale,
                        "{model:?} {i}: cost {} vs {}",
                        e.cost,
                        f.cost
                    );
                    for c in 0..3 {
                        assert!((e.albedo[c] - f.albedo[c]).abs() < 1e-5, "{model:?} albedo");
                    }
                    let a = at.get(i);
                    assert_eq!((a.cost, a.albedo), (e.cost, e.albedo), "{model:?} {i}");
                    // One pixel, its lights in the lanes.
                    let one = PixelCost::new(&setup, &frame, &obs, *mask).cost(x);
                    assert!(
                        (one - f.cost).abs() <= 1e-4 * f.cost + 1e-7 * scale,
                        "{model:?} {i}: one pixel's cost {one} vs {}",
                        f.cost
                    );
                    let normal = frame.normal(x[0], x[1]);
                    for (k, l) in lights.iter().enumerate() {
                        let t = terms(model, normal, *l, *view, x[2], x[3]);
                        let (d, s) = match mask & (1 << k) {
                            0 => (0.0, 0.0),
                            _ => (t.diffuse, t.specular),
                        };
                        let [ld, ls] = a.terms[k].map(f64::from);
                        assert!(
                            (ld - d).abs() < 1e-5 && (ls - s).abs() <= 1e-4 * s + 1e-6,
                            "{model:?} {i} light {k}: ({ld}, {ls}) vs ({d}, {s})"
                        );
                    }
                    let g = f.jtr.iter().map(|v| v.abs()).fold(0.0, f64::max);
                    for p in 0..4 {
                        assert!(
                            (e.jtr[p] - f.jtr[p]).abs() <= 1e-3 * g + 1e-6 * scale,
                            "{model:?} {i} jtr[{p}]: {:?} vs {:?}",
                            e.jtr,
                            f.jtr
                        );
                        for q in 0..4 {
                            let h = (f.jtj[p][p] * f.jtj[q][q]).sqrt();
                            assert!(
                                (e.jtj[p][q] - f.jtj[p][q]).abs() <= 1e-3 * h + 1e-9,
                                "{model:?} {i} jtj[{p}][{q}]: {} vs {}",
                                e.jtj[p][q],
                                f.jtj[p][q]
                            );
                        }
                    }
                }
            }
        }
    }

    /// The §5.3 refit in lanes: F0 and σ stay exactly where they were held, and each
    /// normal lands where the f64 kernel's two-parameter fit puts it.
    #[test]
    fn the_lanes_refit_the_normal_where_the_f64_kernel_does() {
        let lights = lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(29);
        for model in [Model::Paper, Model::Microfacet] {
            let setup = Setup {
                model,
                albedo_penalty: true,
                prior: None,
            };
            let (f0, sigma) = (0.05, 0.12);
            let mut batch = Batch::new(lights.len());
            let pixels = noisy_pixels(model, &lights, &frame, [f0, sigma], &mut rng);
            let observations = observations_of(&pixels, &lights);
            for (obs, (_, _, start)) in observations.iter().zip(&pixels) {
                batch.push(obs, 0xffff, *start);
            }
            let lanes = minimize_normal(&setup, &frame, &batch, Stop::PIXEL);
            // Every third pixel alone: other neighbours, other lanes, the same minimum,
            // its cost and albedo too (a refit's are kept as its result).
            let mut some = Batch::new(lights.len());
            for (obs, (_, _, start)) in observations.iter().zip(&pixels).step_by(3) {
                some.push(obs, 0xffff, *start);
            }
            let alone = minimize_normal(&setup, &frame, &some, Stop::PIXEL);
            for (k, m) in alone.iter().enumerate() {
                let full = &lanes[3 * k];
                assert_eq!(
                    (m.x, m.cost, m.albedo, m.evals, m.converged),
                    (full.x, full.cost, full.albedo, full.evals, full.converged),
                    "{model:?}: pixel {}",
                    3 * k
                );
            }
            // Stopping at a cost: every other pixel asked for one its start already has
            // stops there, as converged after one evaluation; the rest (asked for none
            // reachable) refit exactly as without.
            let enough: Vec<f64> = (0..batch.len())
                .map(|i| if i % 2 == 0 { f64::MAX } else { 0.0 })
                .collect();
            let until = minimize_normal_until(&setup, &frame, &batch, Stop::PIXEL, &enough);
            for (i, (m, full)) in until.iter().zip(&lanes).enumerate() {
                if i % 2 == 0 {
                    let start = pixels[i].2.map(|v| v as f32 as f64);
                    assert_eq!((m.x, m.evals, m.converged), (start, 1, true), "{model:?}");
                } else {
                    assert_eq!(
                        (m.x, m.cost, m.evals),
                        (full.x, full.cost, full.evals),
                        "{model:?}"
                    );
                }
            }
            let (mut lane_error, mut f64_error) = (0.0, 0.0);
            for ((obs, (_, truth, start)), m) in observations.iter().zip(&pixels).zip(&lanes) {
                // Held as the lanes hold them, in f32.
                let held = [f0, sigma].map(|v| v as f32 as f64);
                assert_eq!([m.x[2], m.x[3]], held, "{model:?}: F0 and σ held");
                let f = kernel::minimize::<2>(
                    &setup,
                    &frame,
                    &Pixel::new(obs, 0xffff),
                    *start,
                    Stop::PIXEL,
                );
                let (n_lane, n_f64) = (frame.normal(m.x[0], m.x[1]), frame.normal(f.x[0], f.x[1]));
                let apart = n_lane.angle_between(n_f64).to_degrees();
                assert!(apart < 0.01, "{model:?}: {apart}° from the f64 refit");
                lane_error += n_lane.angle_between(*truth).to_degrees() / pixels.len() as f64;
                f64_error += n_f64.angle_between(*truth).to_degrees() / pixels.len() as f64;
            }
            assert!(
                (lane_error - f64_error).abs() < 0.01,
                "{model:?}: mean error {lane_error}° in lanes, {f64_error}° in f64"
            );
        }
    }

    /// 64 pixels under `lights` with 1 % noise, their normals within 17° of the plane's,
    /// lobe `[f0, σ]`: each its responses, true normal, and a start 0.05 off in each slope.
    fn noisy_pixels(
        model: Model,
        lights: &[DVec3],
        frame: &SurfaceFrame,
        [f0, sigma]: [f64; 2],
        rng: &mut impl Rng,
    ) -> Vec<(Vec<f32>, DVec3, Params)> {
        (0..64)
            .map(|_| {
                let normal = DVec3::new(
                    rng.random_range(-0.3..0.3),
                    rng.random_range(-0.3..0.3),
                    1.0,
                )
                .normalize();
                let responses: Vec<f32> = lights
                    .iter()
                    .flat_map(|l| {
                        let t = terms(model, normal, *l, DVec3::Z, f0, sigma);
                        [0.6, 0.4, 0.2].map(|a| {
                            ((a * t.diffuse + t.specular) * (1.0 + rng.random_range(-0.01..0.01)))
                                as f32
                        })
                    })
                    .collect();
                let (a, b) = frame.slopes(normal);
                let start = [
                    a + rng.random_range(-0.05..0.05),
                    b + rng.random_range(-0.05..0.05),
                    f0,
                    sigma,
                ];
                (responses, normal, start)
            })
            .collect()
    }

    /// The observations of [`noisy_pixels`], seen from straight above.
    fn observations_of<'a>(
        pixels: &'a [(Vec<f32>, DVec3, Params)],
        lights: &'a [DVec3],
    ) -> Vec<Observation<'a>> {
        pixels
            .iter()
            .map(|(responses, _, _)| Observation {
                responses,
                lights,
                view: DVec3::Z,
            })
            .collect()
    }

    /// Started at its minimum, a fit stops at once: the step from there is predicted to
    /// gain nothing, so it ends whether or not the rounding rejects it (raising the
    /// damping until it gave up took 5 to 7 evaluations a pixel here). In the lanes and
    /// in f64, for the fit's four free parameters and the refit's two. (One pixel of the
    /// 256 sits at the albedo penalty's kink, where the quadratic's promise is broken.)
    #[test]
    fn a_fit_started_at_its_minimum_stops_at_once() {
        let lights = lights();
        let frame = SurfaceFrame::new(DVec3::Z);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
        for model in [Model::Paper, Model::Microfacet] {
            let setup = Setup {
                model,
                albedo_penalty: true,
                prior: None,
            };
            let pixels = noisy_pixels(model, &lights, &frame, [0.05, 0.12], &mut rng);
            let observations = observations_of(&pixels, &lights);
            for free in [4, 2] {
                let f64_fit = |obs: &Observation<'_>, start: Params, stop: Stop| {
                    let pixel = Pixel::new(obs, 0xffff);
                    match free {
                        4 => kernel::minimize::<4>(&setup, &frame, &pixel, start, stop),
                        _ => kernel::minimize::<2>(&setup, &frame, &pixel, start, stop),
                    }
                };
                // The minima, to the tight stop.
                let minima: Vec<Params> = observations
                    .iter()
                    .zip(&pixels)
                    .map(|(obs, p)| f64_fit(obs, p.2, Stop::TIGHT).x)
                    .collect();
                let mut batch = Batch::new(lights.len());
                for (obs, start) in observations.iter().zip(&minima) {
                    batch.push(obs, 0xffff, *start);
                }
                let lanes = match free {
                    4 => minimize(&setup, &frame, &batch, Stop::PIXEL),
                    _ => minimize_normal(&setup, &frame, &batch, Stop::PIXEL),
                };
                let f64s: Vec<kernel::Minimum> = observations
                    .iter()
                    .zip(&minima)
                    .map(|(obs, x)| f64_fit(obs, *x, Stop::PIXEL))
                    .collect();
                for (path, minima) in [("lanes", &lanes), ("f64", &f64s)] {
                    let evals: Vec<usize> = minima.iter().map(|m| m.evals).collect();
                    assert!(
                        minima.iter().all(|m| m.converged)
                            && evals.iter().sum::<usize>() <= 2 * evals.len() + 6,
                        "{model:?}, {free} free, {path}: {evals:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn exp_and_angle_are_accurate_in_f32() {
        struct Job;
        impl WithSimd for Job {
            type Output = (f64, f64);
            fn with_simd<S: Simd>(self, simd: S) -> (f64, f64) {
                let mut worst = (0.0f64, 0.0f64);
                for i in 0..2000 {
                    let x = -80.0 + 0.0421 * i as f32;
                    let e = lane(F::splat(simd, x).exp(), 0) as f64;
                    let truth = (x as f64).exp();
                    worst.0 = worst.0.max((e / truth - 1.0).abs());
                    let alpha = 1.57 * i as f64 / 2000.0;
                    let a = lane(
                        angle(
                            F::splat(simd, alpha.sin() as f32),
                            F::splat(simd, alpha.cos() as f32),
                        ),
                        0,
                    ) as f64;
                    worst.1 = worst.1.max((a - alpha).abs());
                }
                worst
            }
        }
        let (exp_error, angle_error) = pulp::Arch::new().dispatch(Job);
        assert!(exp_error < 5e-7, "exp relative error {exp_error}");
        // 3e-7 rad is 2e-5 degrees.
        assert!(angle_error < 3e-7, "angle error {angle_error} rad");
    }
}
