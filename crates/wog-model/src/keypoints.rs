//! The keypoint tower: a small CNN trained with the policy on the current frame's pixels, read out by a
//! spatial softmax (Levine et al. 2016; the image encoders of robomimic and Diffusion Policy) as the
//! expected (x, y) of each of its keypoint maps, and projected to a few LM tokens.
//!
//! Why it exists (issue 12): the frozen DINOv2-S at 128 px gives the goal of Meta-World's reach at ridge
//! R² ≈ 0.3; a policy given the goal reaches all held-out goals, one reading the frozen features a third of
//! them. A marker a few pixels wide is what a trained convolution localises and a frozen patch token blurs.
//! It sits beside the pretrained towers, not instead of them, and is off unless `vlm.keypoints` is set.

use crate::config::KeypointConfig;
use crate::{PolicyError, Result};
use wog_nn::conv::Conv2d;
use wog_nn::layers::Linear;
use wog_nn::{Init, Kind, Path, Tensor};

#[derive(Debug)]
pub struct KeypointTower {
    convs: Vec<Conv2d>,
    /// 1×1 convolution to the keypoint maps.
    maps: Conv2d,
    fc1: Linear,
    fc2: Linear,
    tokens: i64,
    dim: i64,
}

/// He-normal for a ReLU layer of `fan_in` inputs.
fn he(fan_in: i64) -> Init {
    Init::Randn { mean: 0.0, stdev: (2.0 / fan_in as f64).sqrt() }
}

impl KeypointTower {
    /// `vs`: the VLM's `keypoint_tower` path; `dim`: the LM width of the tokens.
    pub fn new(vs: Path, cfg: &KeypointConfig, dim: i64) -> Result<Self> {
        let n = cfg.channels.len();
        if n == 0 || cfg.kernels.len() != n || cfg.strides.len() != n {
            return Err(PolicyError::Config(format!(
                "vlm.keypoints: channels, kernels and strides need one entry per convolution (got {}, {}, {})",
                n,
                cfg.kernels.len(),
                cfg.strides.len()
            )));
        }
        if cfg.keypoints < 1 || cfg.tokens < 1 || cfg.hidden < 1 {
            return Err(PolicyError::Config("vlm.keypoints: keypoints, tokens and hidden must be ≥ 1".into()));
        }
        let mut convs = Vec::with_capacity(n);
        let mut in_ch = 3;
        for (i, ((&c, &k), &s)) in cfg.channels.iter().zip(&cfg.kernels).zip(&cfg.strides).enumerate() {
            let init = he(in_ch * k * k);
            convs.push(Conv2d::with_init(&vs / "conv" / i, in_ch, c, [k, k], [s, s], [k / 2, k / 2], true, init));
            in_ch = c;
        }
        let maps = Conv2d::with_init(&vs / "maps", in_ch, cfg.keypoints, [1, 1], [1, 1], [0, 0], true, he(in_ch));
        let fc1 = Linear::new(&vs / "fc1", 2 * cfg.keypoints, cfg.hidden, true);
        let fc2 = Linear::new(&vs / "fc2", cfg.hidden, cfg.tokens * dim, true);
        Ok(Self { convs, maps, fc1, fc2, tokens: cfg.tokens, dim })
    }

    pub fn num_params(cfg: &KeypointConfig, dim: i64) -> u64 {
        let mut in_ch = 3;
        let mut n = 0;
        for (&c, &k) in cfg.channels.iter().zip(&cfg.kernels) {
            n += Conv2d::num_params(in_ch, c, [k, k], true);
            in_ch = c;
        }
        n + Conv2d::num_params(in_ch, cfg.keypoints, [1, 1], true)
            + Linear::num_params(2 * cfg.keypoints, cfg.hidden, true)
            + Linear::num_params(cfg.hidden, cfg.tokens * dim, true)
    }

    /// Tokens the tower adds to the LM's prompt.
    pub fn tokens(&self) -> i64 {
        self.tokens
    }

    /// The expected (y, x) in [-1, 1] of each map under its softmax over the grid.
    /// maps [b, k, h, w] -> [b, k, 2]
    pub fn spatial_softmax(maps: &Tensor) -> Tensor {
        let s = maps.size();
        let (b, k, h, w) = (s[0], s[1], s[2], s[3]);
        let p = maps.reshape([b, k, h * w]).softmax(-1, maps.kind()).reshape([b, k, h, w]);
        let opts = (maps.kind(), maps.device());
        let ys = Tensor::linspace(-1.0, 1.0, h, opts);
        let xs = Tensor::linspace(-1.0, 1.0, w, opts);
        let ey = p.sum_dim_intlist([3i64].as_slice(), false, None::<Kind>).matmul(&ys.unsqueeze(-1));
        let ex = p.sum_dim_intlist([2i64].as_slice(), false, None::<Kind>).matmul(&xs.unsqueeze(-1));
        Tensor::cat(&[ey, ex], -1)
    }

    /// images [b, 3, H, W] in [0, 1] -> the tokens [b, tokens, dim] and the keypoints they come from, the
    /// expected (y, x) of each map flattened, [b, 2·keypoints].
    pub fn forward(&self, images: &Tensor) -> (Tensor, Tensor) {
        let mut x = images * 2.0 - 1.0;
        for c in &self.convs {
            x = c.forward(&x).relu();
        }
        let kp = Self::spatial_softmax(&self.maps.forward(&x));
        let b = kp.size()[0];
        let kp = kp.reshape([b, -1]);
        let y = self.fc2.forward(&self.fc1.forward(&kp).gelu("none"));
        (y.view([b, self.tokens, self.dim]), kp)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn spatial_softmax_finds_a_bright_pixel() {
        // One map, 5x7, peaked at row 4, column 1: (y, x) = (1, -2/3).
        let m = Tensor::full([1, 1, 5, 7], -50.0, (Kind::Float, wog_nn::Device::Cpu));
        let _ = m.get(0).get(0).get(4).get(1).fill_(50.0);
        let p = KeypointTower::spatial_softmax(&m);
        let v: Vec<f32> = Vec::try_from(p.flatten(0, -1)).unwrap();
        assert!((v[0] - 1.0).abs() < 1e-4 && (v[1] + 2.0 / 3.0).abs() < 1e-4, "{v:?}");
    }
}
