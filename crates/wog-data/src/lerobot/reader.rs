//! `LeRobotDataset`: a LeRobot v3.0 (or v2.1) dataset opened from disk.
//!
//! Numeric per-frame features (actions, states, indices, timestamps) are loaded into memory at open (they are
//! small next to the video); frames are decoded on demand, a whole episode at a time, and kept in a shared LRU
//! cache bounded in bytes.

use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use crate::error::{file_err, input_err, Result};
use crate::image::Image;
use crate::lerobot::info::{format_template, Info};
use crate::lerobot::{pq, video};
use crate::norm::NormStats;

/// Where an episode's frames of one video feature live.
#[derive(Clone, Debug, PartialEq)]
pub struct VideoSegment {
    pub path: PathBuf,
    pub chunk_index: usize,
    pub file_index: usize,
    /// Seconds into the file of the episode's first frame.
    pub from_timestamp: f64,
    pub to_timestamp: f64,
}

/// One episode's metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct EpisodeMeta {
    pub index: usize,
    pub length: usize,
    pub tasks: Vec<String>,
    /// Global frame range [from, to) (the `index` column).
    pub from: usize,
    pub to: usize,
    pub data_file: PathBuf,
    pub videos: BTreeMap<String, VideoSegment>,
}

/// A numeric feature for every frame, row-major [total_frames, dim].
#[derive(Clone, Debug)]
pub struct Column {
    pub dim: usize,
    pub data: Vec<f32>,
}

impl Column {
    /// [dim] values of global frame `i`.
    pub fn row(&self, i: usize) -> &[f32] {
        &self.data[i * self.dim..(i + 1) * self.dim]
    }
    /// [to - from, dim] values.
    pub fn rows(&self, from: usize, to: usize) -> &[f32] {
        &self.data[from * self.dim..to * self.dim]
    }
}

struct FrameCache {
    budget: usize,
    used: usize,
    order: VecDeque<(usize, String)>,
    map: BTreeMap<(usize, String), Arc<Vec<Image>>>,
}

impl FrameCache {
    fn get(&mut self, k: &(usize, String)) -> Option<Arc<Vec<Image>>> {
        let v = self.map.get(k).cloned()?;
        if let Some(p) = self.order.iter().position(|x| x == k) {
            let k = self.order.remove(p).expect("position is valid");
            self.order.push_back(k);
        }
        Some(v)
    }
    fn put(&mut self, k: (usize, String), v: Arc<Vec<Image>>) {
        let size: usize = v.iter().map(|i| i.data.len()).sum();
        if size > self.budget || self.map.contains_key(&k) {
            return;
        }
        while self.used + size > self.budget {
            let Some(old) = self.order.pop_front() else { break };
            if let Some(o) = self.map.remove(&old) {
                self.used -= o.iter().map(|i| i.data.len()).sum::<usize>();
            }
        }
        self.used += size;
        self.order.push_back(k.clone());
        self.map.insert(k, v);
    }
}

/// A LeRobot dataset on disk.
pub struct LeRobotDataset {
    root: PathBuf,
    info: Info,
    tasks: Vec<String>,
    episodes: Vec<EpisodeMeta>,
    columns: BTreeMap<String, Column>,
    stats: Option<NormStats>,
    cache: Mutex<FrameCache>,
}

const INDEX_COLS: [&str; 5] = ["timestamp", "frame_index", "episode_index", "index", "task_index"];

impl LeRobotDataset {
    /// Open a dataset root (the folder holding `meta/info.json`). Frames decoded are cached up to 512 MiB.
    pub fn open(root: impl AsRef<Path>) -> Result<Self> {
        Self::open_with_cache(root, 512 << 20)
    }

