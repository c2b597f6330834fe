//! Reconstruction outputs under `<stack>/results/`: maps as linear f32 EXR, PNG previews
//! (normals coloured as the paintings paper's Fig. 4(b): RGB = XYZ mapped from [-1, 1]),
//! and `report.json`.

use std::path::Path;

use rayon::prelude::*;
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
/// preview. The files are made and written in parallel (a preview's encoding is most of
/// its cost); the list is in the same order whatever the threads.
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
    let mut files = vec![
        MapFile::Rgb("normal".into(), &maps.normal),
        MapFile::Rgb("albedo".into(), &maps.albedo),
        MapFile::Scalar("residual".into(), &maps.residual),
    ];
    for channel in &maps.channels {
        files.push(MapFile::Scalar(channel.name.clone(), &channel.values));
    }
    if let Some(height) = &maps.height_map {
        files.push(MapFile::Scalar("height".into(), height));
    }
    files.push(MapFile::Png(
        "normal".into(),
        3,
        Box::new(|| {
            maps.normal
                .iter()
                .flat_map(|n| n.map(|x| unorm8(0.5 * (x + 1.0))))
                .collect()
        }),
    ));
    files.push(MapFile::Png(
        "albedo".into(),
        3,
        Box::new(|| maps.albedo.iter().flat_map(|a| a.map(srgb8)).collect()),
    ));
    files.push(MapFile::Png(
        "residual".into(),
        1,
        Box::new(|| {
            // Residuals are small; stretch so the 99th percentile is white.
            let mut finite: Vec<f64> = maps
                .residual
                .iter()
                .filter(|r| r.is_finite())
                .map(|r| *r as f64)
                .collect();
            let top = crate::evaluate::quantile(&mut finite, 0.99).max(1e-12) as f32;
            maps.residual
                .iter()
                .map(|r| if r.is_finite() { unorm8(r / top) } else { 255 })
                .collect()
        }),
    ));
    // Scalar parameter maps: [0, 1] to grey as the paper's Fig. 4(c), (d).
    for channel in &maps.channels {
        files.push(MapFile::Png(
            channel.name.clone(),
            1,
            Box::new(|| channel.values.iter().map(|v| unorm8(*v)).collect()),
        ));
    }
    if let Some(height) = &maps.height_map {
        files.push(MapFile::Png(
            "height".into(),
            1,
            Box::new(move || crate::height::shaded_preview(height, w as usize, h as usize, pitch)),
        ));
    }
    files
        .par_iter()
        .map(|file| file.write(dir, (w, h), metadata))
        .collect()
}

/// One file of [`write_maps`], made when it is written.
enum MapFile<'a> {
    /// `<name>.exr` of an RGB map.
    Rgb(String, &'a [[f32; 3]]),
    /// `<name>.exr` of a scalar map.
    Scalar(String, &'a [f32]),
    /// `<name>.png`, a preview with this many channels, its pixels as the closure makes
    /// them.
    Png(String, usize, Box<dyn Fn() -> Vec<u8> + Send + Sync + 'a>),
}

impl MapFile<'_> {
    /// Write the file into `dir`; its name.
    fn write(
        &self,
        dir: &Path,
        (w, h): (u32, u32),
        metadata: &Metadata,
    ) -> Result<String, StoreError> {
        let exr = |name: &str, image: &Image| -> Result<String, StoreError> {
            let file = format!("{name}.exr");
            exr_io::write_described(&dir.join(&file), image, Some(metadata))?;
            Ok(file)
        };
        match self {
            MapFile::Rgb(name, pixels) => exr(name, &Image::from_rgb(w, h, pixels)),
            MapFile::Scalar(name, values) => exr(name, &scalar(w, h, values)),
            MapFile::Png(name, channels, pixels) => {
                let file = format!("{name}.png");
                png_io::write_described(
                    &dir.join(&file),
                    w,
                    h,
                    *channels,
                    &pixels(),
                    Some(metadata),
                )?;
                Ok(file)
            }
        }
    }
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
