//! PTM 1.2, `PTM_FORMAT_LRGB`, as the published format document defines it (T. Malzbender,
//! D. Gelb, "Polynomial Texture Map (.ptm) File Format", HP Labs, version 1.2, 11/2001):
//!
//! - §2.1–2.3: the lines `PTM_1.2`, `PTM_FORMAT_LRGB`, then the width and the height (on
//!   a line each: RTIViewer's `LRGBPtm::load` reads them with one `getLine` apiece).
//! - §2.4: a line of six scale values and a line of six bias values; a coefficient is
//!   `a_i = (raw_i - bias_i) * scale_i`. The biases are written as integers, because
//!   RTIViewer parses that line with `toInt` and refuses a file whose biases are not.
//! - §2.5, `PTM_FORMAT_LRGB`: a block of six bytes per texel, `a0 .. a5` of the luminance
//!   polynomial `L = a0 lu^2 + a1 lv^2 + a2 lu lv + a3 lu + a4 lv + a5`, followed by a
//!   block of three bytes per texel, `R G B`; both blocks in "reversed scanline order
//!   (meaning from bottom to top)", no separators. A texel's colour is `RGB * L / 255`
//!   (RTIViewer's `LRGBPtm` evaluates L in 0..255 units and scales RGB by `L / 255`).
//! - (lu, lv) is the unit light vector projected onto the image's (u, v): u to the right,
//!   v up the image (see `lights.rs` for the axes).

// Loops run over the formats' numbered coefficients, indexing several arrays by them.
#![allow(clippy::needless_range_loop)]

use glam::DVec3;

use super::solve;

pub const TERMS: usize = 6;

/// The biquadratic basis in the document's coefficient order.
pub fn basis(lu: f64, lv: f64) -> [f64; TERMS] {
    [lu * lu, lv * lv, lu * lv, lu, lv, 1.0]
}

/// The ridge of the texel fit, relative to each normal equation's diagonal.
pub const RIDGE: f64 = 1e-6;

/// One texel: the luminance polynomial (0..255 units) and its colour.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Texel {
    pub coefficients: [f32; TERMS],
    pub rgb: [u8; 3],
}

/// Fit one pixel. `values[k * 3 + c]` is channel c under light k, already divided by the
/// white (1.0 shows as 255); `dirs` are the unit light directions in RTI axes. The colour
/// is the pixel's mean chromaticity over the lights, its largest channel 255, and L
/// carries the rest: `RGB * L / 255 = 255 * value`, fitted by least squares (with a
/// vanishing ridge, [`RIDGE`]).
pub fn fit_texel(dirs: &[DVec3], values: &[f32]) -> Texel {
    let n = dirs.len();
    let mut sums = [0.0f64; 3];
    for k in 0..n {
        for (c, s) in sums.iter_mut().enumerate() {
            *s += values[k * 3 + c].max(0.0) as f64;
        }
    }
    let total = sums.iter().sum::<f64>() / 3.0;
    let chroma = if total > 0.0 {
        sums.map(|s| s / total)
    } else {
        [1.0; 3]
    };
    let peak = chroma.iter().cloned().fold(0.0, f64::max).max(1e-9);
    let rgb = chroma.map(|c| (255.0 * c / peak).round().clamp(0.0, 255.0) as u8);
    let mut ata = [0.0f64; TERMS * TERMS];
    let mut atb = [0.0f64; TERMS];
    for k in 0..n {
        let y = (values[k * 3] + values[k * 3 + 1] + values[k * 3 + 2]) as f64 / 3.0;
        let l = 255.0 * y * peak;
        let b = basis(dirs[k].x, dirs[k].y);
        for i in 0..TERMS {
            atb[i] += b[i] * l;
            for j in 0..TERMS {
                ata[i * TERMS + j] += b[i] * b[j];
            }
        }
    }
    // Lights on one zenith ring make the system singular (u² + v² is a multiple of the
    // constant term). A ridge in Marquardt's scaling (each diagonal term grown by a
    // fraction of itself: the monomials' scales differ by orders of magnitude) picks
    // one of the equal fits there, and moves a well-posed one by about that fraction.
    for i in 0..TERMS {
        ata[i * TERMS + i] *= 1.0 + RIDGE;
    }
    if !solve(&mut ata, &mut atb) {
        atb = [0.0; TERMS];
    }
    let a = atb;
    Texel {
        coefficients: a.map(|v| v as f32),
        rgb,
    }
}