    pub fn open_with_cache(root: impl AsRef<Path>, cache_bytes: usize) -> Result<Self> {
        let root = root.as_ref().to_path_buf();
        let info_path = root.join("meta/info.json");
        if !info_path.exists() {
            return Err(file_err(&info_path, "missing: not a LeRobot dataset root"));
        }
        let info = Info::load(&info_path)?;
        let (major, _) = info.version();
        let (tasks, episodes) = match major {
            3 => load_meta_v3(&root, &info)?,
            2 => load_meta_v2(&root, &info)?,
            _ => {
                return Err(file_err(
                    &info_path,
                    format!("codebase_version {} is not supported (v2.1 or v3.0)", info.codebase_version),
                ))
            }
        };
        if episodes.len() != info.total_episodes {
            return Err(file_err(
                &info_path,
                format!("total_episodes is {}, the episodes metadata lists {}", info.total_episodes, episodes.len()),
            ));
        }
        let columns = load_data(&root, &info, &episodes)?;
        let stats_path = root.join("meta/stats.json");
        let stats = if stats_path.exists() { Some(NormStats::load(&stats_path)?) } else { None };
        Ok(Self {
            root,
            info,
            tasks,
            episodes,
            columns,
            stats,
            cache: Mutex::new(FrameCache {
                budget: cache_bytes,
                used: 0,
                order: VecDeque::new(),
                map: BTreeMap::new(),
            }),
        })
    }

