//! Metrics: one JSON object per line (`metrics.jsonl`) and a progress bar with ETA on the terminal.

use crate::{Result, TrainError};
use indicatif::{ProgressBar, ProgressStyle};
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct Metrics {
    path: PathBuf,
    file: std::fs::File,
    pub bar: ProgressBar,
}

impl Metrics {
    /// Opens `<out_dir>/metrics.jsonl`. On resume at `resume_step`, lines of later steps (which the
    /// resumed run recomputes identically) are dropped; all earlier lines are kept.
    pub fn open(out_dir: &Path, total: u64, start: u64, resume_step: Option<u64>) -> Result<Self> {
        let path = out_dir.join("metrics.jsonl");
        let e = |source| TrainError::Io { path: path.to_path_buf(), source };
        if let Some(step) = resume_step {
            if let Ok(text) = std::fs::read_to_string(&path) {
                let kept: String = text
                    .lines()
                    .filter(|l| {
                        serde_json::from_str::<serde_json::Value>(l)
                            .ok()
                            .and_then(|v| v["step"].as_u64())
                            .is_some_and(|s| s <= step)
                    })
                    .map(|l| format!("{l}\n"))
                    .collect();
                wog_nn::io::write_atomic(&path, kept.as_bytes())?;
            }
        } else if path.exists() {
            std::fs::remove_file(&path).map_err(e)?;
        }
        let file = std::fs::OpenOptions::new().create(true).append(true).open(&path).map_err(e)?;
        let bar =
            if std::env::var_os("WOG_NO_PROGRESS").is_some() { ProgressBar::hidden() } else { ProgressBar::new(total) };
        bar.set_style(
            ProgressStyle::with_template(
                "{prefix} [{elapsed_precise} ETA {eta_precise}] {bar:30} {pos}/{len} steps | {msg}",
            )
            .expect("valid template"),
        );
        bar.set_position(start);
        Ok(Self { path, file, bar })
    }

    pub fn log(&mut self, record: &serde_json::Value) -> Result<()> {
        writeln!(self.file, "{record}").map_err(TrainError::io(&self.path))?;
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads `metrics.jsonl` back (for plots and tests).
pub fn read(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(TrainError::io(path))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).map_err(|source| TrainError::MetricsLine {
                path: path.to_path_buf(),
                line: i + 1,
                source,
            })
        })
        .collect()
}

pub type Series = Vec<(f64, f64)>;

/// The curves of one run's `metrics.jsonl`, as (step, value) points in file order: the training records'
/// `flow`, `condition`, `lr`, `grad_norm`, `samples_per_s` and the eval records' `flow_from_z`,
/// `flow_with_future`, `condition_cos_mean`.
#[derive(Debug, Default, Clone)]
pub struct Curves {
    pub flow: Series,
    pub condition: Series,
    /// The state decoder's loss (a model with `state_decoder`).
    pub state: Series,
    pub lr: Series,
    pub grad_norm: Series,
    pub samples_per_s: Series,
    pub eval_flow: Series,
    pub eval_future: Series,
    pub eval_cos: Series,
}

fn bad(what: &str, msg: String) -> TrainError {
    TrainError::Metrics { what: what.to_string(), msg }
}

/// A field that is absent or null gives None; a number gives Some; anything else is an error naming `what`.
fn number(obj: &serde_json::Map<String, serde_json::Value>, key: &str, what: &str) -> Result<Option<f64>> {
    match obj.get(key) {
        None | Some(serde_json::Value::Null) => Ok(None),
        Some(v) => v.as_f64().map(Some).ok_or_else(|| bad(what, format!("`{key}` must be a number or null, got {v}"))),
    }
}

impl Curves {
    /// Every series, training and held-out.
    pub fn all(&self) -> [&Series; 9] {
        [
            &self.flow,
            &self.condition,
            &self.state,
            &self.lr,
            &self.grad_norm,
            &self.samples_per_s,
            &self.eval_flow,
            &self.eval_future,
            &self.eval_cos,
        ]
    }

    /// Parses the text of a `metrics.jsonl` (`metrics` names it in errors); fails when a line is not a JSON object
    /// with a numeric `step`, or when no line carries any curve.
    pub fn parse(text: &str, metrics: &Path) -> Result<Curves> {
        let mut c = Curves::default();
        for (i, line) in text.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() {
                continue;
            }
            let what = format!("{}:{}", metrics.display(), i + 1);
            let value: serde_json::Value = serde_json::from_str(line)
                .map_err(|e| bad(&what, format!("expected one JSON object per line ({e})")))?;
            let obj = value.as_object().ok_or_else(|| bad(&what, format!("expected a JSON object, got {value}")))?;
            let step = number(obj, "step", &what)?.ok_or_else(|| bad(&what, "expected a numeric `step`".into()))?;
            if let Some(eval) = obj.get("eval").filter(|v| !v.is_null()) {
                let eval =
                    eval.as_object().ok_or_else(|| bad(&what, format!("`eval` must be an object, got {eval}")))?;
                let fields: [(&str, &mut Series); 3] = [
                    ("flow_from_z", &mut c.eval_flow),
                    ("flow_with_future", &mut c.eval_future),
                    ("condition_cos_mean", &mut c.eval_cos),
                ];
                push_fields(eval, fields, step, &what)?;
                continue;
            }
            let fields: [(&str, &mut Series); 6] = [
                ("flow", &mut c.flow),
                ("condition", &mut c.condition),
                ("state", &mut c.state),
                ("lr", &mut c.lr),
                ("grad_norm", &mut c.grad_norm),
                ("samples_per_s", &mut c.samples_per_s),
            ];
            push_fields(obj, fields, step, &what)?;
            // Runs written before `flow` was logged apart carry only `loss`.
            if obj.get("flow").is_none() {
                if let Some(v) = number(obj, "loss", &what)?.filter(|v| v.is_finite()) {
                    c.flow.push((step, v));
                }
            }
        }
        if c.all().iter().all(|s| s.is_empty()) {
            return Err(bad(
            &metrics.display().to_string(),
            "no metrics found (expected lines with `step` and `flow`/`loss`/`condition`/`lr`/`grad_norm`, or `eval`)".into(),
        ));
        }
        Ok(c)
    }
}

/// Appends each present, finite `key` of `obj` to its series at `step`.
fn push_fields<const N: usize>(
    obj: &serde_json::Map<String, serde_json::Value>,
    fields: [(&str, &mut Series); N],
    step: f64,
    what: &str,
) -> Result<()> {
    for (key, points) in fields {
        if let Some(v) = number(obj, key, what)?.filter(|v| v.is_finite()) {
            points.push((step, v));
        }
    }
    Ok(())
}
