//! The parametric eigenspace of whole databases (§4, Eq. 9, Fig. 11): how the paper tells
//! that a database made by reflectance transference still carries the light it was sampled
//! under.
//!
//! A database is n images of p pixels. For each of R, G and B, A (p x n) holds one image
//! per column and A = U Σ Vᵀ. Every image is projected into R³ as v_iᵀΣ (its row of V
//! times the three leading singular values), and the cumulative singular values give the
//! retained variability of Fig. 11(a), whose curves cluster by light character.
//!
//! The SVD goes through the n x n Gram matrix AᵀA: p can be a million and n about 120, so
//! AᵀA is cheap to accumulate (in f64, in parallel over pixel chunks, and band by band, so
//! frames can be streamed from disk) and cheap to diagonalise with
//! [`symmetric_eigen`]. Its eigenvalues are σ², its eigenvectors V; U is never needed.
//!
//! Signs: each column of V is only defined up to sign; its entry of largest magnitude is
//! made positive (the [`super::svd`] module's rule), so results repeat run to run.
//!
//! Files ([`write_tables`]; plots in [`super::plot`]):
//!
//! * `eigenspace.csv`: `database,light,channel,image,x,y,z`, one row per (database,
//!   channel, image); `image` is the 0-based index of the frame in its database (the
//!   manifest's order for a stack), x, y, z the point v_iᵀΣ.
//! * `singular_values.csv`: `database,light,channel,component,sigma,cumulative,
//!   cumulative_energy`, one row per (database, channel, component), `component` 1-based;
//!   `cumulative` = Σ_{j≤i} σ_j / Σ σ_j (Fig. 11(a), the one plotted) and
//!   `cumulative_energy` = Σ_{j≤i} σ_j² / Σ σ_j² (the fraction of ‖A‖²_F).
//!
//! `channel` is `R`, `G` or `B`. Text fields are quoted as RFC 4180 says where they need
//! it.

use std::borrow::Cow;
use std::collections::{BTreeMap, BTreeSet};
use std::fmt::Write as _;
use std::ops::Range;
use std::path::{Path, PathBuf};

use rayon::prelude::*;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::{Stack, StackError};
use reflectd_core::store::{StoreError, exr_io, write_atomic};

use super::svd::{fix_sign, symmetric_eigen};

/// The channels, in the order of [`DatabaseEigenspace::channels`] and as the files name them.
pub const CHANNELS: [&str; 3] = ["R", "G", "B"];
pub const EIGENSPACE_CSV: &str = "eigenspace.csv";
pub const SINGULAR_VALUES_CSV: &str = "singular_values.csv";

/// Pixels per parallel work item: large enough to amortise the gather, small enough that a
/// chunk's three n x chunk columns (11 MiB at n = 120) stay in cache-friendly reach.
const CHUNK_PIXELS: usize = 4096;
/// About how much frame data [`eigenspace_of_stack`] holds at once (all n frames' band).
const BAND_BYTES: usize = 256 << 20;

/// One database of the paper: n RGB images of one object under one light character.
#[derive(Clone, Debug, PartialEq)]
pub struct Database {
    pub name: String,
    /// The light character, e.g. `halogen` or `diffuse`: what the databases should
    /// cluster by.
    pub light: String,
    /// 3-channel images, all the same size.
    pub images: Vec<Image>,
    /// The object's pixels (row-major, `true` = used); `None` uses every pixel.
    pub mask: Option<Vec<bool>>,
}

/// Eq. 9 for one channel of one database.
#[derive(Clone, Debug, PartialEq)]
pub struct ChannelEigenspace {
    /// All n singular values σ_i = sqrt(max(λ_i, 0)), descending.
    pub sigma: Vec<f64>,
    /// Σ_{j≤i} σ_j / Σ σ_j, i = 1..n (Fig. 11(a)); zeros for an all-black channel.
    pub cumulative: Vec<f64>,
    /// Σ_{j≤i} σ_j² / Σ σ_j², the retained fraction of ‖A‖²_F.
    pub cumulative_energy: Vec<f64>,
    /// Image i as v_iᵀΣ over the three leading components, i = 1..n.
    pub projections: Vec<[f64; 3]>,
}

/// Eq. 9 for one database, channel by channel.
#[derive(Clone, Debug, PartialEq)]
pub struct DatabaseEigenspace {
    pub name: String,
    pub light: String,
    pub width: u32,
    pub height: u32,
    /// Pixels that entered A (the mask's count, or width x height).
    pub pixels: usize,
    /// R, G, B, as [`CHANNELS`].
    pub channels: [ChannelEigenspace; 3],
}