    pub fn root(&self) -> &Path {
        &self.root
    }
    pub fn info(&self) -> &Info {
        &self.info
    }
    pub fn fps(&self) -> f64 {
        self.info.fps
    }
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }
    pub fn num_frames(&self) -> usize {
        self.episodes.last().map_or(0, |e| e.to)
    }
    pub fn episode(&self, i: usize) -> &EpisodeMeta {
        &self.episodes[i]
    }
    pub fn episodes(&self) -> &[EpisodeMeta] {
        &self.episodes
    }
    /// Task strings by task_index.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }
    /// `meta/stats.json`, if present (with the features [`LeRobotDataset::recompute_stats`] replaced).
    pub fn stats(&self) -> Option<&NormStats> {
        self.stats.as_ref()
    }

    /// Replaces the statistics of the numeric features `keys` by exact ones over every frame of this dataset
    /// (Welford mean/std, min/max, quantiles from `StreamingStats`' histogram: the same as `wog dataset stats`).
    ///
    /// Why: LeRobot's `meta/stats.json` quantiles are count-weighted *averages of per-episode quantiles*
    /// (`aggregate_stats`), not quantiles of the data. For a feature whose episodes differ (a gripper that is
    /// open in some episodes' first percent and closed in others', positions that vary between layouts) the
    /// average lands far inside the data: on the Meta-World demos the gripper's q01 / q99 were 0.43 / 0.56 for
    /// values in {-1, 1}, so `bounds_q99` normalisation clipped every gripper command (issue 12). Trainers
    /// normalise with these instead, as openpi computes its own norm stats.
    pub fn recompute_stats(&mut self, keys: &[&str]) -> Result<()> {
        let mut stats = self.stats.clone().unwrap_or_default();
        for &k in keys {
            let col = self.columns.get(k).ok_or_else(|| {
                file_err(self.root.join("meta/info.json"), format!("no numeric feature '{k}' to compute statistics of"))
            })?;
            let mut st = crate::norm::StreamingStats::new(col.dim);
            st.push(&col.data);
            st.push_quantile(&col.data);
            stats.features.insert(k.to_string(), st.finish());
        }
        self.stats = Some(stats);
        Ok(())
    }
    /// A numeric feature for all frames.
    pub fn column(&self, key: &str) -> Option<&Column> {
        self.columns.get(key)
    }
    pub fn column_names(&self) -> impl Iterator<Item = &String> {
        self.columns.keys().filter(|k| !k.starts_with("__"))
    }

    fn col(&self, key: &str) -> Result<&Column> {
        self.columns.get(key).ok_or_else(|| {
            file_err(self.root.join("meta/info.json"), format!("no numeric feature '{key}' in this dataset"))
        })
    }

    /// [length, dim] values of `key` for episode `ep`.
    pub fn episode_values(&self, ep: usize, key: &str) -> Result<&[f32]> {
        let e = self.ep(ep)?;
        Ok(self.col(key)?.rows(e.from, e.to))
    }

    /// The instruction of frame `idx` of episode `ep` (its task_index), else the episode's first task.
    pub fn instruction(&self, ep: usize, idx: usize) -> Result<&str> {
        let e = self.ep(ep)?;
        if let Some(c) = self.columns.get("task_index") {
            let t = c.row(e.from + idx.min(e.length.saturating_sub(1)))[0];
            if t >= 0.0 && (t as usize) < self.tasks.len() {
                return Ok(&self.tasks[t as usize]);
            }
        }
        e.tasks.first().map(String::as_str).ok_or_else(|| input_err(format!("episode {ep} has no task")))
    }

    fn ep(&self, ep: usize) -> Result<&EpisodeMeta> {
        self.episodes.get(ep).ok_or_else(|| {
            input_err(format!("{}: episode {ep} out of range (0..{})", self.root.display(), self.episodes.len()))
        })
    }

    /// Visual feature keys (video and image), in info.json order.
    pub fn camera_keys(&self) -> Vec<String> {
        self.info.features.iter().filter(|(_, f)| f.is_visual()).map(|(k, _)| k.clone()).collect()
    }

    /// Every frame of episode `ep` for visual feature `key`, decoded once and cached.
    pub fn episode_frames(&self, ep: usize, key: &str) -> Result<Arc<Vec<Image>>> {
        let ck = (ep, key.to_string());
        if let Some(v) = self.cache.lock().map_err(|_| input_err("frame cache poisoned"))?.get(&ck) {
            return Ok(v);
        }
        let frames = Arc::new(self.decode(ep, key, None)?);
        self.cache.lock().map_err(|_| input_err("frame cache poisoned"))?.put(ck, frames.clone());
        Ok(frames)
    }

    /// Frames `indices` (ascending, within the episode) of feature `key`, decoded by seeking (no caching).
    pub fn frames_at(&self, ep: usize, key: &str, indices: &[usize]) -> Result<Vec<Image>> {
        self.decode(ep, key, Some(indices))
    }

    /// Frames `indices` (any order, repeats allowed) of episode `ep`, in that order: from the frame cache when
    /// the episode is there or fits the cache (then decoded whole once), else decoded by seeking to just these
    /// frames (a cache of 0 bytes: a sample then decodes its 5 frames, not its whole episode).
    pub fn frames_for(&self, ep: usize, key: &str, indices: &[usize]) -> Result<Vec<Image>> {
        let e = self.ep(ep)?;
        let frame_bytes: usize = self.info.features.get(key).map_or(1, |f| f.shape.iter().product());
        let (cached, fits) = {
            let mut c = self.cache.lock().map_err(|_| input_err("frame cache poisoned"))?;
            (c.get(&(ep, key.to_string())), c.budget > 0 && e.length * frame_bytes <= c.budget)
        };
        let frames = match cached {
            Some(v) => v,
            None if fits => self.episode_frames(ep, key)?,
            None => {
                let mut uniq = indices.to_vec();
                uniq.sort_unstable();
                uniq.dedup();
                let got = self.frames_at(ep, key, &uniq)?;
                return Ok(indices.iter().map(|i| got[uniq.binary_search(i).expect("in uniq")].clone()).collect());
            }
        };
        indices
            .iter()
            .map(|&i| {
                frames.get(i).cloned().ok_or_else(|| {
                    input_err(format!("{}: frame {i} out of range for episode {ep}", self.root.display()))
                })
            })
            .collect()
    }

    /// One frame.
    pub fn frame(&self, ep: usize, idx: usize, key: &str) -> Result<Image> {
        let frames = self.episode_frames(ep, key)?;
        frames.get(idx).cloned().ok_or_else(|| {
            input_err(format!(
                "{}: frame {idx} out of range for episode {ep} ({} frames)",
                self.root.display(),
                frames.len()
            ))
        })
    }

    fn decode(&self, ep: usize, key: &str, indices: Option<&[usize]>) -> Result<Vec<Image>> {
        let e = self.ep(ep)?;
        let feat = self
            .info
            .features
            .get(key)
            .ok_or_else(|| file_err(self.root.join("meta/info.json"), format!("no feature '{key}'")))?;
        let all: Vec<usize> = (0..e.length).collect();
        let idx = indices.unwrap_or(&all);
        if let Some(&bad) = idx.iter().find(|&&i| i >= e.length) {
            return Err(input_err(format!("frame {bad} out of range for episode {ep} ({} frames)", e.length)));
        }
        if feat.is_image() {
            let (start, _) = row_in_file(e, &self.columns)?;
            let batches = pq::read(&e.data_file, Some(&[key]), Some((start, e.length)))?;
            let bytes = pq::image_bytes_column(&batches, &e.data_file, key)?;
            return idx
                .iter()
                .map(|&i| {
                    Image::decode(&bytes[i])
                        .map_err(|m| file_err(&e.data_file, format!("'{key}' episode {ep} frame {i}: {m}")))
                })
                .collect();
        }
        if !feat.is_video() {
            return Err(input_err(format!("feature '{key}' is {}, not video or image", feat.dtype)));
        }
        let seg = e.videos.get(key).ok_or_else(|| input_err(format!("episode {ep} has no video for '{key}'")))?;
        let ts = self.col("timestamp")?.rows(e.from, e.to);
        let wanted: Vec<f64> = idx.iter().map(|&i| seg.from_timestamp + ts[i] as f64).collect();
        let tol = 0.5 / self.info.fps - 1e-6;
        video::decode_at(&seg.path, &wanted, tol)
    }
}

