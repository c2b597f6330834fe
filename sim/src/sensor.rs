//! A linear three-channel image sensor with a 12-bit ADC.
//!
//! Each channel of each pixel is treated as its own photosite (no Bayer
//! mosaic, no demosaicing): the simulator's job is to give the HDR merge and
//! the reconstruction the noise and clipping that real raw frames have, not
//! colour-filter artefacts. The chain, per photosite:
//!
//! 1. mean signal `μ = L · radiometric_scale · gain_e_per_dn · t · vignette`
//!    electrons, so the noise-free response is `black + L · scale · t` DN;
//! 2. photon shot noise, Poisson (a Gaussian `N(μ, μ)` above 50 e⁻, where the
//!    two agree to well under a percent in variance);
//! 3. the photosite saturates at `full_well_e`;
//! 4. read noise, Gaussian, added on readout *after* the well clips (so it
//!    rides on the black level: the mean of a dark frame is exactly the black
//!    level, as on real sensors with an offset, instead of being biased up by
//!    clipping negative electrons);
//! 5. conversion `DN = black + e / gain`, rounded and clamped to the ADC range
//!    `0 ..= 2^bits - 1`.
//!
//! Whichever of the well or the ADC saturates first sets where a frame clips;
//! [`Sensor::saturation_dn`] says which. Noise is deterministic: a ChaCha RNG
//! per row, seeded from `(seed, frame_index, row)`, so the same exposure gives
//! identical bytes on any number of threads and distinct frames differ.

use crate::camera::RadianceImage;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson, StandardNormal};
use rayon::prelude::*;

/// Above this mean (electrons) shot noise is drawn as a Gaussian.
const GAUSSIAN_SHOT_ABOVE_E: f64 = 50.0;

#[derive(Clone, Debug)]
pub struct Sensor {
    /// DN per second per unit radiance (before black level), i.e.
    /// electrons/s = radiance · radiometric_scale · gain_e_per_dn.
    pub radiometric_scale: f64,
    /// Electrons per DN.
    pub gain_e_per_dn: f64,
    /// Read noise, electrons RMS.
    pub read_noise_e: f64,
    /// Electrons: the photosite clips here.
    pub full_well_e: f64,
    /// Offset added to every code.
    pub black_level_dn: u16,
    /// ADC resolution: 12 gives codes 0..=4095.
    pub adc_bits: u8,
    /// 0 = none; else relative illumination is `1 - vignetting · r²`, with r
    /// the distance from the principal point over the half-diagonal.
    pub vignetting: f64,
    pub seed: u64,
}

/// A raw exposure: DN per channel, RGB interleaved u16, row-major from the
/// top-left pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub width: u32,
    pub height: u32,
    pub exposure_s: f64,
    pub data: Vec<u16>,
}

impl RawFrame {
    /// DN of pixel `(i, j)`.
    pub fn pixel(&self, i: u32, j: u32) -> [u16; 3] {
        let k = (j as usize * self.width as usize + i as usize) * 3;
        [self.data[k], self.data[k + 1], self.data[k + 2]]
    }
}

impl Sensor {
    /// A plausible machine-vision sensor at base gain: 2.5 e⁻/DN, 3 e⁻ read
    /// noise, 12 000 e⁻ well (beyond the ADC range, so the ADC clips first),
    /// black level 256, no vignetting. `radiometric_scale` 12 000 DN/s per
    /// W sr⁻¹ m⁻² puts a mid-grey diffuse painting lit by a 2.5 W/sr lamp at
    /// ~0.5 m near 1000 DN at 1/30 s; tune it to the rig.
    pub fn machine_vision(seed: u64) -> Sensor {
        Sensor {
            radiometric_scale: 12_000.0,
            gain_e_per_dn: 2.5,
            read_noise_e: 3.0,
            full_well_e: 12_000.0,
            black_level_dn: 256,
            adc_bits: 12,
            vignetting: 0.0,
            seed,
        }
    }

