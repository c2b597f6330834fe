//! Normal correspondence (§3.1, Eqs. 3–6 and Fig. 5): for every target pixel, the source
//! pixel whose window of normals is nearest under the Gaussian-weighted distance of Eq. 4,
//! searched within the same sector of normals.
//!
//! Decisions the paper leaves open, and why:
//!
//! * **Direction.** The paper loops over source windows and finds a target window for each
//!   (Eq. 6). Transference (§3.2) needs one source luminance matrix for *every target
//!   pixel*, so here the loop is over target pixels and the minimum is over source windows.
//!   Eq. 4 is symmetric, so this is the same minimum with the roles named for their use.
//! * **Sectors.** Eight, by the sign of n_x, the sign of n_y (zero counts as positive) and
//!   the magnitude of n_z: "frontal" for n_z >= 1/√2, "oblique" below. The 1/√2 cut splits
//!   a head-on sphere's image into halves by pixel count (r² < 1/2 is half the disc), so
//!   on the paper's intermediate sphere each sector holds about an eighth of the pixels.
//!   See [`sector`] for the numbering.
//! * **Windows.** `window` x `window` pixels (odd, default 5) centred on each valid pixel;
//!   the descriptor is the paper's matrix W: three layers (x, y, z components) of k =
//!   window² values each, offsets row-major from the top-left. A window position outside
//!   the image or on an invalid pixel takes the centre pixel's normal: the object's edge is
//!   treated as locally flat, so a rim pixel is not pulled toward windows that happen to
//!   have background (zeros) in the same places.
//! * **Weights.** g_j = exp(−(dx² + dy²) / (2σ²)), σ in pixels (default 1.0), **not
//!   normalised**: the centre weight is exactly 1, so the centre normal counts in full
//!   whatever the window size, and a 1 x 1 window is plain L1 distance of the layers'
//!   centre values.
//! * **Distance, Eq. 4.** d2 = Σ_{i=1..3} sqrt(Σ_j g_j (Ws[i][j] − Wt[i][j])²). Each
//!   descriptor stores sqrt(g_j)·W[i][j], so the inner sum is a plain squared difference;
//!   that is the same quantity, evaluated in `f32` by one function (`window_distance`)
//!   that every search uses, so both searches see bit-identical distances. The sum of three
//!   weighted L2 norms is a metric, which the index relies on.
//! * **Ties.** The smallest source pixel index wins, so results are deterministic and do
//!   not depend on search order or thread count.
//! * **Empty sector.** If the source has no pixel in a target pixel's sector, that pixel is
//!   matched against all source windows; [`Correspondence::fallback_pixels`] counts them.
//! * **Index.** [`correspond`] searches a vantage-point tree per sector (a VP tree needs
//!   only the triangle inequality, and Eq. 4 is a metric but not an L2 a k-d tree could
//!   split). It is exact: a subtree is skipped only when a lower bound on every computed
//!   distance inside it is strictly above the best so far, and the bound allows for the
//!   `f32` rounding of the computed distances (see `RoundingSlack`), so no window that
//!   could win, or tie and win by index, is ever skipped. [`correspond_plain`] is the
//!   exhaustive reference; tests assert the two agree bit for bit.
//! * Queries run in parallel with rayon; each one's result depends only on its own window.

use rayon::prelude::*;
use std::fmt;

use super::NormalMap;

/// The number of sectors [`sector`] assigns.
pub const SECTOR_COUNT: usize = 8;

/// n_z at or above this is "frontal"; it halves a head-on sphere's image by pixel count.
pub const FRONTAL_MIN_Z: f32 = std::f32::consts::FRAC_1_SQRT_2;

/// The sector (0..8) of a normal: bit 0 set for n_x < 0, bit 1 for n_y < 0, bit 2 for
/// oblique (n_z < 1/√2). Zero (and −0.0) counts as positive.
pub fn sector(n: [f32; 3]) -> u8 {
    let negative_x = (n[0] < 0.0) as u8;
    let negative_y = (n[1] < 0.0) as u8;
    let oblique = (n[2] < FRONTAL_MIN_Z) as u8;
    negative_x | (negative_y << 1) | (oblique << 2)
}