/// Row offset of the episode's first frame inside its data file.
fn row_in_file(e: &EpisodeMeta, columns: &BTreeMap<String, Column>) -> Result<(usize, usize)> {
    let c = columns.get("__file_row").ok_or_else(|| input_err("internal: file rows not loaded"))?;
    Ok((c.row(e.from)[0] as usize, e.length))
}

fn load_meta_v3(root: &Path, info: &Info) -> Result<(Vec<String>, Vec<EpisodeMeta>)> {
    let tpath = root.join("meta/tasks.parquet");
    let tb = pq::read(&tpath, None, None)?;
    let names = tb.first().map(|b| b.schema().fields().iter().map(|f| f.name().clone()).collect::<Vec<_>>());
    let names = names.unwrap_or_default();
    let tidx = pq::i64_column(&tb, &tpath, "task_index")?;
    let tcol = ["task", "__index_level_0__"]
        .iter()
        .find(|c| names.iter().any(|n| n == *c))
        .ok_or_else(|| file_err(&tpath, "missing column 'task' (or a pandas index of task strings)"))?;
    let tstr = pq::string_column(&tb, &tpath, tcol)?;
    let mut tasks = vec![String::new(); tidx.len()];
    for (i, s) in tidx.iter().zip(tstr) {
        let i = *i as usize;
        if i >= tasks.len() {
            return Err(file_err(&tpath, format!("task_index {i} out of range ({} tasks)", tasks.len())));
        }
        tasks[i] = s;
    }
    let edir = root.join("meta/episodes");
    let mut files = Vec::new();
    collect_parquet(&edir, &mut files)?;
    if files.is_empty() {
        return Err(file_err(&edir, "no episode metadata parquet files"));
    }
    files.sort();
    let vkeys = info.features.video_keys();
    let vpath = info.video_path.clone().unwrap_or_default();
    let mut eps = Vec::new();
    for f in &files {
        let mut cols: Vec<String> = ["episode_index", "tasks", "length", "data/chunk_index", "data/file_index"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        cols.extend(["dataset_from_index", "dataset_to_index"].iter().map(|s| s.to_string()));
        for k in &vkeys {
            for s in ["chunk_index", "file_index", "from_timestamp", "to_timestamp"] {
                cols.push(format!("videos/{k}/{s}"));
            }
        }
        let refs: Vec<&str> = cols.iter().map(String::as_str).collect();
        let b = pq::read(f, Some(&refs), None)?;
        let ei = pq::i64_column(&b, f, "episode_index")?;
        let tk = pq::string_list_column(&b, f, "tasks")?;
        let len = pq::i64_column(&b, f, "length")?;
        let dc = pq::i64_column(&b, f, "data/chunk_index")?;
        let df = pq::i64_column(&b, f, "data/file_index")?;
        let from = pq::i64_column(&b, f, "dataset_from_index")?;
        let to = pq::i64_column(&b, f, "dataset_to_index")?;
        let mut vids = Vec::new();
        for k in &vkeys {
            let c = pq::i64_column(&b, f, &format!("videos/{k}/chunk_index"))?;
            let fi = pq::i64_column(&b, f, &format!("videos/{k}/file_index"))?;
            let t0 = pq::f64_column(&b, f, &format!("videos/{k}/from_timestamp"), 1)?;
            let t1 = pq::f64_column(&b, f, &format!("videos/{k}/to_timestamp"), 1)?;
            vids.push((k.clone(), c, fi, t0, t1));
        }
        for r in 0..ei.len() {
            let data_file = root.join(format_template(
                &info.data_path,
                &[("chunk_index", &dc[r]), ("file_index", &df[r]), ("episode_chunk", &dc[r])],
            ));
            let mut videos = BTreeMap::new();
            for (k, c, fi, t0, t1) in &vids {
                let p = format_template(&vpath, &[("video_key", k), ("chunk_index", &c[r]), ("file_index", &fi[r])]);
                videos.insert(
                    k.clone(),
                    VideoSegment {
                        path: root.join(p),
                        chunk_index: c[r] as usize,
                        file_index: fi[r] as usize,
                        from_timestamp: t0[r],
                        to_timestamp: t1[r],
                    },
                );
            }
            if to[r] - from[r] != len[r] {
                return Err(file_err(f, format!("episode {}: dataset_to_index - dataset_from_index != length", ei[r])));
            }
            eps.push(EpisodeMeta {
                index: ei[r] as usize,
                length: len[r] as usize,
                tasks: tk[r].clone(),
                from: from[r] as usize,
                to: to[r] as usize,
                data_file,
                videos,
            });
        }
    }
    eps.sort_by_key(|e| e.index);
    for (i, e) in eps.iter().enumerate() {
        if e.index != i {
            return Err(file_err(&edir, format!("episode indices are not 0..{}: found {} at {i}", eps.len(), e.index)));
        }
    }
    Ok((tasks, eps))
}

fn collect_parquet(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    let rd = std::fs::read_dir(dir).map_err(|e| file_err(dir, format!("cannot list: {e}")))?;
    for ent in rd.flatten() {
        let p = ent.path();
        if p.is_dir() {
            collect_parquet(&p, out)?;
        } else if p.extension().is_some_and(|x| x == "parquet") {
            out.push(p);
        }
    }
    Ok(())
}

fn read_jsonl(path: &Path) -> Result<Vec<serde_json::Value>> {
    let text = std::fs::read_to_string(path).map_err(|e| file_err(path, format!("cannot read: {e}")))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| serde_json::from_str(l).map_err(|e| file_err(path, format!("line {}: {e}", i + 1))))
        .collect()
}

