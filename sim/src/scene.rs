//! A procedural oil painting: height field, pigment albedo and surface finish,
//! the ground truth that every simulated capture is rendered from.
//!
//! The painting lies in the plane `z = 0` of the world frame (metres, x to the
//! right of the image, y up, z toward the camera), centred at the origin, with
//! heights as small `+z` offsets. Its content follows what conservators see on
//! real canvases, at real scales, so that a reconstruction meets the same
//! difficulties it meets in a museum:
//!
//! * **Canvas weave** under the paint (period 1–1.5 mm, 20–40 µm deep), hidden
//!   progressively where the paint is thick.
//! * **Brush strokes**: about 80 on a 0.20 x 0.15 m patch (the count scales
//!   with the area), each a gently curved arc
//!   3–15 mm wide with a ridge profile (side ridges where the brush pushed the
//!   paint aside), a loaded start, a tapering tail and bristle grooves running
//!   along it. Broad thin blocking-in strokes go down first; the later, narrower
//!   strokes are thicker, and impasto (up to 0.4 mm) sits in the varnished area.
//! * **Albedo** from a palette of historical pigments (lead white, ochre,
//!   vermilion, ultramarine, viridian, umber, ...), tints mixed with white,
//!   per-stroke variation and faint streaks along the bristles, over a ground
//!   (priming) colour. Thin paint is translucent over what lies below.
//! * **Two finishes**, as in the paper's Fig. 2(d): a varnished glossy blob
//!   covering 32–42 % of the painting with one uniform specular (F0 ≈ 0.05,
//!   Beckmann m ≈ 0.04–0.06), and matte unvarnished paint elsewhere
//!   (F0 0.03–0.04, m 0.25–0.45, varying stroke to stroke).
//! * Outside the painting a flat grey mat (albedo 0.18, matte), so a camera
//!   may frame any field of view.
//!
//! The height field is rasterised once onto a grid (0.1 mm cells by default)
//! and sampled bilinearly; its gradient is precomputed on the same grid by
//! central differences and also sampled bilinearly, so normals are smooth and
//! the render and the ground truth read the very same numbers.

