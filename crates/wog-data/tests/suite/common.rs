//! Shared helpers: a small synthetic dataset written with our own writer.
#![allow(dead_code)]

use std::path::Path;

use serde_json::json;
use wog_data::lerobot::{EncodeOptions, Feature, Features, ImageStorage, VideoCodec};
use wog_data::{Image, LeRobotWriter};

pub const H: usize = 32;
pub const W: usize = 48;

/// A smooth picture (survives 4:2:0 chroma subsampling) that encodes (episode, frame).
pub fn picture(ep: usize, i: usize) -> Image {
    let mut d = Vec::with_capacity(H * W * 3);
    for y in 0..H {
        for x in 0..W {
            d.push((16 + 8 * i) as u8);
            d.push((40 + 3 * x + 20 * ep) as u8);
            d.push((60 + 2 * y) as u8);
        }
    }
    Image::new(H, W, d).unwrap()
}

pub fn action(ep: usize, i: usize) -> [f32; 3] {
    [ep as f32, i as f32 * 0.25, (i as f32 * 0.7).sin()]
}

pub fn features() -> Features {
    Features(vec![
        (
            "observation.image".into(),
            Feature { dtype: "image".into(), shape: vec![H, W, 3], names: json!(null), info: None },
        ),
        (
            "action".into(),
            Feature { dtype: "float32".into(), shape: vec![3], names: json!(["x", "y", "g"]), info: None },
        ),
    ])
}

/// Episodes of the given lengths, tasks alternating "task a"/"task b".
pub fn write(root: &Path, lengths: &[usize], storage: ImageStorage) {
    let mut w = LeRobotWriter::create(root, features(), 10, storage).unwrap();
    for (e, &len) in lengths.iter().enumerate() {
        for i in 0..len {
            let img = picture(e, i);
            w.add_frame(&[("action", &action(e, i))], &[("observation.image", &img)]).unwrap();
        }
        w.save_episode(if e % 2 == 0 { "task a" } else { "task b" }).unwrap();
    }
    w.finalize().unwrap();
}

pub fn h264() -> ImageStorage {
    ImageStorage::Video(EncodeOptions { codec: VideoCodec::H264, crf: 18, gop: 2 })
}