/// Why an eigenspace cannot be computed, written or drawn. Each says what to fix.
#[derive(Debug, thiserror::Error)]
pub enum EigenspaceError {
    #[error("no databases given: the eigenspace needs at least one")]
    NoDatabases,
    #[error(
        "database {database:?} has {count} images; Eq. 9 keeps three components, so it needs at least 3"
    )]
    TooFewImages { database: String, count: usize },
    #[error(
        "database {database:?}: image {image} is {}x{} but image 0 is {}x{}; every image of a database must be the same size",
        found.0, found.1, expected.0, expected.1
    )]
    SizeMismatch {
        database: String,
        image: usize,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error(
        "database {database:?}: the band of rows {}..{} of image {image} came back {}x{}; expected {}x{}",
        rows.start, rows.end, found.0, found.1, expected.0, expected.1
    )]
    BandSize {
        database: String,
        image: usize,
        rows: Range<u32>,
        expected: (u32, u32),
        found: (u32, u32),
    },
    #[error(
        "database {database:?}: image {image} has {channels} channels; the eigenspace is taken per R, G, B channel, so it needs 3"
    )]
    NotRgb {
        database: String,
        image: usize,
        channels: usize,
    },
    #[error(
        "database {database:?}: the mask has {found} entries but the images have {expected} pixels"
    )]
    MaskSize {
        database: String,
        expected: usize,
        found: usize,
    },
    #[error("database {database:?}: the mask selects no pixel")]
    EmptyMask { database: String },
    #[error(
        "database {database:?}: image {image} holds NaN or infinite samples; frames must hold finite linear radiance"
    )]
    NonFinite { database: String, image: usize },
    #[error(
        "leave-one-database-out needs samples from at least 2 databases (groups); got {groups}"
    )]
    TooFewGroups { groups: usize },
    #[error(
        "feature vectors differ in length: {expected} and {found}; give every sample the same features"
    )]
    FeatureLength { expected: usize, found: usize },
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Stack(#[from] StackError),
    #[error("cannot draw {}: {message}", path.display())]
    Plot { path: PathBuf, message: String },
}

impl Database {
    /// Eq. 9 for this database, from the images in memory.
    pub fn eigenspace(&self) -> Result<DatabaseEigenspace, EigenspaceError> {
        let first = self.images.first().ok_or_else(|| self.too_few())?;
        let size = (first.width, first.height);
        if self.images.len() < 3 {
            return Err(self.too_few());
        }
        for (image, frame) in self.images.iter().enumerate() {
            check_frame(&self.name, image, frame, size)?;
        }
        let selected = selected_pixels(&self.name, size, self.mask.as_deref(), 0..size.1)?;
        let n = self.images.len();
        let mut grams = zero_grams(n);
        accumulate(&self.images, &selected, &mut grams);
        finish(&self.name, &self.light, size, selected.len(), n, grams)
    }

    fn too_few(&self) -> EigenspaceError {
        EigenspaceError::TooFewImages {
            database: self.name.clone(),
            count: self.images.len(),
        }
    }
}

/// Eq. 9 for every database, in order; an empty list is an error.
pub fn eigenspaces(databases: &[Database]) -> Result<Vec<DatabaseEigenspace>, EigenspaceError> {
    if databases.is_empty() {
        return Err(EigenspaceError::NoDatabases);
    }
    databases.iter().map(Database::eigenspace).collect()
}

/// Eq. 9 for a database too large to hold: `read_band(k, rows)` yields rows `rows` of
/// image k (3 channels, `width` wide), `band_rows` rows at a time, so only n bands are
/// held at once. AᵀA is a sum over pixels, so the bands' Gram matrices add up to the
/// whole one. `mask` is over the whole image, row-major.
pub fn eigenspace_of_bands<F>(
    name: &str,
    light: &str,
    count: usize,
    (width, height): (u32, u32),
    mask: Option<&[bool]>,
    band_rows: u32,
    mut read_band: F,
) -> Result<DatabaseEigenspace, EigenspaceError>
where
    F: FnMut(usize, Range<u32>) -> Result<Image, EigenspaceError>,
{
    if count < 3 {
        return Err(EigenspaceError::TooFewImages {
            database: name.to_string(),
            count,
        });
    }
    // Check the whole mask first, so an empty one fails before any frame is read.
    let all = selected_pixels(name, (width, height), mask, 0..height)?;
    let mut grams = zero_grams(count);
    let mut top = 0;
    while top < height {
        let rows = top..height.min(top.saturating_add(band_rows.max(1)));
        let selected = selected_pixels_unchecked(width, mask, rows.clone());
        if !selected.is_empty() {
            let mut bands = Vec::with_capacity(count);
            for image in 0..count {
                let band = read_band(image, rows.clone())?;
                let expected = (width, rows.end - rows.start);
                if (band.width, band.height) != expected || band.data.len() != band_len(&band) {
                    return Err(EigenspaceError::BandSize {
                        database: name.to_string(),
                        image,
                        rows,
                        expected,
                        found: (band.width, band.height),
                    });
                }
                if band.channels != 3 {
                    return Err(not_rgb(name, image, band.channels));
                }
                bands.push(band);
            }
            accumulate(&bands, &selected, &mut grams);
        }
        top = rows.end;
    }
    finish(name, light, (width, height), all.len(), count, grams)
}

/// Eq. 9 for a stack folder (`stack.json` and its EXR frames, in the manifest's order),
/// read band by band so that memory stays near 256 MiB whatever the frames' size.
pub fn eigenspace_of_stack(
    dir: &Path,
    name: &str,
    light: &str,
    mask: Option<&[bool]>,
) -> Result<DatabaseEigenspace, EigenspaceError> {
    let stack = Stack::open(dir)?;
    let camera = &stack.manifest.camera;
    let size = (camera.width, camera.height);
    let count = stack.manifest.frames.len();
    let row_bytes = count.max(1) * size.0 as usize * 3 * std::mem::size_of::<f32>();
    let band_rows = (BAND_BYTES / row_bytes.max(1)).clamp(1, size.1.max(1) as usize) as u32;
    eigenspace_of_bands(name, light, count, size, mask, band_rows, |image, rows| {
        let (band, found) = exr_io::read_rows(&stack.frame_path(image), rows)?;
        if found != size {
            return Err(EigenspaceError::SizeMismatch {
                database: name.to_string(),
                image,
                expected: size,
                found,
            });
        }
        Ok(band)
    })
}