use glam::{DVec2, DVec3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::f64::consts::PI;
use std::fmt;

/// Grid cell size used by [`Painting::generate`], in metres (0.1 mm).
pub const DEFAULT_CELL_M: f64 = 1.0e-4;

/// Diffuse albedo of the grey mat around the painting (all channels).
pub const MAT_ALBEDO: f64 = 0.18;
/// Normal-incidence Fresnel reflectance of the mat.
pub const MAT_F0: f64 = 0.04;
/// Beckmann slope parameter of the mat (matte board).
pub const MAT_ROUGHNESS: f64 = 0.5;

const MM: f64 = 1.0e-3;
const UM: f64 = 1.0e-6;
/// Strokes per square metre of painting (78 on a 0.20 x 0.15 m patch).
const STROKE_DENSITY: f64 = 2600.0;
/// Paint this thick hides the canvas weave by a factor e.
const WEAVE_HIDING_M: f64 = 150.0 * UM;
/// Paint this thick hides what lies below by a factor e (optical depth).
const OPACITY_DEPTH_M: f64 = 12.0 * UM;
/// Tile edge (cells) of the max-height acceleration grid used by `occluded`.
const TILE: usize = 8;
/// Height of the bands in which each stroke's x extent is recorded.
const SPAN_M: f64 = 1.0e-3;
/// Sinusoids summed into the bristle-groove pattern of a stroke.
const GROOVES: usize = 6;

/// What to generate: the seed fixes every random choice.
#[derive(Clone, Debug)]
pub struct PaintingSpec {
    pub seed: u64,
    pub width_m: f64,
    pub height_m: f64,
}

impl PaintingSpec {
    pub fn new(seed: u64, width_m: f64, height_m: f64) -> Self {
        Self {
            seed,
            width_m,
            height_m,
        }
    }
}

impl Default for PaintingSpec {
    /// A 0.20 x 0.15 m patch, the size of the paper's analysed region.
    fn default() -> Self {
        Self::new(1, 0.20, 0.15)
    }
}

/// The surface at one point: geometry and material, in the world frame.
#[derive(Clone, Copy, Debug)]
pub struct SurfaceSample {
    /// `(x, y, height)`.
    pub position: DVec3,
    /// Unit normal, from the precomputed gradient grid.
    pub normal: DVec3,
    /// Diffuse albedo per channel, in [0, 1].
    pub albedo: [f64; 3],
    /// Normal-incidence Fresnel reflectance of the surface.
    pub f0: f64,
    /// Beckmann slope parameter m (≈ the paper's σ for small angles).
    pub roughness: f64,
    /// Inside the varnished region.
    pub glossy: bool,
    /// False on the grey mat outside the painting.
    pub on_painting: bool,
}

/// Matte finish of one paint layer (the ground or a stroke).
#[derive(Clone, Copy, Debug)]
struct Finish {
    f0: f32,
    roughness: f32,
}

/// The varnished region: a star-shaped blob `|q| / r(θ) < threshold`, with the
/// threshold chosen as a quantile so the covered fraction is as drawn.
#[derive(Clone, Debug)]
struct GlossBlob {
    centre: DVec2,
    scale: f64,
    harmonics: [(f64, f64); 3],
    threshold: f64,
}

impl GlossBlob {
    fn field(&self, p: DVec2) -> f64 {
        let q = (p - self.centre) / self.scale;
        let th = q.y.atan2(q.x);
        let mut r = 1.0;
        for (k, &(a, phase)) in self.harmonics.iter().enumerate() {
            r += a * ((k as f64 + 2.0) * th + phase).cos();
        }
        q.length() / r
    }

    fn contains(&self, p: DVec2) -> bool {
        self.field(p) < self.threshold
    }
}

/// One brush stroke: a circular arc (a straight segment when nearly flat)
/// with the profile parameters of its paint ridge.
#[derive(Clone, Debug)]
struct Stroke {
    p0: DVec2,
    d0: DVec2,
    n0: DVec2,
    /// Signed curvature, 1/m; 0 for a straight stroke.
    curvature: f64,
    centre: DVec2,
    radius: f64,
    length: f64,
    half_width: f64,
    height: f64,
    /// Weight of the side ridges in the cross profile.
    ridge: f64,
    /// Edge sharpness: the plateau falls as `(1 - |u|^k)²`.
    edge_k: f64,
    taper: f64,
    /// (weight, period, phase) of the bristle grooves; squared weights sum
    /// to 1, so the groove signal has the RMS of one sine of amplitude 1.
    grooves: [(f64, f64, f64); GROOVES],
    /// Sum of the groove weights: the largest the groove signal can be.
    groove_peak: f64,
    /// Groove depth (m), limited by the paint thickness where it is thin.
    groove_amp: f64,
    /// Along-stroke modulation of the groove depth: (fraction, period, phase).
    groove_mod: (f64, f64, f64),
    wobble: (f64, f64, f64),
    colour: [f64; 3],
    streak: f64,
    bbox_min: DVec2,
    bbox_max: DVec2,
    /// x extent of the stroke within each horizontal band of `SPAN_M`,
    /// bands counted up from `bbox_min.y`: culls cells far from the stroke.
    spans: Vec<(f64, f64)>,
}

fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

impl Stroke {
    /// Along-stroke coordinate `t` (0 at the start) and signed lateral offset
    /// `s`; `None` when clearly more than a half-width from the centre line.
    fn local(&self, p: DVec2) -> Option<(f64, f64)> {
        if self.curvature == 0.0 {
            let q = p - self.p0;
            let s = q.dot(self.n0);
            if s.abs() >= self.half_width {
                return None;
            }
            return Some((q.dot(self.d0), s));
        }
        let q = p - self.centre;
        let rho = q.length();
        let s = self.curvature.signum() * (self.radius - rho);
        if s.abs() >= self.half_width {
            return None;
        }
        // Position on the arc is centre + R (cosθ e0 + sinθ d0), e0 = -n0 sgn κ.
        let e0 = -self.n0 * self.curvature.signum();
        let th = q.dot(self.d0).atan2(q.dot(e0));
        Some((self.radius * th, s))
    }

    /// Paint thickness (m) and the groove signal, scaled to [-1, 1], at `p`.
    fn eval(&self, p: DVec2) -> Option<(f64, f64)> {
        let (t, s) = self.local(p)?;
        let hw = self.half_width;
        if t < -hw || t > self.length {
            return None;
        }
        let tail_start = self.length * (1.0 - self.taper);
        let tail = smoothstep(tail_start, self.length, t);
        // Rounded start (distance to the start point), tapering tail.
        let u = if t < 0.0 {
            (p - self.p0).length() / hw
        } else {
            s.abs() / (hw * (1.0 - 0.4 * tail))
        };
        if u >= 1.0 {
            return None;
        }
        let prof = self.profile(u);
        // Loaded brush at the start, running dry toward the end.
        let load = 1.0 + 0.3 * (-t.max(0.0) / (4.0 * MM)).exp();
        let (wa, wp, wph) = self.wobble;
        let s_w = s + wa * (2.0 * PI * t / wp + wph).sin();
        let mut g = 0.0;
        for &(b, period, phase) in &self.grooves {
            g += b * (2.0 * PI * s_w / period + phase).sin();
        }
        let body = self.height * load * (1.0 - tail) * prof;
        // Bristle marks come and go along the stroke and grow as the brush
        // runs dry; in thin paint they cannot be deeper than the paint.
        let (ma, mp, mph) = self.groove_mod;
        let depth = self.groove_amp
            * (1.0 + ma * (2.0 * PI * t / mp + mph).sin())
            * (1.0 + 0.5 * t.max(0.0) / self.length);
        let depth = depth * body / (body + depth);
        let thickness = (body + g * depth).max(0.0);
        Some((thickness, g / self.groove_peak))
    }

    /// Cross profile at `u = s / half_width` in [0, 1]: a plateau with edges
    /// of sharpness `edge_k`, plus side ridges where the brush pushed paint
    /// aside (peaking at `u = 1/√2`).
    fn profile(&self, u: f64) -> f64 {
        let u2 = u * u;
        let base = (1.0 - u.powf(self.edge_k)).powi(2);
        base * (1.0 - self.ridge) + self.ridge * 4.0 * u2 * (1.0 - u2)
    }
}

/// Historical pigments, as linear RGB diffuse reflectance.
const PALETTE: [[f64; 3]; 12] = [
    [0.82, 0.80, 0.74], // lead white
    [0.55, 0.38, 0.12], // yellow ochre
    [0.62, 0.08, 0.05], // vermilion
    [0.07, 0.09, 0.42], // ultramarine
    [0.05, 0.28, 0.20], // viridian
    [0.12, 0.07, 0.04], // burnt umber
    [0.45, 0.25, 0.10], // raw sienna
    [0.78, 0.64, 0.33], // Naples yellow
    [0.04, 0.04, 0.04], // bone black
    [0.14, 0.33, 0.52], // cerulean
    [0.40, 0.06, 0.12], // madder lake
    [0.30, 0.32, 0.12], // green earth
];

const GROUNDS: [[f64; 3]; 3] = [
    [0.76, 0.72, 0.64], // chalk and glue gesso, aged
    [0.50, 0.40, 0.26], // ochre imprimatura
    [0.42, 0.40, 0.37], // grey priming
];

fn clamp_albedo(c: [f64; 3]) -> [f64; 3] {
    c.map(|x| x.clamp(0.03, 0.9))
}

fn random_colour(rng: &mut ChaCha8Rng) -> [f64; 3] {
    let base = PALETTE[rng.random_range(0..PALETTE.len())];
    let mut c = base;
    if rng.random::<f64>() < 0.4 {
        let k = rng.random_range(0.2..0.7);
        for (ch, w) in c.iter_mut().zip(PALETTE[0]) {
            *ch = *ch * (1.0 - k) + w * k;
        }
    }
    let brightness = rng.random_range(0.9..1.1);
    for ch in &mut c {
        *ch *= brightness * rng.random_range(0.96..1.04);
    }
    clamp_albedo(c)
}

/// A generated painting: grids plus the analytic glossy mask.
#[derive(Clone)]
pub struct Painting {
    spec: PaintingSpec,
    nx: usize,
    ny: usize,
    dx: f64,
    dy: f64,
    /// Bottom-left corner of the painting, `(-w/2, -h/2)`.
    origin: DVec2,
    /// Row-major from the bottom row (y increasing), cell centres at
    /// `origin + ((i + 0.5) dx, (j + 0.5) dy)`.
    height: Vec<f32>,
    grad: Vec<[f32; 2]>,
    albedo: Vec<[f32; 3]>,
    layer: Vec<u16>,
    finishes: Vec<Finish>,
    gloss: GlossBlob,
    varnish: Finish,
    max_height: f64,
    min_height: f64,
    tiles_x: usize,
    tiles_y: usize,
    /// Max height over each tile and its 8 neighbours.
    tile_max: Vec<f32>,
    strokes: usize,
}

impl fmt::Debug for Painting {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Painting")
            .field("spec", &self.spec)
            .field("grid", &(self.nx, self.ny))
            .field("strokes", &self.strokes)
            .field("max_height", &self.max_height)
            .finish_non_exhaustive()
    }
}

