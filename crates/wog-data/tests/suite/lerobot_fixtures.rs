//! Datasets laid out exactly as LeRobot writes them (tools/fixtures/gen_lerobot.py, and two written by LeRobot
//! 0.4.4 itself with tools/lerobot/gen_fixtures.py; committed under
//! fixtures/lerobot/): lengths, tasks, frame indices, timestamps, actions and frame contents after decoding.

use std::path::PathBuf;

use wog_data::{Image, LeRobotDataset};

const LENGTHS: [usize; 3] = [7, 12, 9];
const TASKS: [&str; 2] = ["pick up the red block", "open the drawer"];
const EP_TASK: [usize; 3] = [0, 1, 0];

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/lerobot").join(name)
}

/// Mean grey level of the background (top-left 8x8) and the column of the white square's left edge.
fn decode_marks(img: &Image) -> (f64, usize) {
    let mut s = 0.0;
    for y in 0..8 {
        for x in 0..8 {
            s += img.data[(y * img.width + x) * 3] as f64;
        }
    }
    let row = 13;
    let x = (0..img.width).find(|&x| img.data[(row * img.width + x) * 3] > 200).unwrap_or(usize::MAX);
    (s / 64.0, x)
}

fn check(name: &str, tol: f64) {
    let ds = LeRobotDataset::open(fixture(name)).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(ds.num_episodes(), 3, "{name}");
    assert_eq!(ds.num_frames(), LENGTHS.iter().sum::<usize>(), "{name}");
    assert_eq!(ds.fps(), 10.0);
    assert_eq!(ds.tasks(), TASKS.map(String::from).as_slice(), "{name}");
    let fi = ds.column("frame_index").unwrap();
    let ts = ds.column("timestamp").unwrap();
    for (e, &len) in LENGTHS.iter().enumerate() {
        let ep = ds.episode(e);
        assert_eq!(ep.length, len, "{name} episode {e}");
        assert_eq!(ep.from, LENGTHS[..e].iter().sum::<usize>());
        assert_eq!(ep.tasks, vec![TASKS[EP_TASK[e]].to_string()]);
        assert_eq!(ds.instruction(e, 0).unwrap(), TASKS[EP_TASK[e]]);
        let actions = ds.episode_values(e, "action").unwrap();
        assert_eq!(actions.len(), len * 4);
        for i in 0..len {
            assert_eq!(fi.row(ep.from + i)[0] as usize, i);
            assert!((ts.row(ep.from + i)[0] as f64 - i as f64 / 10.0).abs() < 1e-6);
            assert_eq!(actions[i * 4], e as f32);
            assert_eq!(actions[i * 4 + 1], i as f32);
            assert_eq!(actions[i * 4 + 2], 0.5 * i as f32 - e as f32);
        }
        let frames = ds.episode_frames(e, "observation.image").unwrap();
        assert_eq!(frames.len(), len);
        for (i, f) in frames.iter().enumerate() {
            assert_eq!((f.height, f.width), (32, 48));
            let (bg, x) = decode_marks(f);
            let want = 16.0 + 8.0 * i as f64;
            assert!((bg - want).abs() <= tol, "{name} ep {e} frame {i}: background {bg}, expected {want}");
            assert_eq!(x, 4 + 2 * e, "{name} ep {e} frame {i}: square at {x}");
        }
        // Seeking straight to a frame gives the same picture as decoding the episode sequentially.
        let mid = len / 2;
        let seek = ds.frames_at(e, "observation.image", &[mid, len - 1]).unwrap();
        assert_eq!(seek[0], frames[mid], "{name} ep {e}: seek vs sequential");
        assert_eq!(seek[1], frames[len - 1]);
    }
    let stats = ds.stats().expect("stats.json");
    assert_eq!(stats.get("action").unwrap().dim(), 4);
    assert_eq!(stats.get("observation.image").unwrap().dim(), 3);
}

#[test]
fn v30_h264_reads_as_lerobot_writes_it() {
    check("v30_h264", 3.0);
}

#[test]
fn v30_av1_reads_as_lerobot_writes_it() {
    check("v30_av1", 3.0);
}

#[test]
fn v30_png_images_are_lossless() {
    check("v30_png", 0.0);
}

#[test]
fn v21_h264_reads() {
    check("v21_h264", 3.0);
}

/// Written by LeRobot 0.4.4's own `LeRobotDataset.create` (tools/lerobot/gen_fixtures.py): h264 video.
#[test]
fn v30_written_by_lerobot_itself_h264() {
    check("v30_lerobot_h264", 3.0);
}

/// Written by LeRobot 0.4.4's own `LeRobotDataset.create` with `use_videos=False`: PNG images in the parquet.
#[test]
fn v30_written_by_lerobot_itself_png() {
    check("v30_lerobot_png", 0.0);
}
