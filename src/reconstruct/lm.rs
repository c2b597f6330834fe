//! Levenberg–Marquardt on stack arrays, with a forward-difference Jacobian: for a
//! residual vector r(x) of up to [`MAX_RESIDUALS`] entries, minimise |r|² over D
//! parameters within box bounds. Converges in a few tens of residual evaluations where
//! Nelder–Mead takes hundreds.

use glam::DMat4;

pub const MAX_RESIDUALS: usize = 3 * 64 + 3;

#[derive(Clone, Copy, Debug)]
pub struct Minimum<const D: usize> {
    pub x: [f64; D],
    pub cost: f64,
    pub evals: usize,
}

/// `residuals(x, out)` writes r(x) into `out` and returns how many entries it wrote.
pub fn minimize<const D: usize>(
    mut residuals: impl FnMut(&[f64; D], &mut [f64; MAX_RESIDUALS]) -> usize,
    x0: [f64; D],
    lower: [f64; D],
    upper: [f64; D],
    max_iterations: usize,
) -> Minimum<D> {
    debug_assert!(D <= 4, "the normal equations are solved as a 4 x 4 system");
    let clamp = |mut x: [f64; D]| {
        for k in 0..D {
            x[k] = x[k].clamp(lower[k], upper[k]);
        }
        x
    };
    let mut x = clamp(x0);
    let mut r = [0.0; MAX_RESIDUALS];
    let mut m = residuals(&x, &mut r);
    let mut evals = 1;
    let sum_sq = |r: &[f64; MAX_RESIDUALS], m: usize| r[..m].iter().map(|v| v * v).sum::<f64>();
    let mut cost = sum_sq(&r, m);
    let mut lambda = 1e-3;
    let mut jac = [[0.0; MAX_RESIDUALS]; D];
    let mut trial = [0.0; MAX_RESIDUALS];
    for _ in 0..max_iterations {
        // Forward differences, stepping inward at the bounds.
        for k in 0..D {
            let h = 1e-7 * x[k].abs().max(1e-2);
            let mut xk = x;
            let step = if xk[k] + h <= upper[k] { h } else { -h };
            xk[k] += step;
            let mk = residuals(&xk, &mut trial);
            evals += 1;
            for i in 0..m.min(mk) {
                jac[k][i] = (trial[i] - r[i]) / step;
            }
        }
        let mut a = [[0.0; 4]; 4];
        let mut g = [0.0; 4];
        for p in 0..D {
            for q in p..D {
                let s: f64 = (0..m).map(|i| jac[p][i] * jac[q][i]).sum();
                a[p][q] = s;
                a[q][p] = s;
            }
            g[p] = (0..m).map(|i| jac[p][i] * r[i]).sum();
        }
        let mut improved = false;
        for _ in 0..12 {
            let mut damped = a;
            for k in 0..4 {
                damped[k][k] = if k < D {
                    a[k][k] * (1.0 + lambda) + 1e-15
                } else {
                    1.0
                };
            }
            let mat = DMat4::from_cols_array_2d(&damped);
            if mat.determinant().abs() < 1e-300 {
                lambda *= 10.0;
                continue;
            }
            let delta = mat.inverse() * glam::DVec4::from_array(g);
            let mut xn = x;
            for k in 0..D {
                xn[k] -= delta[k];
            }
            let xn = clamp(xn);
            let mn = residuals(&xn, &mut trial);
            evals += 1;
            let cn = sum_sq(&trial, mn);
            if cn < cost {
                let gain = cost - cn;
                let moved = (0..D).map(|k| (xn[k] - x[k]).abs()).fold(0.0, f64::max);
                x = xn;
                r[..mn].copy_from_slice(&trial[..mn]);
                m = mn;
                cost = cn;
                lambda = (lambda / 3.0).max(1e-12);
                improved = gain > 1e-12 * cost.max(1e-30) && moved > 1e-9;
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    Minimum { x, cost, evals }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fits_an_exponential_decay() {
        // r_i = a exp(-b t_i) - y_i with a = 2, b = 0.7.
        let t: Vec<f64> = (0..20).map(|i| i as f64 * 0.25).collect();
        let y: Vec<f64> = t.iter().map(|t| 2.0 * (-0.7 * t).exp()).collect();
        let m = minimize::<2>(
            |x, out| {
                for (i, (t, y)) in t.iter().zip(&y).enumerate() {
                    out[i] = x[0] * (-x[1] * t).exp() - y;
                }
                t.len()
            },
            [1.0, 0.2],
            [0.0, 0.0],
            [10.0, 10.0],
            100,
        );
        assert!(
            (m.x[0] - 2.0).abs() < 1e-6 && (m.x[1] - 0.7).abs() < 1e-6,
            "{m:?}"
        );
        assert!(m.evals < 100, "{m:?}");
    }

    #[test]
    fn respects_the_bounds() {
        let m = minimize::<1>(
            |x, out| {
                out[0] = x[0] - 5.0;
                1
            },
            [0.0],
            [-1.0],
            [1.0],
            50,
        );
        assert_eq!(m.x[0], 1.0);
    }
}
