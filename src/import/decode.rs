//! Archive frames (JPEG, PNG, TIFF; 8 or 16 bit, or float TIFF) decoded to linear RGB.
//!
//! How a file's samples encode light ([`Curve`]) is decided per file from what it says,
//! in this order: an explicit `--encoding` override; PNG's `sRGB` chunk (sRGB), then an
//! ICC profile (PNG `iCCP`, TIFF tag 34675, JPEG `APP2`) by its red (or grey) tone curve:
//! the identity is linear, a single gamma (`curv` with one entry, `para` of function type
//! 0) that power law, and any other curve (a table, or a `para` with a linear toe, as sRGB
//! profiles write theirs) sRGB; then PNG's `gAMA` (the power law it states, linear at
//! 1.0); TIFF float samples are linear. A file that says nothing is sRGB, as cameras and
//! raw converters write them. sRGB is linearised with the exact IEC 61966-2-1 curve.

use std::io::Cursor;
use std::path::Path;

/// How a file's samples encode light.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// IEC 61966-2-1 sRGB transfer curve.
    Srgb,
    /// Samples proportional to radiance.
    Linear,
}

/// The transfer curve a file's samples were decoded with.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Curve {
    /// IEC 61966-2-1.
    Srgb,
    Linear,
    /// A pure power law: linear = code ^ gamma (code in [0, 1]).
    Gamma(f64),
}

impl From<Encoding> for Curve {
    fn from(e: Encoding) -> Curve {
        match e {
            Encoding::Srgb => Curve::Srgb,
            Encoding::Linear => Curve::Linear,
        }
    }
}

impl Curve {
    /// A power law of `gamma`, or linear where it is 1.
    fn power(gamma: f64) -> Curve {
        if (gamma - 1.0).abs() < 0.01 {
            Curve::Linear
        } else {
            Curve::Gamma(gamma)
        }
    }

    /// The linear value of a code value in [0, 1].
    pub fn linearise(self, v: f64) -> f64 {
        match self {
            Curve::Srgb => srgb_to_linear(v),
            Curve::Linear => v,
            Curve::Gamma(g) => v.max(0.0).powf(g),
        }
    }
}

/// A decoded frame: linear RGB in [0, 1] (float TIFFs as stored), interleaved, row-major.
#[derive(Clone, Debug)]
pub struct Decoded {
    pub width: u32,
    pub height: u32,
    pub rgb: Vec<f32>,
    pub encoding: Curve,
    /// What decided the encoding, for the manifest's record.
    pub why: String,
}

/// Decode `path` (by its extension), linearising as the file or `forced` says.
pub fn decode(path: &Path, forced: Option<Encoding>) -> Result<Decoded, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("cannot read it: {e}"))?;
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    let raw = match ext.as_str() {
        "jpg" | "jpeg" => jpeg(&bytes)?,
        "png" => png(&bytes)?,
        "tif" | "tiff" => tiff(&bytes)?,
        other => {
            return Err(format!(
                "extension {other:?} is not one this reads (jpg, jpeg, png, tif, tiff)"
            ));
        }
    };
    let (encoding, why) = match forced {
        Some(e) => (e.into(), "--encoding".to_string()),
        None => raw.said,
    };
    let rgb = match (&raw.samples, encoding) {
        (Samples::Float(v), _) => v.clone(),
        (Samples::Int { values, max }, Curve::Linear) => {
            let scale = 1.0 / *max as f32;
            values.iter().map(|v| *v as f32 * scale).collect()
        }
        (Samples::Int { values, max }, curve) => {
            // One table entry per code value: exact and quick for 8 and 16 bits.
            let table: Vec<f32> = (0..=*max)
                .map(|v| curve.linearise(v as f64 / *max as f64) as f32)
                .collect();
            values.iter().map(|v| table[*v as usize]).collect()
        }
    };
    let n = raw.width as usize * raw.height as usize;
    if raw.width == 0 || raw.height == 0 || rgb.len() != n * 3 {
        return Err(format!(
            "decoded {} samples for {}x{} pixels",
            rgb.len(),
            raw.width,
            raw.height
        ));
    }
    Ok(Decoded {
        width: raw.width,
        height: raw.height,
        rgb,
        encoding,
        why,
    })
}

