//! Small dense decompositions, in f64: a symmetric eigensolver by Householder
//! tridiagonalisation and implicit QL ([`symmetric_eigen`], the fast path, as LAPACK's
//! and EISPACK's tred2/tql2 do it) and by cyclic Jacobi rotations
//! ([`symmetric_eigen_jacobi`], its plain reference); the SVD of one pixel's luminance
//! matrix through its Gram matrix ([`Svd::of`], the fast path), and a one-sided Jacobi
//! SVD on the matrix itself ([`Svd::reference`], the plain reference the fast path is
//! tested against).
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
/// contents are destroyed): Householder reduction to a tridiagonal matrix, then implicit
/// QL iterations, the transforms accumulated (after the public-domain JAMA port of
/// EISPACK's tred2 and tql2). Returns the eigenvalues in descending order, and writes the
/// matching unit eigenvectors as the columns of `vectors` (row-major `n x n`). About five
/// times faster than [`symmetric_eigen_jacobi`] at n = 10, and tested against it.
pub fn symmetric_eigen(a: &mut [f64], n: usize, vectors: &mut [f64]) -> Vec<f64> {
    assert_eq!(a.len(), n * n, "a is n x n");
    assert_eq!(vectors.len(), n * n, "vectors is n x n");
    if n == 0 {
        return Vec::new();
    }
    vectors.copy_from_slice(a);
    let (mut d, mut e) = (vec![0.0; n], vec![0.0; n]);
    tridiagonalise(vectors, n, &mut d, &mut e);
    ql_iterate(vectors, n, &mut d, &mut e);
    sort_descending(d, vectors, n)
}

/// Householder reduction of the symmetric matrix in `v` to tridiagonal form: the
/// diagonal in `d`, the subdiagonal in `e[1..]`, the orthogonal transform left in `v`.
fn tridiagonalise(v: &mut [f64], n: usize, d: &mut [f64], e: &mut [f64]) {
    d.copy_from_slice(&v[(n - 1) * n..]);
    for i in (1..n).rev() {
        let scale: f64 = d[..i].iter().map(|x| x.abs()).sum();
        let mut h = 0.0;
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = v[(i - 1) * n + j];
                v[i * n + j] = 0.0;
                v[j * n + i] = 0.0;
            }
        } else {
            for x in d[..i].iter_mut() {
                *x /= scale;
                h += *x * *x;
            }
            let mut f = d[i - 1];
            let mut g = h.sqrt();
            if f > 0.0 {
                g = -g;
            }
            e[i] = scale * g;
            h -= f * g;
            d[i - 1] = f - g;
            e[..i].fill(0.0);
            for j in 0..i {
                f = d[j];
                v[j * n + i] = f;
                g = e[j] + v[j * n + j] * f;
                for k in j + 1..i {
                    g += v[k * n + j] * d[k];
                    e[k] += v[k * n + j] * f;
                }
                e[j] = g;
            }
            f = 0.0;
            for j in 0..i {
                e[j] /= h;
                f += e[j] * d[j];
            }
            let hh = f / (h + h);
            for j in 0..i {
                e[j] -= hh * d[j];
            }
            for j in 0..i {
                let (f, g) = (d[j], e[j]);
                for k in j..i {
                    v[k * n + j] -= f * e[k] + g * d[k];
                }
                d[j] = v[(i - 1) * n + j];
                v[i * n + j] = 0.0;
            }
        }
        d[i] = h;
    }
    // Accumulate the transforms.
    for i in 0..n - 1 {
        v[(n - 1) * n + i] = v[i * n + i];
        v[i * n + i] = 1.0;
        let h = d[i + 1];
        if h != 0.0 {
            for k in 0..=i {
                d[k] = v[k * n + i + 1] / h;
            }
            for j in 0..=i {
                let g: f64 = (0..=i).map(|k| v[k * n + i + 1] * v[k * n + j]).sum();
                for k in 0..=i {
                    v[k * n + j] -= g * d[k];
                }
            }
        }
        for k in 0..=i {
            v[k * n + i + 1] = 0.0;
        }
    }
    for j in 0..n {
        d[j] = v[(n - 1) * n + j];
        v[(n - 1) * n + j] = 0.0;
    }
    v[n * n - 1] = 1.0;
    e[0] = 0.0;
}

