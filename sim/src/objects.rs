//! The photometric-sampling paper's objects (its Figs. 3, 7 and 11): a sphere and a
//! mannequin-like head, each covered with one of the paper's four materials, standing on
//! a dark backdrop in the plane `z = 0`, seen from the camera above.
//!
//! Both shapes are height fields `z = h(x, y)` over a square of the object's size,
//! rasterised once on a fine grid and sampled bilinearly (with their gradients), as the
//! painting is: the render and the ground truth read the same numbers. The "sphere" is
//! the half of a sphere the camera sees, centred in the backdrop's plane. The head is an
//! ellipsoidal dome with a nose, brow and cheeks, and concave eye sockets and mouth, all
//! smooth, so it has the self-shadowed hollows the paper's mannequin has.
//!
//! Materials (linear RGB albedo; the specular lobe is the simulator's Beckmann model):
//! * **matte paint**: an ochre, rough (m = 0.45), F0 = 0.03;
//! * **sawdust**: golden grains about 1.5 mm across, each its own shade (albedo ×0.55 to
//!   ×1.25) and its own bump (0.15 mm), very rough;
//! * **varnish** (red nail varnish): a dark red under a sharp lobe (m = 0.06, F0 = 0.06);
//! * **crayon** (orange wax): a broad sheen (m = 0.32, F0 = 0.05) over a bright diffuse base.

use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::camera::Surface;
use crate::scene::SurfaceSample;

/// Grid cells across the object's square.
const CELLS: usize = 600;
/// Cells per tile of the max-height grid the shadow march skips over.
const TILE: usize = 8;

/// The backdrop: a dark matte cloth.
pub const BACKDROP_ALBEDO: f64 = 0.04;
const BACKDROP_F0: f64 = 0.02;
const BACKDROP_ROUGHNESS: f64 = 0.8;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Shape {
    Sphere,
    Head,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Material {
    Matte,
    Sawdust,
    Varnish,
    Crayon,
}

impl Material {
    /// Base albedo, F0 and Beckmann m.
    fn finish(self) -> ([f64; 3], f64, f64) {
        match self {
            Material::Matte => ([0.62, 0.42, 0.16], 0.03, 0.45),
            Material::Sawdust => ([0.66, 0.50, 0.28], 0.03, 0.6),
            Material::Varnish => ([0.50, 0.035, 0.04], 0.06, 0.06),
            Material::Crayon => ([0.78, 0.33, 0.05], 0.05, 0.32),
        }
    }
}

/// What to build: the seed fixes the sawdust's grains.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ObjectSpec {
    pub shape: Shape,
    pub material: Material,
    /// Width of the object's square (m); the sphere's diameter.
    pub size_m: f64,
    pub seed: u64,
}

/// A generated object on its backdrop.
#[derive(Debug)]
pub struct ObjectScene {
    spec: ObjectSpec,
    /// Half the square's side (m): the grid covers [-half, half]².
    half: f64,
    cell: f64,
    /// Heights at the grid nodes ((CELLS + 1)², row-major from -y), and gradients.
    height: Vec<f64>,
    grad: Vec<[f64; 2]>,
    /// Albedo factor per node (sawdust grains; 1 elsewhere).
    shade: Vec<f64>,
    /// Max height of each tile's nodes and its neighbours'.
    tile_max: Vec<f64>,
    tiles: usize,
    max_height: f64,
}

impl ObjectScene {
    pub fn generate(spec: &ObjectSpec) -> ObjectScene {
        assert!(spec.size_m > 0.0, "an object has a size");
        let half = spec.size_m / 2.0;
        let n = CELLS + 1;
        let cell = spec.size_m / CELLS as f64;
        let grains = (spec.material == Material::Sawdust).then(|| Grains::new(spec.seed, half));
        let node = |k: usize| {
            let (i, j) = (k % n, k / n);
            (-half + i as f64 * cell, -half + j as f64 * cell)
        };
        let height: Vec<f64> = (0..n * n)
            .into_par_iter()
            .map(|k| {
                let (x, y) = node(k);
                let base = shape_height(spec.shape, x / half, y / half) * half;
                match &grains {
                    Some(g) if base > 0.0 => base + g.bump(x, y),
                    _ => base,
                }
            })
            .collect();
        let shade = (0..n * n)
            .map(|k| {
                let (x, y) = node(k);
                grains.as_ref().map_or(1.0, |g| g.shade(x, y))
            })
            .collect();
        let at = |i: usize, j: usize| height[j.min(n - 1) * n + i.min(n - 1)];
        let grad = (0..n * n)
            .map(|k| {
                let (i, j) = (k % n, k / n);
                let (il, ir) = (i.saturating_sub(1), (i + 1).min(n - 1));
                let (jd, ju) = (j.saturating_sub(1), (j + 1).min(n - 1));
                [
                    (at(ir, j) - at(il, j)) / ((ir - il) as f64 * cell),
                    (at(i, ju) - at(i, jd)) / ((ju - jd) as f64 * cell),
                ]
            })
            .collect();
        let tiles = CELLS.div_ceil(TILE);
        let tile_max = (0..tiles * tiles)
            .map(|t| {
                let (ti, tj) = (t % tiles, t / tiles);
                let mut m = 0.0f64;
                // The tile's nodes and one more cell around, for bilinear reads.
                for j in (tj * TILE).saturating_sub(1)..=((tj + 1) * TILE + 1).min(n - 1) {
                    for i in (ti * TILE).saturating_sub(1)..=((ti + 1) * TILE + 1).min(n - 1) {
                        m = m.max(at(i, j));
                    }
                }
                m
            })
            .collect();
        let max_height = height.iter().copied().fold(0.0, f64::max);
        ObjectScene {
            spec: *spec,
            half,
            cell,
            height,
            grad,
            shade,
            tile_max,
            tiles,
            max_height,
        }
    }

