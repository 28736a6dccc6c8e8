//! Weighted mixtures of datasets (TOML), sampling by weight or proportionally to sample count, and the
//! declared action-space transforms (UMI, human data) that map a dataset's own actions to the training space.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::Rng;
use serde::{Deserialize, Serialize};

use crate::error::{file_err, input_err, Result};
use crate::sample::SampleSpec;

/// Maps rows of a dataset's (normalised) actions into the training action space.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum ActionTransform {
    #[default]
    Identity,
    /// Keep these input dimensions, in this order.
    Select { indices: Vec<usize> },
    /// Append zeros up to `dim`.
    Pad { dim: usize },
    /// y = M x + b, M is [out, in].
    Linear {
        matrix: Vec<Vec<f32>>,
        #[serde(default)]
        bias: Vec<f32>,
    },
}

impl ActionTransform {
    pub fn out_dim(&self, in_dim: usize) -> usize {
        match self {
            Self::Identity => in_dim,
            Self::Select { indices } => indices.len(),
            Self::Pad { dim } => *dim,
            Self::Linear { matrix, .. } => matrix.len(),
        }
    }

    /// Apply to [n, in_dim] rows; returns [n, out_dim] and out_dim.
    pub fn apply_rows(&self, x: &[f32], in_dim: usize) -> Result<(Vec<f32>, usize)> {
        let od = self.out_dim(in_dim);
        let mut out = Vec::with_capacity(x.len() / in_dim.max(1) * od);
        for row in x.chunks(in_dim.max(1)) {
            match self {
                Self::Identity => out.extend_from_slice(row),
                Self::Select { indices } => {
                    for &i in indices {
                        out.push(*row.get(i).ok_or_else(|| {
                            input_err(format!("action_transform select: index {i} >= action dim {in_dim}"))
                        })?);
                    }
                }
                Self::Pad { dim } => {
                    if *dim < in_dim {
                        return Err(input_err(format!("action_transform pad: dim {dim} < action dim {in_dim}")));
                    }
                    out.extend_from_slice(row);
                    out.extend(std::iter::repeat(0.0).take(dim - in_dim));
                }
                Self::Linear { matrix, bias } => {
                    for (o, m) in matrix.iter().enumerate() {
                        if m.len() != in_dim {
                            return Err(input_err(format!(
                                "action_transform linear: row {o} has {} columns, action dim is {in_dim}",
                                m.len()
                            )));
                        }
                        let v: f32 = m.iter().zip(row).map(|(a, b)| a * b).sum();
                        out.push(v + bias.get(o).copied().unwrap_or(0.0));
                    }
                }
            }
        }
        Ok((out, od))
    }
}

fn one() -> f64 {
    1.0
}
fn yes() -> bool {
    true
}

/// Running sums of `probs` (the table both samplers search with `partition_point`).
pub(crate) fn cumulative(probs: &[f64]) -> Vec<f64> {
    probs
        .iter()
        .scan(0.0, |acc, p| {
            *acc += p;
            Some(*acc)
        })
        .collect()
}

/// One `[[datasets]]` entry.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetEntry {
    /// The dataset's name (as the paper spells it for the OXE presets).
    pub name: String,
    /// LeRobot dataset root; relative paths resolve against the data root given at run time.
    #[serde(default)]
    pub path: Option<PathBuf>,
    #[serde(default = "one")]
    pub weight: f64,
    /// False for human videos without action labels: the action loss is masked for its samples.
    #[serde(default = "yes")]
    pub has_actions: bool,
    #[serde(default)]
    pub action_transform: ActionTransform,
    /// The dataset's own normalisation statistics (default: its meta/stats.json).
    #[serde(default)]
    pub stats: Option<PathBuf>,
    #[serde(default)]
    pub image_key: Option<String>,
    #[serde(default)]
    pub action_key: Option<String>,
    /// Sampling weight of each task's episodes within this dataset, keyed by the task string of
    /// `meta/tasks` (an episode takes its first task's weight; tasks not named weigh 1): a dataset whose
    /// tasks differ in difficulty gives the hard ones more of each batch under one normalisation.
    #[serde(default)]
    pub task_weights: BTreeMap<String, f64>,
}

/// How the per-dataset probabilities are formed.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum MixMode {
    /// Weights as given, normalised to sum 1.
    #[default]
    Weights,
    /// Proportional to each dataset's sample count (weights multiply the counts).
    Proportional,
}

/// A mixture file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MixtureConfig {
    #[serde(default)]
    pub name: String,
    #[serde(default)]
    pub description: String,
    #[serde(default)]
    pub mode: MixMode,
    #[serde(default)]
    pub sample: Option<SampleSpec>,
    pub datasets: Vec<DatasetEntry>,
}

/// A mixture with normalised sampling probabilities.
#[derive(Clone, Debug)]
pub struct Mixture {
    pub config: MixtureConfig,
    /// [datasets], sums to 1.
    pub probs: Vec<f64>,
    cumulative: Vec<f64>,
}

impl Mixture {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
        let cfg: MixtureConfig =
            toml::from_str(&text).map_err(|e| file_err(path, format!("bad mixture: {}", e.message())))?;
        Self::new(cfg, None).map_err(|e| file_err(path, e))
    }

    /// `sizes`: each dataset's sample count, required in `Proportional` mode.
    pub fn new(config: MixtureConfig, sizes: Option<&[usize]>) -> Result<Self> {
        if config.datasets.is_empty() {
            return Err(input_err("mixture has no datasets"));
        }
        let mut w: Vec<f64> = Vec::new();
        for (i, d) in config.datasets.iter().enumerate() {
            if !(d.weight >= 0.0) || !d.weight.is_finite() {
                return Err(input_err(format!("dataset '{}': weight {} must be >= 0", d.name, d.weight)));
            }
            let s = match config.mode {
                MixMode::Weights => 1.0,
                MixMode::Proportional => match sizes {
                    Some(s) if s.len() == config.datasets.len() => s[i] as f64,
                    _ => return Err(input_err("proportional mixture needs every dataset's sample count")),
                },
            };
            w.push(d.weight * s);
        }
        let total: f64 = w.iter().sum();
        if !(total > 0.0) {
            return Err(input_err("mixture weights sum to 0"));
        }
        let probs: Vec<f64> = w.iter().map(|x| x / total).collect();
        let cumulative = cumulative(&probs);
        Ok(Self { config, probs, cumulative })
    }

    /// With sample counts (for `Proportional` mode) once the datasets are open.
    pub fn with_sizes(&self, sizes: &[usize]) -> Result<Self> {
        Self::new(self.config.clone(), Some(sizes))
    }

    /// Draw a dataset index by probability.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R) -> usize {
        let u: f64 = rng.gen();
        self.cumulative.partition_point(|c| *c <= u).min(self.probs.len() - 1)
    }

    /// A dataset's root: absolute `path`, or `data_root/path`, or `data_root/name`.
    pub fn resolve(&self, i: usize, data_root: &Path) -> PathBuf {
        let d = &self.config.datasets[i];
        match &d.path {
            Some(p) if p.is_absolute() => p.clone(),
            Some(p) => data_root.join(p),
            None => data_root.join(&d.name),
        }
    }
}
