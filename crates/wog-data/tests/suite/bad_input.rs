//! Bad input gives one error line naming the file and the problem: a missing video file, a parquet missing a
//! column, a corrupt mp4, NaN actions, stats that do not match the action dim.

use std::path::Path;
use std::sync::Arc;

use crate::common::*;
use arrow_array::{ArrayRef, Float32Array, Int64Array, RecordBatch};
use arrow_schema::{DataType, Field, Schema};
use wog_data::{LeRobotDataset, NormStats};

fn one_line(e: &str) {
    assert!(!e.contains('\n'), "error spans lines: {e}");
}

fn copy_dir(src: &Path, dst: &Path) {
    std::fs::create_dir_all(dst).unwrap();
    for e in std::fs::read_dir(src).unwrap() {
        let e = e.unwrap();
        let p = e.path();
        if p.is_dir() {
            copy_dir(&p, &dst.join(e.file_name()));
        } else {
            std::fs::copy(&p, dst.join(e.file_name())).unwrap();
        }
    }
}

fn video_ds() -> (tempfile::TempDir, std::path::PathBuf) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    write(&root, &[4, 4], h264());
    (dir, root)
}

const MP4: &str = "videos/observation.image/chunk-000/file-000.mp4";
const DATA: &str = "data/chunk-000/file-000.parquet";

#[test]
fn missing_video_file() {
    let (_d, root) = video_ds();
    std::fs::remove_file(root.join(MP4)).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = ds.frame(0, 0, "observation.image").unwrap_err().to_string();
    one_line(&e);
    assert!(e.contains("file-000.mp4") && e.contains("missing"), "{e}");
}

#[test]
fn corrupt_mp4() {
    let (_d, root) = video_ds();
    let p = root.join(MP4);
    let mut bytes = std::fs::read(&p).unwrap();
    let n = bytes.len();
    bytes.truncate(n / 2);
    for b in bytes.iter_mut().skip(8).step_by(7) {
        *b ^= 0x5a;
    }
    std::fs::write(&p, bytes).unwrap();
    let ds = LeRobotDataset::open(&root).unwrap();
    let e = ds.frame(1, 3, "observation.image").unwrap_err().to_string();
    one_line(&e);
    assert!(e.contains("file-000.mp4"), "{e}");
}

fn rewrite_data(root: &Path, drop: Option<&str>, nan_at: Option<usize>) {
    // Rebuild the data file from its columns, without `drop` and/or with a NaN action.
    let ds = LeRobotDataset::open(root).unwrap();
    let n = ds.num_frames();
    let mut fields = Vec::new();
    let mut cols: Vec<ArrayRef> = Vec::new();
    for k in ["action", "timestamp", "frame_index", "episode_index", "index", "task_index"] {
        if Some(k) == drop {
            continue;
        }
        let c = ds.column(k).unwrap();
        if k == "action" {
            let mut v = c.data.clone();
            if let Some(i) = nan_at {
                v[i * 3 + 1] = f32::NAN;
            }
            let item = Arc::new(Field::new("item", DataType::Float32, true));
            let l = arrow_array::FixedSizeListArray::new(item.clone(), 3, Arc::new(Float32Array::from(v)), None);
            fields.push(Field::new(k, DataType::FixedSizeList(item, 3), true));
            cols.push(Arc::new(l));
        } else if k == "timestamp" {
            fields.push(Field::new(k, DataType::Float32, true));
            cols.push(Arc::new(Float32Array::from(c.data.clone())));
        } else {
            fields.push(Field::new(k, DataType::Int64, true));
            cols.push(Arc::new(Int64Array::from(c.data.iter().map(|x| *x as i64).collect::<Vec<_>>())));
        }
    }
    assert_eq!(cols[0].len(), n);
    let schema = Arc::new(Schema::new(fields));
    let batch = RecordBatch::try_new(schema.clone(), cols).unwrap();
    let f = std::fs::File::create(root.join(DATA)).unwrap();
    let mut w = parquet::arrow::ArrowWriter::try_new(f, schema, None).unwrap();
    w.write(&batch).unwrap();
    w.close().unwrap();
}

#[test]
fn parquet_missing_a_column() {
    let (_d, root) = video_ds();
    rewrite_data(&root, Some("action"), None);
    let e = LeRobotDataset::open(&root).err().unwrap().to_string();
    one_line(&e);
    assert!(e.contains("file-000.parquet") && e.contains("missing column 'action'"), "{e}");
}