fn band_len(band: &Image) -> usize {
    band.pixel_count() * band.channels
}

fn not_rgb(database: &str, image: usize, channels: usize) -> EigenspaceError {
    EigenspaceError::NotRgb {
        database: database.to_string(),
        image,
        channels,
    }
}

fn check_frame(
    database: &str,
    image: usize,
    frame: &Image,
    size: (u32, u32),
) -> Result<(), EigenspaceError> {
    if (frame.width, frame.height) != size {
        return Err(EigenspaceError::SizeMismatch {
            database: database.to_string(),
            image,
            expected: size,
            found: (frame.width, frame.height),
        });
    }
    if frame.channels != 3 || frame.data.len() != band_len(frame) {
        return Err(not_rgb(database, image, frame.channels));
    }
    Ok(())
}

/// The band-relative indices of the pixels of `rows` that enter A, after checking the
/// mask's size and that it selects something somewhere.
fn selected_pixels(
    database: &str,
    (width, height): (u32, u32),
    mask: Option<&[bool]>,
    rows: Range<u32>,
) -> Result<Vec<usize>, EigenspaceError> {
    let expected = width as usize * height as usize;
    if let Some(mask) = mask {
        if mask.len() != expected {
            return Err(EigenspaceError::MaskSize {
                database: database.to_string(),
                expected,
                found: mask.len(),
            });
        }
    }
    let selected = selected_pixels_unchecked(width, mask, rows);
    if selected.is_empty() && mask.is_some_and(|m| !m.iter().any(|v| *v)) {
        return Err(EigenspaceError::EmptyMask {
            database: database.to_string(),
        });
    }
    Ok(selected)
}

fn selected_pixels_unchecked(width: u32, mask: Option<&[bool]>, rows: Range<u32>) -> Vec<usize> {
    let (w, start) = (width as usize, rows.start as usize * width as usize);
    let len = (rows.end - rows.start) as usize * w;
    match mask {
        Some(mask) => (0..len).filter(|i| mask[start + i]).collect(),
        None => (0..len).collect(),
    }
}

/// One n x n Gram matrix per channel (row-major, upper triangle filled while summing).
fn zero_grams(n: usize) -> [Vec<f64>; 3] {
    std::array::from_fn(|_| vec![0.0; n * n])
}

/// Add the selected pixels' share of AᵀA, per channel, to `grams`: chunks of pixels in
/// parallel, each gathered into f64 columns (one per image) and multiplied pairwise.
fn accumulate(frames: &[Image], selected: &[usize], grams: &mut [Vec<f64>; 3]) {
    let n = frames.len();
    let sum = selected
        .par_chunks(CHUNK_PIXELS)
        .fold(
            || zero_grams(n),
            |mut acc, chunk| {
                add_chunk(frames, chunk, &mut acc);
                acc
            },
        )
        .reduce(
            || zero_grams(n),
            |mut a, b| {
                for (x, y) in a.iter_mut().zip(&b) {
                    x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
                }
                a
            },
        );
    for (g, s) in grams.iter_mut().zip(&sum) {
        g.iter_mut().zip(s).for_each(|(g, s)| *g += s);
    }
}

fn add_chunk(frames: &[Image], chunk: &[usize], grams: &mut [Vec<f64>; 3]) {
    let (n, m) = (frames.len(), chunk.len());
    // columns[(c * n + k) * m + i]: channel c of image k at the chunk's pixel i.
    let mut columns = vec![0.0f64; 3 * n * m];
    for (k, frame) in frames.iter().enumerate() {
        for (i, &pixel) in chunk.iter().enumerate() {
            let rgb = &frame.data[pixel * 3..pixel * 3 + 3];
            for (c, value) in rgb.iter().enumerate() {
                columns[(c * n + k) * m + i] = f64::from(*value);
            }
        }
    }
    for (c, gram) in grams.iter_mut().enumerate() {
        let column = |k: usize| &columns[(c * n + k) * m..(c * n + k + 1) * m];
        for j in 0..n {
            for k in j..n {
                gram[j * n + k] += dot(column(j), column(k));
            }
        }
    }
}

/// A dot product with four running sums, so the compiler can vectorise it.
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut sums = [0.0f64; 4];
    let (qa, qb) = (a.chunks_exact(4), b.chunks_exact(4));
    let tail: f64 = qa
        .remainder()
        .iter()
        .zip(qb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in qa.zip(qb) {
        for l in 0..4 {
            sums[l] += x[l] * y[l];
        }
    }
    sums.iter().sum::<f64>() + tail
}