    pub fn spec(&self) -> &ObjectSpec {
        &self.spec
    }

    pub fn max_height(&self) -> f64 {
        self.max_height
    }

    fn inside(&self, x: f64, y: f64) -> bool {
        x.abs() < self.half && y.abs() < self.half
    }

    /// Bilinear read at (x, y) inside the square of a node field, given as the value
    /// (two lanes) at each node index.
    fn bilerp(&self, x: f64, y: f64, field: impl Fn(usize) -> [f64; 2]) -> [f64; 2] {
        let n = CELLS + 1;
        let fx = ((x + self.half) / self.cell).clamp(0.0, CELLS as f64 - 1e-9);
        let fy = ((y + self.half) / self.cell).clamp(0.0, CELLS as f64 - 1e-9);
        let (i, j) = (fx as usize, fy as usize);
        let (tx, ty) = (fx - i as f64, fy - j as f64);
        let k = j * n + i;
        let (a, b, c, d) = (field(k), field(k + 1), field(k + n), field(k + n + 1));
        std::array::from_fn(|l| {
            (a[l] * (1.0 - tx) + b[l] * tx) * (1.0 - ty) + (c[l] * (1.0 - tx) + d[l] * tx) * ty
        })
    }

    /// Height above the backdrop (m).
    pub fn height(&self, x: f64, y: f64) -> f64 {
        if !self.inside(x, y) {
            return 0.0;
        }
        self.bilerp(x, y, |k| [self.height[k], 0.0])[0]
    }

    /// The surface at (x, y): the object where it stands above the backdrop.
    pub fn sample(&self, x: f64, y: f64) -> SurfaceSample {
        let h = self.height(x, y);
        if h <= 0.0 {
            return SurfaceSample {
                position: DVec3::new(x, y, 0.0),
                normal: DVec3::Z,
                albedo: [BACKDROP_ALBEDO; 3],
                f0: BACKDROP_F0,
                roughness: BACKDROP_ROUGHNESS,
                glossy: false,
                on_painting: false,
            };
        }
        let [gx, gy] = self.bilerp(x, y, |k| self.grad[k]);
        let [shade, _] = self.bilerp(x, y, |k| [self.shade[k], 0.0]);
        let (albedo, f0, roughness) = self.spec.material.finish();
        SurfaceSample {
            position: DVec3::new(x, y, h),
            normal: DVec3::new(-gx, -gy, 1.0).normalize(),
            albedo: albedo.map(|a| (a * shade).clamp(0.0, 1.0)),
            f0,
            roughness,
            glossy: self.spec.material == Material::Varnish,
            on_painting: true,
        }
    }

    fn tile_max_at(&self, x: f64, y: f64) -> f64 {
        if !self.inside(x, y) {
            return 0.0;
        }
        let i = (((x + self.half) / self.cell) as usize).min(CELLS - 1) / TILE;
        let j = (((y + self.half) / self.cell) as usize).min(CELLS - 1) / TILE;
        self.tile_max[j.min(self.tiles - 1) * self.tiles + i.min(self.tiles - 1)]
    }
}

