//! `meta/info.json`: the dataset's version, sizes, path templates and features (in file order).

use std::collections::BTreeMap;
use std::path::Path;

use serde::de::{MapAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserialize, Deserializer, Serialize, Serializer};
use serde_json::Value;

use crate::error::{file_err, Result};

/// One entry of `info.json`'s `features`.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Feature {
    /// "video", "image", "float32", "float64", "int64", "bool", "string", ...
    pub dtype: String,
    /// e.g. [H, W, 3] for images and videos, [dim] for vectors, [1] for scalars.
    pub shape: Vec<usize>,
    #[serde(default)]
    pub names: Value,
    /// Video features: {"video.fps", "video.codec", "video.pix_fmt", ...}.
    #[serde(default, skip_serializing_if = "Option::is_none", alias = "video_info")]
    pub info: Option<Value>,
}

impl Feature {
    pub fn is_video(&self) -> bool {
        self.dtype == "video"
    }
    pub fn is_image(&self) -> bool {
        self.dtype == "image"
    }
    pub fn is_visual(&self) -> bool {
        self.is_video() || self.is_image()
    }
    /// Number of scalars per frame (product of shape).
    pub fn numel(&self) -> usize {
        self.shape.iter().product::<usize>().max(1)
    }
    /// The video codec from `info["video.codec"]`, if recorded.
    pub fn codec(&self) -> Option<String> {
        self.info.as_ref()?.get("video.codec")?.as_str().map(str::to_string)
    }
}

/// Features in the order `info.json` lists them.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Features(pub Vec<(String, Feature)>);

impl Features {
    pub fn get(&self, key: &str) -> Option<&Feature> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, f)| f)
    }
    pub fn iter(&self) -> impl Iterator<Item = (&String, &Feature)> {
        self.0.iter().map(|(k, f)| (k, f))
    }
    pub fn video_keys(&self) -> Vec<String> {
        self.iter().filter(|(_, f)| f.is_video()).map(|(k, _)| k.clone()).collect()
    }
    pub fn image_keys(&self) -> Vec<String> {
        self.iter().filter(|(_, f)| f.is_image()).map(|(k, _)| k.clone()).collect()
    }
}

impl Serialize for Features {
    fn serialize<S: Serializer>(&self, s: S) -> std::result::Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<'de> Deserialize<'de> for Features {
    fn deserialize<D: Deserializer<'de>>(d: D) -> std::result::Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Features;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a map of feature name to {dtype, shape, names}")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut a: A) -> std::result::Result<Features, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = a.next_entry::<String, Feature>()? {
                    out.push((k, v));
                }
                Ok(Features(out))
            }
        }
        d.deserialize_map(V)
    }
}

fn default_chunks_size() -> usize {
    1000
}

/// `meta/info.json` (LeRobot v3.0 fields; v2.1's extra fields are optional).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Info {
    pub codebase_version: String,
    #[serde(default)]
    pub robot_type: Option<String>,
    pub total_episodes: usize,
    pub total_frames: usize,
    #[serde(default)]
    pub total_tasks: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_videos: Option<usize>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub total_chunks: Option<usize>,
    #[serde(default = "default_chunks_size")]
    pub chunks_size: usize,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub data_files_size_in_mb: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub video_files_size_in_mb: Option<f64>,
    pub fps: f64,
    #[serde(default)]
    pub splits: BTreeMap<String, String>,
    pub data_path: String,
    #[serde(default)]
    pub video_path: Option<String>,
    pub features: Features,
}

impl Info {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
        let info: Info =
            serde_json::from_str(&text).map_err(|e| file_err(path, format!("not a LeRobot info.json: {e}")))?;
        if !(info.fps > 0.0) {
            return Err(file_err(path, format!("fps must be > 0, got {}", info.fps)));
        }
        Ok(info)
    }

    /// "v3.0" -> (3, 0).
    pub fn version(&self) -> (u32, u32) {
        let v = self.codebase_version.trim_start_matches('v');
        let mut it = v.split('.').map(|p| p.parse::<u32>().unwrap_or(0));
        (it.next().unwrap_or(0), it.next().unwrap_or(0))
    }
}

/// Fill a LeRobot path template such as `data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet`.
/// Supports `{name}` and `{name:0Nd}` with integer or string values.
pub fn format_template(template: &str, vars: &[(&str, &dyn std::fmt::Display)]) -> String {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let Some(close) = rest[open..].find('}') else {
            out.push_str(&rest[open..]);
            return out;
        };
        let spec = &rest[open + 1..open + close];
        let (name, fmt) = spec.split_once(':').unwrap_or((spec, ""));
        match vars.iter().find(|(n, _)| *n == name) {
            Some((_, v)) => {
                let s = v.to_string();
                let width: usize = fmt.trim_start_matches('0').trim_end_matches('d').parse().unwrap_or(0);
                if s.len() < width && fmt.starts_with('0') {
                    out.push_str(&"0".repeat(width - s.len()));
                }
                out.push_str(&s);
            }
            None => out.push_str(&rest[open..open + close + 1]),
        }
        rest = &rest[open + close + 1..];
    }
    out.push_str(rest);
    out
}
