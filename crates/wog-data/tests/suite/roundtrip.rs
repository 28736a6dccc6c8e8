//! Writer -> reader round trips: PNG identical, mp4 (h264 and AV1) within codec tolerance; several episodes per
//! video file and data files rolling over keep every frame where it belongs.

use crate::common::*;
use wog_data::lerobot::{EncodeOptions, ImageStorage, VideoCodec};
use wog_data::LeRobotDataset;

fn check(storage: ImageStorage, tol: f64, data_file_mb: Option<f64>) {
    let dir = tempfile::tempdir().unwrap();
    let root = dir.path().join("ds");
    let lengths = [5, 9, 3, 7];
    match data_file_mb {
        None => write(&root, &lengths, storage),
        Some(mb) => {
            let mut w = wog_data::LeRobotWriter::create(&root, features(), 10, storage).unwrap();
            w.data_file_mb = mb;
            w.video_file_mb = mb;
            for (e, &len) in lengths.iter().enumerate() {
                for i in 0..len {
                    w.add_frame(&[("action", &action(e, i))], &[("observation.image", &picture(e, i))]).unwrap();
                }
                w.save_episode("task").unwrap();
            }
            w.finalize().unwrap();
        }
    }
    let ds = LeRobotDataset::open(&root).unwrap();
    assert_eq!(ds.num_episodes(), 4);
    assert_eq!(ds.num_frames(), 24);
    for (e, &len) in lengths.iter().enumerate() {
        let a = ds.episode_values(e, "action").unwrap();
        let frames = ds.episode_frames(e, "observation.image").unwrap();
        assert_eq!(frames.len(), len);
        for i in 0..len {
            assert_eq!(&a[i * 3..i * 3 + 3], &action(e, i), "episode {e} frame {i} action");
            let d = frames[i].mean_abs_diff(&picture(e, i));
            assert!(d <= tol, "episode {e} frame {i}: mean abs diff {d} > {tol}");
        }
    }
    let st = ds.stats().unwrap().get("action").unwrap();
    assert_eq!(st.dim(), 3);
    assert_eq!(st.count, vec![24]);
    assert_eq!(st.min[1], 0.0);
    assert_eq!(st.max[1], 8.0 * 0.25);
}

#[test]
fn png_round_trip_is_lossless() {
    check(ImageStorage::Png, 0.0, None);
}

#[test]
fn h264_round_trip_within_codec_tolerance() {
    check(h264(), 2.0, None);
}

#[test]
fn av1_round_trip_within_codec_tolerance() {
    check(ImageStorage::Video(EncodeOptions { codec: VideoCodec::Av1, crf: 20, gop: 2 }), 3.0, None);
}

#[test]
fn files_roll_over_without_splitting_episodes() {
    // A tiny size limit: every episode gets its own data file and video file.
    check(h264(), 2.0, Some(1e-6));
}
