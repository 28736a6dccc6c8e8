//! A deterministic policy backend for tests and the serving benchmark (it is not a model).
//!
//! Each chunk is a fixed function of the observation, so a client can check that it got the answer to its own
//! request: with `m` = mean byte of `observation/image`, `w` = mean byte of the wrist image (0 if absent),
//! `s` = sum of `observation/state` (0 if absent) and `h` = (FNV-1a 64 of the prompt's UTF-8) mod 1000 / 1000,
//! `a[t, d] = f32( sin(0.1 * (t + 1) * (d + 1) + m / 255) + 0.5 * w / 255 + 0.01 * s + h )`, computed in f64.
//! `tests/openpi_client_check.py` recomputes the same formula in numpy.

use std::sync::Mutex;
use std::time::Duration;

use crate::protocol::{ActionChunk, MetaValue, Observation, ServerMetadata};
use crate::worker::{BackendError, PolicyBackend};

/// FNV-1a, 64 bit.
pub fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// See the module docs.
pub struct DeterministicBackend {
    pub horizon: usize,
    pub action_dim: usize,
    /// Time each `infer_batch` call sleeps, plus `per_item_delay` per observation (simulates a forward pass).
    pub batch_delay: Duration,
    pub per_item_delay: Duration,
    /// A request with exactly this prompt gets an error (tests the error path end to end).
    pub fail_prompt: Option<String>,
    /// Announced as metadata `image_size` (the server then enforces it unless configured otherwise).
    pub image_size: Option<(usize, usize)>,
    /// Size of every `infer_batch` call made, in order.
    pub batch_sizes: Mutex<Vec<usize>>,
}

impl DeterministicBackend {
    pub fn new(horizon: usize, action_dim: usize) -> Self {
        Self {
            horizon,
            action_dim,
            batch_delay: Duration::ZERO,
            per_item_delay: Duration::ZERO,
            fail_prompt: Some("__fail__".into()),
            image_size: None,
            batch_sizes: Mutex::new(Vec::new()),
        }
    }

    /// The chunk this backend returns for `obs` `[horizon, action_dim]`.
    pub fn expected(&self, obs: &Observation) -> ActionChunk {
        let mean =
            |d: &[u8]| if d.is_empty() { 0.0 } else { d.iter().map(|&x| x as f64).sum::<f64>() / d.len() as f64 };
        let m = mean(&obs.image.data);
        let w = obs.wrist_image.as_ref().map_or(0.0, |i| mean(&i.data));
        let s: f64 = obs.state.as_ref().map_or(0.0, |s| s.iter().map(|&x| x as f64).sum());
        let h = (fnv1a64(obs.prompt.as_bytes()) % 1000) as f64 / 1000.0;
        let mut data = Vec::with_capacity(self.horizon * self.action_dim);
        for t in 0..self.horizon {
            for d in 0..self.action_dim {
                let v = (0.1 * (t + 1) as f64 * (d + 1) as f64 + m / 255.0).sin() + 0.5 * w / 255.0 + 0.01 * s + h;
                data.push(v as f32);
            }
        }
        ActionChunk { horizon: self.horizon, action_dim: self.action_dim, data }
    }
}

impl PolicyBackend for DeterministicBackend {
    fn metadata(&self) -> ServerMetadata {
        ServerMetadata {
            model: "wog-serve-deterministic-test-backend".into(),
            action_dim: self.action_dim,
            action_horizon: self.horizon,
            norm_key: Some("test".into()),
            image_size: self.image_size,
            state_dim: None,
            extras: vec![("backend".into(), MetaValue::Str("deterministic".into()))],
        }
    }

    fn infer_batch(&self, obs: &[Observation]) -> Result<Vec<ActionChunk>, BackendError> {
        self.batch_sizes.lock().map_err(|_| "batch log poisoned")?.push(obs.len());
        let delay = self.batch_delay + self.per_item_delay * obs.len() as u32;
        if !delay.is_zero() {
            std::thread::sleep(delay);
        }
        if let Some(bad) = obs.iter().find(|o| Some(&o.prompt) == self.fail_prompt.as_ref()) {
            return Err(format!("test backend refuses prompt '{}' (as configured)", bad.prompt).into());
        }
        Ok(obs.iter().map(|o| self.expected(o)).collect())
    }
}
