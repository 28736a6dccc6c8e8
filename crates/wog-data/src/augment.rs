//! Image augmentation as in OpenVLA: random resized crop (90% area, square ratio, resized back) and colour
//! jitter (brightness 0.2, contrast 0.2, saturation 0.2, hue 0.05), drawn from the loader's seeded RNG.

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::image::Image;

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Augment {
    pub enabled: bool,
    /// Fraction of the area kept by the random crop (OpenVLA: 0.9); 1.0 disables cropping.
    pub crop_scale: f32,
    pub brightness: f32,
    pub contrast: f32,
    pub saturation: f32,
    pub hue: f32,
    /// Apply the same crop and jitter to the future frames (off: frozen encoders see clean frames).
    pub apply_to_future: bool,
}

impl Default for Augment {
    fn default() -> Self {
        Self {
            enabled: false,
            crop_scale: 0.9,
            brightness: 0.2,
            contrast: 0.2,
            saturation: 0.2,
            hue: 0.05,
            apply_to_future: false,
        }
    }
}

/// One draw of augmentation parameters, applicable to several images alike.
#[derive(Clone, Debug)]
pub struct AugDraw {
    crop: Option<(f32, f32, f32)>,
    brightness: f32,
    contrast: f32,
    saturation: f32,
    hue: f32,
}

impl Augment {
    pub fn draw<R: Rng>(&self, rng: &mut R) -> AugDraw {
        let j = |rng: &mut R, a: f32| if a > 0.0 { rng.gen_range(1.0 - a..=1.0 + a) } else { 1.0 };
        let crop = (self.crop_scale < 1.0).then(|| {
            let side = self.crop_scale.sqrt();
            (side, rng.gen_range(0.0..=1.0), rng.gen_range(0.0..=1.0))
        });
        AugDraw {
            crop,
            brightness: j(rng, self.brightness),
            contrast: j(rng, self.contrast),
            saturation: j(rng, self.saturation),
            hue: if self.hue > 0.0 { rng.gen_range(-self.hue..=self.hue) } else { 0.0 },
        }
    }
}

impl AugDraw {
    pub fn apply(&self, img: &Image) -> Image {
        let (h, w) = (img.height, img.width);
        let mut out = match self.crop {
            Some((side, fy, fx)) => {
                let ch = ((h as f32 * side).round() as usize).clamp(1, h);
                let cw = ((w as f32 * side).round() as usize).clamp(1, w);
                let y0 = ((h - ch) as f32 * fy) as usize;
                let x0 = ((w - cw) as f32 * fx) as usize;
                img.crop(y0, x0, ch, cw).resize(h, w)
            }
            None => img.clone(),
        };
        let n = (h * w) as f32;
        let mean_grey: f32 = out
            .data
            .chunks_exact(3)
            .map(|p| 0.299 * p[0] as f32 + 0.587 * p[1] as f32 + 0.114 * p[2] as f32)
            .sum::<f32>()
            / n.max(1.0);
        let (cos, sin) = ((self.hue * std::f32::consts::TAU).cos(), (self.hue * std::f32::consts::TAU).sin());
        for p in out.data.chunks_exact_mut(3) {
            let mut c = [p[0] as f32, p[1] as f32, p[2] as f32];
            for v in &mut c {
                *v *= self.brightness;
            }
            for v in &mut c {
                *v = (*v - mean_grey * self.brightness) * self.contrast + mean_grey * self.brightness;
            }
            let g = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
            for v in &mut c {
                *v = g + (*v - g) * self.saturation;
            }
            if self.hue != 0.0 {
                // Hue rotation in YIQ space.
                let y = 0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2];
                let i = 0.596 * c[0] - 0.274 * c[1] - 0.322 * c[2];
                let q = 0.211 * c[0] - 0.523 * c[1] + 0.312 * c[2];
                let (i, q) = (i * cos - q * sin, i * sin + q * cos);
                c = [y + 0.956 * i + 0.621 * q, y - 0.272 * i - 0.647 * q, y - 1.106 * i + 1.703 * q];
            }
            for k in 0..3 {
                p[k] = c[k].round().clamp(0.0, 255.0) as u8;
            }
        }
        out
    }
}
