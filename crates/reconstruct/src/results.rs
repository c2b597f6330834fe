//! Reconstruction outputs under `<stack>/results/`: maps as linear f32 EXR, PNG previews
//! (normals coloured as the paintings paper's Fig. 4(b): RGB = XYZ mapped from [-1, 1]),
//! and `report.json`.

use std::path::Path;

use serde::Serialize;

use crate::Maps;
use reflectd_core::image::Image;
use reflectd_core::store::manifest::StackError;
use reflectd_core::store::metadata::Metadata;
use reflectd_core::store::png_io::{self, srgb8, unorm8};
use reflectd_core::store::{StoreError, exr_io, write_atomic};

pub const RESULTS_DIR: &str = "results";
pub const REPORT_FILE: &str = "report.json";

/// Write every map and its preview, each carrying `metadata`; returns the file names
/// written. `pitch` is one pixel's size on the surface (metres), for the shaded height
/// preview.
pub fn write_maps(
    dir: &Path,
    maps: &Maps,
    pitch: (f64, f64),
    metadata: &Metadata,
) -> Result<Vec<String>, StoreError> {
    std::fs::create_dir_all(dir).map_err(|error| StoreError::Write {
        path: dir.to_owned(),
        error,
    })?;
    let (w, h) = (maps.width, maps.height);
    let mut written = Vec::new();
    // Each file carries the metadata, and goes on the list once written.
    let mut put_exr = |name: &str, image: &Image| -> Result<(), StoreError> {
        exr_io::write_described(&dir.join(name), image, Some(metadata))?;
        written.push(name.to_string());
        Ok(())
    };
    put_exr("normal.exr", &Image::from_rgb(w, h, &maps.normal))?;
    put_exr("albedo.exr", &Image::from_rgb(w, h, &maps.albedo))?;
    put_exr("residual.exr", &scalar(w, h, &maps.residual))?;
    for channel in &maps.channels {
        put_exr(
            &format!("{}.exr", channel.name),
            &scalar(w, h, &channel.values),
        )?;
    }
    if let Some(height) = &maps.height_map {
        put_exr("height.exr", &scalar(w, h, height))?;
    }

    let normal_png: Vec<u8> = maps
        .normal
        .iter()
        .flat_map(|n| n.map(|x| unorm8(0.5 * (x + 1.0))))
        .collect();
    let albedo_png: Vec<u8> = maps.albedo.iter().flat_map(|a| a.map(srgb8)).collect();
    // Residuals are small; stretch so the 99th percentile is white.
    let mut finite: Vec<f64> = maps
        .residual
        .iter()
        .filter(|r| r.is_finite())
        .map(|r| *r as f64)
        .collect();
    let top = crate::evaluate::quantile(&mut finite, 0.99).max(1e-12) as f32;
    let residual_png: Vec<u8> = maps
        .residual
        .iter()
        .map(|r| if r.is_finite() { unorm8(r / top) } else { 255 })
        .collect();
    let mut previews: Vec<(String, usize, Vec<u8>)> = vec![
        ("normal.png".into(), 3, normal_png),
        ("albedo.png".into(), 3, albedo_png),
        ("residual.png".into(), 1, residual_png),
    ];
    // Scalar parameter maps: [0, 1] to grey as the paper's Fig. 4(c), (d).
    for channel in &maps.channels {
        let grey: Vec<u8> = channel.values.iter().map(|v| unorm8(*v)).collect();
        previews.push((format!("{}.png", channel.name), 1, grey));
    }
    if let Some(height) = &maps.height_map {
        let shaded = crate::height::shaded_preview(height, w as usize, h as usize, pitch);
        previews.push(("height.png".into(), 1, shaded));
    }
    for (name, channels, pixels) in previews {
        png_io::write_described(&dir.join(&name), w, h, channels, &pixels, Some(metadata))?;
        written.push(name);
    }
    Ok(written)
}

/// A colour map beyond the albedo as `<name>.exr` (linear) and an sRGB `<name>.png`;
/// returns the file names written.
pub fn write_colour_map(
    dir: &Path,
    name: &str,
    width: u32,
    height: u32,
    pixels: &[[f32; 3]],
    metadata: &Metadata,
) -> Result<Vec<String>, StoreError> {
    let (exr, png) = (format!("{name}.exr"), format!("{name}.png"));
    exr_io::write_described(
        &dir.join(&exr),
        &Image::from_rgb(width, height, pixels),
        Some(metadata),
    )?;
    let srgb: Vec<u8> = pixels.iter().flat_map(|a| a.map(srgb8)).collect();
    png_io::write_described(&dir.join(&png), width, height, 3, &srgb, Some(metadata))?;
    Ok(vec![exr, png])
}

fn scalar(width: u32, height: u32, values: &[f32]) -> Image {
    Image {
        width,
        height,
        channels: 1,
        data: values.to_vec(),
    }
}

/// Read back the maps a reconstruction wrote (normal, albedo, and F0 / roughness where
/// present), for relighting.
pub fn read_maps(dir: &Path) -> Result<Maps, StoreError> {
    let rgb = |name: &str| -> Result<(u32, u32, Vec<[f32; 3]>), StoreError> {
        let image = exr_io::read_rgb(&dir.join(name))?;
        let px = image
            .data
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect();
        Ok((image.width, image.height, px))
    };
    let optional = |name: &str| -> Result<Option<Vec<f32>>, StoreError> {
        let path = dir.join(name);
        if !path.is_file() {
            return Ok(None);
        }
        Ok(Some(rgb(name)?.2.into_iter().map(|p| p[0]).collect()))
    };
    let (w, h, normal) = rgb("normal.exr")?;
    let (aw, ah, albedo) = rgb("albedo.exr")?;
    if (aw, ah) != (w, h) {
        return Err(StoreError::Decode {
            path: dir.join("albedo.exr"),
            message: format!("is {aw}x{ah} but normal.exr is {w}x{h}"),
        });
    }
    let valid = normal
        .iter()
        .zip(&albedo)
        .map(|(n, a)| {
            let len2: f32 = n.iter().map(|x| x * x).sum();
            len2.is_finite() && len2 > 0.25 && a.iter().all(|x| x.is_finite())
        })
        .collect();
    let mut maps = Maps::empty(w, h);
    maps.normal = normal;
    maps.albedo = albedo;
    maps.valid = valid;
    // The channels a relighting model reads.
    for name in [crate::F0, crate::ROUGHNESS] {
        if let Some(values) = optional(&format!("{name}.exr"))? {
            maps.channels.push(crate::Channel {
                name: name.into(),
                values,
            });
        }
    }
    Ok(maps)
}

/// An 8-bit PNG mask (a glossy region), true where above 127, checked to be `size`.
pub fn read_mask(path: &Path, size: (u32, u32)) -> Result<Vec<bool>, StackError> {
    let (w, h, grey) = png_io::read_gray(path)?;
    if (w, h) != size {
        return Err(StackError::FrameSize {
            file: path.to_owned(),
            expected: size,
            found: (w, h),
        });
    }
    Ok(grey.iter().map(|g| *g > 127).collect())
}

pub fn write_report(dir: &Path, report: &impl Serialize) -> Result<(), StoreError> {
    let json = serde_json::to_string_pretty(report).expect("reports serialise");
    write_atomic(&dir.join(REPORT_FILE), json.as_bytes())
}