fn load_meta_v2(root: &Path, info: &Info) -> Result<(Vec<String>, Vec<EpisodeMeta>)> {
    let tpath = root.join("meta/tasks.jsonl");
    let mut tasks = Vec::new();
    for v in read_jsonl(&tpath)? {
        let i = v["task_index"].as_u64().ok_or_else(|| file_err(&tpath, "task_index missing"))? as usize;
        let s = v["task"].as_str().ok_or_else(|| file_err(&tpath, "task missing"))?.to_string();
        if tasks.len() <= i {
            tasks.resize(i + 1, String::new());
        }
        tasks[i] = s;
    }
    let epath = root.join("meta/episodes.jsonl");
    let mut eps = Vec::new();
    let mut from = 0;
    let vkeys = info.features.video_keys();
    let vpath = info.video_path.clone().unwrap_or_default();
    for v in read_jsonl(&epath)? {
        let index = v["episode_index"].as_u64().ok_or_else(|| file_err(&epath, "episode_index missing"))? as usize;
        let length = v["length"].as_u64().ok_or_else(|| file_err(&epath, "length missing"))? as usize;
        let tasks_ep: Vec<String> = v["tasks"]
            .as_array()
            .map(|a| a.iter().filter_map(|t| t.as_str().map(str::to_string)).collect())
            .unwrap_or_default();
        let chunk = index / info.chunks_size.max(1);
        let data_file =
            root.join(format_template(&info.data_path, &[("episode_chunk", &chunk), ("episode_index", &index)]));
        let mut videos = BTreeMap::new();
        for k in &vkeys {
            let p = format_template(&vpath, &[("episode_chunk", &chunk), ("video_key", k), ("episode_index", &index)]);
            let seg = VideoSegment {
                path: root.join(p),
                chunk_index: chunk,
                file_index: index,
                from_timestamp: 0.0,
                to_timestamp: length as f64 / info.fps,
            };
            videos.insert(k.clone(), seg);
        }
        eps.push(EpisodeMeta { index, length, tasks: tasks_ep, from, to: from + length, data_file, videos });
        from += length;
    }
    eps.sort_by_key(|e| e.index);
    Ok((tasks, eps))
}

