//! The hemispherical-harmonics `.rti` that RTIBuilder writes, byte for byte as its
//! fitter does (Cultural Heritage Imaging's `hshfitter`, `HshFitter::hsh_save`) and as
//! RTIViewer (`Hsh::loadData` with `urti`) and relight (`LRti::loadHSH`) read it:
//!
//! ```text
//! #HSH1.2\r\n
//! 3\r\n                        RTI type: 3 = HSH
//! W H 3\r\n                    width, height, colour bands
//! T 2 1\r\n                    terms (order^2: 4 or 9), basis type 2, 1 byte a term
//! f32 LE x T                   scale (max - min of each term over the image)
//! f32 LE x T                   bias (min)
//! u8 x W*H*3*T                 rows top to bottom, for each pixel all R terms, then G, B
//! ```
//!
//! A term is `byte / 255 * scale + bias`, in the units of an 8-bit image over 255 (the
//! fitter reads pixels as `(byte + 1) / 255`). The basis is the fitter's
//! `make_hsh_matrix`, with `phi = atan2(ly, lx)` in [0, 2 pi) and `theta = acos(lz)` of
//! the unit light direction in RTI axes. Unlike PTM, HSH rows run top to bottom.

// Loops run over the formats' numbered coefficients, indexing several arrays by them.
#![allow(clippy::needless_range_loop)]

use glam::DVec3;
use std::f64::consts::PI;

use super::solve;

/// The fitter's basis of order 2 (4 terms) or 3 (9 terms), in its term order.
pub fn basis(order: usize, d: DVec3, out: &mut [f64]) {
    let mut phi = d.y.atan2(d.x);
    if phi < 0.0 {
        phi += 2.0 * PI;
    }
    let ct = d.z.clamp(0.0, 1.0);
    let s = (ct - ct * ct).max(0.0).sqrt();
    out[0] = 1.0 / (2.0 * PI).sqrt();
    out[1] = (6.0 / PI).sqrt() * (phi.cos() * s);
    out[2] = (3.0 / (2.0 * PI)).sqrt() * (-1.0 + 2.0 * ct);
    out[3] = (6.0 / PI).sqrt() * (s * phi.sin());
    if order > 2 {
        out[4] = (30.0 / PI).sqrt() * ((2.0 * phi).cos() * (-ct + ct * ct));
        out[5] = (30.0 / PI).sqrt() * (phi.cos() * (-1.0 + 2.0 * ct) * s);
        out[6] = (5.0 / (2.0 * PI)).sqrt() * (1.0 - 6.0 * ct + 6.0 * ct * ct);
        out[7] = (30.0 / PI).sqrt() * ((-1.0 + 2.0 * ct) * s * phi.sin());
        out[8] = (30.0 / PI).sqrt() * ((-ct + ct * ct) * (2.0 * phi).sin());
    }
}

/// Ridge weight, relative to the mean diagonal of the normal equations.
pub const RIDGE: f64 = 1e-3;

/// Fit one pixel: `values[k * 3 + c]` (already over the white) by ridge-regularised least
/// squares ([`RIDGE`]) in the basis of `terms` terms; the result is channel-major, R's terms, then G's, then B's.
pub fn fit_pixel(terms: usize, dirs: &[DVec3], values: &[f32]) -> Vec<f32> {
    let order = if terms == 4 { 2 } else { 3 };
    let mut ata = [0.0f64; 81];
    let mut atb = [[0.0f64; 9]; 3];
    let mut b = [0.0f64; 9];
    for (k, d) in dirs.iter().enumerate() {
        basis(order, *d, &mut b);
        for i in 0..terms {
            for (c, rhs) in atb.iter_mut().enumerate() {
                rhs[i] += b[i] * values[k * 3 + c] as f64;
            }
            for j in 0..terms {
                ata[i * terms + j] += b[i] * b[j];
            }
        }
    }
    // Ridge: a panel's lights lie on few zenith rings, so the 9-term basis is close to
    // singular at some pixels; unbounded coefficients there would stretch every term's
    // 8-bit range and wash out the rest of the image.
    let ridge = RIDGE * (0..terms).map(|i| ata[i * terms + i]).sum::<f64>() / terms as f64;
    for i in 0..terms {
        ata[i * terms + i] += ridge;
    }
    let mut out = Vec::with_capacity(3 * terms);
    for rhs in &mut atb {
        let mut a = ata;
        if !solve(&mut a[..terms * terms], &mut rhs[..terms]) {
            rhs.fill(0.0);
        }
        out.extend(rhs[..terms].iter().map(|v| *v as f32));
    }
    out
}

/// The whole file. `pixels` are row-major from the top-left pixel, each 3 * terms values
/// channel-major (None: no surface, written as the range's minimum).
pub fn encode(width: u32, height: u32, terms: usize, pixels: &[Option<Vec<f32>>]) -> Vec<u8> {
    let mut lo = vec![f32::INFINITY; terms];
    let mut hi = vec![f32::NEG_INFINITY; terms];
    for p in pixels.iter().flatten() {
        for (i, v) in p.iter().enumerate() {
            lo[i % terms] = lo[i % terms].min(*v);
            hi[i % terms] = hi[i % terms].max(*v);
        }
    }
    for i in 0..terms {
        if !lo[i].is_finite() {
            (lo[i], hi[i]) = (0.0, 1.0);
        }
    }
    let scale: Vec<f32> = (0..terms).map(|i| (hi[i] - lo[i]).max(1e-9)).collect();
    let mut out = format!("#HSH1.2\r\n3\r\n{width} {height} 3\r\n{terms} 2 1\r\n").into_bytes();
    for s in &scale {
        out.extend_from_slice(&s.to_le_bytes());
    }
    for b in &lo {
        out.extend_from_slice(&b.to_le_bytes());
    }
    out.reserve(pixels.len() * 3 * terms);
    for p in pixels {
        match p {
            Some(p) => out.extend(p.iter().enumerate().map(|(i, v)| {
                let t = i % terms;
                ((v - lo[t]) / scale[t] * 255.0).round().clamp(0.0, 255.0) as u8
            })),
            None => out.extend(std::iter::repeat_n(0u8, 3 * terms)),
        }
    }
    out
}