/// Bilinear sampling position on a grid: lower cell indices and weights.
#[derive(Clone, Copy)]
struct Cell {
    i: usize,
    j: usize,
    fx: f64,
    fy: f64,
}

impl Painting {
    /// Generate the painting for `spec` on 0.1 mm cells. Deterministic: the
    /// same spec gives identical grids whatever the thread count.
    pub fn generate(spec: &PaintingSpec) -> Painting {
        Self::generate_with_cell(spec, DEFAULT_CELL_M)
    }

    /// As [`Painting::generate`] with another grid cell size (coarser cells
    /// for large paintings; the content is the same, only resolved differently).
    pub fn generate_with_cell(spec: &PaintingSpec, cell_m: f64) -> Painting {
        assert!(
            spec.width_m > 0.0 && spec.height_m > 0.0 && cell_m > 0.0,
            "painting size and cell must be positive: {spec:?}, cell {cell_m}"
        );
        let nx = ((spec.width_m / cell_m).round() as usize).max(2);
        let ny = ((spec.height_m / cell_m).round() as usize).max(2);
        let dx = spec.width_m / nx as f64;
        let dy = spec.height_m / ny as f64;
        let origin = DVec2::new(-0.5 * spec.width_m, -0.5 * spec.height_m);
        let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);

        let gloss = Self::draw_gloss(&mut rng, spec);
        let varnish = Finish {
            f0: rng.random_range(0.048..0.055),
            roughness: rng.random_range(0.04..0.06),
        };
        let ground = GROUNDS[rng.random_range(0..GROUNDS.len())];
        let mut finishes = vec![Finish {
            f0: rng.random_range(0.03..0.04),
            roughness: rng.random_range(0.3..0.45),
        }];
        let weave = Weave::draw(&mut rng);

        let area = spec.width_m * spec.height_m;
        // Layer ids are u16, id 0 being the ground.
        let count = ((area * STROKE_DENSITY).round() as usize).clamp(6, u16::MAX as usize - 1);
        let dominant = rng.random_range(0.0..PI);
        let mut strokes = Vec::with_capacity(count);
        for k in 0..count {
            let broad = k < count * 35 / 100;
            strokes.push(Self::draw_stroke(&mut rng, spec, &gloss, broad, dominant));
            finishes.push(Finish {
                f0: rng.random_range(0.03..0.04),
                roughness: rng.random_range(0.25..0.45),
            });
        }