/// The window and the Gaussian of Eq. 4.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CorrespondOptions {
    /// Side of the square window in pixels: odd, at least 1.
    pub window: usize,
    /// σ of the Gaussian weights, in pixels: finite and positive.
    pub sigma: f32,
}

impl Default for CorrespondOptions {
    fn default() -> Self {
        CorrespondOptions {
            window: 5,
            sigma: 1.0,
        }
    }
}

/// Which of the two maps an error is about.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum MapRole {
    Source,
    Target,
}

impl fmt::Display for MapRole {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            MapRole::Source => "source",
            MapRole::Target => "target",
        })
    }
}

#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CorrespondError {
    #[error("the window must be odd and at least 1 pixel wide, got {0}")]
    BadWindow(usize),
    #[error("sigma must be finite and positive, got {0}")]
    BadSigma(f32),
    #[error("a {window} x {window} window does not fit the {role} image ({width} x {height})")]
    WindowLargerThanImage {
        role: MapRole,
        window: usize,
        width: u32,
        height: u32,
    },
    #[error("the {role} map is {width} x {height} but holds {normals} normals and {valid} flags")]
    MismatchedMap {
        role: MapRole,
        width: u32,
        height: u32,
        normals: usize,
        valid: usize,
    },
    #[error("the {role} map has {pixels} pixels, more than a u32 can index")]
    TooManyPixels { role: MapRole, pixels: u64 },
    #[error("the {role} normal at pixel {pixel} is not finite")]
    NonFiniteNormal { role: MapRole, pixel: usize },
    #[error("the source has no valid pixel")]
    EmptySource,
    #[error("the target has no valid pixel")]
    EmptyTarget,
}

/// Per target pixel (row-major, as the target map), the source pixel whose window is
/// nearest (Eq. 6) and its distance (Eq. 4).
#[derive(Clone, Debug, PartialEq)]
pub struct Correspondence {
    /// The matched source pixel index; `None` off the target object.
    pub source_index: Vec<Option<u32>>,
    /// d2 to the matched window; 0.0 off the target object.
    pub distance: Vec<f32>,
    /// Target pixels whose sector is empty in the source, matched against all source
    /// windows instead.
    pub fallback_pixels: usize,
}

/// The exhaustive search within each sector: the reference [`correspond`] must equal.
pub fn correspond_plain(
    source: &NormalMap,
    target: &NormalMap,
    options: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    run(source, target, options, Search::Plain)
}

