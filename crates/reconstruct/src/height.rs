//! Height from normals: least-squares integration of a normal map (Poisson equation with
//! natural boundary, solved with a DCT), and a shaded preview of the result.
//!
//! Frames (DESIGN.md "Frames and units"): world x to the right of the image, y UP the image,
//! z toward the camera; images are row-major from the top-left pixel, so pixel (i, j) is
//! column i, row j, and row j grows toward world −y. For a height field z = h(x, y) with
//! normal (nx, ny, nz), nz > 0: ∂h/∂x = −nx/nz and ∂h/∂y = −ny/nz. Per pixel step that is
//!
//! ```text
//! along a row    (i + 1): Δh = −nx/nz · dx
//! down a column  (j + 1): Δh = +ny/nz · dy      (one row down is −dy in world y)
//! ```
//!
//! The discrete problem: every pair of 4-neighbours (an "edge") carries a target difference
//! g_e, the mean of its two pixels' per-step gradients (trapezoid rule, exact for planes and
//! second-order accurate otherwise), and the height minimises Σ_e (h_b − h_a − g_e)². Its
//! normal equations are the graph Laplacian of the grid (the 5-point Laplacian with natural
//! / Neumann boundary) equal to the divergence of the edge gradients. That Laplacian is
//! diagonalised by the 2-D DCT-II, with eigenvalues (2cos(πu/W) − 2) + (2cos(πv/H) − 2), so
//! one forward DCT-II, a division and one DCT-III solve it in O(N log N)
//! (Simchony, Chellappa & Shao 1990; Agrawal, Raskar & Chellappa 2006). Because the boundary
//! is natural rather than periodic, consistent gradients are recovered without boundary
//! bias.
//!
//! Unusable pixels (`valid == false`, a non-finite normal, or nz <= [`MIN_NZ`]) have no
//! gradient: an edge between a usable and an unusable pixel takes the usable pixel's
//! gradient, and an edge between two unusable pixels has target 0. Holes are therefore
//! spanned by the smoothest (harmonic) membrane that meets their rims; their heights are
//! finite but are interpolation, not measurement. They are excluded from the plane fit.

use rayon::prelude::*;
use rustdct::DctPlanner;

/// Normals with nz at or below this are too steep to integrate (slope over ~20) and are
/// treated like invalid pixels.
pub const MIN_NZ: f32 = 0.05;

/// Height map (metres, row-major like the normals) whose gradient best matches the normals
/// in least squares (Poisson equation with natural / Neumann boundary, solved with a DCT),
/// then flattened: the best-fit plane a + b x + c y over the usable pixels is subtracted so
/// the result has zero mean and no tilt there.
///
/// `pixel_pitch_m` = (dx, dy): the size of one pixel on the surface in metres (camera
/// distance / focal length).
///
/// Pixels with `valid[k] == false`, a non-finite normal or nz <= [`MIN_NZ`] contribute no
/// gradient (edges touching them use only the other pixel's gradient, edges between two
/// of them have target difference 0; see the module docs). Every output value is finite.
///
/// # Panics
/// If `normals` or `valid` is not `width * height` long.
pub fn integrate_normals(
    normals: &[[f32; 3]],
    valid: &[bool],
    width: usize,
    height: usize,
    pixel_pitch_m: (f64, f64),
) -> Vec<f32> {
    let n = width * height;
    assert_eq!(normals.len(), n, "normals must be width * height long");
    assert_eq!(valid.len(), n, "valid must be width * height long");
    if n == 0 {
        return Vec::new();
    }
    let grads = Gradients {
        normals,
        valid,
        dx: pixel_pitch_m.0,
        dy: pixel_pitch_m.1,
    };
    let mut h = divergence(&grads, width, height);
    solve_poisson_neumann(&mut h, width, height);
    let usable = |k: usize| grads.at(k).is_some();
    let plane = fit_plane(&h, width, height, &usable);
    h.par_chunks(width)
        .enumerate()
        .flat_map_iter(|(j, row)| {
            row.iter()
                .enumerate()
                .map(move |(i, &v)| (v - plane.at(i, j, width, height)) as f32)
        })
        .collect()
}

