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
        let e = |e: std::io::Error| TrainError::Io(format!("{}: {e}", path.display()));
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
        writeln!(self.file, "{record}").map_err(|e| TrainError::Io(format!("{}: {e}", self.path.display())))?;
        Ok(())
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

/// Reads `metrics.jsonl` back (for plots and tests).
pub fn read(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| TrainError::Io(format!("{}: {e}", path.display())))?;
    text.lines()
        .enumerate()
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| TrainError::Io(format!("{}:{}: {e}", path.display(), i + 1))))
        .collect()
}