/// The IEC 61966-2-1 decoding curve, from an encoded value in [0, 1].
pub fn srgb_to_linear(v: f64) -> f64 {
    if v <= 0.04045 {
        v / 12.92
    } else {
        ((v + 0.055) / 1.055).powf(2.4)
    }
}

/// The IEC 61966-2-1 encoding curve (the inverse of [`srgb_to_linear`]).
pub fn linear_to_srgb(l: f64) -> f64 {
    if l <= 0.0031308 {
        l * 12.92
    } else {
        1.055 * l.powf(1.0 / 2.4) - 0.055
    }
}

enum Samples {
    /// RGB code values from 0 to `max`.
    Int { values: Vec<u16>, max: u16 },
    /// Linear RGB floats.
    Float(Vec<f32>),
}

struct Raw {
    width: u32,
    height: u32,
    samples: Samples,
    said: (Curve, String),
}

/// Interleaved samples of `channels` per pixel to RGB: grey copied, alpha dropped.
fn to_rgb<T: Copy>(values: &[T], channels: usize) -> Result<Vec<T>, String> {
    match channels {
        1 | 2 => Ok(values
            .chunks_exact(channels)
            .flat_map(|p| [p[0]; 3])
            .collect()),
        3 => Ok(values.to_vec()),
        4 => Ok(values
            .chunks_exact(4)
            .flat_map(|p| [p[0], p[1], p[2]])
            .collect()),
        n => Err(format!(
            "{n} samples per pixel; this reads grey, RGB and RGBA"
        )),
    }
}

fn default_srgb(what: &str) -> (Curve, String) {
    (Curve::Srgb, format!("{what}: sRGB assumed"))
}

fn jpeg(bytes: &[u8]) -> Result<Raw, String> {
    use zune_jpeg::zune_core::colorspace::ColorSpace;
    use zune_jpeg::zune_core::options::DecoderOptions;
    let options = DecoderOptions::default().jpeg_set_out_colorspace(ColorSpace::RGB);
    let mut decoder = zune_jpeg::JpegDecoder::new_with_options(Cursor::new(bytes), options);
    let pixels = decoder.decode().map_err(|e| format!("JPEG: {e:?}"))?;
    let info = decoder.info().ok_or("JPEG: no image header")?;
    let said = match decoder.icc_profile().as_deref().map(icc_encoding) {
        Some(said) => said,
        None => default_srgb("JPEG without an ICC profile"),
    };
    Ok(Raw {
        width: info.width as u32,
        height: info.height as u32,
        samples: Samples::Int {
            values: pixels.into_iter().map(u16::from).collect(),
            max: 255,
        },
        said,
    })
}

fn png(bytes: &[u8]) -> Result<Raw, String> {
    let mut decoder = png::Decoder::new(Cursor::new(bytes));
    // Palettes and low-bit grey to 8 bits; 16-bit samples kept.
    decoder.set_transformations(png::Transformations::EXPAND);
    let mut reader = decoder.read_info().map_err(|e| format!("PNG: {e}"))?;
    let said = {
        let info = reader.info();
        if info.srgb.is_some() {
            (Curve::Srgb, "PNG sRGB chunk".to_string())
        } else if let Some(icc) = &info.icc_profile {
            icc_encoding(icc)
        } else if let Some(g) = info.gama_chunk.filter(|g| g.into_value() > 0.0) {
            // gAMA is the encoding exponent (0.45455 for a 2.2 power law).
            let g = g.into_value() as f64;
            (Curve::power(1.0 / g), format!("PNG gAMA {g:.5}"))
        } else {
            default_srgb("PNG without sRGB, iCCP or gAMA")
        }
    };
    let mut buf = vec![0; reader.output_buffer_size()];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| format!("PNG: {e}"))?;
    buf.truncate(frame.buffer_size());
    let channels = frame.color_type.samples();
    let (values, max) = match frame.bit_depth {
        png::BitDepth::Sixteen => (
            buf.chunks_exact(2)
                .map(|b| u16::from_be_bytes([b[0], b[1]]))
                .collect::<Vec<_>>(),
            u16::MAX,
        ),
        png::BitDepth::Eight => (buf.iter().map(|b| *b as u16).collect(), 255),
        other => return Err(format!("PNG: {other:?}-bit samples after expansion")),
    };
    Ok(Raw {
        width: frame.width,
        height: frame.height,
        samples: Samples::Int {
            values: to_rgb(&values, channels)?,
            max,
        },
        said,
    })
}