        let n = nx * ny;
        let mut height = vec![0f32; n];
        let mut albedo = vec![[0f32; 3]; n];
        let mut layer = vec![0u16; n];
        height
            .par_chunks_mut(nx)
            .zip(albedo.par_chunks_mut(nx))
            .zip(layer.par_chunks_mut(nx))
            .enumerate()
            .for_each(|(j, ((h_row, a_row), l_row))| {
                let y = origin.y + (j as f64 + 0.5) * dy;
                let mut paint = vec![0f64; nx];
                let mut col = vec![ground; nx];
                for (id, st) in strokes.iter().enumerate() {
                    if y < st.bbox_min.y || y > st.bbox_max.y {
                        continue;
                    }
                    let band = ((y - st.bbox_min.y) / SPAN_M) as usize;
                    let Some(&(x0, x1)) = st.spans.get(band) else {
                        continue;
                    };
                    if x0 > x1 {
                        continue;
                    }
                    let i0 = (((x0 - origin.x) / dx).floor().max(0.0)) as usize;
                    let i1 = ((((x1 - origin.x) / dx).ceil()) as usize).min(nx);
                    for i in i0..i1 {
                        let x = origin.x + (i as f64 + 0.5) * dx;
                        let Some((thick, g)) = st.eval(DVec2::new(x, y)) else {
                            continue;
                        };
                        paint[i] += thick;
                        let alpha = 1.0 - (-thick / OPACITY_DEPTH_M).exp();
                        let streak = 1.0 + st.streak * g;
                        for (c, s) in col[i].iter_mut().zip(st.colour) {
                            *c = *c * (1.0 - alpha) + (s * streak).clamp(0.03, 0.9) * alpha;
                        }
                        if alpha > 0.5 {
                            l_row[i] = (id + 1) as u16;
                        }
                    }
                }
                for i in 0..nx {
                    let x = origin.x + (i as f64 + 0.5) * dx;
                    let w = weave.height(x, y) * (-paint[i] / WEAVE_HIDING_M).exp();
                    h_row[i] = (paint[i] + w) as f32;
                    a_row[i] = clamp_albedo(col[i]).map(|c| c as f32);
                }
            });

        let mut grad = vec![[0f32; 2]; n];
        grad.par_chunks_mut(nx).enumerate().for_each(|(j, row)| {
            let (jm, jp) = (j.saturating_sub(1), (j + 1).min(ny - 1));
            for (i, g) in row.iter_mut().enumerate() {
                let (im, ip) = (i.saturating_sub(1), (i + 1).min(nx - 1));
                let hx = (height[j * nx + ip] as f64 - height[j * nx + im] as f64)
                    / ((ip - im) as f64 * dx);
                let hy = (height[jp * nx + i] as f64 - height[jm * nx + i] as f64)
                    / ((jp - jm) as f64 * dy);
                *g = [hx as f32, hy as f32];
            }
        });

        let max_height = height.iter().fold(f32::MIN, |a, &b| a.max(b)) as f64;
        let min_height = height.iter().fold(f32::MAX, |a, &b| a.min(b)) as f64;
        let (tiles_x, tiles_y, tile_max) = Self::tile_maxima(&height, nx, ny);

