//! `LeRobotWriter`: writes a LeRobot v3.0 dataset laid out as LeRobot 0.4.4 writes it
//! (`meta/info.json`, `meta/stats.json`, `meta/tasks.parquet`, `meta/episodes/chunk-000/file-000.parquet`,
//! `data/chunk-*/file-*.parquet`, `videos/<key>/chunk-*/file-*.mp4` with several episodes per file).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int64Array, RecordBatch, StringArray,
    StructArray,
};
use arrow_schema::{DataType, Field, Fields, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;
use serde_json::json;

use crate::error::{file_err, input_err, Result};
use crate::image::Image;
use crate::lerobot::info::{format_template, Feature, Features, Info};
use crate::lerobot::video::{EncodeOptions, VideoEncoder};
use crate::norm::{FeatureStats, NormStats, StreamingStats};

pub const DATA_PATH: &str = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet";
pub const VIDEO_PATH: &str = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4";

/// How visual features are stored.
#[derive(Clone, Debug)]
pub enum ImageStorage {
    /// mp4 files, several episodes per file (dtype "video").
    Video(EncodeOptions),
    /// PNG bytes inside the data parquet (dtype "image"), lossless.
    Png,
}

struct VideoFile {
    enc: VideoEncoder,
    chunk: usize,
    file: usize,
}

/// Image statistics per channel, values in [0, 1] as LeRobot records them; exact quantiles from a u8 histogram.
struct PixelStats {
    hist: [[u64; 256]; 3],
}

impl PixelStats {
    fn push(&mut self, img: &Image) {
        for px in img.data.chunks_exact(3) {
            for c in 0..3 {
                self.hist[c][px[c] as usize] += 1;
            }
        }
    }
    fn finish(&self) -> FeatureStats {
        let mut s = FeatureStats::default();
        for h in &self.hist {
            let n: u64 = h.iter().sum();
            let nf = n.max(1) as f64;
            let mean = h.iter().enumerate().map(|(v, c)| v as f64 * *c as f64).sum::<f64>() / nf / 255.0;
            let var =
                h.iter().enumerate().map(|(v, c)| (v as f64 / 255.0 - mean).powi(2) * *c as f64).sum::<f64>() / nf;
            let q = |q: f64| {
                let mut cum = 0u64;
                for (v, c) in h.iter().enumerate() {
                    cum += c;
                    if cum as f64 >= q * n as f64 && *c > 0 {
                        return v as f64 / 255.0;
                    }
                }
                1.0
            };
            s.min.push(h.iter().position(|c| *c > 0).unwrap_or(0) as f64 / 255.0);
            s.max.push(h.iter().rposition(|c| *c > 0).unwrap_or(0) as f64 / 255.0);
            s.mean.push(mean);
            s.std.push(var.sqrt());
            s.q01.push(q(0.01));
            s.q10.push(q(0.10));
            s.q50.push(q(0.50));
            s.q90.push(q(0.90));
            s.q99.push(q(0.99));
            s.count = vec![n / 1];
        }
        s
    }
}

#[derive(Default)]
struct EpisodeRow {
    index: usize,
    tasks: Vec<String>,
    length: usize,
    data: (usize, usize),
    from: usize,
    videos: BTreeMap<String, (usize, usize, f64, f64)>,
    stats: BTreeMap<String, FeatureStats>,
}

/// Writes a LeRobot v3.0 dataset: `add_frame` per step, `save_episode(task)` per episode, then `finalize`.
pub struct LeRobotWriter {
    root: PathBuf,
    info: Info,
    storage: ImageStorage,
    /// Data files roll over past this size (MB), as LeRobot's `data_files_size_in_mb`.
    pub data_file_mb: f64,
    /// Video files roll over past this size (MB), as LeRobot's `video_files_size_in_mb`.
    pub video_file_mb: f64,
    tasks: Vec<String>,
    visual: Vec<String>,
    numeric: Vec<(String, usize, bool)>,
    ep_values: BTreeMap<String, Vec<f32>>,
    ep_images: BTreeMap<String, Vec<Image>>,
    ep_len: usize,
    rows_values: BTreeMap<String, Vec<f32>>,
    rows_png: BTreeMap<String, Vec<Vec<u8>>>,
    rows_meta: Vec<[i64; 4]>,
    rows_ts: Vec<f32>,
    rows_bytes: usize,
    data_pos: (usize, usize),
    videos: BTreeMap<String, VideoFile>,
    episodes: Vec<EpisodeRow>,
    pixel_stats: BTreeMap<String, PixelStats>,
    total_frames: usize,
}

fn next_pos((chunk, file): (usize, usize), chunks_size: usize) -> (usize, usize) {
    if file + 1 >= chunks_size {
        (chunk + 1, 0)
    } else {
        (chunk, file + 1)
    }
}

impl LeRobotWriter {
    /// `features`: the user features (e.g. "observation.image" with dtype "image"/"video" and shape [H, W, 3],
    /// "action" float32 [dim], "observation.state" float32 [dim]); the index features are added as LeRobot does.
    pub fn create(root: impl AsRef<Path>, features: Features, fps: u32, storage: ImageStorage) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        if root.join("meta/info.json").exists() {
            return Err(file_err(&root, "a dataset already exists here"));
        }
        std::fs::create_dir_all(root.join("meta")).map_err(|e| file_err(&root, format!("cannot create: {e}")))?;
        let mut feats = Vec::new();
        let (mut visual, mut numeric) = (Vec::new(), Vec::new());
        for (k, f) in features.0 {
            if ["timestamp", "frame_index", "episode_index", "index", "task_index"].contains(&k.as_str()) {
                continue;
            }
            let mut f = f;
            if f.is_visual() {
                if f.shape.len() != 3 || f.shape[2] != 3 {
                    return Err(input_err(format!("feature '{k}': shape {:?}, expected [H, W, 3]", f.shape)));
                }
                f.names = json!(["height", "width", "channels"]);
                match &storage {
                    ImageStorage::Png => {
                        f.dtype = "image".into();
                        f.info = None;
                    }
                    ImageStorage::Video(o) => {
                        f.dtype = "video".into();
                        f.info = Some(json!({
                            "video.height": f.shape[0], "video.width": f.shape[1],
                            "video.codec": o.codec.lerobot_name(), "video.pix_fmt": "yuv420p",
                            "video.is_depth_map": false, "video.fps": fps, "video.channels": 3, "has_audio": false
                        }));
                    }
                }
                visual.push(k.clone());
            } else {
                if !matches!(f.dtype.as_str(), "float32" | "float64" | "int64" | "int32" | "bool") {
                    return Err(input_err(format!("feature '{k}': dtype {} not supported by the writer", f.dtype)));
                }
                numeric.push((k.clone(), f.numel(), f.dtype.starts_with("float")));
            }
            feats.push((k, f));
        }
        for (k, dt) in [
            ("timestamp", "float32"),
            ("frame_index", "int64"),
            ("episode_index", "int64"),
            ("index", "int64"),
            ("task_index", "int64"),
        ] {
            feats.push((k.to_string(), Feature { dtype: dt.into(), shape: vec![1], names: json!(null), info: None }));
        }
        let has_video = matches!(storage, ImageStorage::Video(_)) && !visual.is_empty();
        let info = Info {
            codebase_version: "v3.0".into(),
            robot_type: None,
            total_episodes: 0,
            total_frames: 0,
            total_tasks: 0,
            total_videos: None,
            total_chunks: None,
            chunks_size: 1000,
            data_files_size_in_mb: Some(100.0),
            video_files_size_in_mb: Some(200.0),
            fps: fps as f64,
            splits: BTreeMap::new(),
            data_path: DATA_PATH.into(),
            video_path: has_video.then(|| VIDEO_PATH.to_string()),
            features: Features(feats),
        };
        let pixel_stats = visual.iter().map(|k| (k.clone(), PixelStats { hist: [[0; 256]; 3] })).collect();
        Ok(Self {
            root,
            info,
            storage,
            data_file_mb: 100.0,
            video_file_mb: 200.0,
            tasks: Vec::new(),
            visual,
            numeric,
            ep_values: BTreeMap::new(),
            ep_images: BTreeMap::new(),
            ep_len: 0,
            rows_values: BTreeMap::new(),
            rows_png: BTreeMap::new(),
            rows_meta: Vec::new(),
            rows_ts: Vec::new(),
            rows_bytes: 0,
            data_pos: (0, 0),
            videos: BTreeMap::new(),
            episodes: Vec::new(),
            pixel_stats,
            total_frames: 0,
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// Append one frame to the current episode: every numeric feature's values and every visual feature's image.
    pub fn add_frame(&mut self, values: &[(&str, &[f32])], images: &[(&str, &Image)]) -> Result<()> {
        for (k, d, _) in &self.numeric {
            let v = values
                .iter()
                .find(|(n, _)| n == k)
                .ok_or_else(|| input_err(format!("add_frame: feature '{k}' missing")))?
                .1;
            if v.len() != *d {
                return Err(input_err(format!("add_frame: '{k}' has {} values, expected {d}", v.len())));
            }
            if v.iter().any(|x| !x.is_finite()) {
                return Err(input_err(format!("add_frame: '{k}' has a NaN or infinite value")));
            }
            self.ep_values.entry(k.clone()).or_default().extend_from_slice(v);
        }
        for k in &self.visual {
            let img = images
                .iter()
                .find(|(n, _)| n == k)
                .ok_or_else(|| input_err(format!("add_frame: image '{k}' missing")))?
                .1;
            let shape = &self.info.features.get(k).expect("visual feature").shape;
            if img.height != shape[0] || img.width != shape[1] {
                return Err(input_err(format!(
                    "add_frame: image '{k}' is {}x{}, expected {}x{}",
                    img.height, img.width, shape[0], shape[1]
                )));
            }
            self.ep_images.entry(k.clone()).or_default().push(img.clone());
        }
        self.ep_len += 1;
        Ok(())
    }

    /// Drop the frames added since the last `save_episode`.
    pub fn clear_episode(&mut self) {
        self.ep_values.clear();
        self.ep_images.clear();
        self.ep_len = 0;
    }

    /// Close the current episode under instruction `task`.
    pub fn save_episode(&mut self, task: &str) -> Result<()> {
        if self.ep_len == 0 {
            return Err(input_err("save_episode: the episode has no frames"));
        }
        let len = self.ep_len;
        let ep_index = self.episodes.len();
        let task_index = match self.tasks.iter().position(|t| t == task) {
            Some(i) => i,
            None => {
                self.tasks.push(task.to_string());
                self.tasks.len() - 1
            }
        };
        let fps = self.info.fps;
        let mut row = EpisodeRow {
            index: ep_index,
            tasks: vec![task.to_string()],
            length: len,
            data: self.data_pos,
            from: self.total_frames,
            ..Default::default()
        };
        for (k, d, _) in &self.numeric {
            let v = self.ep_values.remove(k).unwrap_or_default();
            let mut s = StreamingStats::new(*d);
            s.push(&v);
            let mut st = s.finish();
            st.q01.clear();
            st.q10.clear();
            st.q50.clear();
            st.q90.clear();
            st.q99.clear();
            row.stats.insert(k.clone(), st);
            self.rows_bytes += v.len() * 4;
            self.rows_values.entry(k.clone()).or_default().extend(v);
        }
        for k in self.visual.clone() {
            let frames = self.ep_images.remove(&k).unwrap_or_default();
            for f in &frames {
                self.pixel_stats.get_mut(&k).expect("pixel stats").push(f);
            }
            match &self.storage {
                ImageStorage::Png => {
                    let pngs: Vec<Vec<u8>> = frames.iter().map(Image::to_png).collect();
                    self.rows_bytes += pngs.iter().map(Vec::len).sum::<usize>();
                    self.rows_png.entry(k.clone()).or_default().extend(pngs);
                }
                ImageStorage::Video(opts) => {
                    let opts = opts.clone();
                    let roll = match self.videos.get(&k) {
                        Some(v) => v.enc.bytes() as f64 / 1e6 >= self.video_file_mb,
                        None => false,
                    };
                    if roll {
                        let old = self.videos.remove(&k).expect("checked above");
                        let pos = next_pos((old.chunk, old.file), self.info.chunks_size);
                        old.enc.finish()?;
                        self.open_video(&k, pos, &opts)?;
                    } else if !self.videos.contains_key(&k) {
                        self.open_video(&k, (0, 0), &opts)?;
                    }
                    let v = self.videos.get_mut(&k).expect("opened above");
                    let from = v.enc.frames() as f64 / fps;
                    for f in &frames {
                        v.enc.push(f)?;
                    }
                    row.videos.insert(k.clone(), (v.chunk, v.file, from, from + len as f64 / fps));
                }
            }
        }
        for i in 0..len {
            let g = (self.total_frames + i) as i64;
            self.rows_meta.push([i as i64, ep_index as i64, g, task_index as i64]);
            self.rows_ts.push((i as f64 / fps) as f32);
        }
        self.rows_bytes += len * 36;
        self.total_frames += len;
        self.episodes.push(row);
        self.ep_len = 0;
        if self.rows_bytes as f64 / 1e6 >= self.data_file_mb {
            self.flush_data()?;
        }
        Ok(())
    }

    fn open_video(&mut self, key: &str, pos: (usize, usize), opts: &EncodeOptions) -> Result<()> {
        let shape = self.info.features.get(key).expect("visual feature").shape.clone();
        let rel = format_template(VIDEO_PATH, &[("video_key", &key), ("chunk_index", &pos.0), ("file_index", &pos.1)]);
        let enc =
            VideoEncoder::create(&self.root.join(rel), shape[1] as u32, shape[0] as u32, self.info.fps as u32, opts)?;
        self.videos.insert(key.to_string(), VideoFile { enc, chunk: pos.0, file: pos.1 });
        Ok(())
    }

    fn flush_data(&mut self) -> Result<()> {
        if self.rows_meta.is_empty() {
            return Ok(());
        }
        let n = self.rows_meta.len();
        let mut fields = Vec::new();
        let mut cols: Vec<ArrayRef> = Vec::new();
        for (k, f) in self.info.features.iter() {
            let (field, col): (Field, ArrayRef) = if f.is_image() {
                let pngs = self.rows_png.remove(k).unwrap_or_default();
                let sf = Fields::from(vec![
                    Field::new("bytes", DataType::Binary, true),
                    Field::new("path", DataType::Utf8, true),
                ]);
                let bytes = BinaryArray::from(pngs.iter().map(|b| b.as_slice()).collect::<Vec<_>>());
                let paths = StringArray::from(vec![None::<&str>; n]);
                let st = StructArray::new(sf.clone(), vec![Arc::new(bytes), Arc::new(paths)], None);
                (Field::new(k, DataType::Struct(sf), true), Arc::new(st))
            } else if f.is_video() {
                continue;
            } else if let Some(j) = ["frame_index", "episode_index", "index", "task_index"].iter().position(|x| x == k)
            {
                let v: Vec<i64> = self.rows_meta.iter().map(|r| r[j]).collect();
                (Field::new(k, DataType::Int64, true), Arc::new(Int64Array::from(v)))
            } else if k == "timestamp" {
                (
                    Field::new(k, DataType::Float32, true),
                    Arc::new(Float32Array::from(std::mem::take(&mut self.rows_ts))),
                )
            } else {
                let v = self.rows_values.remove(k).unwrap_or_default();
                let (dt, arr): (DataType, ArrayRef) = match f.dtype.as_str() {
                    "float64" => (
                        DataType::Float64,
                        Arc::new(Float64Array::from(v.iter().map(|x| *x as f64).collect::<Vec<_>>())),
                    ),
                    "int64" | "int32" | "bool" => {
                        (DataType::Int64, Arc::new(Int64Array::from(v.iter().map(|x| *x as i64).collect::<Vec<_>>())))
                    }
                    _ => (DataType::Float32, Arc::new(Float32Array::from(v))),
                };
                if f.shape == [1] {
                    (Field::new(k, dt, true), arr)
                } else {
                    let item = Arc::new(Field::new("item", dt, true));
                    let d = f.numel() as i32;
                    let l = FixedSizeListArray::new(item.clone(), d, arr, None);
                    (Field::new(k, DataType::FixedSizeList(item, d), true), Arc::new(l))
                }
            };
            fields.push(field);
            cols.push(col);
        }
        let rel = format_template(DATA_PATH, &[("chunk_index", &self.data_pos.0), ("file_index", &self.data_pos.1)]);
        write_parquet(&self.root.join(rel), Arc::new(Schema::new(fields)), cols)?;
        self.rows_meta.clear();
        self.rows_ts.clear();
        self.rows_bytes = 0;
        self.data_pos = next_pos(self.data_pos, self.info.chunks_size);
        Ok(())
    }

    /// Write the remaining data, close the videos, and write tasks, episodes, info.json and stats.json.
    pub fn finalize(mut self) -> Result<PathBuf> {
        if self.ep_len > 0 {
            return Err(input_err("finalize: the last episode was not saved (call save_episode or clear_episode)"));
        }
        self.flush_data()?;
        for (_, v) in std::mem::take(&mut self.videos) {
            v.enc.finish()?;
        }
        self.write_tasks()?;
        self.write_episodes()?;
        self.info.total_episodes = self.episodes.len();
        self.info.total_frames = self.total_frames;
        self.info.total_tasks = self.tasks.len();
        self.info.splits = BTreeMap::from([("train".to_string(), format!("0:{}", self.episodes.len()))]);
        let info_path = self.root.join("meta/info.json");
        let text = serde_json::to_string_pretty(&self.info).map_err(|e| file_err(&info_path, e))?;
        std::fs::write(&info_path, text).map_err(|e| file_err(&info_path, format!("cannot write: {e}")))?;
        let mut stats = crate::lerobot::stats::compute(&self.root)?;
        for (k, p) in &self.pixel_stats {
            stats.features.insert(k.clone(), p.finish());
        }
        write_stats(&stats, &self.info, &self.root.join("meta/stats.json"))?;
        Ok(self.root)
    }

    fn write_tasks(&self) -> Result<()> {
        let path = self.root.join("meta/tasks.parquet");
        let idx = Int64Array::from((0..self.tasks.len() as i64).collect::<Vec<_>>());
        let names = StringArray::from(self.tasks.clone());
        let pandas = json!({
            "index_columns": ["task"],
            "column_indexes": [{"name": null, "field_name": null, "pandas_type": "unicode", "numpy_type": "object", "metadata": {"encoding": "UTF-8"}}],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null}
            ],
            "creator": {"library": "pyarrow", "version": "21.0.0"},
            "pandas_version": "2.3.3"
        });
        let schema = Schema::new(vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ])
        .with_metadata([("pandas".to_string(), pandas.to_string())].into());
        write_parquet(&path, Arc::new(schema), vec![Arc::new(idx), Arc::new(names)])
    }

    fn write_episodes(&self) -> Result<()> {
        let path = self.root.join("meta/episodes/chunk-000/file-000.parquet");
        let e = &self.episodes;
        let i64col = |f: &dyn Fn(&EpisodeRow) -> i64| -> ArrayRef {
            Arc::new(Int64Array::from(e.iter().map(f).collect::<Vec<_>>()))
        };
        let mut fields = vec![Field::new("episode_index", DataType::Int64, true)];
        let mut cols = vec![i64col(&|r| r.index as i64)];
        let mut tb = ListBuilder::new(StringBuilder::new());
        for r in e {
            for t in &r.tasks {
                tb.values().append_value(t);
            }
            tb.append(true);
        }
        let tasks = tb.finish();
        fields.push(Field::new("tasks", tasks.data_type().clone(), true));
        cols.push(Arc::new(tasks));
        fields.push(Field::new("length", DataType::Int64, true));
        cols.push(i64col(&|r| r.length as i64));
        for (name, f) in [
            ("data/chunk_index", &(|r: &EpisodeRow| r.data.0 as i64) as &dyn Fn(&EpisodeRow) -> i64),
            ("data/file_index", &|r: &EpisodeRow| r.data.1 as i64),
            ("dataset_from_index", &|r: &EpisodeRow| r.from as i64),
            ("dataset_to_index", &|r: &EpisodeRow| (r.from + r.length) as i64),
        ] {
            fields.push(Field::new(name, DataType::Int64, true));
            cols.push(i64col(f));
        }
        if matches!(self.storage, ImageStorage::Video(_)) {
            for k in &self.visual {
                let g = |r: &EpisodeRow| r.videos.get(k).copied().unwrap_or_default();
                fields.push(Field::new(format!("videos/{k}/chunk_index"), DataType::Int64, true));
                cols.push(i64col(&|r| g(r).0 as i64));
                fields.push(Field::new(format!("videos/{k}/file_index"), DataType::Int64, true));
                cols.push(i64col(&|r| g(r).1 as i64));
                fields.push(Field::new(format!("videos/{k}/from_timestamp"), DataType::Float64, true));
                cols.push(Arc::new(Float64Array::from(e.iter().map(|r| g(r).2).collect::<Vec<_>>())));
                fields.push(Field::new(format!("videos/{k}/to_timestamp"), DataType::Float64, true));
                cols.push(Arc::new(Float64Array::from(e.iter().map(|r| g(r).3).collect::<Vec<_>>())));
            }
        }
        for (k, _, _) in &self.numeric {
            for stat in ["min", "max", "mean", "std", "count"] {
                let mut lb = ListBuilder::new(arrow_array::builder::Float64Builder::new());
                for r in e {
                    let s = &r.stats[k];
                    match stat {
                        "min" => lb.values().append_slice(&s.min),
                        "max" => lb.values().append_slice(&s.max),
                        "mean" => lb.values().append_slice(&s.mean),
                        "std" => lb.values().append_slice(&s.std),
                        _ => lb.values().append_slice(&s.count.iter().map(|c| *c as f64).collect::<Vec<_>>()),
                    }
                    lb.append(true);
                }
                let a = lb.finish();
                fields.push(Field::new(format!("stats/{k}/{stat}"), a.data_type().clone(), true));
                cols.push(Arc::new(a));
            }
        }
        fields.push(Field::new("meta/episodes/chunk_index", DataType::Int64, true));
        cols.push(i64col(&|_| 0));
        fields.push(Field::new("meta/episodes/file_index", DataType::Int64, true));
        cols.push(i64col(&|_| 0));
        write_parquet(&path, Arc::new(Schema::new(fields)), cols)
    }
}

