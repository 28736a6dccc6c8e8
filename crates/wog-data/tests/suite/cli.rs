//! `dataset info` prints episodes, frames, fps, features with codecs, tasks and stats; `dataset stats` rewrites
//! stats.json from the data files.

use std::path::PathBuf;

#[test]
fn dataset_info_and_stats() {
    let fx = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lerobot/v30_av1");
    let text = wog_data::cli::dataset_info(&fx, false).unwrap();
    for want in ["episodes  3", "frames    28", "fps       10", "codec=av1", "open the drawer", "q01"] {
        assert!(text.contains(want), "missing '{want}' in:\n{text}");
    }
    let j: serde_json::Value = serde_json::from_str(&wog_data::cli::dataset_info(&fx, true).unwrap()).unwrap();
    assert_eq!(j["episodes"], 3);
    assert_eq!(j["features"][0]["shape"], serde_json::json!([32, 48, 3]));
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    crate::common::write(&root, &[6, 6], wog_data::lerobot::ImageStorage::Png);
    std::fs::remove_file(root.join("meta/stats.json")).unwrap();
    let st = wog_data::cli::dataset_stats(&root).unwrap();
    assert_eq!(st.get("action").unwrap().count, vec![12]);
    assert!(root.join("meta/stats.json").exists());
}
