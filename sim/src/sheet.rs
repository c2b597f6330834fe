//! The roughness-to-displacements paper's kind of sample (its Figs. 3–5): a nominally
//! flat, strongly textured, moderately glossy surface with local deformations. Here a
//! sheet of coated, printed paper in the plane `z = 0`: a column of text, a colour
//! illustration and a halftone screen printed on a cream stock, under one uniform gloss
//! (the paper's "specularity is a global material property"), with an embossed seal,
//! three dents of different depths and a soft fold across the whole sheet.
//!
//! Everything is analytic: the height, its gradient (so the normals) and the albedo are
//! closed-form functions of (x, y), so the render and the ground truth read the same
//! numbers at any resolution. The gloss is the simulator's Beckmann lobe with exact
//! Fresnel and Smith shadowing ([`crate::brdf`]), not the Ward model the method fits.

use glam::{DVec2, DVec3};

use crate::camera::Surface;
use crate::scene::SurfaceSample;

/// The coating: normal-incidence Fresnel reflectance and Beckmann m (about 9°).
pub const SHEET_F0: f64 = 0.05;
pub const SHEET_ROUGHNESS: f64 = 0.15;

/// The dark mat the sheet lies on, where the view sees past it.
const MAT_ALBEDO: f64 = 0.05;
const MAT_ROUGHNESS: f64 = 0.6;

const PAPER: [f64; 3] = [0.82, 0.78, 0.66];
const INK: [f64; 3] = [0.07, 0.065, 0.075];
/// The illustration's inks, mixed by smooth noise.
const PALETTE: [[f64; 3]; 4] = [
    [0.62, 0.16, 0.10], // red ochre
    [0.10, 0.22, 0.55], // blue
    [0.18, 0.45, 0.20], // green
    [0.85, 0.66, 0.18], // yellow
];

/// What to build: the seed fixes the text's words, the illustration and the paper's fibre.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SheetSpec {
    pub seed: u64,
    /// The sheet's size (m), centred on the world origin.
    pub width_m: f64,
    pub height_m: f64,
}

/// One local deformation of the sheet: its height (m) and gradient at a point.
#[derive(Clone, Copy, Debug)]
enum Deformation {
    /// A raised disc with a cosine rim: flat top at `height` inside `radius - rim`.
    Emboss {
        centre: DVec2,
        radius: f64,
        rim: f64,
        height: f64,
    },
    /// A Gaussian hollow of the given depth and spread.
    Dent {
        centre: DVec2,
        sigma: f64,
        depth: f64,
    },
    /// A ridge `height · sech(d / width)` along the line through `point` with unit
    /// direction `along`.
    Fold {
        point: DVec2,
        along: DVec2,
        width: f64,
        height: f64,
    },
}

impl Deformation {
    fn eval(&self, p: DVec2) -> (f64, DVec2) {
        match *self {
            Deformation::Emboss {
                centre,
                radius,
                rim,
                height,
            } => {
                let d = p - centre;
                let r = d.length();
                let inner = radius - rim;
                if r >= radius {
                    (0.0, DVec2::ZERO)
                } else if r <= inner {
                    (height, DVec2::ZERO)
                } else {
                    let t = (r - inner) / rim;
                    let h = height * 0.5 * (1.0 + (std::f64::consts::PI * t).cos());
                    let dh_dr = -height * 0.5 * std::f64::consts::PI / rim
                        * (std::f64::consts::PI * t).sin();
                    (h, d / r * dh_dr)
                }
            }
            Deformation::Dent {
                centre,
                sigma,
                depth,
            } => {
                let d = p - centre;
                let g = (-d.length_squared() / (2.0 * sigma * sigma)).exp();
                (-depth * g, d * (depth * g / (sigma * sigma)))
            }
            Deformation::Fold {
                point,
                along,
                width,
                height,
            } => {
                let across = DVec2::new(-along.y, along.x);
                let u = (p - point).dot(across) / width;
                let sech = 1.0 / u.cosh();
                (height * sech, across * (-height * sech * u.tanh() / width))
            }
        }
    }
}