/// The minimum of Eq. 6 for every target pixel, through a vantage-point tree per sector;
/// identical (indices and distances, bit for bit) to [`correspond_plain`].
pub fn correspond(
    source: &NormalMap,
    target: &NormalMap,
    options: &CorrespondOptions,
) -> Result<Correspondence, CorrespondError> {
    run(source, target, options, Search::Indexed)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Search {
    Plain,
    Indexed,
}

fn run(
    source: &NormalMap,
    target: &NormalMap,
    options: &CorrespondOptions,
    search: Search,
) -> Result<Correspondence, CorrespondError> {
    check_options(options)?;
    check_map(source, MapRole::Source, options.window)?;
    check_map(target, MapRole::Target, options.window)?;
    let layout = WindowLayout::new(options);
    if !source.valid.iter().any(|v| *v) {
        return Err(CorrespondError::EmptySource);
    }
    if !target.valid.iter().any(|v| *v) {
        return Err(CorrespondError::EmptyTarget);
    }

    let mut target_sectors = [false; SECTOR_COUNT];
    for (n, _) in target
        .normals
        .iter()
        .zip(&target.valid)
        .filter(|(_, v)| **v)
    {
        target_sectors[sector(*n) as usize] = true;
    }
    let sectors: Vec<SectorWindows> = (0..SECTOR_COUNT as u8)
        .into_par_iter()
        .map(|s| SectorWindows::new(source, &layout, Some(s)))
        .collect();
    let needs_all = (0..SECTOR_COUNT).any(|s| target_sectors[s] && sectors[s].is_empty());
    let all = needs_all.then(|| SectorWindows::new(source, &layout, None));
    let slack = RoundingSlack::for_window(layout.k);
    let trees: Vec<Option<VpTree>> = match search {
        Search::Plain => Vec::new(),
        Search::Indexed => sectors
            .par_iter()
            .chain(all.as_ref())
            .enumerate()
            .map(|(s, windows)| {
                let used = s == SECTOR_COUNT || target_sectors[s];
                (used && !windows.is_empty()).then(|| VpTree::new(windows))
            })
            .collect(),
    };

    let matches: Vec<Option<(u32, f32, bool)>> = (0..target.pixel_count())
        .into_par_iter()
        .map_init(
            || vec![0.0f32; layout.descriptor_len()],
            |query, pixel| {
                if !target.valid[pixel] {
                    return None;
                }
                layout.describe(target, pixel, query);
                let s = sector(target.normals[pixel]) as usize;
                let (windows, tree, fallback) = if sectors[s].is_empty() {
                    let all = all.as_ref().expect("built when a target sector is empty");
                    (all, trees.get(SECTOR_COUNT), true)
                } else {
                    (&sectors[s], trees.get(s), false)
                };
                let best = match tree.and_then(Option::as_ref) {
                    Some(tree) => tree.nearest(windows, query, &slack),
                    None => windows.nearest_plain(query),
                };
                Some((windows.pixels[best.row as usize], best.distance, fallback))
            },
        )
        .collect();

    let fallback_pixels = matches.iter().flatten().filter(|m| m.2).count();
    Ok(Correspondence {
        source_index: matches.iter().map(|m| m.map(|m| m.0)).collect(),
        distance: matches.iter().map(|m| m.map_or(0.0, |m| m.1)).collect(),
        fallback_pixels,
    })
}

fn check_options(options: &CorrespondOptions) -> Result<(), CorrespondError> {
    if options.window % 2 == 0 {
        return Err(CorrespondError::BadWindow(options.window));
    }
    if !(options.sigma.is_finite() && options.sigma > 0.0) {
        return Err(CorrespondError::BadSigma(options.sigma));
    }
    Ok(())
}

fn check_map(map: &NormalMap, role: MapRole, window: usize) -> Result<(), CorrespondError> {
    let pixels = map.width as u64 * map.height as u64;
    if pixels > u32::MAX as u64 {
        return Err(CorrespondError::TooManyPixels { role, pixels });
    }
    if map.normals.len() as u64 != pixels || map.valid.len() as u64 != pixels {
        return Err(CorrespondError::MismatchedMap {
            role,
            width: map.width,
            height: map.height,
            normals: map.normals.len(),
            valid: map.valid.len(),
        });
    }
    if window > map.width as usize || window > map.height as usize {
        return Err(CorrespondError::WindowLargerThanImage {
            role,
            window,
            width: map.width,
            height: map.height,
        });
    }
    let bad = map
        .normals
        .iter()
        .zip(&map.valid)
        .position(|(n, v)| *v && !n.iter().all(|c| c.is_finite()));
    match bad {
        Some(pixel) => Err(CorrespondError::NonFiniteNormal { role, pixel }),
        None => Ok(()),
    }
}

/// The window's offsets and the square roots of their Gaussian weights.
struct WindowLayout {
    /// (dx, dy) per window position, row-major from the top-left.
    offsets: Vec<(i32, i32)>,
    /// sqrt(g_j): stored in the descriptor so Eq. 4's inner sum is a plain squared
    /// difference.
    sqrt_weights: Vec<f32>,
    /// Positions per layer, window².
    k: usize,
}

impl WindowLayout {
    /// For checked options: odd, and no wider than an image of at most u32::MAX pixels,
    /// so the offsets and their squares fit an i32.
    fn new(options: &CorrespondOptions) -> WindowLayout {
        let size = options.window;
        let half = (size / 2) as i32;
        let two_sigma2 = 2.0 * options.sigma as f64 * options.sigma as f64;
        let mut offsets = Vec::with_capacity(size * size);
        let mut sqrt_weights = Vec::with_capacity(size * size);
        for dy in -half..=half {
            for dx in -half..=half {
                offsets.push((dx, dy));
                let g = (-((dx * dx + dy * dy) as f64) / two_sigma2).exp();
                sqrt_weights.push(g.sqrt() as f32);
            }
        }
        WindowLayout {
            offsets,
            sqrt_weights,
            k: size * size,
        }
    }

    fn descriptor_len(&self) -> usize {
        3 * self.k
    }

    /// Writes pixel's descriptor, layer-major (x values, then y, then z), into `out`.
    fn describe(&self, map: &NormalMap, pixel: usize, out: &mut [f32]) {
        let (w, h) = (map.width as i64, map.height as i64);
        let (cx, cy) = ((pixel as i64) % w, (pixel as i64) / w);
        let centre = map.normals[pixel];
        for (j, (&(dx, dy), &weight)) in self.offsets.iter().zip(&self.sqrt_weights).enumerate() {
            let (x, y) = (cx + dx as i64, cy + dy as i64);
            let inside = x >= 0 && x < w && y >= 0 && y < h;
            let at = (y * w + x) as usize;
            let n = if inside && map.valid[at] {
                map.normals[at]
            } else {
                centre
            };
            for layer in 0..3 {
                out[layer * self.k + j] = weight * n[layer];
            }
        }
    }
}

/// Eq. 4 on two descriptors from [`WindowLayout::describe`]: the sum over the three layers
/// of the Gaussian-weighted L2 norm of their difference. Every search calls this one
/// function, so their distances agree bit for bit.
fn window_distance(a: &[f32], b: &[f32], k: usize) -> f32 {
    a.chunks_exact(k)
        .zip(b.chunks_exact(k))
        .map(|(a, b)| squared_difference(a, b).sqrt())
        .sum()
}

/// Σ (a_j − b_j)², in eight fixed lanes so it vectorises and rounds the same every call.
fn squared_difference(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0.0f32; 8];
    let (a_chunks, b_chunks) = (a.chunks_exact(8), b.chunks_exact(8));
    let (a_rest, b_rest) = (a_chunks.remainder(), b_chunks.remainder());
    for (a, b) in a_chunks.zip(b_chunks) {
        for lane in 0..8 {
            let d = a[lane] - b[lane];
            lanes[lane] += d * d;
        }
    }
    for (lane, (a, b)) in a_rest.iter().zip(b_rest).enumerate() {
        let d = a - b;
        lanes[lane] += d * d;
    }
    lanes.iter().sum()
}

