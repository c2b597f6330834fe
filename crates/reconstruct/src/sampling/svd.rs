//! Small dense decompositions, in f64: a symmetric eigensolver by Householder
//! tridiagonalisation and implicit QL ([`symmetric_eigen`], the fast path, as LAPACK's
//! and EISPACK's tred2/tql2 do it) and by cyclic Jacobi rotations
//! ([`symmetric_eigen_jacobi`], its plain reference); the SVD of one pixel's luminance
//! matrix through its Gram matrix ([`Svd::of`], the fast path), and a one-sided Jacobi
//! SVD on the matrix itself ([`Svd::reference`], the plain reference the fast path is
//! tested against). [`Svd::of_in`] is the fast path in a reusable [`SvdWorkspace`], for
//! the millions of per-pixel SVDs: it allocates nothing once warm.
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
    let (mut d, mut e, mut order) = (vec![0.0; n], vec![0.0; n], Vec::new());
    eigen_rows(a, n, &mut d, &mut e);
    descending_order(&d, &mut order);
    // `a` holds the eigenvectors as rows; the caller wants them as columns.
    for (new, &from) in order.iter().enumerate() {
        for k in 0..n {
            vectors[k * n + new] = a[from * n + k];
        }
    }
    order.iter().map(|&i| d[i]).collect()
}

/// The eigensolver of both fast paths, in place and without allocating: `a` (symmetric
/// `n x n`) ends holding the unit eigenvectors as its rows and `d` (length n) the matching
/// eigenvalues, unsorted; `e` (length n) is scratch.
fn eigen_rows(a: &mut [f64], n: usize, d: &mut [f64], e: &mut [f64]) {
    if n == 0 {
        return;
    }
    tridiagonalise(a, n, d, e);
    ql_iterate(a, n, d, e);
}