/// A shaded preview of a height map (Lambertian shading of the height field under a light
/// from the upper left of the image at 45° elevation), 8-bit grey, for height.png.
///
/// The light direction is (−1, +1, √2)/2 in the world frame (toward −x, +y = up the image,
/// and the camera). Slopes come from central differences (one-sided at the border); a flat
/// map shades to round(255 · cos 45°) = 180 everywhere. Non-finite heights count as flat.
///
/// # Panics
/// If `height_m` is not `width * height` long.
pub fn shaded_preview(
    height_m: &[f32],
    width: usize,
    height: usize,
    pixel_pitch_m: (f64, f64),
) -> Vec<u8> {
    assert_eq!(
        height_m.len(),
        width * height,
        "height_m must be width * height long"
    );
    if width == 0 || height == 0 {
        return Vec::new();
    }
    let (dx, dy) = pixel_pitch_m;
    let s = std::f64::consts::FRAC_1_SQRT_2;
    let light = [-0.5, 0.5, s];
    let h = |i: usize, j: usize| {
        let v = height_m[j * width + i] as f64;
        if v.is_finite() { v } else { 0.0 }
    };
    // Derivative along one axis by central differences, one-sided at the ends; `step` is the
    // world distance between neighbouring samples.
    let deriv = |lo: f64, hi: f64, span: usize, step: f64| {
        if span == 0 || step == 0.0 {
            0.0
        } else {
            (hi - lo) / (span as f64 * step)
        }
    };
    let mut out = vec![0u8; width * height];
    out.par_chunks_mut(width).enumerate().for_each(|(j, row)| {
        let (j0, j1) = (j.saturating_sub(1), (j + 1).min(height - 1));
        for (i, px) in row.iter_mut().enumerate() {
            let (i0, i1) = (i.saturating_sub(1), (i + 1).min(width - 1));
            let hx = deriv(h(i0, j), h(i1, j), i1 - i0, dx);
            // Rows run toward world −y, so ∂h/∂y is minus the derivative down the rows.
            let hy = -deriv(h(i, j0), h(i, j1), j1 - j0, dy);
            let norm = (hx * hx + hy * hy + 1.0).sqrt();
            let shade = (-hx * light[0] - hy * light[1] + light[2]) / norm;
            let shade = if shade.is_finite() { shade } else { s };
            *px = (255.0 * shade.clamp(0.0, 1.0)).round() as u8;
        }
    });
    out
}

/// Per-pixel height differences per pixel step (see the module docs for the signs).
struct Gradients<'a> {
    normals: &'a [[f32; 3]],
    valid: &'a [bool],
    dx: f64,
    dy: f64,
}

impl Gradients<'_> {
    /// (Δh to the next column, Δh to the next row) at pixel `k`, or None if it is unusable.
    fn at(&self, k: usize) -> Option<(f64, f64)> {
        let [nx, ny, nz] = self.normals[k];
        if !(self.valid[k] && nx.is_finite() && ny.is_finite() && nz > MIN_NZ) {
            return None;
        }
        let gi = -(nx as f64) / nz as f64 * self.dx;
        let gj = ny as f64 / nz as f64 * self.dy;
        (gi.is_finite() && gj.is_finite()).then_some((gi, gj))
    }

    /// Target difference h[b] − h[a] on the edge between pixels a and b; `pick` chooses the
    /// component along the edge.
    fn edge(&self, a: usize, b: usize, pick: fn((f64, f64)) -> f64) -> f64 {
        match (self.at(a).map(pick), self.at(b).map(pick)) {
            (Some(ga), Some(gb)) => 0.5 * (ga + gb),
            (Some(g), None) | (None, Some(g)) => g,
            (None, None) => 0.0,
        }
    }
}