/// Write `stats` as LeRobot's stats.json: visual features' per-channel stats as [3, 1, 1] nested lists.
pub fn write_stats(stats: &NormStats, info: &Info, path: &Path) -> Result<()> {
    let mut out = serde_json::Map::new();
    for (k, s) in &stats.features {
        let visual = info.features.get(k).is_some_and(|f| f.is_visual());
        let wrap = |v: &Vec<f64>| {
            if visual {
                json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
            } else {
                json!(v)
            }
        };
        let mut m = serde_json::Map::new();
        for (n, v) in [("min", &s.min), ("max", &s.max), ("mean", &s.mean), ("std", &s.std)] {
            m.insert(n.into(), wrap(v));
        }
        m.insert("count".into(), json!(s.count));
        for (n, v) in [("q01", &s.q01), ("q10", &s.q10), ("q50", &s.q50), ("q90", &s.q90), ("q99", &s.q99)] {
            if !v.is_empty() {
                m.insert(n.into(), wrap(v));
            }
        }
        out.insert(k.clone(), serde_json::Value::Object(m));
    }
    let text = serde_json::to_string_pretty(&out).map_err(|e| file_err(path, e))?;
    std::fs::write(path, text).map_err(|e| file_err(path, format!("cannot write: {e}")))
}

pub(crate) fn write_parquet(path: &Path, schema: Arc<Schema>, cols: Vec<ArrayRef>) -> Result<()> {
    if let Some(d) = path.parent() {
        std::fs::create_dir_all(d).map_err(|e| file_err(d, format!("cannot create directory: {e}")))?;
    }
    let batch = RecordBatch::try_new(schema.clone(), cols).map_err(|e| file_err(path, format!("bad columns: {e}")))?;
    let f = std::fs::File::create(path).map_err(|e| file_err(path, format!("cannot create: {e}")))?;
    let props = WriterProperties::builder().set_compression(Compression::SNAPPY).build();
    let mut w = ArrowWriter::try_new(f, schema, Some(props)).map_err(|e| file_err(path, e))?;
    w.write(&batch).map_err(|e| file_err(path, format!("cannot write: {e}")))?;
    w.close().map_err(|e| file_err(path, format!("cannot write: {e}")))?;
    Ok(())
}