/// A generated sheet.
#[derive(Debug)]
pub struct Sheet {
    spec: SheetSpec,
    half: DVec2,
    deformations: Vec<Deformation>,
    /// Above every deformation (m): the shadow march stops there.
    max_height: f64,
    seed: u64,
}

impl Sheet {
    pub fn generate(spec: &SheetSpec) -> Sheet {
        assert!(
            spec.width_m > 0.0 && spec.height_m > 0.0,
            "a sheet has a size"
        );
        let half = DVec2::new(spec.width_m, spec.height_m) / 2.0;
        // Placed in units of the half-size, so a larger sheet keeps its layout; sizes in
        // millimetres, as a bookbinder's tools and a careless thumb make them.
        let at = |u: f64, v: f64| DVec2::new(u * half.x, v * half.y);
        let mm = 1e-3;
        let deformations = vec![
            // A blind-embossed seal on the text: 17° at its steepest.
            Deformation::Emboss {
                centre: at(-0.45, 0.35),
                radius: 9.0 * mm,
                rim: 2.5 * mm,
                height: 0.5 * mm,
            },
            // Dents, from shallow (6°) to deep (14°), on the illustration and the screen.
            Deformation::Dent {
                centre: at(0.45, 0.45),
                sigma: 2.5 * mm,
                depth: 0.4 * mm,
            },
            Deformation::Dent {
                centre: at(0.55, -0.55),
                sigma: 2.0 * mm,
                depth: 0.8 * mm,
            },
            Deformation::Dent {
                centre: at(-0.5, -0.5),
                sigma: 3.0 * mm,
                depth: 0.6 * mm,
            },
            // A soft fold from the lower left to the upper right: 11° on its flanks.
            Deformation::Fold {
                point: at(0.0, 0.0),
                along: DVec2::new(1.0, 0.55).normalize(),
                width: 2.0 * mm,
                height: 0.8 * mm,
            },
        ];
        // The seal's top on the fold's crest.
        let max_height = 0.5 * mm + 0.8 * mm;
        Sheet {
            spec: *spec,
            half,
            deformations,
            max_height,
            seed: spec.seed,
        }
    }

    pub fn spec(&self) -> &SheetSpec {
        &self.spec
    }

    fn inside(&self, x: f64, y: f64) -> bool {
        x.abs() < self.half.x && y.abs() < self.half.y
    }

    /// Height (m) and gradient of the sheet at (x, y); 0 on the mat.
    pub fn height(&self, x: f64, y: f64) -> (f64, DVec2) {
        if !self.inside(x, y) {
            return (0.0, DVec2::ZERO);
        }
        let p = DVec2::new(x, y);
        self.deformations
            .iter()
            .map(|d| d.eval(p))
            .fold((0.0, DVec2::ZERO), |(h, g), (dh, dg)| (h + dh, g + dg))
    }

    /// The printed albedo at (x, y), linear RGB.
    pub fn albedo(&self, x: f64, y: f64) -> [f64; 3] {
        let (u, v) = (x / self.half.x, y / self.half.y);
        // The stock's fibre: a few per cent, at paper-fibre scale (0.3 mm).
        let fibre = 1.0 + 0.04 * (value_noise(self.seed, x / 0.3e-3, y / 0.3e-3) - 0.5);
        let paper = PAPER.map(|c| c * fibre);
        let printed = if u < -0.02 {
            self.text(x, y)
        } else if v > -0.15 {
            Some(self.illustration(x, y))
        } else {
            self.halftone(x, y)
        };
        printed.unwrap_or(paper).map(|c| c.clamp(0.0, 1.0))
    }

