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
    read_lines(path, |h| 0..h).map(|(image, _)| image)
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
    read_lines(path, |_| rows)
}

/// The rows `rows` picks (given the image's height) of the first layer, decoded block by
/// block straight into the image, and the file's full size.
fn read_lines(
    path: &Path,
    rows: impl FnOnce(u32) -> std::ops::Range<u32>,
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
    let rows = rows(h);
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
            let start = (y - y0) * w as usize + at.position.x();
            let Some(dst) = out.data.get_mut(start * 3..(start + at.sample_count) * 3) else {
                return Err(decode(format!(
                    "a block's line at row {y} runs outside the image"
                )));
            };
            for (c, _) in sources
                .iter()
                .enumerate()
                .filter(|(_, s)| **s == at.channel)
            {
                samples_into(channels[at.channel].sample_type, line.value, dst, c);
            }
        }
    }
    Ok((out, (w, h)))
}

/// A line's little-endian samples of `kind` into channel `c` of the RGB pixels `dst`,
/// read straight from their bytes (exr's own sample reader takes a call a sample: reading
/// a frame took 3x as long).
fn samples_into(kind: SampleType, bytes: &[u8], dst: &mut [f32], c: usize) {
    let pixels = dst.chunks_exact_mut(3);
    match kind {
        SampleType::F16 => {
            for (px, b) in pixels.zip(bytes.chunks_exact(2)) {
                px[c] = f16::from_le_bytes([b[0], b[1]]).to_f32();
            }
        }
        SampleType::F32 => {
            for (px, b) in pixels.zip(bytes.chunks_exact(4)) {
                px[c] = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
            }
        }
        SampleType::U32 => {
            for (px, b) in pixels.zip(bytes.chunks_exact(4)) {
                px[c] = u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f32;
            }
        }
    }
}

/// An RGB f32 EXR written a band of rows at a time, encoded as [`write`] encodes a whole
/// image (RLE in 64 x 64 tiles, so [`read_rows`] reads a band back from its blocks alone),
/// for frames larger than memory: only the band in hand and the tile row being encoded
/// are held. Like [`write`], durable: a temporary file beside `path`, fsynced and renamed
/// into place by [`RowWriter::finish`]; dropped unfinished, it leaves nothing behind.
///
/// The encoding runs on a thread of its own (exr's chunk writer is scoped to a closure),
/// fed over a channel that holds one band: a writer of many frames at once, one
/// `RowWriter` each, compresses them side by side while the next band renders.
pub struct RowWriter {
    path: std::path::PathBuf,
    tmp: std::path::PathBuf,
    width: u32,
    height: u32,
    rows_given: u32,
    finished: bool,
    tx: Option<std::sync::mpsc::SyncSender<Image>>,
    encoder: Option<std::thread::JoinHandle<std::result::Result<(), StoreError>>>,
}

impl RowWriter {
    /// Start `path`, an image `width` x `height`.
    pub fn create(
        path: &Path,
        width: u32,
        height: u32,
    ) -> std::result::Result<RowWriter, StoreError> {
        let tmp = path.with_extension(format!(
            "{}.tmp",
            path.extension().and_then(|e| e.to_str()).unwrap_or("")
        ));
        let file = std::fs::File::create(&tmp).map_err(|error| StoreError::Write {
            path: path.to_owned(),
            error,
        })?;
        let (tx, rx) = std::sync::mpsc::sync_channel::<Image>(1);
        let target = path.to_owned();
        let encoder = std::thread::Builder::new()
            .name("exr-rows".into())
            .spawn(move || encode_rows(&target, file, width, height, rx))
            .map_err(|error| StoreError::Write {
                path: path.to_owned(),
                error,
            })?;
        Ok(RowWriter {
            path: path.to_owned(),
            tmp,
            width,
            height,
            rows_given: 0,
            finished: false,
            tx: Some(tx),
            encoder: Some(encoder),
        })
    }

    /// The image's next `band.height` rows (3 channels, the image's width).
    pub fn write_rows(&mut self, band: Image) -> std::result::Result<(), StoreError> {
        let encode = |message: String| StoreError::Encode {
            path: self.path.clone(),
            message,
        };
        if band.width != self.width || band.channels != 3 {
            return Err(encode(format!(
                "a band {} px wide with {} channels given to an RGB image {} px wide",
                band.width, band.channels, self.width
            )));
        }
        if self.rows_given + band.height > self.height {
            return Err(encode(format!(
                "rows {}..{} given to an image {} rows high",
                self.rows_given,
                self.rows_given + band.height,
                self.height
            )));
        }
        self.rows_given += band.height;
        let sent = self.tx.as_ref().map(|tx| tx.send(band));
        if !matches!(sent, Some(Ok(()))) {
            // The encoder stopped: its error says why.
            self.tx = None;
            let stopped = encode("the encoder stopped before the last row".into());
            return Err(self.join().err().unwrap_or(stopped));
        }
        Ok(())
    }