fn tiff(bytes: &[u8]) -> Result<Raw, String> {
    use tiff::decoder::{Decoder, DecodingResult};
    use tiff::tags::Tag;
    let err = |e: tiff::TiffError| format!("TIFF: {e}");
    let mut decoder = Decoder::new(Cursor::new(bytes)).map_err(err)?;
    let (width, height) = decoder.dimensions().map_err(err)?;
    let channels = match decoder.colortype().map_err(err)? {
        tiff::ColorType::Gray(_) => 1,
        tiff::ColorType::GrayA(_) => 2,
        tiff::ColorType::RGB(_) => 3,
        tiff::ColorType::RGBA(_) => 4,
        other => {
            return Err(format!(
                "TIFF: colour type {other:?}; this reads grey and RGB"
            ));
        }
    };
    let icc = match decoder.find_tag(Tag::IccProfile).map_err(err)? {
        Some(value) => Some(value.into_u8_vec().map_err(err)?),
        None => None,
    };
    let int_said = || match &icc {
        Some(icc) => icc_encoding(icc),
        None => default_srgb("TIFF without an ICC profile"),
    };
    let image = decoder.read_image().map_err(err)?;
    let (samples, said) = match image {
        DecodingResult::U8(v) => (
            Samples::Int {
                values: to_rgb(&v, channels)?.into_iter().map(u16::from).collect(),
                max: 255,
            },
            int_said(),
        ),
        DecodingResult::U16(v) => (
            Samples::Int {
                values: to_rgb(&v, channels)?,
                max: u16::MAX,
            },
            int_said(),
        ),
        DecodingResult::F32(v) => (
            Samples::Float(to_rgb(&v, channels)?),
            (Curve::Linear, "TIFF float samples".to_string()),
        ),
        _ => return Err("TIFF: samples are neither 8 or 16-bit unsigned nor 32-bit float".into()),
    };
    Ok(Raw {
        width,
        height,
        samples,
        said,
    })
}

/// What an ICC profile's tone curve says (see the module doc).
fn icc_encoding(icc: &[u8]) -> (Curve, String) {
    match icc_curve(icc) {
        Some(IccCurve::Gamma(g)) => (
            Curve::power(g),
            format!("ICC profile with a tone curve of gamma {g:.2}"),
        ),
        Some(IccCurve::Other) => (
            Curve::Srgb,
            "ICC profile with a tone-curve table or a toed curve: read as sRGB".into(),
        ),
        None => default_srgb("ICC profile without a readable tone curve"),
    }
}

enum IccCurve {
    /// The identity (1) or a pure power law.
    Gamma(f64),
    /// A table of more than one entry, or a parametric curve with a linear segment.
    Other,
}

