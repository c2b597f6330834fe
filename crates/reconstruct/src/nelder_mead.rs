//! A fixed-size Nelder–Mead downhill simplex (Lagarias et al. 1998 coefficients) on stack
//! arrays: no allocation per call, so it can run once per pixel.

/// Why the search stopped.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Stop {
    Converged,
    MaxEvals,
}

#[derive(Clone, Copy, Debug)]
pub struct Minimum<const D: usize> {
    pub x: [f64; D],
    pub f: f64,
    pub evals: usize,
    pub stop: Stop,
}

/// Tolerances: stop when every vertex is within `x_tol` (per coordinate) of the best and
/// their costs within `f_tol` (absolute), or after `max_evals` evaluations.
#[derive(Clone, Copy, Debug)]
pub struct Tolerances {
    pub x_tol: f64,
    pub f_tol: f64,
    pub max_evals: usize,
}

/// Minimise `f` from `x0` with initial simplex steps `step` along each axis.
pub fn minimize<const D: usize, const V: usize>(
    mut f: impl FnMut(&[f64; D]) -> f64,
    x0: [f64; D],
    step: [f64; D],
    tol: Tolerances,
) -> Minimum<D> {
    debug_assert_eq!(V, D + 1, "a simplex has D + 1 vertices");
    let mut xs = [x0; V];
    let mut fs = [0.0; V];
    for (i, x) in xs.iter_mut().enumerate().skip(1) {
        x[i - 1] += step[i - 1];
    }
    for i in 0..V {
        fs[i] = f(&xs[i]);
    }
    let mut evals = V;
    let mut order = [0usize; V];
    loop {
        // Sort vertex indices by cost (V is tiny: insertion sort).
        for (i, o) in order.iter_mut().enumerate() {
            *o = i;
        }
        for i in 1..V {
            let mut j = i;
            while j > 0 && fs[order[j]] < fs[order[j - 1]] {
                order.swap(j, j - 1);
                j -= 1;
            }
        }
        let (best, worst, second) = (order[0], order[V - 1], order[V - 2]);
        let converged = (fs[worst] - fs[best]).abs() <= tol.f_tol
            && xs
                .iter()
                .all(|x| (0..D).all(|k| (x[k] - xs[best][k]).abs() <= tol.x_tol));
        if converged || evals >= tol.max_evals {
            return Minimum {
                x: xs[best],
                f: fs[best],
                evals,
                stop: if converged {
                    Stop::Converged
                } else {
                    Stop::MaxEvals
                },
            };
        }
        let mut centroid = [0.0; D];
        for &i in &order[..V - 1] {
            for k in 0..D {
                centroid[k] += xs[i][k] / D as f64;
            }
        }
        let along = |t: f64| -> [f64; D] {
            let mut p = [0.0; D];
            for k in 0..D {
                p[k] = centroid[k] + t * (xs[worst][k] - centroid[k]);
            }
            p
        };
        let reflected = along(-1.0);
        let fr = f(&reflected);
        evals += 1;
        if fr < fs[best] {
            let expanded = along(-2.0);
            let fe = f(&expanded);
            evals += 1;
            if fe < fr {
                (xs[worst], fs[worst]) = (expanded, fe);
            } else {
                (xs[worst], fs[worst]) = (reflected, fr);
            }
            continue;
        }
        if fr < fs[second] {
            (xs[worst], fs[worst]) = (reflected, fr);
            continue;
        }
        // Contract, outside or inside.
        let (contracted, fc) = if fr < fs[worst] {
            let c = along(-0.5);
            (c, f(&c))
        } else {
            let c = along(0.5);
            (c, f(&c))
        };
        evals += 1;
        if fc < fr.min(fs[worst]) {
            (xs[worst], fs[worst]) = (contracted, fc);
            continue;
        }
        // Shrink toward the best vertex.
        let xb = xs[best];
        for i in 0..V {
            if i == best {
                continue;
            }
            for k in 0..D {
                xs[i][k] = xb[k] + 0.5 * (xs[i][k] - xb[k]);
            }
            fs[i] = f(&xs[i]);
        }
        evals += D;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TIGHT: Tolerances = Tolerances {
        x_tol: 1e-9,
        f_tol: 1e-14,
        max_evals: 5000,
    };

    #[test]
    fn finds_the_rosenbrock_minimum() {
        let m = minimize::<2, 3>(
            |x| (1.0 - x[0]).powi(2) + 100.0 * (x[1] - x[0] * x[0]).powi(2),
            [-1.2, 1.0],
            [0.1, 0.1],
            TIGHT,
        );
        assert_eq!(m.stop, Stop::Converged);
        assert!(
            (m.x[0] - 1.0).abs() < 1e-6 && (m.x[1] - 1.0).abs() < 1e-6,
            "{m:?}"
        );
    }

    #[test]
    fn four_dimensional_quadratic() {
        let target = [0.3, -0.2, 0.05, 0.4];
        let m = minimize::<4, 5>(
            |x| {
                (0..4)
                    .map(|k| (k + 1) as f64 * (x[k] - target[k]).powi(2))
                    .sum()
            },
            [0.0; 4],
            [0.1; 4],
            TIGHT,
        );
        for (x, t) in m.x.iter().zip(target) {
            assert!((x - t).abs() < 1e-7, "{m:?}");
        }
    }

    #[test]
    fn stops_at_the_evaluation_budget() {
        let m = minimize::<2, 3>(
            |x| x[0].abs() + x[1].abs(),
            [5.0, 5.0],
            [0.01, 0.01],
            Tolerances {
                max_evals: 20,
                ..TIGHT
            },
        );
        assert_eq!(m.stop, Stop::MaxEvals);
        assert!(m.evals >= 20 && m.evals < 25);
    }
}