/// Diagonalise each channel's Gram matrix and form σ, the cumulative curves and v_iᵀΣ.
fn finish(
    name: &str,
    light: &str,
    (width, height): (u32, u32),
    pixels: usize,
    n: usize,
    grams: [Vec<f64>; 3],
) -> Result<DatabaseEigenspace, EigenspaceError> {
    let mut channels = Vec::with_capacity(3);
    for mut gram in grams {
        if let Some(image) = (0..n).find(|&k| !gram[k * n + k].is_finite()) {
            return Err(EigenspaceError::NonFinite {
                database: name.to_string(),
                image,
            });
        }
        for j in 0..n {
            for k in 0..j {
                gram[j * n + k] = gram[k * n + j];
            }
        }
        let mut vectors = vec![0.0; n * n];
        let values = symmetric_eigen(&mut gram, n, &mut vectors);
        let sigma: Vec<f64> = values.iter().map(|l| l.max(0.0).sqrt()).collect();
        let columns: Vec<Vec<f64>> = (0..3)
            .map(|i| {
                let column = (0..n).map(|k| vectors[k * n + i]).collect();
                fix_sign(Vec::new(), column).1
            })
            .collect();
        let projections = (0..n)
            .map(|k| std::array::from_fn(|i| sigma[i] * columns[i][k]))
            .collect();
        channels.push(ChannelEigenspace {
            cumulative: cumulative_fraction(sigma.iter().copied()),
            cumulative_energy: cumulative_fraction(sigma.iter().map(|s| s * s)),
            sigma,
            projections,
        });
    }
    let channels: [ChannelEigenspace; 3] = channels
        .try_into()
        .unwrap_or_else(|_| unreachable!("three channels were pushed"));
    Ok(DatabaseEigenspace {
        name: name.to_string(),
        light: light.to_string(),
        width,
        height,
        pixels,
        channels,
    })
}

/// Running sums over the total; zeros where the total is zero (nothing to retain).
fn cumulative_fraction(values: impl Iterator<Item = f64> + Clone) -> Vec<f64> {
    let total: f64 = values.clone().sum();
    let mut running = 0.0;
    values
        .map(|v| {
            running += v;
            if total > 0.0 { running / total } else { 0.0 }
        })
        .collect()
}

/// A feature vector with its class (what it should be classified as) and its group (what
/// is held out together).
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledFeatures {
    /// Held out together: the database, so that an object never helps classify itself.
    pub group: String,
    /// The truth: the light character.
    pub class: String,
    pub features: Vec<f64>,
}

/// The feature that Fig. 11(a) says clusters by light: for each (database, channel), the
/// first `components` cumulative retained-variability values (σ-sum form). Group =
/// database name, class = its light.
pub fn cumulative_features(
    spaces: &[DatabaseEigenspace],
    components: usize,
) -> Vec<LabelledFeatures> {
    spaces
        .iter()
        .flat_map(|space| {
            space.channels.iter().map(move |channel| LabelledFeatures {
                group: space.name.clone(),
                class: space.light.clone(),
                features: channel
                    .cumulative
                    .iter()
                    .take(components)
                    .copied()
                    .collect(),
            })
        })
        .collect()
}

/// The light's colour as the singular values carry it (§2: σ holds the light's
/// character): for each database, and each k of the first `components`, the share of R, G
/// and B in the cumulative Σ_{i≤k} σ_i, one sample per database (3 x `components`
/// values). Shares do not depend on the object's size or the exposure, so among
/// databases of one material they separate the lamps by spectrum and room light, where
/// each channel's own normalised curve ([`cumulative_features`]) mostly follows the shape.
pub fn chromatic_features(
    spaces: &[DatabaseEigenspace],
    components: usize,
) -> Vec<LabelledFeatures> {
    spaces
        .iter()
        .map(|space| {
            let mut features = Vec::with_capacity(3 * components);
            for k in 0..components {
                let sums: Vec<f64> = space
                    .channels
                    .iter()
                    .map(|c| c.sigma.iter().take(k + 1).sum())
                    .collect();
                let total: f64 = sums.iter().sum();
                features.extend(
                    sums.iter()
                        .map(|s| if total > 0.0 { s / total } else { 0.0 }),
                );
            }
            LabelledFeatures {
                group: space.name.clone(),
                class: space.light.clone(),
                features,
            }
        })
        .collect()
}

/// How well the classes separate: each group in turn is held out, the classes' centroids
/// are taken over the other groups' samples, and each held-out sample is given the class
/// of the nearest centroid (Euclidean; ties to the first class in name order). Returns
/// the fraction classified right. With one group per database this is leave-one-
/// database-out; give every sample its own group for leave-one-out.
pub fn nearest_centroid_accuracy(samples: &[LabelledFeatures]) -> Result<f64, EigenspaceError> {
    let groups: BTreeSet<&str> = samples.iter().map(|s| s.group.as_str()).collect();
    if groups.len() < 2 {
        return Err(EigenspaceError::TooFewGroups {
            groups: groups.len(),
        });
    }
    let dims = samples[0].features.len();
    if let Some(odd) = samples.iter().find(|s| s.features.len() != dims) {
        return Err(EigenspaceError::FeatureLength {
            expected: dims,
            found: odd.features.len(),
        });
    }
    let mut correct = 0usize;
    for held_out in &groups {
        let mut sums: BTreeMap<&str, (Vec<f64>, usize)> = BTreeMap::new();
        for s in samples.iter().filter(|s| s.group != *held_out) {
            let (sum, count) = sums
                .entry(s.class.as_str())
                .or_insert_with(|| (vec![0.0; dims], 0));
            sum.iter_mut().zip(&s.features).for_each(|(a, x)| *a += x);
            *count += 1;
        }
        let centroids: Vec<(&str, Vec<f64>)> = sums
            .into_iter()
            .map(|(class, (sum, count))| (class, sum.iter().map(|x| x / count as f64).collect()))
            .collect();
        for s in samples.iter().filter(|s| s.group == *held_out) {
            let mut best: Option<(&str, f64)> = None;
            for (class, centroid) in &centroids {
                let d: f64 = centroid
                    .iter()
                    .zip(&s.features)
                    .map(|(c, x)| (c - x) * (c - x))
                    .sum();
                if best.is_none_or(|(_, b)| d < b) {
                    best = Some((class, d));
                }
            }
            if best.is_some_and(|(class, _)| class == s.class) {
                correct += 1;
            }
        }
    }
    Ok(correct as f64 / samples.len() as f64)
}