/// A candidate: a row of a [`SectorWindows`] and its distance to the query.
#[derive(Clone, Copy, Debug)]
struct Best {
    distance: f32,
    row: u32,
}

impl Best {
    const NONE: Best = Best {
        distance: f32::INFINITY,
        row: u32::MAX,
    };

    /// The tie rule: smaller distance, then the smaller row (rows ascend with the source
    /// pixel index, so this is the smallest source pixel index).
    fn offer(&mut self, distance: f32, row: u32) {
        if distance < self.distance || (distance == self.distance && row < self.row) {
            *self = Best { distance, row };
        }
    }
}

/// The source windows of one sector (or of all sectors, for the fallback), in ascending
/// pixel order.
struct SectorWindows {
    /// Source pixel index per row.
    pixels: Vec<u32>,
    /// Row-major descriptors, `stride` values each.
    descriptors: Vec<f32>,
    stride: usize,
    k: usize,
}

impl SectorWindows {
    /// The valid source pixels in `only` (all sectors when `None`).
    fn new(source: &NormalMap, layout: &WindowLayout, only: Option<u8>) -> SectorWindows {
        let pixels: Vec<u32> = (0..source.pixel_count())
            .filter(|&p| source.valid[p] && only.is_none_or(|s| sector(source.normals[p]) == s))
            .map(|p| p as u32)
            .collect();
        let stride = layout.descriptor_len();
        let mut descriptors = vec![0.0f32; pixels.len() * stride];
        descriptors
            .par_chunks_exact_mut(stride.max(1))
            .zip(pixels.par_iter())
            .for_each(|(out, &p)| layout.describe(source, p as usize, out));
        SectorWindows {
            pixels,
            descriptors,
            stride,
            k: layout.k,
        }
    }

    fn is_empty(&self) -> bool {
        self.pixels.is_empty()
    }

    fn descriptor(&self, row: u32) -> &[f32] {
        let start = row as usize * self.stride;
        &self.descriptors[start..start + self.stride]
    }

    fn distance_to(&self, query: &[f32], row: u32) -> f32 {
        window_distance(query, self.descriptor(row), self.k)
    }

    fn nearest_plain(&self, query: &[f32]) -> Best {
        let mut best = Best::NONE;
        for row in 0..self.pixels.len() as u32 {
            best.offer(self.distance_to(query, row), row);
        }
        best
    }
}