/// Implicit QL iterations on the tridiagonal (`d`, `e`), rotating `v` along: `d` ends as
/// the eigenvalues, `v`'s columns as the eigenvectors.
fn ql_iterate(v: &mut [f64], n: usize, d: &mut [f64], e: &mut [f64]) {
    /// QL steps per eigenvalue before giving up (two or three is usual).
    const MAX_STEPS: usize = 60;
    for i in 1..n {
        e[i - 1] = e[i];
    }
    e[n - 1] = 0.0;
    let (mut f, mut tst1) = (0.0f64, 0.0f64);
    let eps = f64::EPSILON;
    for l in 0..n {
        tst1 = tst1.max(d[l].abs() + e[l].abs());
        let mut m = l;
        while m < n - 1 && e[m].abs() > eps * tst1 {
            m += 1;
        }
        if m > l {
            for _ in 0..MAX_STEPS {
                let mut g = d[l];
                let mut p = (d[l + 1] - g) / (2.0 * e[l]);
                let mut r = p.hypot(1.0);
                if p < 0.0 {
                    r = -r;
                }
                d[l] = e[l] / (p + r);
                d[l + 1] = e[l] * (p + r);
                let dl1 = d[l + 1];
                let mut h = g - d[l];
                for x in d[l + 2..].iter_mut() {
                    *x -= h;
                }
                f += h;
                p = d[m];
                let (mut c, mut c2, mut c3) = (1.0, 1.0, 1.0);
                let el1 = e[l + 1];
                let (mut s, mut s2) = (0.0, 0.0);
                for i in (l..m).rev() {
                    c3 = c2;
                    c2 = c;
                    s2 = s;
                    g = c * e[i];
                    h = c * p;
                    r = p.hypot(e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    for k in 0..n {
                        let h = v[k * n + i + 1];
                        v[k * n + i + 1] = s * v[k * n + i] + c * h;
                        v[k * n + i] = c * v[k * n + i] - s * h;
                    }
                }
                p = -s * s2 * c3 * el1 * e[l] / dl1;
                e[l] = s * p;
                d[l] = c * p;
                // Converged (a NaN ends it too, rather than looping).
                if e[l].abs() <= eps * tst1 || e[l].is_nan() {
                    break;
                }
            }
        }
        d[l] += f;
        e[l] = 0.0;
    }
}

/// The eigenvalues in descending order, `vectors`' columns moved with them.
fn sort_descending(values: Vec<f64>, vectors: &mut [f64], n: usize) -> Vec<f64> {
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| values[j].total_cmp(&values[i]));
    let old = vectors.to_vec();
    for (new, &from) in order.iter().enumerate() {
        for k in 0..n {
            vectors[k * n + new] = old[k * n + from];
        }
    }
    order.iter().map(|&i| values[i]).collect()
}

/// As [`symmetric_eigen`], by cyclic Jacobi rotations: the plain reference.
pub fn symmetric_eigen_jacobi(a: &mut [f64], n: usize, vectors: &mut [f64]) -> Vec<f64> {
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
    let values = (0..n).map(|i| a[i * n + i]).collect();
    sort_descending(values, vectors, n)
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
    fn the_two_eigensolvers_agree() {
        for (n, seed) in [(1, 5), (2, 6), (10, 7), (12, 8)] {
            let b = random(n, n, seed);
            let a: Vec<f64> = (0..n * n)
                .map(|k| {
                    (0..n)
                        .map(|m| b[(k / n) * n + m] * b[(k % n) * n + m])
                        .sum()
                })
                .collect();
            let (mut a1, mut a2) = (a.clone(), a.clone());
            let (mut v1, mut v2) = (vec![0.0; n * n], vec![0.0; n * n]);
            let fast = symmetric_eigen(&mut a1, n, &mut v1);
            let plain = symmetric_eigen_jacobi(&mut a2, n, &mut v2);
            for (x, y) in fast.iter().zip(&plain) {
                assert!(
                    (x - y).abs() < 1e-10 * plain[0].abs().max(1.0),
                    "{x} vs {y}"
                );
            }
            // Eigenvectors agree up to sign (the eigenvalues are distinct).
            for i in 0..n {
                let dot: f64 = (0..n).map(|k| v1[k * n + i] * v2[k * n + i]).sum();
                assert!((dot.abs() - 1.0).abs() < 1e-8, "column {i}: {dot}");
            }
        }
        // Rank-deficient: a Gram matrix of rank 2 has eight zero eigenvalues.
        let m = random(2, 10, 3);
        let mut g: Vec<f64> = (0..100)
            .map(|k| {
                (0..2)
                    .map(|r| m[r * 10 + k / 10] * m[r * 10 + k % 10])
                    .sum()
            })
            .collect();
        let mut v = vec![0.0; 100];
        let values = symmetric_eigen(&mut g, 10, &mut v);
        assert!(values[2..].iter().all(|l| l.abs() < 1e-12), "{values:?}");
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