/// Householder reduction of the symmetric matrix in `v` to tridiagonal form: the
/// diagonal in `d`, the subdiagonal in `e[1..]`, the orthogonal transform left in `v`
/// with its basis vectors as rows. This is tred2 with every index of `v` transposed (it
/// works on the upper triangle where tred2 works on the lower), so that its inner loops,
/// and [`ql_iterate`]'s after it, run along contiguous rows.
fn tridiagonalise(v: &mut [f64], n: usize, d: &mut [f64], e: &mut [f64]) {
    // The last row, which is the last column: `v` is symmetric.
    d.copy_from_slice(&v[(n - 1) * n..]);
    for i in (1..n).rev() {
        let scale: f64 = d[..i].iter().map(|x| x.abs()).sum();
        let mut h = 0.0;
        if scale == 0.0 {
            e[i] = d[i - 1];
            for j in 0..i {
                d[j] = v[j * n + i - 1];
                v[j * n + i] = 0.0;
                v[i * n + j] = 0.0;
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
                v[i * n + j] = f;
                let row = &v[j * n..j * n + i];
                g = e[j] + row[j] * f;
                for ((x, dk), ek) in row[j + 1..].iter().zip(&d[j + 1..i]).zip(&mut e[j + 1..i]) {
                    g += x * dk;
                    *ek += x * f;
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
                let row = &mut v[j * n..j * n + i];
                for ((x, ek), dk) in row[j..].iter_mut().zip(&e[j..i]).zip(&d[j..i]) {
                    *x -= f * ek + g * dk;
                }
                d[j] = row[i - 1];
                v[j * n + i] = 0.0;
            }
        }
        d[i] = h;
    }
    // Accumulate the transforms, row i + 1 holding the Householder vector of step i + 1.
    for i in 0..n - 1 {
        v[i * n + n - 1] = v[i * n + i];
        v[i * n + i] = 1.0;
        let h = d[i + 1];
        let (head, tail) = v.split_at_mut((i + 1) * n);
        let house = &mut tail[..=i];
        if h != 0.0 {
            for (dk, x) in d[..=i].iter_mut().zip(house.iter()) {
                *dk = x / h;
            }
            for row in head.chunks_exact_mut(n) {
                let row = &mut row[..=i];
                let g = dot(house, row);
                for (x, dk) in row.iter_mut().zip(&d[..=i]) {
                    *x -= g * dk;
                }
            }
        }
        house.fill(0.0);
    }
    for j in 0..n {
        d[j] = v[j * n + n - 1];
        v[j * n + n - 1] = 0.0;
    }
    v[n * n - 1] = 1.0;
    e[0] = 0.0;
}

/// Implicit QL iterations on the tridiagonal (`d`, `e`), rotating `v` along: `d` ends as
/// the eigenvalues, `v`'s rows as the eigenvectors (`v` comes in as the transform of
/// [`tridiagonalise`], its basis in the rows).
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
                let mut r = hypot(p, 1.0);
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
                    r = hypot(p, e[i]);
                    e[i + 1] = s * r;
                    s = e[i] / r;
                    c = p / r;
                    p = c * d[i] - s * g;
                    d[i + 1] = h + s * (c * g + s * d[i]);
                    let (head, tail) = v.split_at_mut((i + 1) * n);
                    let (vi, vi1) = (&mut head[i * n..], &mut tail[..n]);
                    for (x, y) in vi.iter_mut().zip(vi1.iter_mut()) {
                        let h = *y;
                        *y = s * *x + c * h;
                        *x = c * *x - s * h;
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

/// sqrt(a² + b²), as `f64::hypot` but several times faster where the squares neither
/// overflow nor underflow (a quarter of the eigensolver's time went to libm's hypot);
/// libm's where they might.
fn hypot(a: f64, b: f64) -> f64 {
    let s = a * a + b * b;
    if s.is_finite() && s >= f64::MIN_POSITIVE {
        s.sqrt()
    } else {
        a.hypot(b)
    }
}

/// The indices of `values` in descending order of value, ties in index order (so as a
/// stable sort, but `sort_unstable_by` never allocates).
fn descending_order(values: &[f64], order: &mut Vec<usize>) {
    order.clear();
    order.extend(0..values.len());
    order.sort_unstable_by(|&i, &j| values[j].total_cmp(&values[i]).then(i.cmp(&j)));
}

/// The eigenvalues in descending order, `vectors`' columns moved with them.
fn sort_descending(values: Vec<f64>, vectors: &mut [f64], n: usize) -> Vec<f64> {
    let mut order = Vec::new();
    descending_order(&values, &mut order);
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
                // The rotation that zeroes a[p][q].
                let (c, s) = jacobi_rotation((aqq - app) / (2.0 * apq));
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

/// The cosine and sine of the Jacobi rotation for cot 2θ = `tau` (Golub & Van Loan,
/// Alg. 8.4.1): the smaller of the two angles that zero the pair.
fn jacobi_rotation(tau: f64) -> (f64, f64) {
    let t = if tau == 0.0 {
        1.0
    } else {
        tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt())
    };
    let c = 1.0 / (1.0 + t * t).sqrt();
    (c, t * c)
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

/// Reusable buffers for [`Svd::of_in`], so that the SVDs of many pixels allocate nothing.
/// One per thread (e.g. rayon's `map_init`).
#[derive(Clone, Debug, Default)]
pub struct SvdWorkspace {
    /// Mᵀ, for a tall M.
    transposed: Vec<f64>,
    /// The Gram matrix, then its eigenvectors as rows.
    gram: Vec<f64>,
    /// The eigenvalues, unsorted, and the solver's scratch.
    d: Vec<f64>,
    e: Vec<f64>,
    /// The eigenvalues' indices, descending.
    order: Vec<usize>,
    sigma: Vec<f64>,
    /// The kept singular vectors, one after another.
    u: Vec<f64>,
    v: Vec<f64>,
}

impl SvdWorkspace {
    pub fn new() -> SvdWorkspace {
        SvdWorkspace::default()
    }
}

/// An SVD held in an [`SvdWorkspace`] (from [`Svd::of_in`]): what [`Svd`] holds, borrowed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SvdView<'w> {
    pub rows: usize,
    pub cols: usize,
    /// The number of singular pairs kept.
    pub keep: usize,
    /// All min(rows, cols) singular values, descending (zeros included).
    pub sigma: &'w [f64],
    u: &'w [f64],
    v: &'w [f64],
}

impl<'w> SvdView<'w> {
    /// The left singular vector `i` (< keep), of length `rows`.
    pub fn u(&self, i: usize) -> &'w [f64] {
        assert!(i < self.keep, "singular pair {i} not kept");
        &self.u[i * self.rows..(i + 1) * self.rows]
    }

    /// The right singular vector `i` (< keep), of length `cols`.
    pub fn v(&self, i: usize) -> &'w [f64] {
        assert!(i < self.keep, "singular pair {i} not kept");
        &self.v[i * self.cols..(i + 1) * self.cols]
    }

    /// An owned copy.
    pub fn to_svd(&self) -> Svd {
        Svd {
            rows: self.rows,
            cols: self.cols,
            sigma: self.sigma.to_vec(),
            u: (0..self.keep).map(|i| self.u(i).to_vec()).collect(),
            v: (0..self.keep).map(|i| self.v(i).to_vec()).collect(),
        }
    }
}