/// Load every numeric feature of every data file, in global frame order, checking columns, indices and NaNs.
fn load_data(root: &Path, info: &Info, eps: &[EpisodeMeta]) -> Result<BTreeMap<String, Column>> {
    let total = eps.last().map_or(0, |e| e.to);
    let mut files: Vec<&PathBuf> = Vec::new();
    for e in eps {
        if files.last() != Some(&&e.data_file) && !files.contains(&&e.data_file) {
            files.push(&e.data_file);
        }
    }
    let numeric: Vec<(String, usize, bool)> = info
        .features
        .iter()
        .filter(|(_, f)| !f.is_visual() && f.dtype != "string")
        .map(|(k, f)| (k.clone(), f.numel(), f.dtype.starts_with("float")))
        .collect();
    for need in ["index", "timestamp", "episode_index", "frame_index"] {
        if !numeric.iter().any(|(k, _, _)| k == need) {
            return Err(file_err(root.join("meta/info.json"), format!("features lack '{need}'")));
        }
    }
    let mut cols: BTreeMap<String, Column> =
        numeric.iter().map(|(k, d, _)| (k.clone(), Column { dim: *d, data: vec![0.0; total * d] })).collect();
    let mut file_row = vec![0f32; total];
    let mut seen = vec![false; total];
    for f in files {
        let names: Vec<&str> = numeric.iter().map(|(k, _, _)| k.as_str()).collect();
        let b = pq::read(f, Some(&names), None)?;
        let index = pq::i64_column(&b, f, "index")?;
        for (r, &g) in index.iter().enumerate() {
            if g < 0 || g as usize >= total || seen[g as usize] {
                return Err(file_err(f, format!("row {r}: index {g} is out of range 0..{total} or repeated")));
            }
            seen[g as usize] = true;
            file_row[g as usize] = r as f32;
        }
        for (k, d, is_float) in &numeric {
            let v = pq::f64_column(&b, f, k, *d)?;
            if *is_float {
                if let Some(p) = v.iter().position(|x| !x.is_finite()) {
                    let r = p / d;
                    return Err(file_err(f, format!("non-finite value (NaN/inf) in column '{k}' at row {r}")));
                }
            }
            let c = cols.get_mut(k).expect("column allocated above");
            for (r, &g) in index.iter().enumerate() {
                let g = g as usize;
                for j in 0..*d {
                    c.data[g * d + j] = v[r * d + j] as f32;
                }
            }
        }
    }
    if let Some(missing) = seen.iter().position(|s| !s) {
        return Err(file_err(root.join("data"), format!("frame index {missing} is in no data file")));
    }
    for k in INDEX_COLS {
        if k != "task_index" && !cols.contains_key(k) {
            return Err(file_err(root.join("meta/info.json"), format!("features lack '{k}'")));
        }
    }
    // Each episode's rows must be its own frames 0..length.
    let epi = &cols["episode_index"];
    let fi = &cols["frame_index"];
    for e in eps {
        for (k, g) in (e.from..e.to).enumerate() {
            if epi.row(g)[0] as usize != e.index || fi.row(g)[0] as usize != k {
                return Err(file_err(
                    &e.data_file,
                    format!(
                        "index {g}: episode_index {} frame_index {}, expected episode {} frame {k}",
                        epi.row(g)[0],
                        fi.row(g)[0],
                        e.index
                    ),
                ));
            }
        }
    }
    cols.insert("__file_row".to_string(), Column { dim: 1, data: file_row });
    Ok(cols)
}