    /// ADC max code, `2^bits - 1`.
    pub fn white_level_dn(&self) -> u16 {
        ((1u32 << self.adc_bits.clamp(1, 16)) - 1) as u16
    }

    /// The lowest code at which a photosite may be clipped: the ADC max, or
    /// the full well's code if the well fills first (then saturated readings
    /// still scatter by the read noise below and above it).
    pub fn saturation_dn(&self) -> u16 {
        let well = self.black_level_dn as f64 + self.full_well_e / self.gain_e_per_dn;
        (well.round().min(self.white_level_dn() as f64)) as u16
    }

    /// Expected DN (noise-free, before clipping) for `radiance` over
    /// `exposure_s` at relative illumination 1.
    pub fn expected_dn(&self, radiance: f64, exposure_s: f64) -> f64 {
        self.black_level_dn as f64 + radiance * self.radiometric_scale * exposure_s
    }

    fn row_rng(&self, frame_index: u64, row: u64) -> ChaCha8Rng {
        let mut seed = [0u8; 32];
        seed[..8].copy_from_slice(&self.seed.to_le_bytes());
        seed[8..16].copy_from_slice(&frame_index.to_le_bytes());
        seed[16..24].copy_from_slice(&row.to_le_bytes());
        seed[24..].copy_from_slice(b"rflsensr");
        ChaCha8Rng::from_seed(seed)
    }

    /// Expose the radiance image for `exposure_s`; `(cx, cy)` is the
    /// principal point (continuous pixel coordinates) for vignetting.
    /// `frame_index` makes each exposure's noise distinct yet deterministic.
    pub fn expose(
        &self,
        radiance: &RadianceImage,
        exposure_s: f64,
        frame_index: u64,
        cx: f64,
        cy: f64,
    ) -> RawFrame {
        self.expose_rows(
            radiance,
            exposure_s,
            frame_index,
            0,
            radiance.height,
            cx,
            cy,
        )
    }

    /// [`Sensor::expose`] of a band of a frame `frame_height` rows high: `radiance` holds
    /// its rows from `first_row` on, and the band's raw frame is those rows of the whole
    /// frame's, bit for bit (each row's noise is seeded by its row in the frame, and
    /// vignetting is the frame's), so a frame larger than memory is sensed a band at a time.
    #[allow(clippy::too_many_arguments)]
    pub fn expose_rows(
        &self,
        radiance: &RadianceImage,
        exposure_s: f64,
        frame_index: u64,
        first_row: u32,
        frame_height: u32,
        cx: f64,
        cy: f64,
    ) -> RawFrame {
        let (w, h) = (radiance.width as usize, radiance.height as usize);
        assert_eq!(radiance.data.len(), w * h * 3, "radiance image size");
        let mut data = vec![0u16; w * h * 3];
        let white = self.white_level_dn() as f64;
        let black = self.black_level_dn as f64;
        let e_per_unit = self.radiometric_scale * self.gain_e_per_dn * exposure_s.max(0.0);
        let frame_h = frame_height as usize;
        let half_diag2 = 0.25 * ((w * w + frame_h * frame_h) as f64);
        if w > 0 {
            data.par_chunks_mut(w * 3)
                .zip(radiance.data.par_chunks(w * 3))
                .enumerate()
                .for_each(|(j, (out, rad))| {
                    let j = j + first_row as usize;
                    let mut rng = self.row_rng(frame_index, j as u64);
                    let y = j as f64 + 0.5 - cy;
                    for i in 0..w {
                        let x = i as f64 + 0.5 - cx;
                        let vig = if self.vignetting == 0.0 {
                            1.0
                        } else {
                            (1.0 - self.vignetting * (x * x + y * y) / half_diag2).max(0.0)
                        };
                        for c in 0..3 {
                            let k = i * 3 + c;
                            // NaN and negative radiance read as dark.
                            let mean = (rad[k] as f64).max(0.0) * e_per_unit * vig;
                            let mut e = self.shot(mean, &mut rng).min(self.full_well_e);
                            let read: f64 = rng.sample(StandardNormal);
                            e += self.read_noise_e * read;
                            let dn = black + e / self.gain_e_per_dn;
                            out[k] = dn.round().clamp(0.0, white) as u16;
                        }
                    }
                });
        }
        RawFrame {
            width: radiance.width,
            height: radiance.height,
            exposure_s,
            data,
        }
    }

