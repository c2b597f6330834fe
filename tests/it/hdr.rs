//! HDR merge against brackets exposed by the simulator's sensor model (an independent
//! forward model): radiance is recovered without bias wherever any exposure is
//! unsaturated, at least as precisely as the best single exposure.

use reflectd_core::image::RawFrame;
use reflectd_core::profile::Profile;
use reflectd_reconstruct::hdr;
use reflectd_sim::camera::RadianceImage;
use reflectd_sim::sensor::Sensor;

const PIXELS_PER_LEVEL: usize = 400;

fn setup() -> (Profile, Sensor) {
    let p = Profile::embedded_default();
    let s = &p.camera.sensor;
    let sensor = Sensor {
        radiometric_scale: s.radiometric_scale,
        gain_e_per_dn: s.gain,
        read_noise_e: s.read_noise,
        full_well_e: 20000.0,
        black_level_dn: s.black_level,
        adc_bits: s.bits,
        vignetting: 0.0,
        seed: 5,
    };
    (p, sensor)
}

/// Radiance levels, one row of identical pixels each.
fn levels() -> Vec<f64> {
    (0..40)
        .map(|i| 0.003 * 10f64.powf(i as f64 * 0.1))
        .collect() // 0.003 .. ~24
}

fn bracket(p: &Profile, sensor: &Sensor, levels: &[f64]) -> Vec<RawFrame> {
    let w = PIXELS_PER_LEVEL as u32;
    let mut radiance = RadianceImage::zeros(w, levels.len() as u32);
    for (row, l) in levels.iter().enumerate() {
        for v in &mut radiance.data[row * w as usize * 3..(row + 1) * w as usize * 3] {
            *v = *l as f32;
        }
    }
    p.bracket
        .exposures
        .iter()
        .enumerate()
        .map(|(k, &t)| {
            let raw = sensor.expose(&radiance, t, k as u64, 0.0, 0.0);
            RawFrame {
                width: raw.width,
                height: raw.height,
                exposure_s: t,
                data: raw.data,
            }
        })
        .collect()
}

fn row_stats(values: &[f32]) -> (f64, f64) {
    let n = values.len() as f64;
    let mean = values.iter().map(|v| *v as f64).sum::<f64>() / n;
    let var = values
        .iter()
        .map(|v| (*v as f64 - mean).powi(2))
        .sum::<f64>()
        / (n - 1.0);
    (mean, var.sqrt())
}

/// Radiance noise of one exposure at `t`, from the sensor model.
fn single_exposure_sigma(sensor: &Sensor, radiance: f64, t: f64) -> f64 {
    let electrons = radiance * sensor.radiometric_scale * sensor.gain_e_per_dn * t;
    let var_dn = electrons / sensor.gain_e_per_dn.powi(2)
        + (sensor.read_noise_e / sensor.gain_e_per_dn).powi(2)
        + 1.0 / 12.0;
    var_dn.sqrt() / (sensor.radiometric_scale * t)
}

#[test]
fn radiance_is_recovered_within_noise_over_four_decades() {
    let (p, sensor) = setup();
    let levels = levels();
    let merged = hdr::merge(&bracket(&p, &sensor, &levels), &p.camera.sensor).unwrap();
    let sat = p.camera.sensor.saturation as f64;
    let mut checked = 0;
    for (row, &truth) in levels.iter().enumerate() {
        let values: Vec<f32> = merged.radiance.data
            [row * PIXELS_PER_LEVEL * 3..(row + 1) * PIXELS_PER_LEVEL * 3]
            .to_vec();
        // Exposures whose mean stays clearly below saturation.
        let usable: Vec<f64> = p
            .bracket
            .exposures
            .iter()
            .copied()
            .filter(|t| {
                sensor.expected_dn(truth, *t)
                    + 4.0 * single_exposure_sigma(&sensor, truth, *t) * sensor.radiometric_scale * t
                    < sat
            })
            .collect();
        if usable.is_empty() {
            continue;
        }
        let (mean, std) = row_stats(&values);
        let best = usable
            .iter()
            .map(|t| single_exposure_sigma(&sensor, truth, *t))
            .fold(f64::INFINITY, f64::min);
        let standard_error = std / (values.len() as f64).sqrt();
        assert!(
            (mean - truth).abs() < 4.0 * standard_error + 1e-4 * truth,
            "radiance {truth}: merged mean {mean} (standard error {standard_error})"
        );
        assert!(
            std < 1.1 * best,
            "radiance {truth}: merged noise {std} worse than best exposure {best}"
        );
        checked += 1;
    }
    assert!(
        checked >= 35,
        "only {checked} levels had an unsaturated exposure"
    );
}

#[test]
fn black_level_is_subtracted_and_full_saturation_is_flagged() {
    let (p, sensor) = setup();
    let merged = hdr::merge(&bracket(&p, &sensor, &[0.0, 1000.0]), &p.camera.sensor).unwrap();
    let (dark, _) = row_stats(&merged.radiance.data[..PIXELS_PER_LEVEL * 3]);
    // Read noise and quantisation only: well under one DN at the longest exposure.
    assert!(
        dark.abs() < 1.0 / (sensor.radiometric_scale * 0.064),
        "dark level {dark}"
    );
    // Radiance 1000 saturates even the 1 ms exposure: half the samples.
    assert!(
        (merged.saturated_fraction - 0.5).abs() < 1e-9,
        "{}",
        merged.saturated_fraction
    );
    let bright = merged.radiance.data[PIXELS_PER_LEVEL * 3];
    assert!(
        bright > 10.0 && bright < 1000.0,
        "a saturated sample is a lower bound: {bright}"
    );
}

#[test]
fn mismatched_brackets_are_errors_not_panics() {
    let (p, sensor) = setup();
    let mut frames = bracket(&p, &sensor, &[0.5]);
    assert!(matches!(
        hdr::merge(&[], &p.camera.sensor),
        Err(hdr::HdrError::Empty)
    ));
    frames[1].width = 7;
    assert!(matches!(
        hdr::merge(&frames, &p.camera.sensor),
        Err(hdr::HdrError::SizeMismatch { index: 1, .. })
    ));
}
