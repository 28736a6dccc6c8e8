//! A plain Adam step over raw tensors, for tests that exercise one module without the trainer.
use wog_nn::Tensor;

pub struct Adam {
    params: Vec<Tensor>,
    m: Vec<Tensor>,
    v: Vec<Tensor>,
    t: i32,
    lr: f64,
}

impl Adam {
    pub fn new(params: Vec<Tensor>, lr: f64) -> Self {
        let m = params.iter().map(|p| p.zeros_like()).collect();
        let v = params.iter().map(|p| p.zeros_like()).collect();
        Self { params, m, v, t: 0, lr }
    }

    pub fn zero_grad(&self) {
        for p in &self.params {
            let mut g = p.grad();
            if g.defined() {
                let _ = g.zero_();
            }
        }
    }

    /// One update with betas (0.9, 0.99); parameters without a gradient are skipped.
    pub fn step(&mut self) {
        let (b1, b2) = (0.9, 0.99);
        self.t += 1;
        let t = self.t;
        wog_nn::no_grad(|| {
            for ((p, m), v) in self.params.iter().zip(self.m.iter_mut()).zip(self.v.iter_mut()) {
                let g = p.grad();
                if !g.defined() {
                    continue;
                }
                *m = &*m * b1 + &g * (1.0 - b1);
                *v = &*v * b2 + g.pow_tensor_scalar(2) * (1.0 - b2);
                let mh = &*m / (1.0 - f64::powi(b1, t));
                let vh = &*v / (1.0 - f64::powi(b2, t));
                let mut p = p.shallow_clone();
                let _ = p.g_sub_(&(mh / (vh.sqrt() + 1e-8) * self.lr));
            }
        });
    }
}
