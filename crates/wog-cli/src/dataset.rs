//! `wog dataset info|stats` and `wog cache build`: thin wiring over `wog_data::cli` and `wog_train::cache`.

use anyhow::Result;
use std::path::Path;
pub use wog_train::cache::CacheArgs;

/// `wog dataset info PATH [--json]`.
pub fn info(path: &Path, json: bool) -> Result<()> {
    print!("{}", ensure_nl(wog_data::cli::dataset_info(path, json)?));
    Ok(())
}

/// `wog dataset stats PATH`: recomputes `meta/stats.json` in a streaming pass.
pub fn stats(path: &Path) -> Result<()> {
    let s = wog_data::cli::dataset_stats(path)?;
    println!("{}: stats of {} features written to meta/stats.json", path.display(), s.features.len());
    Ok(())
}

fn ensure_nl(mut s: String) -> String {
    if !s.ends_with('\n') {
        s.push('\n');
    }
    s
}

/// `wog cache build`: prints the cache folder.
pub fn cache_build(a: CacheArgs<'_>) -> Result<()> {
    println!("{}", wog_train::cache::build(a)?.display());
    Ok(())
}