/// `eigenspace.csv` (columns in the module's doc).
pub fn eigenspace_csv(spaces: &[DatabaseEigenspace]) -> String {
    let mut out = String::from("database,light,channel,image,x,y,z\n");
    for space in spaces {
        let (name, light) = (csv_field(&space.name), csv_field(&space.light));
        for (channel, data) in CHANNELS.iter().zip(&space.channels) {
            for (image, [x, y, z]) in data.projections.iter().enumerate() {
                let _ = writeln!(out, "{name},{light},{channel},{image},{x},{y},{z}");
            }
        }
    }
    out
}

/// `singular_values.csv` (columns in the module's doc).
pub fn singular_values_csv(spaces: &[DatabaseEigenspace]) -> String {
    let mut out =
        String::from("database,light,channel,component,sigma,cumulative,cumulative_energy\n");
    for space in spaces {
        let (name, light) = (csv_field(&space.name), csv_field(&space.light));
        for (channel, data) in CHANNELS.iter().zip(&space.channels) {
            for (i, sigma) in data.sigma.iter().enumerate() {
                let (c, e) = (data.cumulative[i], data.cumulative_energy[i]);
                let _ = writeln!(out, "{name},{light},{channel},{},{sigma},{c},{e}", i + 1);
            }
        }
    }
    out
}

/// Write `eigenspace.csv` and `singular_values.csv` into `dir` (durably, each whole or
/// not at all), returning their paths.
pub fn write_tables(
    spaces: &[DatabaseEigenspace],
    dir: &Path,
) -> Result<[PathBuf; 2], EigenspaceError> {
    if spaces.is_empty() {
        return Err(EigenspaceError::NoDatabases);
    }
    let eigenspace = dir.join(EIGENSPACE_CSV);
    let singular = dir.join(SINGULAR_VALUES_CSV);
    write_atomic(&eigenspace, eigenspace_csv(spaces).as_bytes())?;
    write_atomic(&singular, singular_values_csv(spaces).as_bytes())?;
    Ok([eigenspace, singular])
}