    /// A column of large type: lines 4 mm apart, words 2.6 mm high, 1.2 mm apart.
    fn text(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        let (line_pitch, x_height, gap) = (4.0e-3, 2.6e-3, 1.2e-3);
        let line = (y / line_pitch).floor();
        if y - line * line_pitch > x_height {
            return None;
        }
        // Words of 3 to 12 mm, drawn per line from the seed.
        let mut start = -self.half.x;
        let mut k = 0u64;
        while start < x {
            let len = 3.0e-3 + 9.0e-3 * hash01(self.seed, line as i64, k as i64, 1);
            if x < start + len {
                // Letters within the word: stems 0.7 mm wide every 1.6 mm.
                let within = (x - start) % 1.6e-3;
                return (within < 0.7e-3).then_some(INK);
            }
            start += len + gap;
            k += 1;
        }
        None
    }

    /// Smooth colour fields, mixed from the palette by two noises at 6 mm.
    fn illustration(&self, x: f64, y: f64) -> [f64; 3] {
        let a = value_noise(self.seed ^ 0x11, x / 6e-3, y / 6e-3);
        let b = value_noise(self.seed ^ 0x22, x / 6e-3, y / 6e-3);
        let (i, j) = ((a * 3.999) as usize, (b * 3.999) as usize);
        let w = (a * 4.0).fract();
        std::array::from_fn(|c| PALETTE[i][c] * (1.0 - w) + PALETTE[(i + j) % 4][c] * w)
    }

    /// A 2 mm halftone screen whose dots grow from left to right.
    fn halftone(&self, x: f64, y: f64) -> Option<[f64; 3]> {
        let pitch = 2.0e-3;
        let cell = DVec2::new(x / pitch, y / pitch);
        let d = (cell - cell.floor() - DVec2::splat(0.5)).length() * pitch;
        let coverage = ((x / self.half.x) + 1.0) / 2.0;
        let radius = 0.5 * pitch * coverage.clamp(0.1, 1.0);
        (d < radius).then_some([0.12, 0.10, 0.30])
    }

    /// The surface at (x, y).
    pub fn sample(&self, x: f64, y: f64) -> SurfaceSample {
        if !self.inside(x, y) {
            return SurfaceSample {
                position: DVec3::new(x, y, 0.0),
                normal: DVec3::Z,
                albedo: [MAT_ALBEDO; 3],
                f0: SHEET_F0,
                roughness: MAT_ROUGHNESS,
                glossy: false,
                on_painting: false,
            };
        }
        let (h, g) = self.height(x, y);
        SurfaceSample {
            position: DVec3::new(x, y, h),
            normal: DVec3::new(-g.x, -g.y, 1.0).normalize(),
            albedo: self.albedo(x, y),
            f0: SHEET_F0,
            roughness: SHEET_ROUGHNESS,
            glossy: true,
            on_painting: true,
        }
    }
}

impl Surface for Sheet {
    /// Fixed-point iteration `z ← h(x(z), y(z))`: converges for rays steeper than the
    /// sheet's slopes (camera rays are within a few degrees of the normal).
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<SurfaceSample> {
        if dir.z >= -1e-12 {
            return None;
        }
        let mut h = 0.0;
        for _ in 0..32 {
            let t = (h - origin.z) / dir.z;
            if t < 0.0 {
                return None;
            }
            let p = origin + t * dir;
            let next = self.height(p.x, p.y).0;
            let done = (next - h).abs() < 1e-11;
            h = next;
            if done {
                break;
            }
        }
        let p = origin + ((h - origin.z) / dir.z) * dir;
        Some(self.sample(p.x, p.y))
    }

    /// Marches the path in 0.1 mm steps until it rises above the highest deformation.
    fn occluded(&self, point: DVec3, light: DVec3) -> bool {
        const EPS: f64 = 1e-7;
        let d = light - point;
        if d.z <= 0.0 {
            return true;
        }
        let dxy = d.truncate().length();
        if dxy < 1e-12 {
            return false;
        }
        let step = 0.1e-3 / dxy;
        let mut s = 2.0 * step;
        while s < 1.0 {
            let q = point + d * s;
            if q.z > self.max_height + EPS {
                return false;
            }
            if self.height(q.x, q.y).0 > q.z + EPS {
                return true;
            }
            s += step;
        }
        false
    }
}

