//! Dataset statistics recomputed from the data files in a streaming way: each parquet file is read twice
//! (moments, then histogram quantiles), one file and one column at a time, so large datasets never sit whole
//! in memory.

use std::path::{Path, PathBuf};

use crate::error::{file_err, Result};
use crate::lerobot::info::Info;
use crate::lerobot::pq;
use crate::norm::{NormStats, StreamingStats};

fn data_files(root: &Path) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut stack = vec![root.join("data")];
    while let Some(d) = stack.pop() {
        let rd = std::fs::read_dir(&d).map_err(|e| file_err(&d, format!("cannot list: {e}")))?;
        for ent in rd.flatten() {
            let p = ent.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.extension().is_some_and(|x| x == "parquet") {
                out.push(p);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(file_err(root.join("data"), "no data parquet files"));
    }
    Ok(out)
}

/// Statistics of every numeric feature of the dataset at `root` (visual features are not included).
pub fn compute(root: &Path) -> Result<NormStats> {
    let info = Info::load(&root.join("meta/info.json"))?;
    let files = data_files(root)?;
    let mut stats = NormStats::default();
    for (k, f) in info.features.iter() {
        if f.is_visual() || f.dtype == "string" {
            continue;
        }
        let d = f.numel();
        let mut s = StreamingStats::new(d);
        for pass in 0..2 {
            for file in &files {
                let b = pq::read(file, Some(&[k.as_str()]), None)?;
                let v: Vec<f32> = pq::f64_column(&b, file, k, d)?.into_iter().map(|x| x as f32).collect();
                if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                    return Err(file_err(file, format!("non-finite value (NaN/inf) in column '{k}' at row {}", p / d)));
                }
                if pass == 0 {
                    s.push(&v);
                } else {
                    s.push_quantile(&v);
                }
            }
        }
        stats.features.insert(k.clone(), s.finish());
    }
    Ok(stats)
}
