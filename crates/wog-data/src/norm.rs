//! Normalisation statistics: streaming computation (two passes, never the whole dataset in memory),
//! LeRobot-compatible `stats.json` (min, max, mean, std, count, q01, q10, q50, q90, q99), and the
//! bounds-q99 map to [-1, 1] (dimensions with zero range pass through unchanged).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use serde_json::Value;

use crate::error::{file_err, input_err, Result};

/// Per-dimension statistics of one feature.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct FeatureStats {
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    #[serde(default)]
    pub count: Vec<u64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q01: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q10: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q50: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q90: Vec<f64>,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub q99: Vec<f64>,
}

impl FeatureStats {
    pub fn dim(&self) -> usize {
        self.mean.len()
    }
}

/// How actions are mapped before training.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum NormMode {
    /// q01 -> -1, q99 -> +1, clipped to [-1, 1] (OpenVLA's BOUNDS_Q99).
    #[default]
    BoundsQ99,
    /// min -> -1, max -> +1.
    MinMax,
    /// (x - mean) / std.
    MeanStd,
    /// Unchanged.
    Identity,
}

/// Statistics of every numeric feature of a dataset, as in LeRobot's `meta/stats.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct NormStats {
    #[serde(flatten)]
    pub features: BTreeMap<String, FeatureStats>,
}

fn flatten(v: &Value, out: &mut Vec<f64>) -> bool {
    match v {
        Value::Number(n) => {
            out.push(n.as_f64().unwrap_or(f64::NAN));
            true
        }
        Value::Array(a) => a.iter().all(|x| flatten(x, out)),
        Value::Null => {
            out.push(f64::NAN);
            true
        }
        _ => false,
    }
}

impl NormStats {
    /// Load a LeRobot `stats.json` (nested image stats such as [3, 1, 1] are flattened).
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
        let v: Value = serde_json::from_str(&text).map_err(|e| file_err(path, format!("not JSON: {e}")))?;
        let Value::Object(map) = v else { return Err(file_err(path, "expected an object of features")) };
        let mut features = BTreeMap::new();
        for (key, fv) in map {
            let Value::Object(stats) = fv else { continue };
            let get = |name: &str| -> Result<Vec<f64>> {
                let mut out = Vec::new();
                if let Some(x) = stats.get(name) {
                    if !flatten(x, &mut out) {
                        return Err(file_err(path, format!("'{key}.{name}' is not a number array")));
                    }
                }
                Ok(out)
            };
            let fs = FeatureStats {
                min: get("min")?,
                max: get("max")?,
                mean: get("mean")?,
                std: get("std")?,
                count: get("count")?.into_iter().map(|c| c.max(0.0) as u64).collect(),
                q01: get("q01")?,
                q10: get("q10")?,
                q50: get("q50")?,
                q90: get("q90")?,
                q99: get("q99")?,
            };
            let d = fs.mean.len();
            for (n, v) in [("min", &fs.min), ("max", &fs.max), ("std", &fs.std), ("q01", &fs.q01), ("q99", &fs.q99)] {
                if !v.is_empty() && v.len() != d {
                    return Err(file_err(path, format!("'{key}.{n}' has {} dims, '{key}.mean' has {d}", v.len())));
                }
            }
            features.insert(key, fs);
        }
        Ok(Self { features })
    }

    /// Write as JSON (atomically: temp file then rename).
    pub fn save(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).map_err(|e| file_err(path, e))?;
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, text).map_err(|e| file_err(&tmp, format!("cannot write: {e}")))?;
        std::fs::rename(&tmp, path).map_err(|e| file_err(path, format!("cannot write: {e}")))
    }

    pub fn get(&self, key: &str) -> Option<&FeatureStats> {
        self.features.get(key)
    }

    /// Check that `key` has statistics of `dim` dimensions; `origin` names the stats file in the error.
    pub fn check(&self, key: &str, dim: usize, origin: &Path) -> Result<&FeatureStats> {
        let s = self.features.get(key).ok_or_else(|| file_err(origin, format!("no statistics for '{key}'")))?;
        if s.dim() != dim {
            return Err(file_err(origin, format!("statistics for '{key}' have {} dims, the data has {dim}", s.dim())));
        }
        Ok(s)
    }
}

fn bounds(s: &FeatureStats, mode: NormMode) -> Result<(Vec<f64>, Vec<f64>)> {
    Ok(match mode {
        NormMode::BoundsQ99 if !s.q01.is_empty() && !s.q99.is_empty() => (s.q01.clone(), s.q99.clone()),
        NormMode::BoundsQ99 | NormMode::MinMax => (s.min.clone(), s.max.clone()),
        NormMode::MeanStd => (s.mean.clone(), s.std.clone()),
        NormMode::Identity => (vec![0.0; s.dim()], vec![1.0; s.dim()]),
    })
}