impl Svd {
    /// The fast path: eigenvectors of the small Gram matrix MᵀM give V and σ², and
    /// u_i = M v_i / σ_i. Exact in exact arithmetic; in f64 the leading components (the
    /// ones kept) lose nothing that matters, and every σ is accurate to about
    /// 1e-7 σ1, which is far below a camera's noise. `keep` is the number of leading
    /// triplets returned (at most min(rows, cols)). Allocates; for many matrices, reuse
    /// one [`SvdWorkspace`] through [`Svd::of_in`].
    pub fn of(m: &[f64], rows: usize, cols: usize, keep: usize) -> Svd {
        Svd::of_in(&mut SvdWorkspace::default(), m, rows, cols, keep).to_svd()
    }

    /// As [`Svd::of`], in `workspace`'s buffers: no allocation once they have grown to the
    /// largest shape seen. The result borrows the workspace until its next use.
    pub fn of_in<'w>(
        workspace: &'w mut SvdWorkspace,
        m: &[f64],
        rows: usize,
        cols: usize,
        keep: usize,
    ) -> SvdView<'w> {
        assert_eq!(m.len(), rows * cols, "m is rows x cols");
        let (n, len) = (rows.min(cols), rows.max(cols));
        let keep = keep.min(n);
        let SvdWorkspace {
            transposed,
            gram,
            d,
            e,
            order,
            sigma,
            u,
            v,
        } = workspace;
        // Work on the smaller Gram matrix, MᵀM (cols x cols), or MMᵀ for a wide matrix:
        // A Aᵀ, where the n rows of A are M's columns (tall) or its rows (wide), so that
        // every product below runs along contiguous rows.
        let wide = cols > rows;
        let a: &[f64] = if wide {
            m
        } else {
            transposed.resize(n * len, 0.0);
            for r in 0..rows {
                for c in 0..cols {
                    transposed[c * len + r] = m[r * cols + c];
                }
            }
            transposed
        };
        gram.resize(n * n, 0.0);
        for p in 0..n {
            for q in 0..=p {
                let s = dot(&a[p * len..][..len], &a[q * len..][..len]);
                gram[p * n + q] = s;
                gram[q * n + p] = s;
            }
        }
        d.resize(n, 0.0);
        e.resize(n, 0.0);
        eigen_rows(gram, n, d, e);
        descending_order(d, order);
        sigma.clear();
        sigma.extend(order.iter().map(|&i| d[i].max(0.0).sqrt()));
        u.resize(keep * rows, 0.0);
        v.resize(keep * cols, 0.0);
        for (i, &from) in order.iter().take(keep).enumerate() {
            // The eigenvector x is the short side's singular vector, Aᵀ x / σ the long
            // side's (zero where σ is): only the kept ones are formed.
            let (ui, vi) = (&mut u[i * rows..][..rows], &mut v[i * cols..][..cols]);
            let (short, long) = if wide { (ui, vi) } else { (vi, ui) };
            short.copy_from_slice(&gram[from * n..][..n]);
            long.fill(0.0);
            for (row, w) in a.chunks_exact(len).zip(short.iter()) {
                for (y, x) in long.iter_mut().zip(row) {
                    *y += w * x;
                }
            }
            normalise(long);
            let (ui, vi) = if wide { (short, long) } else { (long, short) };
            fix_sign_in(ui, vi);
        }
        SvdView {
            rows,
            cols,
            keep,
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
                    let (c, s) = jacobi_rotation((beta - alpha) / (2.0 * gamma));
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
    normalise(&mut x);
    x
}