/// Divergence of the edge targets (row-major, f64), the right-hand side of the normal
/// equations L h = d with (L h)[k] = Σ over k's neighbours n of (h[n] − h[k]) (the Neumann
/// Laplacian): d[k] = g(k→right) − g(left→k) + g(k→below) − g(above→k), edges that leave
/// the grid omitted.
fn divergence(g: &Gradients<'_>, width: usize, height: usize) -> Vec<f64> {
    let pick_i = |p: (f64, f64)| p.0;
    let pick_j = |p: (f64, f64)| p.1;
    let mut d = vec![0.0f64; width * height];
    d.par_chunks_mut(width).enumerate().for_each(|(j, row)| {
        for (i, out) in row.iter_mut().enumerate() {
            let k = j * width + i;
            let mut v = 0.0;
            if i + 1 < width {
                v += g.edge(k, k + 1, pick_i);
            }
            if i > 0 {
                v -= g.edge(k - 1, k, pick_i);
            }
            if j + 1 < height {
                v += g.edge(k, k + width, pick_j);
            }
            if j > 0 {
                v -= g.edge(k - width, k, pick_j);
            }
            *out = v;
        }
    });
    d
}

/// Solves L h = d in place (L the 5-point Laplacian with Neumann boundary on a
/// `width` × `height` grid, unit spacing), returning the zero-mean solution. `d` must sum to
/// zero (a divergence does); its mean is ignored otherwise.
fn solve_poisson_neumann(data: &mut [f64], width: usize, height: usize) {
    let mut planner = DctPlanner::<f64>::new();
    let row_dct = planner.plan_dct2(width);
    let col_dct = planner.plan_dct2(height);

    // Forward DCT-II along rows, then along columns (as rows of the transpose).
    let row_scratch = row_dct.get_scratch_len();
    let col_scratch = col_dct.get_scratch_len();
    transform_rows(data, width, row_scratch, |buf, scratch| {
        row_dct.process_dct2_with_scratch(buf, scratch)
    });
    let mut t = vec![0.0f64; data.len()];
    transpose(data, &mut t, width, height);
    transform_rows(&mut t, height, col_scratch, |buf, scratch| {
        col_dct.process_dct2_with_scratch(buf, scratch)
    });

    // Divide by the eigenvalues. `t` is indexed [u][v]: u the column frequency, v the row
    // frequency. DCT-III ∘ DCT-II = N/2 per axis, folded in here.
    let lam_u: Vec<f64> = (0..width).map(|u| eigen(u, width)).collect();
    let lam_v: Vec<f64> = (0..height).map(|v| eigen(v, height)).collect();
    let scale = 4.0 / (width as f64 * height as f64);
    t.par_chunks_mut(height).enumerate().for_each(|(u, row)| {
        for (v, c) in row.iter_mut().enumerate() {
            let lam = lam_u[u] + lam_v[v];
            *c = if u == 0 && v == 0 {
                0.0
            } else {
                *c * scale / lam
            };
        }
    });

    // Inverse: DCT-III along columns, back to row-major, DCT-III along rows.
    transform_rows(&mut t, height, col_scratch, |buf, scratch| {
        col_dct.process_dct3_with_scratch(buf, scratch)
    });
    transpose(&t, data, height, width);
    drop(t);
    transform_rows(data, width, row_scratch, |buf, scratch| {
        row_dct.process_dct3_with_scratch(buf, scratch)
    });
}

/// Eigenvalue of the 1-D Neumann path Laplacian of length n for the DCT-II mode k.
fn eigen(k: usize, n: usize) -> f64 {
    2.0 * (std::f64::consts::PI * k as f64 / n as f64).cos() - 2.0
}