/// Applies `f(value, a_j, b_j)` to every value of every row of `s.dim()` values, except masked
/// dimensions (`mask[d] == false`), the identity mode, and dimensions whose range (or std) is zero.
/// (a, b) are (low, high) bounds, or (mean, std) for [`NormMode::MeanStd`].
fn map_rows(
    what: &str,
    s: &FeatureStats,
    mode: NormMode,
    mask: Option<&[bool]>,
    x: &mut [f32],
    f: impl Fn(f64, f64, f64) -> f64,
) -> Result<()> {
    let d = s.dim();
    if d == 0 || x.len() % d != 0 {
        return Err(input_err(format!("{what}: {} values are not rows of the statistics' {d} dims", x.len())));
    }
    let (a, b) = bounds(s, mode)?;
    for row in x.chunks_mut(d) {
        for (j, v) in row.iter_mut().enumerate() {
            if mask.is_some_and(|m| !m.get(j).copied().unwrap_or(true)) || mode == NormMode::Identity {
                continue;
            }
            let spread = if mode == NormMode::MeanStd { b[j] } else { b[j] - a[j] };
            if spread > 1e-8 {
                *v = f(*v as f64, a[j], b[j]) as f32;
            }
        }
    }
    Ok(())
}

/// Normalise rows of `s.dim()` values in place. `mask[d] == false` leaves dimension d unchanged
/// (e.g. a binary gripper); dimensions whose range (or std) is zero are passed through.
pub fn normalise(s: &FeatureStats, mode: NormMode, mask: Option<&[bool]>, x: &mut [f32]) -> Result<()> {
    map_rows("normalise", s, mode, mask, x, |v, a, b| match mode {
        NormMode::MeanStd => (v - a) / b,
        _ => (2.0 * (v - a) / (b - a) - 1.0).clamp(-1.0, 1.0),
    })
}

/// Inverse of [`normalise`] (clipping is not undone).
pub fn unnormalise(s: &FeatureStats, mode: NormMode, mask: Option<&[bool]>, x: &mut [f32]) -> Result<()> {
    map_rows("unnormalise", s, mode, mask, x, |v, a, b| match mode {
        NormMode::MeanStd => v * b + a,
        _ => (v + 1.0) / 2.0 * (b - a) + a,
    })
}

/// Streaming statistics: pass 1 (`push`) gives count/min/max/mean/std (Welford); pass 2 (`push_quantile`)
/// fills a per-dimension histogram between min and max from which q01..q99 are read.
#[derive(Clone, Debug)]
pub struct StreamingStats {
    dim: usize,
    count: u64,
    mean: Vec<f64>,
    m2: Vec<f64>,
    min: Vec<f64>,
    max: Vec<f64>,
    bins: usize,
    hist: Vec<u64>,
}

impl StreamingStats {
    pub fn new(dim: usize) -> Self {
        Self {
            dim,
            count: 0,
            mean: vec![0.0; dim],
            m2: vec![0.0; dim],
            min: vec![f64::INFINITY; dim],
            max: vec![f64::NEG_INFINITY; dim],
            bins: 8192,
            hist: Vec::new(),
        }
    }

    /// Pass 1: rows of `dim` values.
    pub fn push(&mut self, rows: &[f32]) {
        for row in rows.chunks_exact(self.dim) {
            self.count += 1;
            let n = self.count as f64;
            for (j, &v) in row.iter().enumerate() {
                let v = v as f64;
                let d = v - self.mean[j];
                self.mean[j] += d / n;
                self.m2[j] += d * (v - self.mean[j]);
                self.min[j] = self.min[j].min(v);
                self.max[j] = self.max[j].max(v);
            }
        }
    }

    /// Pass 2: the same rows again.
    pub fn push_quantile(&mut self, rows: &[f32]) {
        if self.hist.is_empty() {
            self.hist = vec![0; self.dim * self.bins];
        }
        for row in rows.chunks_exact(self.dim) {
            for (j, &v) in row.iter().enumerate() {
                let r = self.max[j] - self.min[j];
                let b = if r > 0.0 { (((v as f64 - self.min[j]) / r) * self.bins as f64) as usize } else { 0 };
                self.hist[j * self.bins + b.min(self.bins - 1)] += 1;
            }
        }
    }

    fn quantile(&self, j: usize, q: f64) -> f64 {
        let r = self.max[j] - self.min[j];
        if r <= 0.0 || self.hist.is_empty() {
            return self.min[j];
        }
        let target = q * self.count as f64;
        let h = &self.hist[j * self.bins..(j + 1) * self.bins];
        let mut cum = 0.0;
        for (b, &c) in h.iter().enumerate() {
            let next = cum + c as f64;
            if next >= target && c > 0 {
                let frac = ((target - cum) / c as f64).clamp(0.0, 1.0);
                return self.min[j] + (b as f64 + frac) / self.bins as f64 * r;
            }
            cum = next;
        }
        self.max[j]
    }

    pub fn finish(&self) -> FeatureStats {
        let n = self.count.max(1) as f64;
        let qs = |q: f64| (0..self.dim).map(|j| self.quantile(j, q)).collect::<Vec<_>>();
        FeatureStats {
            min: self.min.clone(),
            max: self.max.clone(),
            mean: self.mean.clone(),
            std: self.m2.iter().map(|m| (m / n).sqrt()).collect(),
            count: vec![self.count],
            q01: qs(0.01),
            q10: qs(0.10),
            q50: qs(0.50),
            q90: qs(0.90),
            q99: qs(0.99),
        }
    }
}