    fn shot(&self, mean: f64, rng: &mut ChaCha8Rng) -> f64 {
        // NaN compares false everywhere and reads as dark too.
        if mean.is_nan() || mean <= 0.0 {
            0.0
        } else if mean > GAUSSIAN_SHOT_ABOVE_E {
            let z: f64 = rng.sample(StandardNormal);
            (mean + mean.sqrt() * z).max(0.0)
        } else {
            Poisson::new(mean).map_or(0.0, |p| p.sample(rng))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor() -> Sensor {
        Sensor {
            radiometric_scale: 1000.0,
            gain_e_per_dn: 2.0,
            read_noise_e: 4.0,
            full_well_e: 20_000.0,
            black_level_dn: 200,
            adc_bits: 12,
            vignetting: 0.0,
            seed: 11,
        }
    }

    #[test]
    fn a_band_of_rows_senses_as_the_same_rows_of_the_whole_frame() {
        let sensor = Sensor {
            vignetting: 0.3,
            ..sensor()
        };
        let (w, h) = (9u32, 20u32);
        let mut radiance = RadianceImage::zeros(w, h);
        for (k, v) in radiance.data.iter_mut().enumerate() {
            *v = 0.5 + (k as f32 * 0.37).sin();
        }
        let (cx, cy) = (4.5, 10.0);
        let whole = sensor.expose(&radiance, 0.02, 3, cx, cy);
        let row = w as usize * 3;
        for rows in [0..1, 0..20, 3..11, 19..20] {
            let band = RadianceImage {
                width: w,
                height: rows.end - rows.start,
                data: radiance.data[rows.start as usize * row..rows.end as usize * row].to_vec(),
            };
            let raw = sensor.expose_rows(&band, 0.02, 3, rows.start, h, cx, cy);
            assert_eq!(raw.height, rows.end - rows.start);
            assert!(
                raw.data == whole.data[rows.start as usize * row..rows.end as usize * row],
                "rows {rows:?} differ"
            );
        }
    }

    fn stats(f: &RawFrame) -> (f64, f64) {
        let n = f.data.len() as f64;
        let mean = f.data.iter().map(|&d| d as f64).sum::<f64>() / n;
        let var = f
            .data
            .iter()
            .map(|&d| (d as f64 - mean).powi(2))
            .sum::<f64>()
            / (n - 1.0);
        (mean, var)
    }

    #[test]
    fn deterministic_per_frame_index() {
        let s = sensor();
        let img = RadianceImage::uniform(64, 48, 1.5);
        let a = s.expose(&img, 0.01, 3, 32.0, 24.0);
        let b = s.expose(&img, 0.01, 3, 32.0, 24.0);
        let c = s.expose(&img, 0.01, 4, 32.0, 24.0);
        assert_eq!(a, b);
        assert_ne!(a.data, c.data);
        // Same bytes on a single thread as on the global pool.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let d = pool.install(|| s.expose(&img, 0.01, 3, 32.0, 24.0));
        assert_eq!(a, d);
    }

    /// Mean and variance against the noise model, for a high signal (Gaussian
    /// shot noise) and a low one (Poisson).
    #[test]
    fn mean_and_variance_match_noise_model() {
        let s = sensor();
        for (radiance, t) in [(2.0f64, 0.5f64), (0.005, 1.0)] {
            let img = RadianceImage::uniform(200, 150, radiance as f32);
            let f = s.expose(&img, t, 0, 100.0, 75.0);
            let (mean, var) = stats(&f);
            let mu_e = radiance * s.radiometric_scale * s.gain_e_per_dn * t;
            // Shot + read noise in DN², plus rounding (1/12 DN²).
            let want_var = (mu_e + s.read_noise_e.powi(2)) / s.gain_e_per_dn.powi(2) + 1.0 / 12.0;
            let want_mean = s.expected_dn(radiance, t);
            let n = f.data.len() as f64;
            let sigma_mean = (want_var / n).sqrt();
            assert!(
                (mean - want_mean).abs() < 3.0 * sigma_mean,
                "L={radiance}: mean {mean} vs {want_mean} (σ {sigma_mean})"
            );
            assert!(
                (var / want_var - 1.0).abs() < 0.1,
                "L={radiance}: var {var} vs {want_var}"
            );
        }
    }

    #[test]
    fn dark_frame_sits_on_black_level() {
        let s = sensor();
        let f = s.expose(&RadianceImage::zeros(128, 96), 0.1, 0, 64.0, 48.0);
        let (mean, var) = stats(&f);
        assert!((mean - 200.0).abs() < 0.05, "dark mean {mean}");
        let want = (s.read_noise_e / s.gain_e_per_dn).powi(2) + 1.0 / 12.0;
        assert!((var / want - 1.0).abs() < 0.1, "dark var {var} vs {want}");
        assert!(f.data.iter().all(|&d| (185..=215).contains(&d)));
    }

    #[test]
    fn saturation_clips() {
        // ADC clips first: 20 000 e- / 2 = 10 000 DN > 4095.
        let s = sensor();
        assert_eq!(s.white_level_dn(), 4095);
        assert_eq!(s.saturation_dn(), 4095);
        let f = s.expose(&RadianceImage::uniform(32, 24, 1e3), 1.0, 0, 16.0, 12.0);
        assert!(f.data.iter().all(|&d| d == 4095));
        // Well fills first: 5000 e- / 2 = 2500 DN + 200 black.
        let mut small_well = sensor();
        small_well.full_well_e = 5000.0;
        assert_eq!(small_well.saturation_dn(), 2700);
        let f = small_well.expose(&RadianceImage::uniform(64, 48, 1e3), 1.0, 0, 32.0, 24.0);
        let (mean, _) = stats(&f);
        assert!((mean - 2700.0).abs() < 0.2, "saturated mean {mean}");
        assert!(f.data.iter().all(|&d| (2690..=2710).contains(&d)));
        // A 10-bit ADC.
        let mut ten = sensor();
        ten.adc_bits = 10;
        assert_eq!(ten.white_level_dn(), 1023);
        let f = ten.expose(&RadianceImage::uniform(8, 8, 1e3), 1.0, 0, 4.0, 4.0);
        assert!(f.data.iter().all(|&d| d == 1023));
    }

    #[test]
    fn vignetting_darkens_corners() {
        let mut s = sensor();
        s.read_noise_e = 0.0;
        s.vignetting = 0.3;
        let f = s.expose(&RadianceImage::uniform(64, 48, 2.0), 1.0, 0, 32.0, 24.0);
        // Centre: about black + 2000; the corner pixel centre is at r ≈ 0.98.
        let centre = f.pixel(32, 24)[0] as f64 - 200.0;
        let corner = f.pixel(0, 0)[0] as f64 - 200.0;
        let r2 = (31.5f64.powi(2) + 23.5f64.powi(2)) / (0.25 * (64.0f64 * 64.0 + 48.0 * 48.0));
        let want = 2000.0 * (1.0 - 0.3 * r2);
        // Shot noise alone is ~ 22 DN at 2000 DN (gain 2).
        assert!((centre - 2000.0).abs() < 150.0, "centre {centre}");
        assert!((corner - want).abs() < 150.0, "corner {corner} vs {want}");
        assert!(corner < centre - 300.0);
    }
}