impl Surface for ObjectScene {
    /// Marches down the ray from the object's top in steps of half a cell (vertical
    /// camera rays cross the height range in a few hundred), then bisects the crossing.
    fn intersect(&self, origin: DVec3, dir: DVec3) -> Option<SurfaceSample> {
        if dir.z >= -1e-12 {
            return None;
        }
        let above = |t: f64| {
            let p = origin + t * dir;
            p.z - self.height(p.x, p.y)
        };
        let t_top = ((self.max_height + 1e-6 - origin.z) / dir.z).max(0.0);
        let t_floor = -origin.z / dir.z;
        if t_floor < 0.0 {
            return None;
        }
        let step = 0.5 * self.cell / dir.length();
        let (mut t0, mut t) = (t_top, t_top);
        while t < t_floor && above(t) > 0.0 {
            t0 = t;
            t += step;
        }
        let mut t1 = t.min(t_floor);
        if above(t1) > 0.0 {
            t1 = t_floor;
        }
        for _ in 0..40 {
            let mid = 0.5 * (t0 + t1);
            if above(mid) > 0.0 {
                t0 = mid;
            } else {
                t1 = mid;
            }
        }
        let p = origin + t1 * dir;
        Some(self.sample(p.x, p.y))
    }

    /// True where the object blocks the path from `point` to `light` (the backdrop is a
    /// plane the lights are above, so it blocks nothing).
    fn occluded(&self, point: DVec3, light: DVec3) -> bool {
        const EPS: f64 = 1e-7;
        let d = light - point;
        let dxy = d.truncate().length();
        if dxy < 1e-12 {
            return d.z < 0.0;
        }
        let fine = 0.5 * self.cell / dxy;
        let skip = (TILE - 2) as f64 * self.cell / dxy;
        // Start a little off the surface so the point does not shadow itself.
        let mut s = 2.0 * fine;
        while s < 1.0 {
            let q = point + d * s;
            if d.z >= 0.0 && q.z > self.max_height + EPS {
                return false;
            }
            // Off the square the backdrop is all there is, and the path stays above it.
            let tm = self.tile_max_at(q.x, q.y) + EPS;
            if q.z > tm && (point + d * (s + skip)).z > tm {
                s += skip;
                continue;
            }
            if self.height(q.x, q.y) > q.z + EPS {
                return true;
            }
            s += fine;
        }
        false
    }
}

/// The head's height over its square, in units of the half-width; 0 off the object.
fn shape_height(shape: Shape, u: f64, v: f64) -> f64 {
    match shape {
        Shape::Sphere => (1.0 - u * u - v * v).max(0.0).sqrt(),
        Shape::Head => {
            let e = 1.0 - (u / 0.72).powi(2) - (v / 0.95).powi(2);
            if e <= 0.0 {
                return 0.0;
            }
            let bump = |cu: f64, cv: f64, su: f64, sv: f64, a: f64| {
                a * (-((u - cu) / su).powi(2) / 2.0 - ((v - cv) / sv).powi(2) / 2.0).exp()
            };
            let features = bump(0.0, -0.02, 0.07, 0.2, 0.16) // nose bridge
                + bump(0.0, -0.24, 0.09, 0.07, 0.08) // nose tip
                + bump(0.0, 0.40, 0.32, 0.06, 0.04) // brow
                + bump(-0.34, -0.22, 0.13, 0.13, 0.05) // cheeks
                + bump(0.34, -0.22, 0.13, 0.13, 0.05)
                - bump(-0.28, 0.20, 0.11, 0.08, 0.10) // eye sockets
                - bump(0.28, 0.20, 0.11, 0.08, 0.10)
                - bump(0.0, -0.50, 0.20, 0.035, 0.05); // mouth
            // Features fade out toward the rim, so the silhouette stays the dome's.
            let fade = (e / 0.35).min(1.0);
            (0.75 * e.sqrt() + features * fade * fade).max(0.0)
        }
    }
}

/// Sawdust: grains on a jittered lattice, each with a shade and a bump.
#[derive(Debug)]
struct Grains {
    /// Lattice pitch (m).
    pitch: f64,
    /// Per lattice site: jitter (m), albedo factor, bump height (m).
    sites: Vec<([f64; 2], f64, f64)>,
    per_row: usize,
    half: f64,
}

const GRAIN_M: f64 = 1.5e-3;
const GRAIN_BUMP_M: f64 = 0.15e-3;

