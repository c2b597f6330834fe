//! 8-bit PNG previews (sRGB-encoded for viewing) and grey masks.

use std::path::Path;

use super::metadata::Metadata;
use super::{StoreError, write_atomic};

/// Write 8-bit pixels with 1 (grey) or 3 (RGB) channels.
pub fn write(
    path: &Path,
    width: u32,
    height: u32,
    channels: usize,
    pixels: &[u8],
) -> Result<(), StoreError> {
    write_described(path, width, height, channels, pixels, None)
}

/// [`write`], with what the image is (the artwork, rig, capture and method) as text
/// chunks.
pub fn write_described(
    path: &Path,
    width: u32,
    height: u32,
    channels: usize,
    pixels: &[u8],
    metadata: Option<&Metadata>,
) -> Result<(), StoreError> {
    let bytes = encode_described(width, height, channels, pixels, metadata).map_err(|e| {
        StoreError::Encode {
            path: path.to_owned(),
            message: e.to_string(),
        }
    })?;
    write_atomic(path, &bytes)
}

/// 8-bit pixels with 1 (grey) or 3 (RGB) channels as PNG bytes.
pub fn encode(
    width: u32,
    height: u32,
    channels: usize,
    pixels: &[u8],
) -> Result<Vec<u8>, png::EncodingError> {
    encode_described(width, height, channels, pixels, None)
}

fn encode_described(
    width: u32,
    height: u32,
    channels: usize,
    pixels: &[u8],
    metadata: Option<&Metadata>,
) -> Result<Vec<u8>, png::EncodingError> {
    let mut bytes = Vec::new();
    {
        let mut encoder = png::Encoder::new(&mut bytes, width, height);
        for (keyword, text) in metadata.map(Metadata::png_text).unwrap_or_default() {
            // International text (UTF-8): a title may be in any script.
            encoder.add_itxt_chunk(keyword.to_string(), text)?;
        }
        encoder.set_color(if channels == 3 {
            png::ColorType::Rgb
        } else {
            png::ColorType::Grayscale
        });
        encoder.set_depth(png::BitDepth::Eight);
        let mut writer = encoder.write_header()?;
        writer.write_image_data(pixels)?;
    }
    Ok(bytes)
}

/// Read an 8-bit grey (or RGB, taking the first channel) PNG, e.g. a region mask.
pub fn read_gray(path: &Path) -> Result<(u32, u32, Vec<u8>), StoreError> {
    let decode = |message: String| StoreError::Decode {
        path: path.to_owned(),
        message,
    };
    let file = super::open(path)?;
    let mut reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .map_err(|e| decode(e.to_string()))?;
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader
        .next_frame(&mut buf)
        .map_err(|e| decode(e.to_string()))?;
    if info.bit_depth != png::BitDepth::Eight {
        return Err(decode("only 8-bit masks are supported".into()));
    }
    let step = info.color_type.samples();
    let gray = buf[..info.buffer_size()]
        .iter()
        .step_by(step)
        .copied()
        .collect();
    Ok((info.width, info.height, gray))
}

/// Linear value in [0, 1] to an sRGB-encoded byte.
pub fn srgb8(linear: f32) -> u8 {
    let x = linear.clamp(0.0, 1.0);
    let s = if x <= 0.003_130_8 {
        12.92 * x
    } else {
        1.055 * x.powf(1.0 / 2.4) - 0.055
    };
    (s * 255.0 + 0.5) as u8
}

/// Value in [0, 1] to a byte, no transfer curve (for normals and parameter maps).
pub fn unorm8(x: f32) -> u8 {
    (x.clamp(0.0, 1.0) * 255.0 + 0.5) as u8
}