/// `x` scaled to unit length, or left alone where it is zero.
fn normalise(x: &mut [f64]) {
    let norm = dot(x, x).sqrt();
    if norm > 0.0 {
        x.iter_mut().for_each(|v| *v /= norm);
    }
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

/// The module's sign rule: the largest-magnitude entry of v is positive (u follows).
/// Shared with [`super::eigenspace`], whose columns of V follow the same rule.
pub(super) fn fix_sign(mut u: Vec<f64>, mut v: Vec<f64>) -> (Vec<f64>, Vec<f64>) {
    fix_sign_in(&mut u, &mut v);
    (u, v)
}

/// [`fix_sign`] in place.
fn fix_sign_in(u: &mut [f64], v: &mut [f64]) {
    let mut best = 0.0f64;
    let mut sign = 1.0;
    for x in v.iter() {
        if x.abs() > best.abs() * (1.0 + 1e-9) {
            best = *x;
            sign = x.signum();
        }
    }
    if sign < 0.0 {
        u.iter_mut().for_each(|x| *x = -*x);
        v.iter_mut().for_each(|x| *x = -*x);
    }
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
        let empty = Svd::of(&[], 0, 4, 2);
        assert!(empty.sigma.is_empty() && empty.u.is_empty());
        let zero = Svd::of(&[0.0; 120], 12, 10, 3);
        assert!(zero.sigma.iter().all(|s| *s == 0.0));
        assert_eq!(zero.relative_error(1), 0.0);
        assert!(zero.u.iter().flatten().all(|x| x.is_finite()));
    }

    #[test]
    fn the_fast_hypot_falls_back_where_squares_overflow_or_underflow() {
        assert_eq!(hypot(3.0, 4.0), 5.0);
        assert!((hypot(3e200, 4e200) / 5e200 - 1.0).abs() < 1e-15);
        assert!((hypot(3e-200, -4e-200) / 5e-200 - 1.0).abs() < 1e-15);
        assert_eq!(hypot(0.0, 0.0), 0.0);
    }

    #[test]
    fn a_reused_workspace_gives_what_a_fresh_one_does() {
        // Shapes that grow, shrink and turn wide, so stale buffer contents would show.
        let mut workspace = SvdWorkspace::new();
        for (seed, (rows, cols, keep)) in [(12, 10, 3), (3, 12, 2), (12, 10, 10), (5, 5, 1)]
            .into_iter()
            .enumerate()
        {
            let m = luminance_like(rows, cols, 20 + seed as u64);
            let view = Svd::of_in(&mut workspace, &m, rows, cols, keep);
            assert_eq!(view.to_svd(), Svd::of(&m, rows, cols, keep));
            assert_eq!((view.u(0).len(), view.v(0).len()), (rows, cols));
        }
    }
}
