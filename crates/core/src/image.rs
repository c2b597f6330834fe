//! In-memory images: linear f32 samples, interleaved channels, row-major from the top-left
//! pixel (the layout of the EXR frames on disk).

/// A linear float image with 1 or 3 interleaved channels.
#[derive(Clone, Debug, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub channels: usize,
    pub data: Vec<f32>,
}

impl Image {
    pub fn new(width: u32, height: u32, channels: usize) -> Image {
        Image {
            width,
            height,
            channels,
            data: vec![0.0; width as usize * height as usize * channels],
        }
    }

    pub fn from_rgb(width: u32, height: u32, rgb: &[[f32; 3]]) -> Image {
        Image {
            width,
            height,
            channels: 3,
            data: rgb.iter().flatten().copied().collect(),
        }
    }

    pub fn pixel_count(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn pixel(&self, index: usize) -> &[f32] {
        &self.data[index * self.channels..(index + 1) * self.channels]
    }

    /// Rows `rows` of the image, copied.
    pub fn rows(&self, rows: std::ops::Range<u32>) -> Image {
        let row = self.width as usize * self.channels;
        Image {
            width: self.width,
            height: rows.len() as u32,
            channels: self.channels,
            data: self.data[rows.start as usize * row..rows.end as usize * row].to_vec(),
        }
    }

    /// The first pixel index holding a NaN or infinite sample, if any.
    pub fn first_non_finite(&self) -> Option<usize> {
        self.data
            .iter()
            .position(|v| !v.is_finite())
            .map(|i| i / self.channels)
    }
}

/// One raw exposure from a camera: DN per channel, RGB interleaved, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct RawFrame {
    pub width: u32,
    pub height: u32,
    /// The exposure the frame was actually taken at, seconds.
    pub exposure_s: f64,
    pub data: Vec<u16>,
}
