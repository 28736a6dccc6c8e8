//! RGB u8 images, PNG coding and the few pixel operations the loader needs.

use crate::error::{input_err, Result};

/// An RGB image, row-major, `data` is [height, width, 3] u8.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Image {
    pub height: usize,
    pub width: usize,
    /// [height, width, 3]
    pub data: Vec<u8>,
}

impl Image {
    /// Wrap [height, width, 3] pixels; errors if the buffer length does not match.
    pub fn new(height: usize, width: usize, data: Vec<u8>) -> Result<Self> {
        if data.len() != height * width * 3 {
            return Err(input_err(format!(
                "image buffer has {} bytes, expected {height}x{width}x3 = {}",
                data.len(),
                height * width * 3
            )));
        }
        Ok(Self { height, width, data })
    }

    /// A black image.
    pub fn zeros(height: usize, width: usize) -> Self {
        Self { height, width, data: vec![0; height * width * 3] }
    }

    /// Decode PNG (or JPEG) bytes into RGB.
    pub fn decode(bytes: &[u8]) -> std::result::Result<Self, String> {
        let img = image::load_from_memory(bytes).map_err(|e| format!("cannot decode image: {e}"))?.to_rgb8();
        let (w, h) = img.dimensions();
        Ok(Self { height: h as usize, width: w as usize, data: img.into_raw() })
    }

    /// Encode as PNG (lossless).
    pub fn to_png(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new_with_quality(
            &mut out,
            image::codecs::png::CompressionType::Fast,
            image::codecs::png::FilterType::Sub,
        );
        use image::ImageEncoder;
        enc.write_image(&self.data, self.width as u32, self.height as u32, image::ExtendedColorType::Rgb8)
            .expect("PNG encoding into memory cannot fail for a valid RGB buffer");
        out
    }

    /// A sub-rectangle (clamped to the image).
    pub fn crop(&self, y0: usize, x0: usize, h: usize, w: usize) -> Self {
        let y0 = y0.min(self.height.saturating_sub(1));
        let x0 = x0.min(self.width.saturating_sub(1));
        let h = h.min(self.height - y0).max(1);
        let w = w.min(self.width - x0).max(1);
        let mut data = Vec::with_capacity(h * w * 3);
        for y in y0..y0 + h {
            let row = (y * self.width + x0) * 3;
            data.extend_from_slice(&self.data[row..row + w * 3]);
        }
        Self { height: h, width: w, data }
    }

    /// Bilinear resize (pixel centres aligned, as torchvision with antialias off).
    pub fn resize(&self, h: usize, w: usize) -> Self {
        if h == self.height && w == self.width {
            return self.clone();
        }
        let mut data = vec![0u8; h * w * 3];
        let sy = self.height as f32 / h as f32;
        let sx = self.width as f32 / w as f32;
        for y in 0..h {
            let fy = ((y as f32 + 0.5) * sy - 0.5).clamp(0.0, (self.height - 1) as f32);
            let y0 = fy.floor() as usize;
            let y1 = (y0 + 1).min(self.height - 1);
            let ay = fy - y0 as f32;
            for x in 0..w {
                let fx = ((x as f32 + 0.5) * sx - 0.5).clamp(0.0, (self.width - 1) as f32);
                let x0 = fx.floor() as usize;
                let x1 = (x0 + 1).min(self.width - 1);
                let ax = fx - x0 as f32;
                for c in 0..3 {
                    let p = |yy: usize, xx: usize| self.data[(yy * self.width + xx) * 3 + c] as f32;
                    let v = (1.0 - ay) * ((1.0 - ax) * p(y0, x0) + ax * p(y0, x1))
                        + ay * ((1.0 - ax) * p(y1, x0) + ax * p(y1, x1));
                    data[(y * w + x) * 3 + c] = v.round().clamp(0.0, 255.0) as u8;
                }
            }
        }
        Self { height: h, width: w, data }
    }

    /// Mean absolute pixel difference to another image of the same size (for codec-tolerance checks).
    pub fn mean_abs_diff(&self, other: &Image) -> f64 {
        if self.data.len() != other.data.len() {
            return f64::INFINITY;
        }
        let s: u64 =
            self.data.iter().zip(&other.data).map(|(a, b)| (*a as i32 - *b as i32).unsigned_abs() as u64).sum();
        s as f64 / self.data.len().max(1) as f64
    }
}