/// Per-coefficient scale and (integer) bias that take the texels' range onto 0..255.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quantisation {
    pub scale: [f32; TERMS],
    pub bias: [i32; TERMS],
}

impl Quantisation {
    pub fn of(texels: &[Option<Texel>]) -> Quantisation {
        let mut lo = [f32::INFINITY; TERMS];
        let mut hi = [f32::NEG_INFINITY; TERMS];
        for t in texels.iter().flatten() {
            for i in 0..TERMS {
                lo[i] = lo[i].min(t.coefficients[i]);
                hi[i] = hi[i].max(t.coefficients[i]);
            }
        }
        let mut scale = [1.0f32; TERMS];
        let mut bias = [0i32; TERMS];
        for i in 0..TERMS {
            if !lo[i].is_finite() {
                continue;
            }
            // 254 steps, not 255: the bias is rounded up to an integer, which can shift
            // the top of the range by up to one step.
            scale[i] = ((hi[i] - lo[i]) / 254.0).max(1e-6);
            bias[i] = (-lo[i] / scale[i]).ceil() as i32;
        }
        Quantisation { scale, bias }
    }

    pub fn raw(&self, i: usize, a: f32) -> u8 {
        ((a / self.scale[i]).round() + self.bias[i] as f32).clamp(0.0, 255.0) as u8
    }
}

/// The whole file. `texels` are row-major from the top-left pixel (None: no surface).
pub fn encode(width: u32, height: u32, texels: &[Option<Texel>]) -> (Vec<u8>, Quantisation) {
    let q = Quantisation::of(texels);
    let join = |v: Vec<String>| v.join(" ");
    let mut out = format!(
        "PTM_1.2\nPTM_FORMAT_LRGB\n{width}\n{height}\n{}\n{}\n",
        join(q.scale.iter().map(|s| s.to_string()).collect()),
        join(q.bias.iter().map(|b| b.to_string()).collect()),
    )
    .into_bytes();
    let (w, h) = (width as usize, height as usize);
    let blank = Texel {
        coefficients: [0.0; TERMS],
        rgb: [0; 3],
    };
    out.reserve(w * h * 9);
    for y in (0..h).rev() {
        for t in &texels[y * w..(y + 1) * w] {
            let t = t.unwrap_or(blank);
            out.extend((0..TERMS).map(|i| q.raw(i, t.coefficients[i])));
        }
    }
    for y in (0..h).rev() {
        for t in &texels[y * w..(y + 1) * w] {
            out.extend_from_slice(&t.unwrap_or(blank).rgb);
        }
    }
    (out, q)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lights on one ring make PTM's normal equations singular (u² + v² is constant);
    /// the ridge still gives a texel that reproduces the pixel under those lights.
    #[test]
    fn a_texel_from_one_ring_of_lights_reproduces_the_pixel() {
        let dirs: Vec<DVec3> = (0..8)
            .map(|k| {
                let a = k as f64 * std::f64::consts::FRAC_PI_4;
                DVec3::new(0.7 * a.cos(), 0.7 * a.sin(), 0.714)
            })
            .collect();
        // A grey Lambertian pixel tilted toward +u.
        let n = DVec3::new(0.2, 0.0, 1.0).normalize();
        let values: Vec<f32> = dirs
            .iter()
            .flat_map(|d| [(0.5 * n.dot(*d)) as f32; 3])
            .collect();
        let t = fit_texel(&dirs, &values);
        assert!(t.coefficients.iter().any(|c| *c != 0.0));
        for (d, v) in dirs.iter().zip(values.chunks(3)) {
            let b = basis(d.x, d.y);
            let l: f64 = (0..TERMS).map(|i| b[i] * t.coefficients[i] as f64).sum();
            let want = 255.0 * v[0] as f64;
            assert!((l - want).abs() < 0.01 * want, "{l} vs {want}");
        }
    }
}