/// A uniform value in [0, 1) from the seed and three integers (SplitMix64's finaliser).
fn hash01(seed: u64, i: i64, j: i64, k: i64) -> f64 {
    let mut z = seed
        ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (j as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
        ^ (k as u64).wrapping_mul(0x1656_67b1_9e37_79f9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Smooth noise in [0, 1]: lattice values blended with a smoothstep.
fn value_noise(seed: u64, x: f64, y: f64) -> f64 {
    let (i, j) = (x.floor(), y.floor());
    let (tx, ty) = (x - i, y - j);
    let (sx, sy) = (tx * tx * (3.0 - 2.0 * tx), ty * ty * (3.0 - 2.0 * ty));
    let (i, j) = (i as i64, j as i64);
    let v = |a: i64, b: i64| hash01(seed, i + a, j + b, 7);
    let top = v(0, 0) * (1.0 - sx) + v(1, 0) * sx;
    let bottom = v(0, 1) * (1.0 - sx) + v(1, 1) * sx;
    top * (1.0 - sy) + bottom * sy
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sheet() -> Sheet {
        Sheet::generate(&SheetSpec {
            seed: 5,
            width_m: 0.2,
            height_m: 0.15,
        })
    }

    #[test]
    fn the_gradient_is_the_height_s() {
        let s = sheet();
        let e = 1e-7;
        for (x, y) in [
            (-0.045, 0.0262),
            (-0.0386, 0.0262),
            (0.045, 0.035),
            (0.001, 0.0),
        ] {
            let (_, g) = s.height(x, y);
            let dx = (s.height(x + e, y).0 - s.height(x - e, y).0) / (2.0 * e);
            let dy = (s.height(x, y + e).0 - s.height(x, y - e).0) / (2.0 * e);
            assert!(
                (g.x - dx).abs() < 1e-5 && (g.y - dy).abs() < 1e-5,
                "{g} vs {dx} {dy}"
            );
        }
    }

    #[test]
    fn the_deformations_tilt_the_normal_as_drawn_and_the_rest_is_flat() {
        let s = sheet();
        let tilt = |x: f64, y: f64| s.sample(x, y).normal.z.acos().to_degrees();
        let mut steepest: f64 = 0.0;
        // Across the seal's rim.
        for k in 0..200 {
            steepest = steepest.max(tilt(-0.045 + 6.5e-3 + k as f64 * 2.5e-3 / 200.0, 0.02625));
        }
        assert!((steepest - 17.4).abs() < 0.3, "seal rim {steepest}°");
        // Far from every deformation the sheet is flat.
        assert!(tilt(-0.08, 0.06) < 0.01);
        // A ray finds the raised seal's top.
        let hit = s
            .intersect(DVec3::new(-0.045, 0.02625, 0.8), DVec3::NEG_Z)
            .unwrap();
        assert!((hit.position.z - 0.5e-3).abs() < 1e-9);
    }

    #[test]
    fn the_print_is_strongly_textured() {
        let s = sheet();
        let lum = |x: f64, y: f64| {
            let a = s.albedo(x, y);
            0.2126 * a[0] + 0.7152 * a[1] + 0.0722 * a[2]
        };
        let row: Vec<f64> = (0..400)
            .map(|k| lum(-0.09 + k as f64 * 0.45e-3, 0.0301))
            .collect();
        let (lo, hi) = row
            .iter()
            .fold((1.0f64, 0.0f64), |(lo, hi), v| (lo.min(*v), hi.max(*v)));
        assert!(lo < 0.1 && hi > 0.7, "luminance {lo}..{hi}");
    }
}
