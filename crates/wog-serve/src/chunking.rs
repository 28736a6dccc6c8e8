//! Executing action chunks: the paper's protocol (execute the first 8 of 16 actions, then re-plan) and CogACT's
//! adaptive action ensemble (predict every step; average the last K predictions for the current step with
//! weights `exp(alpha * cos(pred_k, newest))`, alpha = 0.1). `python/wog_client/chunking.py` is the same in numpy.

use std::collections::VecDeque;

use crate::error::ServeError;
use crate::protocol::ActionChunk;

/// Executes the first `execute` actions of each chunk, then asks for a new chunk.
#[derive(Debug, Clone)]
pub struct ReplanExecutor {
    execute: usize,
    current: Option<ActionChunk>,
    step: usize,
}

impl ReplanExecutor {
    /// `execute` >= 1 actions per chunk.
    pub fn new(execute: usize) -> Result<Self, ServeError> {
        if execute == 0 {
            return Err(ServeError::Chunk("ReplanExecutor: execute must be >= 1".into()));
        }
        Ok(Self { execute, current: None, step: 0 })
    }

    /// The paper's protocol: 8 actions of each 16-step chunk.
    pub fn paper() -> Self {
        Self { execute: 8, current: None, step: 0 }
    }

    pub fn execute(&self) -> usize {
        self.execute
    }

    /// True when the next action needs a new chunk.
    pub fn needs_plan(&self) -> bool {
        self.current.is_none()
    }

    /// Installs a new chunk; it must hold at least `execute` actions.
    pub fn set_plan(&mut self, chunk: ActionChunk) -> Result<(), ServeError> {
        if chunk.horizon < self.execute {
            return Err(ServeError::Chunk(format!(
                "chunk has {} actions, fewer than the {} to execute",
                chunk.horizon, self.execute
            )));
        }
        self.current = Some(chunk);
        self.step = 0;
        Ok(())
    }

    /// Next action `[action_dim]` of the current chunk, or `None` when a plan is needed.
    pub fn next_action(&mut self) -> Option<Vec<f32>> {
        let chunk = self.current.as_ref()?;
        let a = chunk.row(self.step).to_vec();
        self.step += 1;
        if self.step >= self.execute {
            self.current = None;
        }
        Some(a)
    }

    /// One control step: calls `plan` only when the previous chunk is used up.
    pub fn step(&mut self, plan: impl FnOnce() -> Result<ActionChunk, ServeError>) -> Result<Vec<f32>, ServeError> {
        if self.needs_plan() {
            self.set_plan(plan()?)?;
        }
        Ok(self.next_action().expect("a plan was just installed"))
    }

    pub fn reset(&mut self) {
        self.current = None;
        self.step = 0;
    }
}

/// CogACT's `AdaptiveEnsembler`: keeps the last `k` chunks (one predicted per step); the action for the current
/// step averages what each of them predicted for it (chunk of age `i` contributes its row `i`), weighted by
/// `exp(alpha * cos(pred, newest))`, normalised.
#[derive(Debug, Clone)]
pub struct AdaptiveEnsembler {
    k: usize,
    alpha: f64,
    history: VecDeque<ActionChunk>,
}

impl AdaptiveEnsembler {
    /// `k` >= 1 chunks (each must hold at least `k` actions).
    pub fn new(k: usize, alpha: f64) -> Result<Self, ServeError> {
        if k == 0 {
            return Err(ServeError::Chunk("AdaptiveEnsembler: k must be >= 1".into()));
        }
        Ok(Self { k, alpha, history: VecDeque::with_capacity(k) })
    }

    /// CogACT's setting: alpha = 0.1.
    pub fn cogact(k: usize) -> Result<Self, ServeError> {
        Self::new(k, 0.1)
    }

