//! Linear f32 EXR files: RGB frames and maps, one-channel (Y) scalar maps. Reading accepts
//! what other tools write too: RGB or RGBA, half or float, or a single Y channel.

use std::io::Cursor;
use std::path::Path;

use exr::prelude::*;

use super::{StoreError, write_atomic};
use crate::image::Image;

/// Write a 1- or 3-channel image as an RLE-compressed f32 EXR, durably.
pub fn write(path: &Path, image: &crate::image::Image) -> std::result::Result<(), StoreError> {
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
    let exr_image = exr::image::Image::from_encoded_channels(
        (w, h),
        Encoding::FAST_LOSSLESS,
        AnyChannels::sort(channels),
    );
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
    let find = |name: &str| {
        layer
            .channel_data
            .list
            .iter()
            .find(|c| c.name.eq_case_insensitive(name))
    };
    let planes: Vec<Vec<f32>> = match (find("R"), find("G"), find("B"), find("Y")) {
        (Some(r), Some(g), Some(b), _) => [r, g, b]
            .iter()
            .map(|c| c.sample_data.values_as_f32().collect())
            .collect(),
        (_, _, _, Some(y)) => {
            let y: Vec<f32> = y.sample_data.values_as_f32().collect();
            vec![y.clone(), y.clone(), y]
        }
        _ => {
            let names: Vec<String> = layer
                .channel_data
                .list
                .iter()
                .map(|c| c.name.to_string())
                .collect();
            return Err(decode(format!(
                "it has channels {names:?}; reflectd needs R, G and B (or a single Y)"
            )));
        }
    };
    let mut out = Image::new(w as u32, h as u32, 3);
    for (c, plane) in planes.iter().enumerate() {
        for (i, v) in plane.iter().enumerate() {
            out.data[i * 3 + c] = *v;
        }
    }
    Ok(out)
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
    fn garbage_is_a_decode_error() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.exr");
        std::fs::write(&p, b"not an exr").unwrap();
        assert!(matches!(read_rgb(&p), Err(StoreError::Decode { .. })));
    }
}