/// How far a computed `f32` distance may stray from the exact Eq. 4 on the stored
/// descriptors. The exact value is a metric; the computed one d̂ = d·(1 + δ) with
/// |δ| <= `relative`: the differences, squares and lane sums of one layer round to within
/// (k + 2) units of 2⁻²⁴, the square root halves that and adds one, the sum of three
/// norms adds two, so (k/2 + 4)·2⁻²⁴; `relative` = (k + 8)·2⁻²³ is four times that.
/// `absolute` covers squares that underflow to subnormals.
struct RoundingSlack {
    relative: f64,
    absolute: f64,
}

impl RoundingSlack {
    fn for_window(k: usize) -> RoundingSlack {
        RoundingSlack {
            relative: (k as f64 + 8.0) * f32::EPSILON as f64,
            absolute: 1e-12,
        }
    }

    /// A lower bound on every computed d̂(q, p) for p on the far side of a ball around a
    /// vantage point v: p outside (d̂(v, p) >= radius) or inside (d̂(v, p) <= radius),
    /// given d̂(q, v). From the triangle inequality on the exact metric, converted both
    /// ways through the rounding bound.
    fn lower_bound(&self, to_vantage: f32, radius: f32, outside: bool) -> f64 {
        let e = self.relative;
        let (q, r) = (to_vantage as f64, radius as f64);
        let exact = if outside {
            r / (1.0 + e) - q / (1.0 - e)
        } else {
            q / (1.0 + e) - r / (1.0 - e)
        };
        exact * (1.0 - e) - self.absolute
    }
}

/// Subtrees this small are scanned rather than split.
const LEAF_SIZE: usize = 12;

/// A vantage-point tree over the rows of one [`SectorWindows`], laid out in place: the
/// range `lo..hi` of `order` holds its vantage point at `lo`, the rows within `radius[lo]`
/// of it in `lo + 1..split[lo]` and the rest in `split[lo]..hi`. Ranges of at most
/// [`LEAF_SIZE`] rows are leaves.
struct VpTree {
    order: Vec<u32>,
    radius: Vec<f32>,
    split: Vec<u32>,
}

impl VpTree {
    fn new(windows: &SectorWindows) -> VpTree {
        let n = windows.pixels.len();
        let mut tree = VpTree {
            order: (0..n as u32).collect(),
            radius: vec![0.0; n],
            split: vec![0; n],
        };
        let mut scratch = Vec::with_capacity(n);
        tree.build(windows, 0, n, &mut scratch);
        tree
    }

    fn build(&mut self, windows: &SectorWindows, lo: usize, hi: usize, scratch: &mut Vec<Best>) {
        if hi - lo <= LEAF_SIZE {
            return;
        }
        // The vantage point: the row farthest from the range's first, which tends to lie
        // at the edge of the set and so splits it into a ball and a shell well.
        let first = windows.descriptor(self.order[lo]);
        let mut farthest = (f32::NEG_INFINITY, lo);
        for at in lo..hi {
            let d = windows.distance_to(first, self.order[at]);
            if d > farthest.0 {
                farthest = (d, at);
            }
        }
        self.order.swap(lo, farthest.1);
        let vantage = windows.descriptor(self.order[lo]);

        scratch.clear();
        scratch.extend(self.order[lo + 1..hi].iter().map(|&row| Best {
            distance: windows.distance_to(vantage, row),
            row,
        }));
        let inside = scratch.len().div_ceil(2);
        scratch.select_nth_unstable_by(inside - 1, |a, b| {
            a.distance.total_cmp(&b.distance).then(a.row.cmp(&b.row))
        });
        self.radius[lo] = scratch[inside - 1].distance;
        for (slot, candidate) in self.order[lo + 1..hi].iter_mut().zip(scratch.iter()) {
            *slot = candidate.row;
        }
        let split = lo + 1 + inside;
        self.split[lo] = split as u32;
        self.build(windows, lo + 1, split, scratch);
        self.build(windows, split, hi, scratch);
    }

    fn nearest(&self, windows: &SectorWindows, query: &[f32], slack: &RoundingSlack) -> Best {
        let mut best = Best::NONE;
        self.search(windows, query, slack, 0, self.order.len(), &mut best);
        best
    }

