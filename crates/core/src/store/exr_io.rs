//! Linear f32 EXR files: RGB frames and maps, one-channel (Y) scalar maps. Reading accepts
//! what other tools write too: RGB or RGBA, half or float, or a single Y channel.

use std::io::Cursor;
use std::path::Path;

use exr::prelude::*;

use super::metadata::Metadata;
use super::{StoreError, write_atomic};
use crate::image::Image;

/// Write a 1- or 3-channel image as an RLE-compressed f32 EXR, durably.
pub fn write(path: &Path, image: &crate::image::Image) -> std::result::Result<(), StoreError> {
    write_described(path, image, None)
}

/// [`write`], with what the file is (the artwork, rig, capture and method) in its header:
/// OpenEXR's standard attributes where one fits, text attributes otherwise.
pub fn write_described(
    path: &Path,
    image: &crate::image::Image,
    metadata: Option<&Metadata>,
) -> std::result::Result<(), StoreError> {
    let (w, h) = (image.width as usize, image.height as usize);
    let n = w * h;
    let plane =
        |c: usize| -> Vec<f32> { (0..n).map(|i| image.data[i * image.channels + c]).collect() };
    let channels: SmallVec<[AnyChannel<FlatSamples>; 4]> = if image.channels == 3 {
        smallvec::smallvec![
            AnyChannel::new("R", FlatSamples::F32(plane(0))),
            AnyChannel::new("G", FlatSamples::F32(plane(1))),
            AnyChannel::new("B", FlatSamples::F32(plane(2))),
        ]
    } else {
        smallvec::smallvec![AnyChannel::new("Y", FlatSamples::F32(plane(0)))]
    };
    let mut exr_image = exr::image::Image::from_encoded_channels(
        (w, h),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(channels),
    );
    if let Some(metadata) = metadata {
        let attributes = &mut exr_image.layer_data.attributes;
        for (name, value) in metadata.exr_text() {
            // OpenEXR's strings are bytes (a length, then the bytes, no terminator in a
            // string attribute); OpenEXR 3 and its Python binding read them as UTF-8, so
            // a title in any script survives. A NUL would end it early in C readers.
            let value = value.replace('\0', "");
            let text = Text::from_slice_unchecked(value.as_bytes());
            match name {
                "comments" => attributes.comments = Some(text),
                "capDate" => {
                    attributes.capture_date = Some(text);
                    attributes.utc_offset = Some(0.0);
                }
                "software" => attributes.software_name = Some(text),
                _ => {
                    attributes
                        .other
                        .insert(Text::from(name), AttributeValue::Text(text));
                }
            }
        }
    }
    let mut bytes = Cursor::new(Vec::with_capacity(n * image.channels * 4 + 4096));
    exr_image
        .write()
        .to_buffered(&mut bytes)
        .map_err(|e| StoreError::Encode {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
    write_atomic(path, bytes.get_ref())
}

/// Read the first layer of an EXR as a 3-channel image (R, G, B; a lone Y channel is
/// copied to all three).
pub fn read_rgb(path: &Path) -> std::result::Result<Image, StoreError> {
    let decode = |message: String| StoreError::Decode {
        path: path.to_owned(),
        message,
    };
    let bytes = std::fs::read(path).map_err(|error| StoreError::Read {
        path: path.to_owned(),
        error,
    })?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| decode(e.to_string()))?;
    let layer = &image.layer_data;
    let (w, h) = (layer.size.width(), layer.size.height());
    let channels = &layer.channel_data.list;
    let sources = rgb_sources(channels.iter().map(|c| &c.name)).map_err(&decode)?;
    let planes: Vec<Vec<f32>> = sources
        .iter()
        .map(|k| channels[*k].sample_data.values_as_f32().collect())
        .collect();
    let mut out = Image::new(w as u32, h as u32, 3);
    for (c, plane) in planes.iter().enumerate() {
        for (i, v) in plane.iter().enumerate() {
            out.data[i * 3 + c] = *v;
        }
    }
    Ok(out)
}

/// Which of a layer's channels (by name) feeds each of R, G and B: R, G and B, or a lone
/// Y for all three.
fn rgb_sources<'a>(
    names: impl Iterator<Item = &'a Text> + Clone,
) -> std::result::Result<[usize; 3], String> {
    let find = |name: &str| names.clone().position(|n| n.eq_case_insensitive(name));
    match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => Ok([r, g, b]),
        (_, _, _, Some(y)) => Ok([y; 3]),
        _ => {
            let names: Vec<String> = names.map(|n| n.to_string()).collect();
            Err(format!(
                "it has channels {names:?}; reflectd needs R, G and B (or a single Y)"
            ))
        }
    }
}

/// The first layer's size, from the header alone.
pub fn size(path: &Path) -> std::result::Result<(u32, u32), StoreError> {
    let meta =
        exr::meta::MetaData::read_from_file(path, false).map_err(|e| StoreError::Decode {
            path: path.to_owned(),
            message: e.to_string(),
        })?;
    let header = meta.headers.first().ok_or_else(|| StoreError::Decode {
        path: path.to_owned(),
        message: "it has no layers".into(),
    })?;
    Ok((
        header.layer_size.width() as u32,
        header.layer_size.height() as u32,
    ))
}