impl Grains {
    fn new(seed: u64, half: f64) -> Grains {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5a3d_0057);
        let per_row = (2.0 * half / GRAIN_M).ceil() as usize + 2;
        let sites = (0..per_row * per_row)
            .map(|_| {
                let jitter = [rng.random_range(-0.35..0.35), rng.random_range(-0.35..0.35)];
                (
                    jitter.map(|j: f64| j * GRAIN_M),
                    rng.random_range(0.55..1.25),
                    GRAIN_BUMP_M * rng.random_range(0.4..1.0),
                )
            })
            .collect();
        Grains {
            pitch: GRAIN_M,
            sites,
            per_row,
            half,
        }
    }

    /// The nearest grain's site and its distance (m).
    fn nearest(&self, x: f64, y: f64) -> (&([f64; 2], f64, f64), f64) {
        let (gx, gy) = ((x + self.half) / self.pitch, (y + self.half) / self.pitch);
        let (ci, cj) = (gx.floor() as i64, gy.floor() as i64);
        let mut best = (&self.sites[0], f64::INFINITY);
        for j in cj - 1..=cj + 1 {
            for i in ci - 1..=ci + 1 {
                if i < 0 || j < 0 || i as usize >= self.per_row || j as usize >= self.per_row {
                    continue;
                }
                let site = &self.sites[j as usize * self.per_row + i as usize];
                let sx = -self.half + (i as f64 + 0.5) * self.pitch + site.0[0];
                let sy = -self.half + (j as f64 + 0.5) * self.pitch + site.0[1];
                let d = ((x - sx).powi(2) + (y - sy).powi(2)).sqrt();
                if d < best.1 {
                    best = (site, d);
                }
            }
        }
        best
    }

    fn shade(&self, x: f64, y: f64) -> f64 {
        self.nearest(x, y).0.1
    }

    /// A smooth dome per grain (cosine profile over its radius).
    fn bump(&self, x: f64, y: f64) -> f64 {
        let (site, d) = self.nearest(x, y);
        let r = 0.6 * self.pitch;
        if d >= r {
            return 0.0;
        }
        site.2 * 0.5 * (1.0 + (std::f64::consts::PI * d / r).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn spec(shape: Shape, material: Material) -> ObjectSpec {
        ObjectSpec {
            shape,
            material,
            size_m: 0.1,
            seed: 3,
        }
    }

    #[test]
    fn the_sphere_has_the_sphere_s_normals() {
        let s = ObjectScene::generate(&spec(Shape::Sphere, Material::Matte));
        for (x, y) in [(0.0, 0.0), (0.02, 0.01), (-0.03, 0.025), (0.0, -0.04)] {
            let hit = s
                .intersect(DVec3::new(x, y, 1.0), DVec3::NEG_Z)
                .expect("a vertical ray meets the sphere");
            let r = 0.05f64;
            let want = DVec3::new(x, y, (r * r - x * x - y * y).sqrt()) / r;
            assert!(hit.on_painting);
            assert!(
                (hit.position.z - want.z * r).abs() < 2e-4,
                "{:?}",
                hit.position
            );
            let angle = hit.normal.dot(want).clamp(-1.0, 1.0).acos().to_degrees();
            assert!(angle < 1.0, "{angle}° at ({x}, {y})");
        }
        // The backdrop around it.
        let off = s
            .intersect(DVec3::new(0.049, 0.049, 1.0), DVec3::NEG_Z)
            .unwrap();
        assert!(!off.on_painting && off.position.z == 0.0);
    }

    #[test]
    fn the_head_has_hollows_that_shadow_under_a_low_light() {
        let s = ObjectScene::generate(&spec(Shape::Head, Material::Crayon));
        // An eye socket's floor lies below the brow above it.
        let socket = s.height(0.5 * 0.05 * 0.28, 0.05 * 0.2);
        let brow = s.height(0.5 * 0.05 * 0.28, 0.05 * 0.38);
        assert!(socket < brow, "{socket} vs {brow}");
        // A low light from the far side of the head shadows the near side of its dome.
        let p = s.sample(-0.02, 0.0).position;
        assert!(s.occluded(p, DVec3::new(0.6, 0.0, 0.05)));
        assert!(!s.occluded(p, DVec3::new(0.0, 0.0, 0.6)));
    }

    #[test]
    fn sawdust_grains_vary_the_albedo_and_the_normal() {
        let s = ObjectScene::generate(&spec(Shape::Sphere, Material::Sawdust));
        let samples: Vec<SurfaceSample> = (0..200)
            .map(|k| s.sample(-0.01 + k as f64 * 1e-4, 0.005))
            .collect();
        let reds: Vec<f64> = samples.iter().map(|x| x.albedo[0]).collect();
        let spread = reds.iter().cloned().fold(f64::MIN, f64::max)
            - reds.iter().cloned().fold(f64::MAX, f64::min);
        assert!(spread > 0.2, "albedo spread {spread}");
        let matte = ObjectScene::generate(&spec(Shape::Sphere, Material::Matte));
        let deviation = samples
            .iter()
            .map(|x| {
                let smooth = matte.sample(x.position.x, x.position.y).normal;
                x.normal.dot(smooth).clamp(-1.0, 1.0).acos().to_degrees()
            })
            .fold(0.0, f64::max);
        assert!(
            deviation > 5.0,
            "grain bumps tilt the normal by {deviation}°"
        );
    }
}