    /// Every row given: complete the file, fsync it, and rename it into place.
    pub fn finish(mut self) -> std::result::Result<(), StoreError> {
        self.tx = None;
        self.join()?;
        let err = |error| StoreError::Write {
            path: self.path.clone(),
            error,
        };
        std::fs::rename(&self.tmp, &self.path).map_err(err)?;
        self.finished = true;
        super::sync_parent(&self.path).map_err(err)
    }

    fn join(&mut self) -> std::result::Result<(), StoreError> {
        match self.encoder.take().map(|t| t.join()) {
            Some(Ok(result)) => result,
            Some(Err(_)) => Err(StoreError::Encode {
                path: self.path.clone(),
                message: "the encoder thread panicked".into(),
            }),
            None => Ok(()),
        }
    }
}

impl Drop for RowWriter {
    fn drop(&mut self) {
        if !self.finished {
            self.tx = None;
            let _ = self.join();
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

/// [`RowWriter`]'s thread: receive bands, encode each tile once its rows are all in.
fn encode_rows(
    path: &Path,
    file: std::fs::File,
    width: u32,
    height: u32,
    rows: std::sync::mpsc::Receiver<Image>,
) -> std::result::Result<(), StoreError> {
    use exr::block::UncompressedBlock;
    use exr::block::writer::ChunksWriter;
    use exr::math::RoundingMode;
    use exr::meta::attribute::{ChannelDescription, LevelMode, TileDescription};
    use exr::meta::header::Header;
    let encode = |message: String| StoreError::Encode {
        path: path.to_owned(),
        message,
    };
    let (w, h) = (width as usize, height as usize);
    let channels: SmallVec<[ChannelDescription; 5]> = smallvec::smallvec![
        ChannelDescription::named("B", SampleType::F32),
        ChannelDescription::named("G", SampleType::F32),
        ChannelDescription::named("R", SampleType::F32),
    ];
    let header = Header::new(Text::from("main"), (w, h), channels).with_encoding(
        Compression::RLE,
        exr::meta::BlockDescription::Tiles(TileDescription {
            tile_size: Vec2(64, 64),
            level_mode: LevelMode::Singular,
            rounding_mode: RoundingMode::Down,
        }),
        LineOrder::Increasing,
    );
    // The rows received and not yet encoded in every tile that holds them: from `first`.
    let mut held: Vec<f32> = Vec::new();
    let mut first = 0usize;
    let mut io_error = None;
    let mut buffered = std::io::BufWriter::with_capacity(1 << 20, &file);
    let written = exr::block::write(
        &mut buffered,
        smallvec::smallvec![header],
        true,
        |meta, chunks| {
            let header = &meta.headers[0];
            let blocks: Vec<(usize, exr::block::BlockIndex)> =
                exr::block::enumerate_ordered_header_block_indices(&meta.headers).collect();
            for (index, block) in blocks {
                let (top, bottom) = (
                    block.pixel_position.y(),
                    block.pixel_position.y() + block.pixel_size.height(),
                );
                if top > first {
                    held.drain(..(top - first) * w * 3);
                    first = top;
                }
                while first + held.len() / (w * 3) < bottom {
                    let Ok(band) = rows.recv() else {
                        io_error = Some(format!(
                            "only {} of its {h} rows were given",
                            first + held.len() / (w * 3)
                        ));
                        return Err(exr::error::Error::Aborted);
                    };
                    held.extend_from_slice(&band.data);
                }
                let block = UncompressedBlock::from_lines(&header.channels, block, |line| {
                    let at = line.location;
                    // Channels are sorted by name: B, G, R.
                    let c = 2 - at.channel;
                    let start = ((at.position.y() - first) * w + at.position.x()) * 3 + c;
                    let row = &held[start..];
                    line.write_samples(|i| row[i * 3])
                        .expect("a line's own sample count");
                });
                chunks.write_chunk(index, block.compress_to_chunk(&meta.headers)?)?;
            }
            Ok(())
        },
    );
    if let Some(message) = io_error {
        return Err(encode(message));
    }
    written.map_err(|e| encode(e.to_string()))?;
    drop(buffered);
    file.sync_all().map_err(|error| StoreError::Write {
        path: path.to_owned(),
        error,
    })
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

    /// Files from other tools: half floats and unsigned integers, in scanline blocks of
    /// any compression, read to the same values.
    #[test]
    fn half_float_and_integer_files_read_as_their_values() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (37, 21);
        // Eighths up to 12: exact in f16.
        let value = |x: usize, y: usize, c: usize| ((x * 7 + y * 13 + c * 29) % 97) as f32 / 8.0;
        for compression in [
            Compression::Uncompressed,
            Compression::RLE,
            Compression::ZIP16,
        ] {
            let p = dir.path().join("half.exr");
            let channels = SpecificChannels::rgb(|at: Vec2<usize>| {
                let v = |c| f16::from_f32(value(at.x(), at.y(), c));
                (v(0), v(1), v(2))
            });
            // A data window away from the origin (as a crop leaves it): pixels count from
            // its corner.
            let layer = Layer::new(
                (w, h),
                LayerAttributes {
                    layer_position: Vec2(5, -3),
                    ..LayerAttributes::default()
                },
                Encoding {
                    compression,
                    ..Encoding::default()
                },
                channels,
            );
            exr::image::Image::from_layer(layer)
                .write()
                .to_file(&p)
                .unwrap();
            let back = read_rgb(&p).unwrap();
            assert_eq!((back.width, back.height), (w as u32, h as u32));
            for (i, v) in back.data.iter().enumerate() {
                let (px, c) = (i / 3, i % 3);
                assert_eq!(*v, value(px % w, px / w, c), "{compression:?} at {i}");
            }
        }
        let p = dir.path().join("u32.exr");
        let channels = SpecificChannels::rgb(|at: Vec2<usize>| {
            let v = |c| (value(at.x(), at.y(), c) * 8.0) as u32;
            (v(0), v(1), v(2))
        });
        exr::image::Image::from_channels((w, h), channels)
            .write()
            .to_file(&p)
            .unwrap();
        let (band, size) = read_rows(&p, 3..9).unwrap();
        assert_eq!(size, (w as u32, h as u32));
        for (i, v) in band.data.iter().enumerate() {
            let (px, c) = (i / 3 + 3 * w, i % 3);
            assert_eq!(*v, value(px % w, px / w, c) * 8.0, "u32 at {i}");
        }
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
    fn an_image_written_a_band_at_a_time_reads_as_the_whole_image() {
        let dir = tempfile::tempdir().unwrap();
        // Several tiles each way, the last ones partial, and bands that cut tiles.
        for ((w, h), bands) in [
            ((150, 140), vec![1, 63, 7, 64, 5]),
            ((3, 2), vec![2]),
            ((70, 64), vec![64]),
        ] {
            let mut rgb = Image::new(w, h, 3);
            for (i, v) in rgb.data.iter_mut().enumerate() {
                *v = (i as f32 * 0.1).sin();
            }
            let p = dir.path().join(format!("rows_{w}x{h}.exr"));
            let mut writer = RowWriter::create(&p, w, h).unwrap();
            let row = w as usize * 3;
            let mut top = 0u32;
            for rows in bands.into_iter().chain(std::iter::once(u32::MAX)) {
                let end = top.saturating_add(rows).min(h);
                if end == top {
                    break;
                }
                let mut band = Image::new(w, end - top, 3);
                band.data
                    .copy_from_slice(&rgb.data[top as usize * row..end as usize * row]);
                writer.write_rows(band).unwrap();
                top = end;
            }
            writer.finish().unwrap();
            assert_eq!(read_rgb(&p).unwrap(), rgb, "{w}x{h}");
            if h >= 70 {
                let (band, _) = read_rows(&p, 60..70).unwrap();
                assert!(band.data[..] == rgb.data[60 * row..70 * row]);
            }
            assert!(!p.with_extension("exr.tmp").exists());
        }
        // Too few rows: an error, and no file.
        let p = dir.path().join("short.exr");
        let mut writer = RowWriter::create(&p, 4, 10).unwrap();
        writer.write_rows(Image::new(4, 3, 3)).unwrap();
        assert!(matches!(writer.finish(), Err(StoreError::Encode { .. })));
        assert!(!p.exists() && !p.with_extension("exr.tmp").exists());
        // Too many, or the wrong width: refused.
        let mut writer = RowWriter::create(&p, 4, 2).unwrap();
        assert!(writer.write_rows(Image::new(4, 3, 3)).is_err());
        assert!(writer.write_rows(Image::new(5, 1, 3)).is_err());
        drop(writer);
        assert!(!p.with_extension("exr.tmp").exists());
    }

    #[test]
    fn garbage_is_a_decode_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.exr");
        std::fs::write(&p, b"not an exr").unwrap();
        assert!(matches!(read_rgb(&p), Err(StoreError::Decode { .. })));
    }
}