/// Read image rows `rows` of the first layer as a 3-channel image (as [`read_rgb`]), and
/// the file's full size: only the blocks that hold those rows are read and decoded, so a
/// band of a frame larger than memory costs the band's share.
pub fn read_rows(
    path: &Path,
    rows: std::ops::Range<u32>,
) -> std::result::Result<(Image, (u32, u32)), StoreError> {
    use exr::block::UncompressedBlock;
    use exr::block::chunk::Chunk;
    let decode = |message: String| StoreError::Decode {
        path: path.to_owned(),
        message,
    };
    let file = super::open(path)?;
    let reader = exr::block::read(std::io::BufReader::new(file), false)
        .map_err(|e| decode(e.to_string()))?;
    let meta = reader.meta_data().clone();
    let header = meta
        .headers
        .first()
        .ok_or_else(|| decode("it has no layers".into()))?;
    let size = header.layer_size;
    let (w, h) = (size.width() as u32, size.height() as u32);
    if rows.end > h || rows.start >= rows.end {
        return Err(decode(format!(
            "rows {}..{} asked of an image {h} rows high",
            rows.start, rows.end
        )));
    }
    let channels = &header.channels.list;
    let sources = rgb_sources(channels.iter().map(|c| &c.name)).map_err(&decode)?;
    let (y0, y1) = (rows.start as usize, rows.end as usize);
    let chunks = reader
        .filter_chunks(false, |_, _, block| {
            let top = block.pixel_position.y();
            block.layer == 0
                && block.level == exr::math::Vec2(0, 0)
                && top < y1
                && top + block.pixel_size.height() > y0
        })
        .map_err(|e| decode(e.to_string()))?;
    let mut out = Image::new(w, rows.end - rows.start, 3);
    for chunk in chunks {
        let chunk: Chunk = chunk.map_err(|e| decode(e.to_string()))?;
        let block = UncompressedBlock::decompress_chunk(chunk, &meta, false)
            .map_err(|e| decode(e.to_string()))?;
        for line in block.lines(&header.channels) {
            let at = line.location;
            let y = at.position.y();
            if !(y0..y1).contains(&y) {
                continue;
            }
            let values: exr::error::Result<Vec<f32>> = match channels[at.channel].sample_type {
                SampleType::F16 => line
                    .read_samples::<f16>()
                    .map(|v| v.map(f16::to_f32))
                    .collect(),
                SampleType::F32 => line.read_samples::<f32>().collect(),
                SampleType::U32 => line
                    .read_samples::<u32>()
                    .map(|v| v.map(|v| v as f32))
                    .collect(),
            };
            let values = values.map_err(|e| decode(e.to_string()))?;
            let start = (y - y0) * w as usize + at.position.x();
            for (c, _) in sources
                .iter()
                .enumerate()
                .filter(|(_, s)| **s == at.channel)
            {
                for (i, v) in values.iter().enumerate() {
                    out.data[(start + i) * 3 + c] = *v;
                }
            }
        }
    }
    Ok((out, (w, h)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rgb_and_scalar_maps_round_trip_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let mut rgb = Image::new(5, 3, 3);
        for (i, v) in rgb.data.iter_mut().enumerate() {
            *v = i as f32 * 0.125 - 1.0;
        }
        let p = dir.path().join("rgb.exr");
        write(&p, &rgb).unwrap();
        assert_eq!(read_rgb(&p).unwrap(), rgb);

        let mut y = Image::new(4, 2, 1);
        y.data
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f32);
        let p = dir.path().join("y.exr");
        write(&p, &y).unwrap();
        let back = read_rgb(&p).unwrap();
        assert_eq!(back.data[3 * 5 + 1], 5.0);
        assert_eq!(back.width, 4);
    }

    #[test]
    fn a_band_of_rows_reads_as_the_same_rows_of_the_whole_image() {
        let dir = tempfile::tempdir().unwrap();
        // Tall enough for several RLE blocks, and bands that start and end mid-block.
        let (w, h) = (7, 100);
        let mut rgb = Image::new(w, h, 3);
        for (i, v) in rgb.data.iter_mut().enumerate() {
            *v = (i as f32).sin();
        }
        let p = dir.path().join("rgb.exr");
        write(&p, &rgb).unwrap();
        for rows in [0..1, 10..47, 31..33, 90..100, 0..100] {
            let (band, size) = read_rows(&p, rows.clone()).unwrap();
            assert_eq!(size, (w, h));
            let row = (w * 3) as usize;
            let expected = &rgb.data[rows.start as usize * row..rows.end as usize * row];
            assert_eq!((band.width, band.height), (w, rows.end - rows.start));
            assert_eq!(band.data, expected, "rows {rows:?}");
        }
        let mut y = Image::new(3, 40, 1);
        y.data
            .iter_mut()
            .enumerate()
            .for_each(|(i, v)| *v = i as f32);
        let p = dir.path().join("y.exr");
        write(&p, &y).unwrap();
        let (band, _) = read_rows(&p, 20..21).unwrap();
        assert_eq!(
            band.data,
            [60.0, 60.0, 60.0, 61.0, 61.0, 61.0, 62.0, 62.0, 62.0]
        );
        assert!(matches!(
            read_rows(&p, 30..41),
            Err(StoreError::Decode { .. })
        ));
    }

    #[test]
    fn garbage_is_a_decode_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.exr");
        std::fs::write(&p, b"not an exr").unwrap();
        assert!(matches!(read_rgb(&p), Err(StoreError::Decode { .. })));
    }
}