        Painting {
            spec: spec.clone(),
            nx,
            ny,
            dx,
            dy,
            origin,
            height,
            grad,
            albedo,
            layer,
            finishes,
            gloss,
            varnish,
            max_height,
            min_height,
            tiles_x,
            tiles_y,
            tile_max,
            strokes: count,
        }
    }

    fn draw_gloss(rng: &mut ChaCha8Rng, spec: &PaintingSpec) -> GlossBlob {
        let (w, h) = (spec.width_m, spec.height_m);
        let mut blob = GlossBlob {
            centre: DVec2::new(
                rng.random_range(-0.3..0.3) * w,
                rng.random_range(-0.3..0.3) * h,
            ),
            scale: (w * h).sqrt(),
            harmonics: [
                (rng.random_range(0.0..0.18), rng.random_range(0.0..2.0 * PI)),
                (rng.random_range(0.0..0.12), rng.random_range(0.0..2.0 * PI)),
                (rng.random_range(0.0..0.08), rng.random_range(0.0..2.0 * PI)),
            ],
            threshold: 0.0,
        };
        let target = rng.random_range(0.32..0.42);
        let (gx, gy) = (200, 150);
        let mut values: Vec<f64> = (0..gx * gy)
            .map(|k| {
                let p = DVec2::new(
                    (-0.5 + ((k % gx) as f64 + 0.5) / gx as f64) * w,
                    (-0.5 + ((k / gx) as f64 + 0.5) / gy as f64) * h,
                );
                blob.field(p)
            })
            .collect();
        values.sort_by(f64::total_cmp);
        blob.threshold = values[((target * values.len() as f64) as usize).min(values.len() - 1)];
        blob
    }

    fn draw_stroke(
        rng: &mut ChaCha8Rng,
        spec: &PaintingSpec,
        gloss: &GlossBlob,
        broad: bool,
        dominant: f64,
    ) -> Stroke {
        // Strokes may start beyond the edges so the borders are painted too.
        let mid = DVec2::new(
            rng.random_range(-0.5..0.5) * (spec.width_m + 10.0 * MM),
            rng.random_range(-0.5..0.5) * (spec.height_m + 10.0 * MM),
        );
        let mut angle = if rng.random::<f64>() < 0.7 {
            dominant + rng.random_range(-0.7..0.7)
        } else {
            rng.random_range(0.0..PI)
        };
        if rng.random::<bool>() {
            angle += PI;
        }
        let (length, half_width, mut height) = if broad {
            (
                rng.random_range(50.0..110.0) * MM,
                rng.random_range(5.0..7.5) * MM,
                rng.random_range(40.0..120.0) * UM,
            )
        } else {
            (
                rng.random_range(15.0..60.0) * MM,
                rng.random_range(1.5..5.0) * MM,
                rng.random_range(60.0..250.0) * UM,
            )
        };
        let impasto = !broad && gloss.contains(mid);
        let mut ridge = rng.random_range(0.0..0.4);
        if impasto {
            height = rng.random_range(150.0..400.0) * UM;
            ridge = rng.random_range(0.2..0.6);
        }
        let edge_k = rng.random_range(2.0..6.0);
        // Gentle curvature: at most ~60° of turn and a radius over 60 mm.
        let kmax = (1.0 / (60.0 * MM)).min(1.0 / length);
        let mut curvature = rng.random_range(-1.0..1.0) * kmax;
        if curvature.abs() < 1e-3 {
            curvature = 0.0;
        }
        let d_mid = DVec2::new(angle.cos(), angle.sin());
        // Start half a length back along the chord, turned back by half the
        // total turn so the arc is centred on `mid`.
        let turn = curvature * length;
        let a0 = angle - 0.5 * turn;
        let d0 = DVec2::new(a0.cos(), a0.sin());
        let n0 = DVec2::new(-d0.y, d0.x);
        let chord = if turn.abs() > 1e-9 {
            2.0 * (0.5 * turn).sin() / curvature
        } else {
            length
        };
        let p0 = mid - d_mid * 0.5 * chord;
        let (centre, radius) = if curvature != 0.0 {
            (p0 + n0 / curvature, 1.0 / curvature.abs())
        } else {
            (p0, f64::INFINITY)
        };
        let mut grooves = [(0.0, 1.0, 0.0); GROOVES];
        for gr in &mut grooves {
            *gr = (
                rng.random_range(0.3..1.0),
                rng.random_range(0.4..1.5) * MM,
                rng.random_range(0.0..2.0 * PI),
            );
        }
        let norm = grooves.iter().map(|g| g.0 * g.0).sum::<f64>().sqrt();
        for gr in &mut grooves {
            gr.0 /= norm;
        }
        let groove_peak = grooves.iter().map(|g| g.0).sum();
        let mut st = Stroke {
            p0,
            d0,
            n0,
            curvature,
            centre,
            radius,
            length,
            half_width,
            height,
            ridge,
            edge_k,
            taper: rng.random_range(0.2..0.5),
            grooves,
            groove_peak,
            groove_amp: rng.random_range(10.0..30.0) * UM,
            groove_mod: (
                rng.random_range(0.2..0.5),
                rng.random_range(4.0..12.0) * MM,
                rng.random_range(0.0..2.0 * PI),
            ),
            wobble: (
                rng.random_range(0.05..0.2) * MM,
                rng.random_range(5.0..20.0) * MM,
                rng.random_range(0.0..2.0 * PI),
            ),
            colour: random_colour(rng),
            streak: rng.random_range(0.02..0.06),
            bbox_min: DVec2::splat(f64::INFINITY),
            bbox_max: DVec2::splat(f64::NEG_INFINITY),
            spans: Vec::new(),
        };
        // Keep the profile's steepest slope (with the loaded start) within
        // what brushes leave, about 27°, before grooves and overlaps add theirs.
        let steepest = (0..200)
            .map(|k| {
                let (a, b) = (k as f64 / 200.0, (k + 1) as f64 / 200.0);
                (st.profile(a) - st.profile(b)).abs() * 200.0
            })
            .fold(0.0, f64::max);
        st.height = st.height.min(0.5 * half_width / (1.3 * steepest));
        // Every point of the stroke lies within half a width of the centre
        // line (the start cap too); sample the line densely and pad by half
        // the sample spacing.
        let samples = ((length / (0.25 * MM)).ceil() as usize).max(1);
        let reach = half_width + 0.5 * length / samples as f64;
        let centre_line: Vec<DVec2> = (0..=samples)
            .map(|k| {
                let t = length * k as f64 / samples as f64;
                if curvature == 0.0 {
                    p0 + d0 * t
                } else {
                    let th = t * curvature.abs();
                    let e0 = -n0 * curvature.signum();
                    centre + radius * (e0 * th.cos() + d0 * th.sin())
                }
            })
            .collect();
        for &p in &centre_line {
            st.bbox_min = st.bbox_min.min(p - DVec2::splat(reach));
            st.bbox_max = st.bbox_max.max(p + DVec2::splat(reach));
        }
        let bands = ((st.bbox_max.y - st.bbox_min.y) / SPAN_M) as usize + 1;
        st.spans = vec![(f64::INFINITY, f64::NEG_INFINITY); bands];
        for &p in &centre_line {
            let b0 = ((p.y - reach - st.bbox_min.y) / SPAN_M).max(0.0) as usize;
            let b1 = (((p.y + reach - st.bbox_min.y) / SPAN_M) as usize).min(bands - 1);
            for span in &mut st.spans[b0..=b1] {
                span.0 = span.0.min(p.x - reach);
                span.1 = span.1.max(p.x + reach);
            }
        }
        st
    }

    fn tile_maxima(height: &[f32], nx: usize, ny: usize) -> (usize, usize, Vec<f32>) {
        let tx = nx.div_ceil(TILE);
        let ty = ny.div_ceil(TILE);
        let mut raw = vec![f32::MIN; tx * ty];
        for j in 0..ny {
            for i in 0..nx {
                let t = (j / TILE) * tx + i / TILE;
                raw[t] = raw[t].max(height[j * nx + i]);
            }
        }
        let mut dilated = vec![f32::MIN; tx * ty];
        for b in 0..ty {
            for a in 0..tx {
                let mut m = f32::MIN;
                for bb in b.saturating_sub(1)..(b + 2).min(ty) {
                    for aa in a.saturating_sub(1)..(a + 2).min(tx) {
                        m = m.max(raw[bb * tx + aa]);
                    }
                }
                dilated[b * tx + a] = m;
            }
        }
        (tx, ty, dilated)
    }

    pub fn spec(&self) -> &PaintingSpec {
        &self.spec
    }

    /// Grid dimensions (cells along x, along y) and cell size (m).
    pub fn grid(&self) -> (usize, usize, f64, f64) {
        (self.nx, self.ny, self.dx, self.dy)
    }

    /// Number of brush strokes laid down.
    pub fn stroke_count(&self) -> usize {
        self.strokes
    }

    /// Whether `(x, y)` lies on the painting rather than on the mat.
    pub fn contains(&self, x: f64, y: f64) -> bool {
        x >= self.origin.x && x <= -self.origin.x && y >= self.origin.y && y <= -self.origin.y
    }

    /// Whether `(x, y)` lies in the varnished (glossy) region.
    pub fn is_glossy(&self, x: f64, y: f64) -> bool {
        self.contains(x, y) && self.gloss.contains(DVec2::new(x, y))
    }

    fn cell(&self, x: f64, y: f64) -> Cell {
        let gx = ((x - self.origin.x) / self.dx - 0.5).clamp(0.0, (self.nx - 1) as f64);
        let gy = ((y - self.origin.y) / self.dy - 0.5).clamp(0.0, (self.ny - 1) as f64);
        let i = (gx.floor() as usize).min(self.nx - 2);
        let j = (gy.floor() as usize).min(self.ny - 2);
        Cell {
            i,
            j,
            fx: gx - i as f64,
            fy: gy - j as f64,
        }
    }

    fn bilerp<const N: usize>(&self, c: Cell, get: impl Fn(usize) -> [f32; N]) -> [f64; N] {
        let k = c.j * self.nx + c.i;
        let (a, b, d, e) = (get(k), get(k + 1), get(k + self.nx), get(k + self.nx + 1));
        let mut out = [0.0; N];
        for n in 0..N {
            let lo = a[n] as f64 * (1.0 - c.fx) + b[n] as f64 * c.fx;
            let hi = d[n] as f64 * (1.0 - c.fx) + e[n] as f64 * c.fx;
            out[n] = lo * (1.0 - c.fy) + hi * c.fy;
        }
        out
    }

    /// Height above `z = 0` (m); the mat outside the painting is at 0.
    pub fn height(&self, x: f64, y: f64) -> f64 {
        if !self.contains(x, y) {
            return 0.0;
        }
        self.height_inside(x, y)
    }

    fn height_inside(&self, x: f64, y: f64) -> f64 {
        let c = self.cell(x, y);
        self.bilerp(c, |k| [self.height[k]])[0]
    }

    /// Highest point of the height field (m).
    pub fn max_height(&self) -> f64 {
        self.max_height
    }

    /// Lowest point of the height field on the painting (m), at least 0.
    pub fn min_height(&self) -> f64 {
        self.min_height
    }

    /// Surface (geometry and material) at `(x, y)`; `position.z` is the height.
    pub fn sample(&self, x: f64, y: f64) -> SurfaceSample {
        if !self.contains(x, y) {
            return SurfaceSample {
                position: DVec3::new(x, y, 0.0),
                normal: DVec3::Z,
                albedo: [MAT_ALBEDO; 3],
                f0: MAT_F0,
                roughness: MAT_ROUGHNESS,
                glossy: false,
                on_painting: false,
            };
        }
        let c = self.cell(x, y);
        let h = self.bilerp(c, |k| [self.height[k]])[0];
        let [gx, gy] = self.bilerp(c, |k| self.grad[k]);
        let albedo = self.bilerp(c, |k| self.albedo[k]);
        let glossy = self.gloss.contains(DVec2::new(x, y));
        let finish = if glossy {
            self.varnish
        } else {
            // Nearest cell: a layer is a label, not a quantity to blend.
            let i = c.i + (c.fx >= 0.5) as usize;
            let j = c.j + (c.fy >= 0.5) as usize;
            self.finishes[self.layer[j * self.nx + i] as usize]
        };
        SurfaceSample {
            position: DVec3::new(x, y, h),
            normal: DVec3::new(-gx, -gy, 1.0).normalize(),
            albedo,
            f0: finish.f0 as f64,
            roughness: finish.roughness as f64,
            glossy,
            on_painting: true,
        }
    }

    /// Where a ray from `origin` along `dir` meets the surface: fixed-point
    /// iteration `z ← height(x(z), y(z))` on the height field, which converges
    /// for any ray steeper than the surface slopes (camera rays are within a
    /// few degrees of the normal). `None` for rays that do not descend toward
    /// the surface or start below it.
    pub fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<SurfaceSample> {
        if dir.z >= -1e-12 {
            return None;
        }
        let mut h = 0.5 * (self.max_height + self.min_height);
        for _ in 0..16 {
            let t = (h - origin.z) / dir.z;
            if t < 0.0 {
                return None;
            }
            let p = origin + t * dir;
            let next = self.height(p.x, p.y);
            let done = (next - h).abs() < 1e-10;
            h = next;
            if done {
                break;
            }
        }
        let t = (h - origin.z) / dir.z;
        if t < 0.0 {
            return None;
        }
        let p = origin + t * dir;
        Some(self.sample(p.x, p.y))
    }

    /// Max height around the tile holding `(x, y)` (which lies on the painting).
    fn tile_max_at(&self, x: f64, y: f64) -> f64 {
        let i = (((x - self.origin.x) / self.dx) as usize).min(self.nx - 1) / TILE;
        let j = (((y - self.origin.y) / self.dy) as usize).min(self.ny - 1) / TILE;
        self.tile_max[j.min(self.tiles_y - 1) * self.tiles_x + i.min(self.tiles_x - 1)] as f64
    }

    /// True when the straight path from `point` (on the surface) to `light` is
    /// blocked: by the height field (cast shadow), or by the mat plane `z = 0`
    /// around the painting. Marches in half-cell steps, skipping tiles whose
    /// neighbourhood lies wholly below the path, until the path rises above
    /// the highest paint.
    pub fn occluded(&self, point: DVec3, light: DVec3) -> bool {
        const EPS: f64 = 1e-7;
        let d = light - point;
        let z_at = |s: f64| point.z + d.z * s;

        // Portion of the segment s in [0, 1] over the painting (slab clip).
        let (mut s_in, mut s_out) = (0.0f64, 1.0f64);
        for (p, dd, lo) in [(point.x, d.x, self.origin.x), (point.y, d.y, self.origin.y)] {
            let hi = -lo;
            if dd.abs() < 1e-300 {
                if p < lo || p > hi {
                    s_in = 1.0;
                    s_out = 0.0;
                }
            } else {
                let (a, b) = ((lo - p) / dd, (hi - p) / dd);
                s_in = s_in.max(a.min(b));
                s_out = s_out.min(a.max(b));
            }
        }
        // Over the mat the only obstacle is the plane z = 0; z(s) is linear,
        // so checking the ends of each mat portion suffices.
        if s_in >= s_out {
            return z_at(1.0) < -EPS || z_at(0.0) < -EPS;
        }
        if (s_in > 0.0 && z_at(s_in).min(z_at(0.0)) < -EPS)
            || (s_out < 1.0 && z_at(s_out).min(z_at(1.0)) < -EPS)
        {
            return true;
        }

        let dxy = d.truncate().length();
        if dxy < 1e-12 {
            // Straight up (or down) from the point: only its own surface.
            return d.z < 0.0;
        }
        let cell = self.dx.min(self.dy);
        let fine = 0.5 * cell / dxy;
        // A tile skip must not reach past the dilated neighbourhood, counting
        // the extra cell that bilinear sampling reads.
        let skip = (TILE - 2) as f64 * cell / dxy;
        let mut s = s_in.max(fine);
        let s_end = s_out;
        while s < s_end {
            let q = point + d * s;
            if d.z >= 0.0 && q.z > self.max_height + EPS {
                return false;
            }
            if d.z < 0.0 && q.z < self.min_height - EPS {
                return true;
            }
            let tm = self.tile_max_at(q.x, q.y) + EPS;
            if q.z > tm && z_at(s + skip) > tm {
                s += skip;
                continue;
            }
            if self.height_inside(q.x, q.y) > q.z + EPS {
                return true;
            }
            s += fine;
        }
        false
    }
}