/// The rTRC (or kTRC for grey) of an ICC profile: `curv` with 0 entries is the identity,
/// 1 entry a gamma (u8Fixed8), more a table; `para` of function type 0 a gamma
/// (s15Fixed16), other types a curve with a toe.
fn icc_curve(icc: &[u8]) -> Option<IccCurve> {
    let u32_at =
        |o: usize| -> Option<u32> { Some(u32::from_be_bytes(icc.get(o..o + 4)?.try_into().ok()?)) };
    let u16_at =
        |o: usize| -> Option<u16> { Some(u16::from_be_bytes(icc.get(o..o + 2)?.try_into().ok()?)) };
    let count = u32_at(128)? as usize;
    let offset = (0..count.min(256)).find_map(|k| {
        let entry = 132 + 12 * k;
        let sig = icc.get(entry..entry + 4)?;
        (sig == b"rTRC" || sig == b"kTRC").then(|| u32_at(entry + 4))?
    })? as usize;
    match icc.get(offset..offset + 4)? {
        b"curv" => match u32_at(offset + 8)? {
            0 => Some(IccCurve::Gamma(1.0)),
            1 => Some(IccCurve::Gamma(u16_at(offset + 12)? as f64 / 256.0)),
            _ => Some(IccCurve::Other),
        },
        b"para" => match u16_at(offset + 8)? {
            0 => Some(IccCurve::Gamma(u32_at(offset + 12)? as f64 / 65536.0)),
            _ => Some(IccCurve::Other),
        },
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn srgb_curve_is_iec_61966_2_1() {
        assert_eq!(srgb_to_linear(0.0), 0.0);
        assert!((srgb_to_linear(1.0) - 1.0).abs() < 1e-12);
        // The linear segment and the power segment meet at 0.04045.
        assert!((srgb_to_linear(0.04045) - 0.04045 / 12.92).abs() < 1e-12);
        assert!((srgb_to_linear(0.5) - 0.214_041_140_482_232_5).abs() < 1e-12);
        for k in 0..=100 {
            let l = k as f64 / 100.0;
            assert!((srgb_to_linear(linear_to_srgb(l)) - l).abs() < 1e-9);
        }
    }

    fn profile(curve: &[u8]) -> Vec<u8> {
        let mut icc = vec![0u8; 128];
        icc.extend(1u32.to_be_bytes());
        icc.extend(b"rTRC");
        icc.extend(144u32.to_be_bytes());
        icc.extend((curve.len() as u32).to_be_bytes());
        icc.extend(curve);
        icc
    }

    #[test]
    fn icc_tone_curves() {
        let identity = profile(b"curv\0\0\0\0\0\0\0\0");
        assert_eq!(icc_encoding(&identity).0, Curve::Linear);
        // 2.2 in u8Fixed8 is 2 + 51/256 = 2.199.
        let g22 = profile(&[b"curv".as_slice(), &[0; 4], &1u32.to_be_bytes(), &[2, 51]].concat());
        assert_eq!(icc_encoding(&g22).0, Curve::Gamma(2.0 + 51.0 / 256.0));
        let table = profile(
            &[
                b"curv".as_slice(),
                &[0; 4],
                &3u32.to_be_bytes(),
                &[0, 0, 0x40, 0, 0xff, 0xff],
            ]
            .concat(),
        );
        assert_eq!(icc_encoding(&table).0, Curve::Srgb);
        let para1 = profile(
            &[
                b"para".as_slice(),
                &[0; 4],
                &[0, 0, 0, 0],
                &65536u32.to_be_bytes(),
            ]
            .concat(),
        );
        assert_eq!(icc_encoding(&para1).0, Curve::Linear);
        // sRGB's own parametric curve (function type 3: a linear toe) is sRGB.
        let para3 = profile(
            &[
                b"para".as_slice(),
                &[0; 4],
                &[0, 3, 0, 0],
                &(157286u32).to_be_bytes(),
            ]
            .concat(),
        );
        assert_eq!(icc_encoding(&para3).0, Curve::Srgb);
        assert_eq!(icc_encoding(b"junk").0, Curve::Srgb);
        assert!((Curve::Gamma(2.2).linearise(0.5) - 0.5f64.powf(2.2)).abs() < 1e-12);
    }

    /// A PNG that states a 2.2 power law (gAMA 0.45455, no sRGB chunk) is decoded by it,
    /// not by the sRGB curve (which gives 1.7 % less at mid-grey).
    #[test]
    fn a_png_gama_power_law_is_decoded_by_it() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("g22.png");
        let file = std::fs::File::create(&path).unwrap();
        let mut encoder = png::Encoder::new(std::io::BufWriter::new(file), 2, 1);
        encoder.set_color(png::ColorType::Rgb);
        encoder.set_depth(png::BitDepth::Eight);
        encoder.set_source_gamma(png::ScaledFloat::new(1.0 / 2.2));
        let mut writer = encoder.write_header().unwrap();
        writer
            .write_image_data(&[128, 128, 128, 255, 64, 0])
            .unwrap();
        writer.finish().unwrap();
        let d = decode(&path, None).unwrap();
        let Curve::Gamma(g) = d.encoding else {
            panic!("{:?}: {}", d.encoding, d.why);
        };
        assert!((g - 2.2).abs() < 1e-3, "{g}");
        let want = (128.0f64 / 255.0).powf(g);
        assert!(
            (d.rgb[0] as f64 - want).abs() < 1e-6,
            "{} vs {want}",
            d.rgb[0]
        );
        assert!((d.rgb[0] as f64 - srgb_to_linear(128.0 / 255.0)).abs() > 0.003);
        assert_eq!((d.rgb[3], d.rgb[5]), (1.0, 0.0));
    }
}