    /// Adds the newest chunk `[horizon, action_dim]` and returns the ensembled action `[action_dim]` for now.
    pub fn ensemble(&mut self, chunk: ActionChunk) -> Result<Vec<f32>, ServeError> {
        if let Some(prev) = self.history.back() {
            if prev.action_dim != chunk.action_dim {
                return Err(ServeError::Chunk(format!(
                    "chunk action_dim {} differs from the previous {}",
                    chunk.action_dim, prev.action_dim
                )));
            }
        }
        if chunk.horizon < self.k {
            return Err(ServeError::Chunk(format!(
                "chunk has {} actions but the ensemble looks back over k = {}",
                chunk.horizon, self.k
            )));
        }
        self.history.push_back(chunk);
        if self.history.len() > self.k {
            self.history.pop_front();
        }
        let n = self.history.len();
        // preds[j]: what chunk j (oldest first, age n-1-j) predicted for the current step.
        let preds: Vec<&[f32]> = self.history.iter().enumerate().map(|(j, c)| c.row(n - 1 - j)).collect();
        let newest = preds[n - 1];
        let norm = |v: &[f32]| v.iter().map(|&x| (x as f64) * (x as f64)).sum::<f64>().sqrt();
        let ref_norm = norm(newest);
        let weights: Vec<f64> = preds
            .iter()
            .map(|p| {
                let dot: f64 = p.iter().zip(newest).map(|(&a, &b)| a as f64 * b as f64).sum();
                let cos = dot / (norm(p) * ref_norm + 1e-7);
                (self.alpha * cos).exp()
            })
            .collect();
        let total: f64 = weights.iter().sum();
        let dim = newest.len();
        let mut out = vec![0f64; dim];
        for (p, w) in preds.iter().zip(&weights) {
            for (o, &x) in out.iter_mut().zip(p.iter()) {
                *o += w / total * x as f64;
            }
        }
        Ok(out.into_iter().map(|x| x as f32).collect())
    }

    pub fn reset(&mut self) {
        self.history.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chunk(rows: &[&[f32]]) -> ActionChunk {
        ActionChunk::new(rows.len(), rows[0].len(), rows.concat()).unwrap()
    }

    #[test]
    fn replan_executes_first_8_of_16() {
        let mut ex = ReplanExecutor::paper();
        let mut plans = 0;
        let mut seen = vec![];
        for _ in 0..24 {
            let a = ex
                .step(|| {
                    plans += 1;
                    let base = plans as f32 * 100.0;
                    Ok(ActionChunk::new(16, 1, (0..16).map(|t| base + t as f32).collect()).unwrap())
                })
                .unwrap();
            seen.push(a[0]);
        }
        assert_eq!(plans, 3);
        let want: Vec<f32> = (1..=3).flat_map(|p| (0..8).map(move |t| p as f32 * 100.0 + t as f32)).collect();
        assert_eq!(seen, want);
    }

    #[test]
    fn replan_refuses_short_chunks() {
        let mut ex = ReplanExecutor::paper();
        assert!(ex.set_plan(ActionChunk::new(4, 1, vec![0.0; 4]).unwrap()).is_err());
        assert!(ReplanExecutor::new(0).is_err());
    }

    #[test]
    fn ensemble_matches_hand_computed_cogact_weights() {
        // Chunk 0 predicts [1, 0] then [0, 1]; chunk 1 (newest) predicts [1, 1] now.
        let mut e = AdaptiveEnsembler::cogact(2).unwrap();
        let a0 = e.ensemble(chunk(&[&[1.0, 0.0], &[0.0, 1.0]])).unwrap();
        assert_eq!(a0, vec![1.0, 0.0]);
        let a1 = e.ensemble(chunk(&[&[1.0, 1.0], &[5.0, 5.0]])).unwrap();
        // preds: chunk0 row1 = [0, 1], chunk1 row0 = [1, 1]; cos = 1/sqrt2 and 1.
        let w0 = (0.1f64 / 2f64.sqrt()).exp();
        let w1 = 0.1f64.exp();
        let want = [(w1) / (w0 + w1), (w0 + w1) / (w0 + w1)];
        assert!((a1[0] as f64 - want[0]).abs() < 1e-6, "{a1:?} vs {want:?}");
        assert!((a1[1] as f64 - want[1]).abs() < 1e-6, "{a1:?} vs {want:?}");
        // The same sequence as python/wog_client/tests/test_chunking.py: K = 3, five 4x3 chunks.
        let mut e = AdaptiveEnsembler::cogact(3).unwrap();
        let mut last = vec![];
        for s in 0..5 {
            let rows: Vec<Vec<f32>> =
                (0..4).map(|t| (0..3).map(|d| ((s * 7 + t * 3 + d) % 5) as f32 - 2.0).collect()).collect();
            let refs: Vec<&[f32]> = rows.iter().map(|r| r.as_slice()).collect();
            last = e.ensemble(chunk(&refs)).unwrap();
        }
        // Computed with CogACT's AdaptiveEnsembler (numpy, copied verbatim into the check script).
        let want: [f32; 3] = [0.400_665_4, -0.240_139_2, -1.053_508_8];
        for (a, w) in last.iter().zip(want) {
            assert!((a - w).abs() < 1e-5, "{last:?} vs {want:?}");
        }
    }

    #[test]
    fn ensemble_errors() {
        let mut e = AdaptiveEnsembler::cogact(3).unwrap();
        assert!(e.ensemble(chunk(&[&[1.0], &[1.0]])).is_err());
        assert!(AdaptiveEnsembler::new(0, 0.1).is_err());
    }
}