/// Plain-weave canvas: an egg-crate of warp and weft with wavy threads.
#[derive(Clone, Copy, Debug)]
struct Weave {
    amplitude: f64,
    period_u: f64,
    period_v: f64,
    cos_a: f64,
    sin_a: f64,
    jitter: [(f64, f64, f64); 2],
}

impl Weave {
    fn draw(rng: &mut ChaCha8Rng) -> Weave {
        let period_u = rng.random_range(1.0..1.5) * MM;
        let angle: f64 = rng.random_range(-0.03..0.03);
        Weave {
            amplitude: rng.random_range(20.0..40.0) * UM,
            period_u,
            period_v: period_u * rng.random_range(0.9..1.1),
            cos_a: angle.cos(),
            sin_a: angle.sin(),
            jitter: [
                (
                    rng.random_range(0.05..0.12),
                    rng.random_range(20.0..50.0) * MM,
                    rng.random_range(0.0..2.0 * PI),
                ),
                (
                    rng.random_range(0.05..0.12),
                    rng.random_range(20.0..50.0) * MM,
                    rng.random_range(0.0..2.0 * PI),
                ),
            ],
        }
    }

    /// Weave height in [0, amplitude].
    fn height(&self, x: f64, y: f64) -> f64 {
        let u = self.cos_a * x + self.sin_a * y;
        let v = -self.sin_a * x + self.cos_a * y;
        let [(ja, jp, jph), (ka, kp, kph)] = self.jitter;
        // Threads wander by a fraction of a period over a few centimetres.
        let pu = u / self.period_u + ja * (2.0 * PI * v / jp + jph).sin();
        let pv = v / self.period_v + ka * (2.0 * PI * u / kp + kph).sin();
        0.5 * self.amplitude * (1.0 + (2.0 * PI * pu).sin() * (2.0 * PI * pv).sin())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::OnceLock;

    /// The full-size painting, generated once for the statistics tests.
    pub(crate) fn full() -> &'static Painting {
        static P: OnceLock<Painting> = OnceLock::new();
        P.get_or_init(|| Painting::generate(&PaintingSpec::new(42, 0.20, 0.15)))
    }