#[test]
fn nan_actions() {
    let (_d, root) = video_ds();
    rewrite_data(&root, None, Some(5));
    let e = LeRobotDataset::open(&root).err().unwrap().to_string();
    one_line(&e);
    assert!(e.contains("file-000.parquet") && e.contains("'action'") && e.contains("row 5"), "{e}");
    let e = wog_data::cli::dataset_stats(&root).unwrap_err().to_string();
    assert!(e.contains("NaN"), "{e}");
}

#[test]
fn stats_not_matching_the_action_dim() {
    let (_d, root) = video_ds();
    let sp = root.join("meta/stats.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&sp).unwrap()).unwrap();
    for k in ["min", "max", "mean", "std", "q01", "q10", "q50", "q90", "q99"] {
        v["action"][k].as_array_mut().unwrap().pop();
    }
    std::fs::write(&sp, v.to_string()).unwrap();
    let st = NormStats::load(&sp).unwrap();
    let e = st.check("action", 3, &sp).unwrap_err().to_string();
    one_line(&e);
    assert!(e.contains("stats.json") && e.contains("2 dims") && e.contains("has 3"), "{e}");
    // The loader refuses a mixture entry whose own `stats` file is that (it normalises with the entry's file;
    // meta/stats.json's action entry is recomputed from the frames instead, see `recompute_stats`).
    let mix: wog_data::MixtureConfig = toml::from_str(&format!(
        "[[datasets]]\nname = \"x\"\npath = \"{}\"\nstats = \"{}\"\n",
        root.display(),
        sp.display()
    ))
    .unwrap();
    let mix = wog_data::Mixture::new(mix, None).unwrap();
    let e = wog_data::Loader::from_mixture(&mix, Path::new("/"), &Default::default(), Default::default())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("stats.json") && e.contains("2 dims"), "{e}");
}

#[test]
fn not_a_dataset_and_bad_info() {
    let dir = tempfile::tempdir().unwrap();
    let e = LeRobotDataset::open(dir.path()).err().unwrap().to_string();
    assert!(e.contains("info.json") && e.contains("missing"), "{e}");
    let fx = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lerobot/v30_h264");
    let root = dir.path().join("copy");
    copy_dir(&fx, &root);
    std::fs::write(root.join("meta/info.json"), "{\"codebase_version\": \"v3.0\"}").unwrap();
    let e = LeRobotDataset::open(&root).err().unwrap().to_string();
    one_line(&e);
    assert!(e.contains("info.json") && e.contains("missing field"), "{e}");
}

#[test]
fn corrupt_mp4_through_a_seeking_sample() {
    // No frame cache: the sample seeks to its 5 frames; a corrupt file is still one line naming it.
    let (_d, root) = video_ds();
    let p = root.join(MP4);
    let mut bytes = std::fs::read(&p).unwrap();
    for b in bytes.iter_mut().skip(64).step_by(5) {
        *b ^= 0xa5;
    }
    std::fs::write(&p, bytes).unwrap();
    let ds = LeRobotDataset::open_with_cache(&root, 0).unwrap();
    let spec = wog_data::SampleSpec::default();
    let e = wog_data::build_sample(&ds, "d", 1, 1, &spec, None, &wog_data::ActionTransform::Identity, true)
        .unwrap_err()
        .to_string();
    one_line(&e);
    assert!(e.contains("file-000.mp4"), "{e}");
}

#[test]
fn video_rewritten_in_place_is_reopened_and_a_deleted_one_is_missing() {
    // Each thread keeps recently opened mp4s open; a file replaced under the same path must not be read stale.
    let (_d, root) = video_ds();
    let ds = LeRobotDataset::open_with_cache(&root, 0).unwrap();
    // Episode 1 frame 0 is the file's frame 4 (episodes of 4 frames).
    let before = ds.frames_at(1, "observation.image", &[0]).unwrap();
    assert!(before[0].mean_abs_diff(&picture(1, 0)) < 3.0);
    let other = tempfile::tempdir().unwrap();
    let oroot = other.path().join("ds");
    write(&oroot, &[6, 4], h264());
    std::fs::copy(oroot.join(MP4), root.join(MP4)).unwrap();
    // The file's frame 4 is now the other dataset's episode 0 frame 4.
    let after = ds.frames_at(1, "observation.image", &[0]).unwrap();
    assert!(after[0].mean_abs_diff(&picture(0, 4)) < 3.0, "the file kept open was read, not the rewritten one");
    std::fs::remove_file(root.join(MP4)).unwrap();
    let e = ds.frames_at(0, "observation.image", &[1]).unwrap_err().to_string();
    one_line(&e);
    assert!(e.contains("file-000.mp4") && e.contains("missing"), "{e}");
}