/// Runs `f` on every row (length `len`) of `data` in parallel, with a scratch buffer of
/// `scratch_len` per rayon task.
fn transform_rows(
    data: &mut [f64],
    len: usize,
    scratch_len: usize,
    f: impl Fn(&mut [f64], &mut [f64]) + Sync,
) {
    data.par_chunks_mut(len)
        .for_each_init(|| vec![0.0f64; scratch_len], |scratch, row| f(row, scratch));
}

/// `dst` (cols × rows) = transpose of `src` (rows × cols), row-major, in parallel bands.
fn transpose(src: &[f64], dst: &mut [f64], cols: usize, rows: usize) {
    const BAND: usize = 16;
    dst.par_chunks_mut(BAND * rows)
        .enumerate()
        .for_each(|(band, out)| {
            let c0 = band * BAND;
            let nc = out.len() / rows;
            for r in 0..rows {
                let src_row = &src[r * cols + c0..r * cols + c0 + nc];
                for (dc, &v) in src_row.iter().enumerate() {
                    out[dc * rows + r] = v;
                }
            }
        });
}

/// The plane a + b·ci + c·cj (ci, cj pixel coordinates centred on the image).
#[derive(Clone, Copy, Debug, Default)]
struct Plane {
    a: f64,
    b: f64,
    c: f64,
}

impl Plane {
    fn at(&self, i: usize, j: usize, width: usize, height: usize) -> f64 {
        let (ci, cj) = centred(i, j, width, height);
        self.a + self.b * ci + self.c * cj
    }
}

fn centred(i: usize, j: usize, width: usize, height: usize) -> (f64, f64) {
    (
        i as f64 - 0.5 * (width as f64 - 1.0),
        j as f64 - 0.5 * (height as f64 - 1.0),
    )
}

/// Least-squares plane through `h` over the pixels where `use_px` holds. Falls back to the
/// mean (no tilt) when the pixels do not span a plane, and to 0 when there are none.
fn fit_plane(
    h: &[f64],
    width: usize,
    height: usize,
    use_px: &(impl Fn(usize) -> bool + Sync),
) -> Plane {
    // Sums of 1, ci, cj, ci², ci·cj, cj², h, h·ci, h·cj.
    let s = h
        .par_chunks(width)
        .enumerate()
        .map(|(j, row)| {
            let mut s = [0.0f64; 9];
            for (i, &v) in row.iter().enumerate() {
                if !use_px(j * width + i) {
                    continue;
                }
                let (x, y) = centred(i, j, width, height);
                for (acc, t) in s
                    .iter_mut()
                    .zip([1.0, x, y, x * x, x * y, y * y, v, v * x, v * y])
                {
                    *acc += t;
                }
            }
            s
        })
        .reduce(|| [0.0; 9], |a, b| std::array::from_fn(|k| a[k] + b[k]));
    let [n, sx, sy, sxx, sxy, syy, sh, shx, shy] = s;
    if n == 0.0 {
        return Plane::default();
    }
    let m = [[n, sx, sy], [sx, sxx, sxy], [sy, sxy, syy]];
    let det = det3(&m);
    // The centred second moments are at least ~n for any two distinct columns and rows; a
    // determinant far below n³ means the pixels are (nearly) collinear.
    if det.abs() <= 1e-9 * n * n * n {
        return Plane {
            a: sh / n,
            b: 0.0,
            c: 0.0,
        };
    }
    let rhs = [sh, shx, shy];
    let solve = |col: usize| {
        let mut mc = m;
        for r in 0..3 {
            mc[r][col] = rhs[r];
        }
        det3(&mc) / det
    };
    Plane {
        a: solve(0),
        b: solve(1),
        c: solve(2),
    }
}