    fn search(
        &self,
        windows: &SectorWindows,
        query: &[f32],
        slack: &RoundingSlack,
        lo: usize,
        hi: usize,
        best: &mut Best,
    ) {
        if hi - lo <= LEAF_SIZE {
            for &row in &self.order[lo..hi] {
                best.offer(windows.distance_to(query, row), row);
            }
            return;
        }
        let vantage = self.order[lo];
        let to_vantage = windows.distance_to(query, vantage);
        best.offer(to_vantage, vantage);
        let (radius, split) = (self.radius[lo], self.split[lo] as usize);
        let inside = (lo + 1, split, false);
        let outside = (split, hi, true);
        let order = if to_vantage < radius {
            [inside, outside]
        } else {
            [outside, inside]
        };
        for (start, end, is_outside) in order {
            // Strictly above: a window at exactly the best distance may still win by index.
            if start < end
                && slack.lower_bound(to_vantage, radius, is_outside) <= best.distance as f64
            {
                self.search(windows, query, slack, start, end, best);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::{Quat, Vec3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// The sphere at `size` with each normal rotated by a random angle up to `max_degrees`
    /// about a random axis perpendicular to it.
    fn perturbed_sphere(size: u32, max_degrees: f32, seed: u64) -> NormalMap {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut map = NormalMap::sphere(size);
        for (n, v) in map.normals.iter_mut().zip(&map.valid) {
            if !*v {
                continue;
            }
            let normal = Vec3::from_array(*n);
            let random = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            );
            let axis = normal.cross(random).try_normalize().unwrap_or(Vec3::X);
            let angle = rng.random_range(0.0..max_degrees).to_radians();
            *n = (Quat::from_axis_angle(axis, angle) * normal)
                .normalize()
                .to_array();
        }
        map
    }

    /// A smooth random height field filling a `size` x `size` image: a few sinusoids with
    /// slopes up to about 50°, normals from the analytic gradient.
    fn smooth_surface(size: u32, seed: u64) -> NormalMap {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let waves: Vec<(f32, f32, f32, f32)> = (0..4)
            .map(|_| {
                let amplitude = rng.random_range(1.0..3.0);
                let angle: f32 = rng.random_range(0.0..std::f32::consts::TAU);
                let frequency = rng.random_range(0.02..0.08);
                let phase = rng.random_range(0.0..std::f32::consts::TAU);
                (
                    amplitude,
                    frequency * angle.cos(),
                    frequency * angle.sin(),
                    phase,
                )
            })
            .collect();
        let mut normals = Vec::new();
        for j in 0..size {
            for i in 0..size {
                // Camera frame: x right, y up the image.
                let (x, y) = (i as f32, -(j as f32));
                let (mut hx, mut hy) = (0.0, 0.0);
                for &(a, fx, fy, phase) in &waves {
                    let c = a * (fx * x + fy * y + phase).cos();
                    hx += c * fx;
                    hy += c * fy;
                }
                normals.push(Vec3::new(-hx, -hy, 1.0).normalize().to_array());
            }
        }
        let n = normals.len();
        NormalMap {
            width: size,
            height: size,
            normals,
            valid: vec![true; n],
        }
    }

    fn angle_degrees(a: [f32; 3], b: [f32; 3]) -> f32 {
        let (a, b) = (Vec3::from_array(a), Vec3::from_array(b));
        a.normalize()
            .dot(b.normalize())
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees()
    }

    fn assert_same(plain: &Correspondence, indexed: &Correspondence) {
        assert_eq!(plain.fallback_pixels, indexed.fallback_pixels);
        assert_eq!(plain.source_index, indexed.source_index);
        let bits = |c: &Correspondence| c.distance.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(plain), bits(indexed));
    }

    #[test]
    fn sectors_follow_the_signs_and_the_frontal_cone() {
        let s = FRONTAL_MIN_Z;
        assert_eq!(sector([0.0, 0.0, 1.0]), 0);
        assert_eq!(
            sector([-0.0, -0.0, 1.0]),
            0,
            "zero, even negative zero, is positive"
        );
        assert_eq!(sector([0.3, 0.2, 0.93]), 0);
        assert_eq!(sector([-0.3, 0.2, 0.93]), 1);
        assert_eq!(sector([0.3, -0.2, 0.93]), 2);
        assert_eq!(sector([-0.3, -0.2, 0.93]), 3);
        assert_eq!(sector([0.8, 0.1, 0.59]), 4);
        assert_eq!(sector([-0.8, 0.1, 0.59]), 5);
        assert_eq!(sector([0.1, -0.8, 0.59]), 6);
        assert_eq!(sector([-0.6, -0.6, 0.53]), 7);
        assert_eq!(sector([0.5, 0.5, s]), 0, "n_z = 1/√2 is frontal");
        assert_eq!(sector([0.5, 0.5, s - 1e-6]), 4);
        assert_eq!(sector([0.0, 0.0, -1.0]), 4, "facing away is oblique");

        // 1/√2 halves the sphere's image, and each sector holds about an eighth.
        let sphere = NormalMap::sphere(150);
        let mut counts = [0usize; SECTOR_COUNT];
        for (n, _) in sphere
            .normals
            .iter()
            .zip(&sphere.valid)
            .filter(|(_, v)| **v)
        {
            counts[sector(*n) as usize] += 1;
        }
        let total: usize = counts.iter().sum();
        let frontal: usize = counts[..4].iter().sum();
        assert!(
            (frontal as f64 / total as f64 - 0.5).abs() < 0.01,
            "{counts:?}"
        );
        for c in counts {
            assert!((c as f64 / total as f64 - 0.125).abs() < 0.01, "{counts:?}");
        }
    }

    #[test]
    fn the_sphere_matches_itself_at_distance_zero() {
        let sphere = NormalMap::sphere(150);
        let options = CorrespondOptions::default();
        let indexed = correspond(&sphere, &sphere, &options).unwrap();
        let plain = correspond_plain(&sphere, &sphere, &options).unwrap();
        assert_same(&plain, &indexed);
        assert_eq!(indexed.fallback_pixels, 0);
        for p in 0..sphere.pixel_count() {
            match indexed.source_index[p] {
                None => assert!(!sphere.valid[p]),
                Some(s) => {
                    assert!(sphere.valid[p]);
                    assert_eq!(indexed.distance[p], 0.0);
                    assert_eq!(sphere.normals[s as usize], sphere.normals[p]);
                }
            }
        }
    }

    #[test]
    fn indexed_equals_plain_on_a_perturbed_sphere() {
        let source = NormalMap::sphere(150);
        let target = perturbed_sphere(200, 20.0, 7);
        let options = CorrespondOptions::default();
        let plain = correspond_plain(&source, &target, &options).unwrap();
        let indexed = correspond(&source, &target, &options).unwrap();
        assert_same(&plain, &indexed);
        let matched = indexed.source_index.iter().flatten().count();
        assert_eq!(matched, target.valid.iter().filter(|v| **v).count());
    }

    #[test]
    fn indexed_equals_plain_with_other_windows_and_sigmas() {
        let source = perturbed_sphere(60, 10.0, 3);
        let target = smooth_surface(50, 4);
        for (window, sigma) in [(1, 1.0), (3, 0.5), (7, 2.0)] {
            let options = CorrespondOptions { window, sigma };
            let plain = correspond_plain(&source, &target, &options).unwrap();
            let indexed = correspond(&source, &target, &options).unwrap();
            assert_same(&plain, &indexed);
        }
    }

    #[test]
    fn ties_go_to_the_smallest_source_pixel() {
        // A flat source facing the camera: every window is the same, so every target
        // pixel in the frontal (+x, +y) sector ties with all of them.
        let (w, h) = (40u32, 30u32);
        let n = (w * h) as usize;
        let mut source = NormalMap {
            width: w,
            height: h,
            normals: vec![[0.0, 0.0, 1.0]; n],
            valid: vec![true; n],
        };
        // Off the object at the top-left, so the first valid pixel is not pixel 0.
        source.valid[0] = false;
        source.valid[1] = false;
        source.normals[0] = [0.0; 3];
        source.normals[1] = [0.0; 3];
        let target = smooth_surface(30, 11);
        let options = CorrespondOptions::default();
        let plain = correspond_plain(&source, &target, &options).unwrap();
        let indexed = correspond(&source, &target, &options).unwrap();
        assert_same(&plain, &indexed);
        for s in indexed.source_index.iter().flatten() {
            assert_eq!(*s, 2);
        }
        // Every target pixel outside sector 0 found it empty in the source.
        let outside = target.normals.iter().filter(|n| sector(**n) != 0).count();
        assert!(outside > 0);
        assert_eq!(indexed.fallback_pixels, outside);
    }

    #[test]
    fn an_empty_source_sector_falls_back_to_all_windows() {
        // Only the upper half of the sphere: no source pixel has n_y < 0.
        let mut source = NormalMap::sphere(80);
        for (p, v) in source.valid.iter_mut().enumerate() {
            if source.normals[p][1] < 0.0 {
                *v = false;
            }
        }
        let target = perturbed_sphere(60, 15.0, 5);
        let options = CorrespondOptions::default();
        let plain = correspond_plain(&source, &target, &options).unwrap();
        let indexed = correspond(&source, &target, &options).unwrap();
        assert_same(&plain, &indexed);
        let expected = target
            .normals
            .iter()
            .zip(&target.valid)
            .filter(|(n, v)| **v && sector(**n) & 2 != 0)
            .count();
        assert!(expected > 0);
        assert_eq!(indexed.fallback_pixels, expected);
        for s in indexed.source_index.iter().flatten() {
            assert!(source.valid[*s as usize]);
        }
    }

    #[test]
    fn matched_normals_are_close_on_a_smooth_target() {
        let source = NormalMap::sphere(150);
        let target = smooth_surface(200, 21);
        let indexed = correspond(&source, &target, &CorrespondOptions::default()).unwrap();
        let angles: Vec<f32> = indexed
            .source_index
            .iter()
            .enumerate()
            .filter_map(|(p, s)| {
                s.map(|s| angle_degrees(target.normals[p], source.normals[s as usize]))
            })
            .collect();
        assert_eq!(angles.len(), 200 * 200);
        let mean = angles.iter().sum::<f32>() / angles.len() as f32;
        assert!(mean < 3.0, "mean angle {mean}°");
        assert_eq!(indexed.fallback_pixels, 0);
    }

    #[test]
    fn bad_inputs_give_typed_errors() {
        let sphere = NormalMap::sphere(20);
        let ok = CorrespondOptions::default();
        for search in [correspond, correspond_plain] {
            for window in [0, 4] {
                let options = CorrespondOptions { window, sigma: 1.0 };
                assert_eq!(
                    search(&sphere, &sphere, &options),
                    Err(CorrespondError::BadWindow(window))
                );
            }
            for sigma in [0.0, -1.0, f32::NAN, f32::INFINITY] {
                let options = CorrespondOptions { window: 5, sigma };
                assert!(matches!(
                    search(&sphere, &sphere, &options),
                    Err(CorrespondError::BadSigma(_))
                ));
            }
            let small = NormalMap::sphere(4);
            assert_eq!(
                search(&sphere, &small, &ok),
                Err(CorrespondError::WindowLargerThanImage {
                    role: MapRole::Target,
                    window: 5,
                    width: 4,
                    height: 4
                })
            );
            assert_eq!(
                search(&small, &sphere, &ok),
                Err(CorrespondError::WindowLargerThanImage {
                    role: MapRole::Source,
                    window: 5,
                    width: 4,
                    height: 4
                })
            );
            let mut empty = sphere.clone();
            empty.valid.fill(false);
            assert_eq!(
                search(&empty, &sphere, &ok),
                Err(CorrespondError::EmptySource)
            );
            assert_eq!(
                search(&sphere, &empty, &ok),
                Err(CorrespondError::EmptyTarget)
            );
            let mut short = sphere.clone();
            short.normals.pop();
            assert!(matches!(
                search(&short, &sphere, &ok),
                Err(CorrespondError::MismatchedMap {
                    role: MapRole::Source,
                    ..
                })
            ));
            let mut nan = sphere.clone();
            nan.normals[210] = [f32::NAN, 0.0, 1.0];
            assert_eq!(
                search(&sphere, &nan, &ok),
                Err(CorrespondError::NonFiniteNormal {
                    role: MapRole::Target,
                    pixel: 210
                })
            );
            let zero = NormalMap {
                width: 0,
                height: 0,
                normals: vec![],
                valid: vec![],
            };
            assert!(search(&zero, &sphere, &ok).is_err());
        }
    }
}