/// A CSV field, quoted (and its quotes doubled) where it holds a comma, quote or newline.
fn csv_field(text: &str) -> Cow<'_, str> {
    if text.contains([',', '"', '\n', '\r']) {
        Cow::Owned(format!("\"{}\"", text.replace('"', "\"\"")))
    } else {
        Cow::Borrowed(text)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sampling::svd::Svd;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// `count` images of `w x h`, each an exact combination of three random basis images;
    /// the weights are returned too.
    fn rank_three(
        w: u32,
        h: u32,
        count: usize,
        spread: [f64; 3],
        seed: u64,
    ) -> (Vec<Image>, Vec<[f64; 3]>) {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let p = (w * h) as usize * 3;
        let basis: Vec<Vec<f64>> = (0..3)
            .map(|_| (0..p).map(|_| rng.random_range(0.0..1.0)).collect())
            .collect();
        let mut images = Vec::new();
        let mut weights = Vec::new();
        for _ in 0..count {
            let wk: [f64; 3] = std::array::from_fn(|j| spread[j] * rng.random_range(0.2..1.0));
            let data = (0..p)
                .map(|i| (0..3).map(|j| wk[j] * basis[j][i]).sum::<f64>() as f32)
                .collect();
            images.push(Image {
                width: w,
                height: h,
                channels: 3,
                data,
            });
            weights.push(wk);
        }
        (images, weights)
    }

    fn database(name: &str, light: &str, images: Vec<Image>) -> Database {
        Database {
            name: name.into(),
            light: light.into(),
            images,
            mask: None,
        }
    }

    fn channel_column(image: &Image, c: usize) -> Vec<f64> {
        image
            .data
            .iter()
            .skip(c)
            .step_by(3)
            .map(|v| f64::from(*v))
            .collect()
    }

    #[test]
    fn eq9_on_a_rank_three_database_keeps_three_components_and_the_images_geometry() {
        let (images, _) = rank_three(40, 30, 12, [1.0, 0.7, 0.4], 1);
        let space = database("mix", "halogen", images.clone())
            .eigenspace()
            .unwrap();
        assert_eq!(space.pixels, 1200);
        for (c, channel) in space.channels.iter().enumerate() {
            let s = &channel.sigma;
            assert_eq!(s.len(), 12);
            assert!(s.windows(2).all(|w| w[0] >= w[1]));
            assert!(s[2] > 1e-2 * s[0], "{s:?}");
            assert!(s[3] < 1e-5 * s[0], "{s:?}");
            assert!((channel.cumulative[11] - 1.0).abs() < 1e-12);
            assert!(channel.cumulative[2] > 1.0 - 1e-5);
            // A = UΣVᵀ with U orthonormal: v_iᵀΣ keeps every inner product <a_i, a_j>, so
            // the projections are the mixing weights up to an orthogonal map.
            let columns: Vec<Vec<f64>> = images.iter().map(|im| channel_column(im, c)).collect();
            let scale = dot(&columns[0], &columns[0]);
            for i in 0..12 {
                for j in 0..12 {
                    let pi = channel.projections[i];
                    let pj = channel.projections[j];
                    let projected: f64 = (0..3).map(|d| pi[d] * pj[d]).sum();
                    let direct = dot(&columns[i], &columns[j]);
                    assert!(
                        (projected - direct).abs() < 1e-5 * scale,
                        "{projected} {direct}"
                    );
                }
            }
            // The sign rule: each component's largest-magnitude coordinate is positive.
            for d in 0..3 {
                let extreme = channel
                    .projections
                    .iter()
                    .map(|p| p[d])
                    .max_by(|a, b| a.abs().total_cmp(&b.abs()))
                    .unwrap();
                assert!(extreme > 0.0);
            }
        }
    }

    #[test]
    fn eq9_through_the_gram_matrix_matches_the_one_sided_reference() {
        // p = 12 pixels (4 x 3), n = 10 images: A's column k is image k's channel.
        let mut rng = ChaCha8Rng::seed_from_u64(2);
        let images: Vec<Image> = (0..10)
            .map(|_| Image {
                width: 4,
                height: 3,
                channels: 3,
                data: (0..36).map(|_| rng.random_range(0.0..1.0)).collect(),
            })
            .collect();
        let space = database("small", "diffuse", images.clone())
            .eigenspace()
            .unwrap();
        for c in 0..3 {
            let columns: Vec<Vec<f64>> = images.iter().map(|im| channel_column(im, c)).collect();
            let a: Vec<f64> = (0..12)
                .flat_map(|row| columns.iter().map(move |col| col[row]))
                .collect();
            let reference = Svd::reference(&a, 12, 10, 3);
            let fast = &space.channels[c];
            for (x, y) in fast.sigma.iter().zip(&reference.sigma) {
                assert!((x - y).abs() < 1e-9 * reference.sigma[0], "{x} vs {y}");
            }
            // v_iᵀΣ is the reference's V scaled by σ, same signs.
            for i in 0..10 {
                for d in 0..3 {
                    let expected = reference.sigma[d] * reference.v[d][i];
                    assert!((fast.projections[i][d] - expected).abs() < 1e-6);
                }
            }
        }
    }

    #[test]
    fn a_mask_and_banded_reading_give_the_same_eigenspace() {
        let (images, _) = rank_three(20, 17, 6, [1.0, 0.5, 0.3], 3);
        let mask: Vec<bool> = (0..340).map(|i| i % 3 != 0).collect();
        let mut masked = database("m", "halogen", images.clone());
        masked.mask = Some(mask.clone());
        let masked = masked.eigenspace().unwrap();
        assert_eq!(masked.pixels, mask.iter().filter(|v| **v).count());
        // Masked-out pixels set to zero add nothing to AᵀA.
        let zeroed: Vec<Image> = images
            .iter()
            .map(|im| {
                let mut im = im.clone();
                for (i, keep) in mask.iter().enumerate() {
                    if !keep {
                        im.data[i * 3..i * 3 + 3].fill(0.0);
                    }
                }
                im
            })
            .collect();
        let zeroed = database("m", "halogen", zeroed).eigenspace().unwrap();
        // Bands of 4 rows (17 = 4 + 4 + 4 + 4 + 1), read from the in-memory images.
        let banded = eigenspace_of_bands("m", "halogen", 6, (20, 17), Some(&mask), 4, |k, rows| {
            let (a, b) = (rows.start as usize * 60, rows.end as usize * 60);
            Ok(Image {
                width: 20,
                height: rows.end - rows.start,
                channels: 3,
                data: images[k].data[a..b].to_vec(),
            })
        })
        .unwrap();
        for other in [&zeroed, &banded] {
            for (x, y) in masked.channels.iter().zip(&other.channels) {
                // The null space's σ are sqrt(rounding of λ), about 1e-8 σ1, in both.
                for (i, (s, t)) in x.sigma.iter().zip(&y.sigma).enumerate() {
                    let tolerance = if i < 3 { 1e-9 } else { 1e-6 };
                    assert!((s - t).abs() < tolerance * x.sigma[0], "σ{i}: {s} vs {t}");
                }
                for (p, q) in x.projections.iter().zip(&y.projections) {
                    for d in 0..3 {
                        assert!((p[d] - q[d]).abs() < 1e-6 * x.sigma[0]);
                    }
                }
            }
        }
    }

    #[test]
    fn a_stack_folder_streams_to_the_same_eigenspace_as_memory() {
        let (images, _) = rank_three(12, 9, 4, [1.0, 0.5, 0.3], 6);
        let dir = tempfile::tempdir().unwrap();
        let mut frames = Vec::new();
        let lights = [
            [0.3, 0.1, 1.0],
            [-0.3, 0.2, 1.0],
            [0.1, -0.4, 1.0],
            [0.0, 0.0, 1.0],
        ];
        for (k, (image, light)) in images.iter().zip(lights).enumerate() {
            let file = format!("frame{k}.exr");
            exr_io::write(&dir.path().join(&file), image).unwrap();
            frames.push(serde_json::json!({
                "image": file,
                "light": {"kind": "directional", "direction": light},
            }));
        }
        let manifest = serde_json::json!({
            "format": reflectd_core::store::manifest::FORMAT,
            "camera": {
                "width": 12, "height": 9,
                "intrinsics": {"fx": 20.0, "fy": 20.0, "cx": 6.0, "cy": 4.5},
                "pose": {"position": [0.0, 0.0, 1.0], "look_at": [0.0, 0.0, 0.0], "up": [0.0, 1.0, 0.0]},
            },
            "surface": {"point": [0.0, 0.0, 0.0], "normal": [0.0, 0.0, 1.0]},
            "frames": frames,
        });
        std::fs::write(dir.path().join("stack.json"), manifest.to_string()).unwrap();
        let streamed = eigenspace_of_stack(dir.path(), "s", "diffuse", None).unwrap();
        let memory = database("s", "diffuse", images).eigenspace().unwrap();
        assert_eq!(streamed.pixels, 108);
        for (x, y) in memory.channels.iter().zip(&streamed.channels) {
            for (s, t) in x.sigma.iter().zip(&y.sigma) {
                // The frames are written as f32 EXR: the same samples come back.
                assert!((s - t).abs() < 1e-9 * x.sigma[0], "{s} vs {t}");
            }
        }
    }

    #[test]
    fn bad_databases_are_typed_errors() {
        let (images, _) = rank_three(8, 6, 4, [1.0, 0.5, 0.2], 4);
        let two = database("two", "halogen", images[..2].to_vec());
        assert!(matches!(
            two.eigenspace(),
            Err(EigenspaceError::TooFewImages { count: 2, .. })
        ));
        let empty = database("none", "halogen", Vec::new());
        assert!(matches!(
            empty.eigenspace(),
            Err(EigenspaceError::TooFewImages { count: 0, .. })
        ));
        let mut odd = images.clone();
        odd[2] = Image::new(6, 8, 3);
        assert!(matches!(
            database("odd", "halogen", odd).eigenspace(),
            Err(EigenspaceError::SizeMismatch { image: 2, .. })
        ));
        let mut grey = images.clone();
        grey[1] = Image::new(8, 6, 1);
        assert!(matches!(
            database("grey", "halogen", grey).eigenspace(),
            Err(EigenspaceError::NotRgb { image: 1, .. })
        ));
        let mut nan = images.clone();
        nan[3].data[5] = f32::NAN;
        assert!(matches!(
            database("nan", "halogen", nan).eigenspace(),
            Err(EigenspaceError::NonFinite { image: 3, .. })
        ));
        let mut masked = database("mask", "halogen", images.clone());
        masked.mask = Some(vec![true; 10]);
        assert!(matches!(
            masked.eigenspace(),
            Err(EigenspaceError::MaskSize { found: 10, .. })
        ));
        masked.mask = Some(vec![false; 48]);
        assert!(matches!(
            masked.eigenspace(),
            Err(EigenspaceError::EmptyMask { .. })
        ));
        assert!(matches!(
            eigenspaces(&[]),
            Err(EigenspaceError::NoDatabases)
        ));
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            write_tables(&[], dir.path()),
            Err(EigenspaceError::NoDatabases)
        ));
        assert!(matches!(
            crate::sampling::plot::write_plots(&[], dir.path()),
            Err(EigenspaceError::NoDatabases)
        ));
        let short_band = eigenspace_of_bands("b", "halogen", 3, (8, 6), None, 6, |_, _| {
            Ok(Image::new(8, 5, 3))
        });
        assert!(matches!(
            short_band,
            Err(EigenspaceError::BandSize { image: 0, .. })
        ));
    }

    /// Databases of the two light characters: halogen's images are dominated by one
    /// component (a strong directional lobe), diffuse's spread over three.
    fn two_lights() -> Vec<DatabaseEigenspace> {
        let objects = ["mannequin", "bunny", "dragon"];
        let mut spaces = Vec::new();
        for (o, object) in objects.iter().enumerate() {
            for (light, spread) in [("halogen", [1.0, 0.15, 0.05]), ("diffuse", [1.0, 0.6, 0.4])] {
                let (images, _) = rank_three(16, 12, 9, spread, 10 + o as u64);
                let name = format!("{object} {light}");
                spaces.push(database(&name, light, images).eigenspace().unwrap());
            }
        }
        spaces
    }

    #[test]
    fn the_tables_parse_back_with_a_row_per_image_and_per_component() {
        let mut spaces = two_lights();
        spaces[0].name = "mannequin, \"matte\"".into();
        let dir = tempfile::tempdir().unwrap();
        let [eigen, singular] = write_tables(&spaces, dir.path()).unwrap();
        assert_eq!(eigen, dir.path().join(EIGENSPACE_CSV));
        let parse = |path: &Path| -> Vec<Vec<String>> {
            std::fs::read_to_string(path)
                .unwrap()
                .lines()
                .map(split_csv)
                .collect()
        };
        let rows = parse(&eigen);
        assert_eq!(
            rows[0],
            ["database", "light", "channel", "image", "x", "y", "z"]
        );
        assert_eq!(rows.len() - 1, spaces.len() * 3 * 9);
        assert_eq!(rows[1][0], "mannequin, \"matte\"");
        for row in &rows[1..] {
            assert_eq!(row.len(), 7);
            assert!(CHANNELS.contains(&row[2].as_str()));
            assert!(row[3].parse::<usize>().unwrap() < 9);
            assert!(
                row[4..]
                    .iter()
                    .all(|v| v.parse::<f64>().unwrap().is_finite())
            );
        }
        let first = &spaces[0].channels[0].projections[0];
        assert_eq!(rows[1][4].parse::<f64>().unwrap(), first[0]);
        let rows = parse(&singular);
        assert_eq!(
            rows[0][..5],
            ["database", "light", "channel", "component", "sigma"]
        );
        assert_eq!(rows[0].len(), 7);
        assert_eq!(rows.len() - 1, spaces.len() * 3 * 9);
        for row in rows[1..].iter().filter(|r| r[3] == "9") {
            assert!((row[5].parse::<f64>().unwrap() - 1.0).abs() < 1e-12);
        }
    }

    /// Split one CSV line, honouring quotes (enough for what [`csv_field`] writes).
    fn split_csv(line: &str) -> Vec<String> {
        let (mut fields, mut field, mut quoted) = (Vec::new(), String::new(), false);
        let mut chars = line.chars().peekable();
        while let Some(ch) = chars.next() {
            match (ch, quoted) {
                ('"', true) if chars.peek() == Some(&'"') => {
                    field.push('"');
                    chars.next();
                }
                ('"', _) => quoted = !quoted,
                (',', false) => fields.push(std::mem::take(&mut field)),
                _ => field.push(ch),
            }
        }
        fields.push(field);
        fields
    }

    #[test]
    fn the_plots_are_written_as_png_and_svg_with_their_labels() {
        let spaces = two_lights();
        let dir = tempfile::tempdir().unwrap();
        let files = crate::sampling::plot::write_plots(&spaces, dir.path()).unwrap();
        assert_eq!(files.len(), 4);
        for file in &files {
            let bytes = std::fs::read(file).unwrap();
            assert!(
                bytes.len() > 2000,
                "{} is {} bytes",
                file.display(),
                bytes.len()
            );
            match file.extension().and_then(|e| e.to_str()) {
                Some("png") => {
                    let decoder = png::Decoder::new(std::io::Cursor::new(bytes));
                    let mut reader = decoder.read_info().unwrap();
                    let mut pixels = vec![0; reader.output_buffer_size()];
                    let info = reader.next_frame(&mut pixels).unwrap();
                    let expected = crate::sampling::plot::size_of(file).unwrap();
                    assert_eq!((info.width, info.height), expected);
                    // Lines and text: far more than a blank canvas.
                    let inked = pixels.chunks(3).filter(|p| p != &[255, 255, 255]).count();
                    assert!(inked > 5000, "{inked} pixels drawn");
                    // Both lights' colours are there (halogen blue, diffuse red).
                    assert!(pixels.chunks(3).any(|p| p == [0, 0, 255]));
                    assert!(pixels.chunks(3).any(|p| p == [255, 0, 0]));
                }
                Some("svg") => {
                    let text = String::from_utf8(bytes).unwrap();
                    assert!(text.starts_with("<svg"));
                    assert!(text.contains("component"));
                    if file.file_stem().unwrap() == crate::sampling::plot::RETAINED_VARIABILITY {
                        assert!(text.contains("cumulative retained variability"));
                        assert!(text.contains("halogen") && text.contains("diffuse"));
                    } else {
                        assert!(text.contains("mannequin halogen"));
                    }
                }
                other => panic!("unexpected file {other:?}"),
            }
        }
    }

    fn sample(group: &str, class: &str, features: Vec<f64>) -> LabelledFeatures {
        LabelledFeatures {
            group: group.into(),
            class: class.into(),
            features,
        }
    }

    #[test]
    fn nearest_centroid_separates_separated_classes_and_not_identical_ones() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut separated = Vec::new();
        let mut identical = Vec::new();
        for g in 0..40 {
            let class = if g % 2 == 0 { "halogen" } else { "diffuse" };
            let offset = if g % 2 == 0 { 0.0 } else { 10.0 };
            for _ in 0..3 {
                let noise: Vec<f64> = (0..3).map(|_| rng.random_range(-1.0..1.0)).collect();
                let shifted = noise.iter().map(|x| x + offset).collect();
                separated.push(sample(&format!("db{g}"), class, shifted));
                identical.push(sample(&format!("db{g}"), class, noise));
            }
        }
        assert_eq!(nearest_centroid_accuracy(&separated).unwrap(), 1.0);
        let chance = nearest_centroid_accuracy(&identical).unwrap();
        assert!((0.25..=0.75).contains(&chance), "{chance}");
        // Errors: one group, mismatched lengths.
        let one = [sample("a", "x", vec![1.0]), sample("a", "y", vec![2.0])];
        assert!(matches!(
            nearest_centroid_accuracy(&one),
            Err(EigenspaceError::TooFewGroups { groups: 1 })
        ));
        assert!(matches!(
            nearest_centroid_accuracy(&[]),
            Err(EigenspaceError::TooFewGroups { groups: 0 })
        ));
        let ragged = [
            sample("a", "x", vec![1.0]),
            sample("b", "y", vec![2.0, 3.0]),
        ];
        assert!(matches!(
            nearest_centroid_accuracy(&ragged),
            Err(EigenspaceError::FeatureLength { .. })
        ));
    }

    #[test]
    fn cumulative_curves_separate_the_two_lights_leaving_each_database_out() {
        let spaces = two_lights();
        let features = cumulative_features(&spaces, 3);
        assert_eq!(features.len(), spaces.len() * 3);
        assert!(features.iter().all(|f| f.features.len() == 3));
        assert_eq!(nearest_centroid_accuracy(&features).unwrap(), 1.0);
    }
}