fn det3(m: &[[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const PITCH: (f64, f64) = (2e-4, 2e-4);

    /// World (x, y) of pixel (i, j)'s centre: y is up the image, rows run down.
    fn world(i: usize, j: usize, (dx, dy): (f64, f64)) -> (f64, f64) {
        ((i as f64 + 0.5) * dx, -(j as f64 + 0.5) * dy)
    }

    /// Heights and analytic normals of a surface given as (x, y) -> (h, ∂h/∂x, ∂h/∂y).
    fn sample(
        w: usize,
        h: usize,
        pitch: (f64, f64),
        f: impl Fn(f64, f64) -> (f64, f64, f64),
    ) -> (Vec<f64>, Vec<[f32; 3]>) {
        let mut heights = Vec::with_capacity(w * h);
        let mut normals = Vec::with_capacity(w * h);
        for j in 0..h {
            for i in 0..w {
                let (x, y) = world(i, j, pitch);
                let (z, hx, hy) = f(x, y);
                let len = (hx * hx + hy * hy + 1.0).sqrt();
                heights.push(z);
                normals.push([(-hx / len) as f32, (-hy / len) as f32, (1.0 / len) as f32]);
            }
        }
        (heights, normals)
    }

    /// The truth flattened exactly like the output (plane fit over the `use_px` pixels).
    fn flatten(h: &[f64], w: usize, ht: usize, use_px: impl Fn(usize) -> bool + Sync) -> Vec<f64> {
        let p = fit_plane(h, w, ht, &use_px);
        (0..w * ht)
            .map(|k| h[k] - p.at(k % w, k / w, w, ht))
            .collect()
    }

    fn range(v: &[f64]) -> f64 {
        let (lo, hi) = v
            .iter()
            .fold((f64::MAX, f64::MIN), |(lo, hi), &x| (lo.min(x), hi.max(x)));
        hi - lo
    }

    fn rms_diff(a: &[f32], b: &[f64], keep: impl Fn(usize) -> bool) -> f64 {
        let (mut s, mut n) = (0.0, 0usize);
        for k in (0..b.len()).filter(|&k| keep(k)) {
            s += (a[k] as f64 - b[k]).powi(2);
            n += 1;
        }
        (s / n as f64).sqrt()
    }

    /// Sinusoid (3 periods across x, 2 along y) plus a paraboloid cap of radius 3 mm.
    fn analytic(x: f64, y: f64) -> (f64, f64, f64) {
        let (a, lx, ly) = (30e-6, 6.4e-3, 8e-3);
        let (kx, ky) = (2.0 * PI / lx, 2.0 * PI / ly);
        let mut z = a * (kx * x).sin() * (ky * y).cos();
        let mut hx = a * kx * (kx * x).cos() * (ky * y).cos();
        let mut hy = -a * ky * (kx * x).sin() * (ky * y).sin();
        let (b, r, x0, y0) = (50e-6, 3e-3, 11e-3, -7e-3);
        let r2 = (x - x0).powi(2) + (y - y0).powi(2);
        if r2 < r * r {
            z += b * (1.0 - r2 / (r * r));
            hx += -2.0 * b * (x - x0) / (r * r);
            hy += -2.0 * b * (y - y0) / (r * r);
        }
        (z, hx, hy)
    }

    #[test]
    fn analytic_surface_is_recovered_to_well_under_one_percent_of_its_range() {
        let (w, h) = (96, 80);
        let (truth, normals) = sample(w, h, PITCH, analytic);
        let valid = vec![true; w * h];
        let out = integrate_normals(&normals, &valid, w, h, PITCH);
        let truth = flatten(&truth, w, h, |_| true);
        let rel = rms_diff(&out, &truth, |_| true) / range(&truth);
        // Natural boundary: no boundary bias, so the whole grid is measured. What is left is
        // the trapezoid rule at the cap's rim (where its slope jumps) and f32 normals.
        // Measured 2.4e-3: the trapezoid rule's O((k·dx)²) error on the sinusoid.
        assert!(rel < 0.01, "RMS error {rel:.2e} of the height range");
    }

    #[test]
    fn tilted_plane_flattens_to_zero() {
        let (w, h) = (96, 80);
        let (_, normals) = sample(w, h, PITCH, |x, y| (0.3 * x - 0.2 * y, 0.3, -0.2));
        let out = integrate_normals(&normals, &vec![true; w * h], w, h, PITCH);
        let rms = rms_diff(&out, &vec![0.0; w * h], |_| true);
        assert!(rms < 1e-9, "RMS {rms:e} m");
    }

    /// A smooth step of 2·A across the middle of the image, along world x or y.
    fn step(t: f64, t0: f64) -> (f64, f64) {
        let (a, width) = (20e-6, 1e-3);
        let s = ((t - t0) / width).tanh();
        (a * s, a * (1.0 - s * s) / width)
    }

    #[test]
    fn surface_rising_toward_plus_x_rises_with_column() {
        let (w, h) = (96, 80);
        let x0 = 48.0 * PITCH.0;
        let (truth, normals) = sample(w, h, PITCH, |x, _| {
            let (z, d) = step(x, x0);
            (z, d, 0.0)
        });
        // The normals lean toward −x.
        assert!(normals.iter().all(|n| n[0] < 0.0));
        let out = integrate_normals(&normals, &vec![true; w * h], w, h, PITCH);
        let truth = flatten(&truth, w, h, |_| true);
        for j in 0..h {
            let row = &out[j * w..(j + 1) * w];
            // Strictly increasing with i across the step (flattening only tilts the rest).
            for i in 42..54 {
                assert!(row[i + 1] > row[i], "row {j}: h[{}] <= h[{i}]", i + 1);
            }
            let rise = (row[56] - row[40]) as f64;
            let want = truth[j * w + 56] - truth[j * w + 40];
            assert!(want > 20e-6);
            assert!(
                (rise - want).abs() < 0.02 * want,
                "rise {rise:e}, want {want:e}"
            );
        }
    }

    #[test]
    fn surface_rising_toward_plus_y_falls_with_row() {
        let (w, h) = (96, 80);
        let y0 = -40.0 * PITCH.1;
        let (truth, normals) = sample(w, h, PITCH, |_, y| {
            let (z, d) = step(y, y0);
            (z, 0.0, d)
        });
        // The normals lean toward −y, i.e. down the image.
        assert!(normals.iter().all(|n| n[1] < 0.0));
        let out = integrate_normals(&normals, &vec![true; w * h], w, h, PITCH);
        let truth = flatten(&truth, w, h, |_| true);
        for i in 0..w {
            let col = |j: usize| out[j * w + i];
            for j in 34..46 {
                assert!(
                    col(j + 1) < col(j),
                    "column {i}: h at row {} >= row {j}",
                    j + 1
                );
            }
            let fall = (col(32) - col(48)) as f64;
            let want = truth[32 * w + i] - truth[48 * w + i];
            assert!(want > 20e-6);
            assert!(
                (fall - want).abs() < 0.02 * want,
                "fall {fall:e}, want {want:e}"
            );
        }
    }

    /// Tiny deterministic generator (xorshift64*), uniform in [0, 1).
    struct Rng(u64);
    impl Rng {
        fn next(&mut self) -> f64 {
            self.0 ^= self.0 >> 12;
            self.0 ^= self.0 << 25;
            self.0 ^= self.0 >> 27;
            (self.0.wrapping_mul(0x2545_f491_4f6c_dd1d) >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Least squares over the explicit edge list, min Σ_e (h_b − h_a − g_e)², by conjugate
    /// gradients on AᵀA h = Aᵀg, zero mean.
    fn reference_solve(g: &Gradients<'_>, w: usize, h: usize) -> Vec<f64> {
        let mut edges = Vec::new();
        for j in 0..h {
            for i in 0..w {
                let k = j * w + i;
                if i + 1 < w {
                    edges.push((k, k + 1, g.edge(k, k + 1, |p| p.0)));
                }
                if j + 1 < h {
                    edges.push((k, k + w, g.edge(k, k + w, |p| p.1)));
                }
            }
        }
        let n = w * h;
        let apply = |x: &[f64]| {
            let mut y = vec![0.0; n];
            for &(a, b, _) in &edges {
                let d = x[b] - x[a];
                y[b] += d;
                y[a] -= d;
            }
            y
        };
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(a, b)| a * b).sum::<f64>();
        let mut rhs = vec![0.0; n];
        for &(a, b, ge) in &edges {
            rhs[b] += ge;
            rhs[a] -= ge;
        }
        let mut x = vec![0.0; n];
        let mut r = rhs.clone();
        let mut p = r.clone();
        let mut rr = dot(&r, &r);
        let stop = 1e-28 * rr;
        for _ in 0..20 * n {
            if rr <= stop {
                break;
            }
            let ap = apply(&p);
            let alpha = rr / dot(&p, &ap);
            for k in 0..n {
                x[k] += alpha * p[k];
                r[k] -= alpha * ap[k];
            }
            let rr_new = dot(&r, &r);
            for k in 0..n {
                p[k] = r[k] + rr_new / rr * p[k];
            }
            rr = rr_new;
        }
        assert!(rr <= stop, "CG did not converge");
        let mean = x.iter().sum::<f64>() / n as f64;
        x.iter().map(|v| v - mean).collect()
    }

    #[test]
    fn dct_solver_matches_reference_least_squares() {
        // Odd and even sizes, a power of two, and degenerate strips.
        for (w, h) in [(23, 17), (16, 12), (1, 9), (7, 1), (1, 1)] {
            let mut rng = Rng(0x9e37_79b9_7f4a_7c15 ^ (w * 131 + h) as u64);
            let normals: Vec<[f32; 3]> = (0..w * h)
                .map(|_| {
                    let (nx, ny) = (rng.next() - 0.5, rng.next() - 0.5);
                    [
                        nx as f32,
                        ny as f32,
                        (1.0 - nx * nx - ny * ny).sqrt() as f32,
                    ]
                })
                .collect();
            // Random (non-integrable) gradients with some invalid pixels.
            let valid: Vec<bool> = (0..w * h).map(|_| rng.next() > 0.15).collect();
            let g = Gradients {
                normals: &normals,
                valid: &valid,
                dx: 3e-4,
                dy: 2e-4,
            };
            let want = reference_solve(&g, w, h);
            let mut got = divergence(&g, w, h);
            solve_poisson_neumann(&mut got, w, h);
            let scale = want.iter().fold(1e-300f64, |m, v| m.max(v.abs()));
            let err = got
                .iter()
                .zip(&want)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(
                err <= 1e-6 * scale,
                "{w}x{h}: max diff {err:e}, scale {scale:e}"
            );
            if w * h > 1 {
                assert!(scale > 1e-5, "{w}x{h}: degenerate test data");
            }
        }
    }

    #[test]
    fn unusable_pixels_give_finite_heights() {
        let (w, h) = (96, 80);
        let (truth, mut normals) = sample(w, h, PITCH, analytic);
        let mut valid = vec![true; w * h];
        // Scattered pixels with every kind of unusable normal, and a masked-off pixel.
        normals[5] = [f32::NAN, 0.0, 1.0];
        normals[50 * w + 60] = [0.0, f32::INFINITY, 1.0];
        normals[60 * w + 70] = [0.999, 0.0, 0.04];
        normals[61 * w + 71] = [0.0, 0.0, -1.0];
        normals[62 * w + 72] = [0.0, 0.0, 0.0];
        normals[w * h - 1] = [f32::NEG_INFINITY; 3];
        valid[30 * w + 30] = false;
        let usable = |normals: &[[f32; 3]], valid: &[bool], k: usize| {
            let n = normals[k];
            valid[k] && n.iter().all(|c| c.is_finite()) && n[2] > MIN_NZ
        };
        let out = integrate_normals(&normals, &valid, w, h, PITCH);
        assert!(out.iter().all(|v| v.is_finite()));
        let keep = |k| usable(&normals, &valid, k);
        let flat = flatten(&truth, w, h, keep);
        let rel = rms_diff(&out, &flat, keep) / range(&flat);
        assert!(
            rel < 0.01,
            "isolated holes: RMS error {rel:.2e} of the height range"
        );

        // A 20 x 15 masked block: still finite. Its zero-gradient membrane pulls on the rim,
        // so the usable pixels are off by more (measured 2.3 % of the range).
        for j in 20..35 {
            for i in 10..30 {
                valid[j * w + i] = false;
                normals[j * w + i] = [f32::NAN; 3];
            }
        }
        let out = integrate_normals(&normals, &valid, w, h, PITCH);
        assert!(out.iter().all(|v| v.is_finite()));
        let keep = |k| usable(&normals, &valid, k);
        let flat = flatten(&truth, w, h, keep);
        let rel = rms_diff(&out, &flat, keep) / range(&flat);
        assert!(
            rel < 0.05,
            "masked block: RMS error {rel:.2e} of the height range"
        );

        // Nothing usable at all: zeros, not NaN.
        let out = integrate_normals(&normals, &vec![false; w * h], w, h, PITCH);
        assert!(out.iter().all(|v| *v == 0.0));
        let nan = vec![[f32::NAN; 3]; w * h];
        let out = integrate_normals(&nan, &vec![true; w * h], w, h, PITCH);
        assert!(out.iter().all(|v| *v == 0.0));
        // Usable pixels on one line only: the fit falls back to the mean, still finite.
        let mut one_row = vec![false; w * h];
        one_row[10 * w..11 * w].fill(true);
        let out = integrate_normals(&normals, &one_row, w, h, PITCH);
        assert!(out.iter().all(|v| v.is_finite()));
        assert!(integrate_normals(&[], &[], 0, 5, PITCH).is_empty());
    }

    #[test]
    fn shaded_preview_shades_flat_uniformly_and_lights_from_the_upper_left() {
        let (w, h) = (40, 30);
        let flat = shaded_preview(&vec![1e-3; w * h], w, h, PITCH);
        assert_eq!(flat.len(), w * h);
        assert!(flat.iter().all(|&v| v == 180), "flat shades to 255·cos 45°");

        // Facing the upper left: rising toward +x and down the image (toward −y).
        let slope = 0.2;
        let ramp = |sign: f64| -> Vec<f32> {
            (0..w * h)
                .map(|k| {
                    let (i, j) = ((k % w) as f64, (k / w) as f64);
                    (sign * slope * (i * PITCH.0 + j * PITCH.1)) as f32
                })
                .collect()
        };
        let lit = shaded_preview(&ramp(1.0), w, h, PITCH);
        let dark = shaded_preview(&ramp(-1.0), w, h, PITCH);
        // n ∝ (−0.2, 0.2, 1), l = (−0.5, 0.5, √½): n·l = (0.2 + √½)/√1.08 = 0.8729.
        assert!(lit.iter().all(|&v| v == 223), "{:?}", &lit[..5]);
        // n ∝ (0.2, −0.2, 1): (√½ − 0.2)/√1.08 = 0.4880.
        assert!(dark.iter().all(|&v| v == 124), "{:?}", &dark[..5]);
        // Across the light the shade is flat ground's dimmed by the tilt: 0.7071/√1.08.
        let other: Vec<f32> = (0..w * h)
            .map(|k| (slope * ((k % w) as f64 * PITCH.0 - (k / w) as f64 * PITCH.1)) as f32)
            .collect();
        let side = shaded_preview(&other, w, h, PITCH);
        assert!(side.iter().all(|&v| v == 174), "{:?}", &side[..5]);
        // Non-finite heights do not poison the preview.
        let mut holes = vec![0.0f32; w * h];
        holes[7] = f32::NAN;
        assert_eq!(shaded_preview(&holes, w, h, PITCH).len(), w * h);
    }
}