    fn grid_points(p: &Painting, n: usize) -> impl Iterator<Item = (f64, f64)> + '_ {
        let (w, h) = (p.spec.width_m, p.spec.height_m);
        let m = n * 3 / 4;
        (0..n * m).map(move |k| {
            let (a, b) = (k % n, k / n);
            // Irrational offsets keep the probes off the grid-cell lattice.
            (
                (-0.5 + (a as f64 + 0.29) / n as f64) * w,
                (-0.5 + (b as f64 + 0.618) / m as f64) * h,
            )
        })
    }

    #[test]
    fn deterministic_by_seed() {
        let spec = PaintingSpec::new(9, 0.05, 0.04);
        let a = Painting::generate(&spec);
        let b = Painting::generate(&spec);
        let c = Painting::generate(&PaintingSpec::new(10, 0.05, 0.04));
        assert_eq!(a.height, b.height);
        assert_eq!(a.albedo, b.albedo);
        // Whatever the thread count.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let d = pool.install(|| Painting::generate(&spec));
        assert_eq!(a.height, d.height);
        assert_eq!(a.grad, d.grad);
        assert_eq!(a.layer, d.layer);
        let mut differ = 0;
        for (x, y) in grid_points(&a, 40) {
            let (sa, sb, sc) = (a.sample(x, y), b.sample(x, y), c.sample(x, y));
            assert_eq!(sa.position, sb.position);
            assert_eq!(sa.normal, sb.normal);
            assert_eq!(sa.albedo, sb.albedo);
            assert_eq!(
                (sa.f0, sa.roughness, sa.glossy),
                (sb.f0, sb.roughness, sb.glossy)
            );
            if (sa.position.z - sc.position.z).abs() > 1e-6 {
                differ += 1;
            }
        }
        assert!(
            differ > 600,
            "seeds 9 and 10 differ at only {differ} of 1200 probes"
        );
    }

    #[test]
    fn normals_are_unit_and_tilts_plausible() {
        let p = full();
        let mut tilts: Vec<f64> = grid_points(p, 400)
            .map(|(x, y)| {
                let n = p.sample(x, y).normal;
                assert!((n.length() - 1.0).abs() < 1e-12);
                assert!(n.z > 0.0);
                n.z.acos().to_degrees()
            })
            .collect();
        tilts.sort_by(f64::total_cmp);
        let mean = tilts.iter().sum::<f64>() / tilts.len() as f64;
        let p99 = tilts[tilts.len() * 99 / 100];
        let p50 = tilts[tilts.len() / 2];
        assert!((3.0..15.0).contains(&mean), "mean tilt {mean}°");
        assert!(p99 < 40.0, "p99 tilt {p99}°");
        assert!(p99 > 10.0, "p99 tilt {p99}°: strokes too flat");
        assert!(p50 > 1.0, "median tilt {p50}°");
    }

    #[test]
    fn heights_at_oil_painting_scale() {
        let p = full();
        assert!(p.min_height() >= 0.0);
        assert!(
            (0.2e-3..2.0e-3).contains(&p.max_height()),
            "max height {} m",
            p.max_height()
        );
        assert!((60..100).contains(&p.stroke_count()));
        assert_eq!(p.height(0.5, 0.0), 0.0);
    }

    #[test]
    fn finishes_and_albedo() {
        let p = full();
        let mut glossy = 0usize;
        let mut total = 0usize;
        let mut ground_or_strokes = std::collections::HashSet::new();
        for (x, y) in grid_points(p, 200) {
            let s = p.sample(x, y);
            total += 1;
            assert!(s.on_painting);
            for a in s.albedo {
                assert!((0.03..=0.9).contains(&a), "albedo {a}");
            }
            if s.glossy {
                glossy += 1;
                assert!((0.048..0.055).contains(&s.f0));
                assert!((0.04..0.06).contains(&s.roughness));
            } else {
                assert!((0.03..0.04).contains(&s.f0));
                assert!((0.25..0.45).contains(&s.roughness));
            }
            ground_or_strokes.insert((s.roughness * 1e6) as i64);
        }
        let frac = glossy as f64 / total as f64;
        assert!((0.25..0.50).contains(&frac), "glossy fraction {frac}");
        assert!(ground_or_strokes.len() > 10, "too few distinct finishes");
        let mat = p.sample(0.2, 0.0);
        assert!(!mat.on_painting && !mat.glossy);
        assert_eq!(mat.albedo, [MAT_ALBEDO; 3]);
        assert_eq!(mat.normal, DVec3::Z);
    }

    #[test]
    fn intersect_lands_on_the_height_field() {
        let p = full();
        let origin = DVec3::new(0.01, -0.02, 0.8);
        for k in 0..200 {
            let target = DVec3::new(-0.09 + k as f64 * 0.0009, 0.06 - k as f64 * 0.0006, 0.0);
            let dir = (target - origin).normalize();
            let s = p.intersect(origin, dir).expect("hit");
            assert!((s.position.z - p.height(s.position.x, s.position.y)).abs() < 1e-9);
            // The hit lies on the ray.
            let t = (s.position - origin).dot(dir);
            assert!((origin + t * dir - s.position).length() < 1e-8);
        }
        assert!(p.intersect(origin, DVec3::Z).is_none());
    }

    #[test]
    fn occlusion_basics() {
        let p = full();
        // Straight overhead light: nothing on a painting can shadow it.
        for (x, y) in grid_points(p, 40) {
            let s = p.sample(x, y);
            assert!(!p.occluded(s.position, s.position + DVec3::new(0.0, 0.0, 1.0)));
            assert!(!p.occluded(s.position, DVec3::new(x * 0.5, y * 0.5, 0.6)));
        }
        // A light below the mat plane is always hidden.
        let s = p.sample(0.0, 0.0);
        assert!(p.occluded(s.position, DVec3::new(1.0, 0.0, -0.05)));
    }
}
