//! Small dense decompositions, in f64: a cyclic Jacobi eigensolver for symmetric
//! matrices ([`symmetric_eigen`]), the SVD of one pixel's luminance matrix through its
//! Gram matrix ([`Svd::of`], the fast path), and a one-sided Jacobi SVD on the matrix
//! itself ([`Svd::reference`], the plain reference the fast path is tested against).
//!
//! Matrices are row-major slices. The luminance matrix is `a x z` (azimuths down the
//! rows, zeniths across the columns, Eq. 2), so the left singular vectors run over
//! azimuth and the right ones over zenith.
//!
//! Signs: a singular pair (u, v) is only defined up to a common sign. Both paths fix it
//! the same way, so that results repeat and the two can be compared: the entry of v of
//! largest magnitude (the first of equals) is positive. For a luminance matrix, which is
//! non-negative, that makes u1 and v1 non-negative too.

/// Sweeps of the Jacobi methods before giving up (they converge quadratically; a 10 x 10
/// matrix takes 5 to 7).
const MAX_SWEEPS: usize = 30;

/// Eigenvalues and eigenvectors of the symmetric `n x n` matrix `a` (row-major; its
/// contents are destroyed), by cyclic Jacobi rotations. Returns the eigenvalues in
/// descending order, and writes the matching unit eigenvectors as the columns of
/// `vectors` (row-major `n x n`).
pub fn symmetric_eigen(a: &mut [f64], n: usize, vectors: &mut [f64]) -> Vec<f64> {
    assert_eq!(a.len(), n * n, "a is n x n");
    assert_eq!(vectors.len(), n * n, "vectors is n x n");
    vectors.fill(0.0);
    for i in 0..n {
        vectors[i * n + i] = 1.0;
    }
    let scale: f64 = a.iter().map(|x| x * x).sum::<f64>().sqrt();
    if scale == 0.0 || !scale.is_finite() {
        return (0..n).map(|i| a[i * n + i]).collect();
    }
    for _ in 0..MAX_SWEEPS {
        let mut rotated = false;
        for p in 0..n {
            for q in p + 1..n {
                let apq = a[p * n + q];
                // Small beside both diagonal entries (the classic test), or beside the
                // whole matrix (rounding noise around a zero eigenvalue): the sweep ends
                // when no pair needs a rotation.
                let (dp, dq) = (a[p * n + p].abs(), a[q * n + q].abs());
                if apq.abs() <= 1e-15 * (dp * dq).sqrt() || apq.abs() <= 1e-14 * scale {
                    continue;
                }
                rotated = true;
                let (app, aqq) = (a[p * n + p], a[q * n + q]);
                // The rotation that zeroes a[p][q] (Golub & Van Loan, Alg. 8.4.1).
                let tau = (aqq - app) / (2.0 * apq);
                let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
                let t = if tau == 0.0 { 1.0 } else { t };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (akp, akq) = (a[k * n + p], a[k * n + q]);
                    a[k * n + p] = c * akp - s * akq;
                    a[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let (apk, aqk) = (a[p * n + k], a[q * n + k]);
                    a[p * n + k] = c * apk - s * aqk;
                    a[q * n + k] = s * apk + c * aqk;
                }
                for k in 0..n {
                    let (vkp, vkq) = (vectors[k * n + p], vectors[k * n + q]);
                    vectors[k * n + p] = c * vkp - s * vkq;
                    vectors[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
        if !rotated {
            break;
        }
    }
    // Sort descending, columns with their values.
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| a[j * n + j].total_cmp(&a[i * n + i]));
    let values = order.iter().map(|&i| a[i * n + i]).collect();
    let old = vectors.to_vec();
    for (new, &from) in order.iter().enumerate() {
        for k in 0..n {
            vectors[k * n + new] = old[k * n + from];
        }
    }
    values
}

/// The singular value decomposition of a `rows x cols` matrix: every singular value,
/// descending, and the leading singular vectors.
#[derive(Clone, Debug, PartialEq)]
pub struct Svd {
    pub rows: usize,
    pub cols: usize,
    /// All min(rows, cols) singular values, descending (zeros included).
    pub sigma: Vec<f64>,
    /// Left singular vectors, `u[i]` of length `rows`, for the leading components kept.
    pub u: Vec<Vec<f64>>,
    /// Right singular vectors, `v[i]` of length `cols`.
    pub v: Vec<Vec<f64>>,
}

impl Svd {
    /// The fast path: eigenvectors of the small Gram matrix MᵀM give V and σ², and
    /// u_i = M v_i / σ_i. Exact in exact arithmetic; in f64 the leading components (the
    /// ones kept) lose nothing that matters, and every σ is accurate to about
    /// 1e-7 σ1, which is far below a camera's noise. `keep` is the number of leading
    /// triplets returned (at most min(rows, cols)).
    pub fn of(m: &[f64], rows: usize, cols: usize, keep: usize) -> Svd {
        assert_eq!(m.len(), rows * cols, "m is rows x cols");
        let r = rows.min(cols);
        let keep = keep.min(r);
        // Work on the smaller Gram matrix: MᵀM (cols x cols), or MMᵀ for a wide matrix.
        let wide = cols > rows;
        let n = if wide { rows } else { cols };
        let at = |i: usize, j: usize| m[i * cols + j];
        let mut gram = vec![0.0; n * n];
        for p in 0..n {
            for q in p..n {
                let s: f64 = if wide {
                    (0..cols).map(|k| at(p, k) * at(q, k)).sum()
                } else {
                    (0..rows).map(|k| at(k, p) * at(k, q)).sum()
                };
                gram[p * n + q] = s;
                gram[q * n + p] = s;
            }
        }
        let mut vectors = vec![0.0; n * n];
        let values = symmetric_eigen(&mut gram, n, &mut vectors);
        let sigma: Vec<f64> = values.iter().take(r).map(|l| l.max(0.0).sqrt()).collect();
        let (mut u, mut v) = (Vec::with_capacity(keep), Vec::with_capacity(keep));
        for i in 0..keep {
            let e: Vec<f64> = (0..n).map(|k| vectors[k * n + i]).collect();
            // The other side: M e / σ (or Mᵀ e / σ), zero where σ is.
            let other: Vec<f64> = if wide {
                (0..cols)
                    .map(|j| (0..rows).map(|k| at(k, j) * e[k]).sum())
                    .collect()
            } else {
                (0..rows)
                    .map(|j| (0..cols).map(|k| at(j, k) * e[k]).sum())
                    .collect()
            };
            let other = unit_or_zero(other);
            let (ui, vi) = if wide { (e, other) } else { (other, e) };
            let (ui, vi) = fix_sign(ui, vi);
            u.push(ui);
            v.push(vi);
        }
        Svd {
            rows,
            cols,
            sigma,
            u,
            v,
        }
    }

    /// The plain reference: one-sided Jacobi (Hestenes) rotations orthogonalise the
    /// columns of M itself; their norms are the singular values. Slower, and accurate for
    /// the small singular values too.
    pub fn reference(m: &[f64], rows: usize, cols: usize, keep: usize) -> Svd {
        assert_eq!(m.len(), rows * cols, "m is rows x cols");
        // Orthogonalise the columns of the taller orientation.
        let wide = cols > rows;
        let (h, w) = if wide { (cols, rows) } else { (rows, cols) };
        let mut a: Vec<f64> = if wide {
            (0..h * w).map(|k| m[(k % w) * cols + k / w]).collect()
        } else {
            m.to_vec()
        };
        let mut vec = vec![0.0; w * w];
        for i in 0..w {
            vec[i * w + i] = 1.0;
        }
        for _ in 0..MAX_SWEEPS {
            let mut rotated = false;
            for p in 0..w {
                for q in p + 1..w {
                    let (mut alpha, mut beta, mut gamma) = (0.0, 0.0, 0.0);
                    for k in 0..h {
                        let (x, y) = (a[k * w + p], a[k * w + q]);
                        alpha += x * x;
                        beta += y * y;
                        gamma += x * y;
                    }
                    if gamma.abs() <= 1e-15 * (alpha * beta).sqrt() || gamma == 0.0 {
                        continue;
                    }
                    rotated = true;
                    let zeta = (beta - alpha) / (2.0 * gamma);
                    let t = zeta.signum() / (zeta.abs() + (1.0 + zeta * zeta).sqrt());
                    let t = if zeta == 0.0 { 1.0 } else { t };
                    let c = 1.0 / (1.0 + t * t).sqrt();
                    let s = c * t;
                    for k in 0..h {
                        let (x, y) = (a[k * w + p], a[k * w + q]);
                        a[k * w + p] = c * x - s * y;
                        a[k * w + q] = s * x + c * y;
                    }
                    for k in 0..w {
                        let (x, y) = (vec[k * w + p], vec[k * w + q]);
                        vec[k * w + p] = c * x - s * y;
                        vec[k * w + q] = s * x + c * y;
                    }
                }
            }
            if !rotated {
                break;
            }
        }
        let norms: Vec<f64> = (0..w)
            .map(|j| {
                (0..h)
                    .map(|k| a[k * w + j] * a[k * w + j])
                    .sum::<f64>()
                    .sqrt()
            })
            .collect();
        let mut order: Vec<usize> = (0..w).collect();
        order.sort_by(|&i, &j| norms[j].total_cmp(&norms[i]));
        let sigma = order.iter().map(|&j| norms[j]).collect();
        let keep = keep.min(w);
        let (mut u, mut v) = (Vec::with_capacity(keep), Vec::with_capacity(keep));
        for &j in order.iter().take(keep) {
            let left = unit_or_zero((0..h).map(|k| a[k * w + j]).collect());
            let right: Vec<f64> = (0..w).map(|k| vec[k * w + j]).collect();
            let (ui, vi) = if wide { (right, left) } else { (left, right) };
            let (ui, vi) = fix_sign(ui, vi);
            u.push(ui);
            v.push(vi);
        }
        Svd {
            rows,
            cols,
            sigma,
            u,
            v,
        }
    }

    /// The Frobenius norm of M minus its best rank-`k` approximation, relative to that of
    /// M (0 where M is zero): sqrt(Σ_{i>k} σ_i² / Σ σ_i²).
    pub fn relative_error(&self, k: usize) -> f64 {
        let total: f64 = self.sigma.iter().map(|s| s * s).sum();
        if total == 0.0 {
            return 0.0;
        }
        let rest: f64 = self.sigma.iter().skip(k).map(|s| s * s).sum();
        (rest / total).sqrt()
    }

    /// Σ_{i<k} σ_i u_i v_iᵀ, row-major `rows x cols`, from the kept components.
    pub fn rank(&self, k: usize) -> Vec<f64> {
        let mut out = vec![0.0; self.rows * self.cols];
        for i in 0..k.min(self.u.len()) {
            for r in 0..self.rows {
                let su = self.sigma[i] * self.u[i][r];
                for c in 0..self.cols {
                    out[r * self.cols + c] += su * self.v[i][c];
                }
            }
        }
        out
    }
}

fn unit_or_zero(mut x: Vec<f64>) -> Vec<f64> {
    let norm = x.iter().map(|v| v * v).sum::<f64>().sqrt();
    if norm > 0.0 {
        x.iter_mut().for_each(|v| *v /= norm);
    }
    x
}

/// The module's sign rule: the largest-magnitude entry of v is positive (u follows).
/// Shared with [`super::eigenspace`], whose columns of V follow the same rule.
pub(super) fn fix_sign(mut u: Vec<f64>, mut v: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
    let mut best = 0.0f64;
    let mut sign = 1.0;
    for x in &v {
        if x.abs() > best.abs() * (1.0 + 1e-9) {
            best = *x;
            sign = x.signum();
        }
    }
    if sign < 0.0 {
        u.iter_mut().for_each(|x| *x = -*x);
        v.iter_mut().for_each(|x| *x = -*x);
    }
    (u, v)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn random(rows: usize, cols: usize, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..rows * cols)
            .map(|_| rng.random_range(-1.0..1.0))
            .collect()
    }

    /// A luminance-like matrix: positive, nearly rank 3, with a little noise.
    fn luminance_like(rows: usize, cols: usize, seed: u64) -> Vec<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n: [f64; 3] = [0.3, -0.2, 0.93];
        let mut m = Vec::with_capacity(rows * cols);
        for a in 0..rows {
            let phi = a as f64 / rows as f64 * std::f64::consts::TAU;
            for z in 0..cols {
                let theta = (10.0 + 7.0 * z as f64).to_radians();
                let l = [
                    theta.sin() * phi.cos(),
                    theta.sin() * phi.sin(),
                    theta.cos(),
                ];
                let shade = (n[0] * l[0] + n[1] * l[1] + n[2] * l[2]).max(0.0);
                m.push(0.6 * shade + 0.05 + rng.random_range(-0.002..0.002));
            }
        }
        m
    }

    fn assert_close(a: &Svd, b: &Svd, keep: usize, tol: f64) {
        for (x, y) in a.sigma.iter().zip(&b.sigma) {
            assert!((x - y).abs() <= tol * a.sigma[0], "σ {x} vs {y}");
        }
        for i in 0..keep {
            // Leading components of a noisy matrix are well separated: vectors agree.
            for (x, y) in a.u[i].iter().zip(&b.u[i]) {
                assert!((x - y).abs() < 1e-6, "u{i}: {x} vs {y}");
            }
            for (x, y) in a.v[i].iter().zip(&b.v[i]) {
                assert!((x - y).abs() < 1e-6, "v{i}: {x} vs {y}");
            }
        }
    }

    #[test]
    fn the_eigensolver_diagonalises_a_symmetric_matrix() {
        let n = 7;
        let b = random(n, n, 1);
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                a[i * n + j] = (0..n).map(|k| b[i * n + k] * b[j * n + k]).sum();
            }
        }
        let original = a.clone();
        let mut v = vec![0.0; n * n];
        let values = symmetric_eigen(&mut a, n, &mut v);
        assert!(values.windows(2).all(|w| w[0] >= w[1]));
        for (i, lambda) in values.iter().enumerate() {
            for r in 0..n {
                let av: f64 = (0..n).map(|k| original[r * n + k] * v[k * n + i]).sum();
                assert!((av - lambda * v[r * n + i]).abs() < 1e-10);
            }
        }
    }

    #[test]
    fn the_gram_path_agrees_with_the_one_sided_reference() {
        for (seed, (rows, cols)) in [(12, 10), (10, 12), (12, 3), (5, 5)]
            .into_iter()
            .enumerate()
        {
            let m = luminance_like(rows, cols, seed as u64);
            let fast = Svd::of(&m, rows, cols, 3);
            let plain = Svd::reference(&m, rows, cols, 3);
            assert_eq!(fast.sigma.len(), rows.min(cols));
            assert_close(&fast, &plain, 3.min(rows.min(cols)), 1e-7);
            // The three leading components rebuild M to its noise.
            let rebuilt = fast.rank(3);
            let err: f64 = rebuilt.iter().zip(&m).map(|(a, b)| (a - b).powi(2)).sum();
            let norm: f64 = m.iter().map(|x| x * x).sum();
            assert!((err / norm).sqrt() < 0.05, "{}", (err / norm).sqrt());
            assert!((fast.relative_error(3) - (err / norm).sqrt()).abs() < 1e-6);
        }
    }

    #[test]
    fn a_random_matrix_is_rebuilt_exactly_from_every_component() {
        let (rows, cols) = (12, 10);
        let m = random(rows, cols, 9);
        let s = Svd::of(&m, rows, cols, 10);
        let rebuilt = s.rank(10);
        for (a, b) in rebuilt.iter().zip(&m) {
            assert!((a - b).abs() < 1e-7);
        }
        assert!(s.relative_error(10) < 1e-12);
        let r = Svd::reference(&m, rows, cols, 10);
        assert_close(&s, &r, 0, 1e-9);
    }

    #[test]
    fn non_negative_matrices_have_non_negative_leading_vectors_and_zero_is_harmless() {
        let m = luminance_like(12, 10, 4);
        let s = Svd::of(&m, 12, 10, 1);
        assert!(s.u[0].iter().chain(&s.v[0]).all(|x| *x >= 0.0));
        let zero = Svd::of(&[0.0; 120], 12, 10, 3);
        assert!(zero.sigma.iter().all(|s| *s == 0.0));
        assert_eq!(zero.relative_error(1), 0.0);
        assert!(zero.u.iter().flatten().all(|x| x.is_finite()));
    }
}
