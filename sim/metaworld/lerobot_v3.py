"""A LeRobot v3.0 dataset writer (pyarrow/pandas + PyAV), laid out as LeRobot 0.4.4 writes it.

    meta/info.json                                   codebase_version "v3.0", fps, features, paths
    meta/stats.json                                  per-feature min/max/mean/std/count/q01..q99
    meta/tasks.parquet                               index "task" (string) -> column task_index (int64)
    meta/episodes/chunk-000/file-000.parquet         one row per episode (see EPISODE_COLUMNS)
    data/chunk-000/file-000.parquet                  one row per frame, all episodes concatenated
    videos/<video_key>/chunk-000/file-000.mp4        all episodes' frames concatenated, h264

Mirrors lerobot.datasets.lerobot_dataset (v3.0): episodes are appended to the current data/video
file until it would pass `data_files_size_in_mb` / `video_files_size_in_mb`, then a new
file-NNN (and after `chunks_size` files a new chunk-NNN) starts. In a video file, episode e's
frames sit at [from_timestamp, to_timestamp) where from_timestamp is the duration of the episodes
before it in that file; frame i of the episode has timestamp i / fps in the data parquet.

Stats follow lerobot.datasets.compute_stats: per-episode stats (images: per channel over
[N, C, H, W] of up to 100 evenly spaced frames, scaled to [0, 1], shape [3, 1, 1]; vectors:
per dimension) aggregated by count-weighted mean/variance, min/max, and count-weighted
averages of the per-episode quantiles. Per-episode quantiles here are exact (numpy, linear
interpolation) where LeRobot uses a 5000-bin histogram; they agree to the histogram's resolution.
"""

from __future__ import annotations

import json
import os
from fractions import Fraction
from pathlib import Path

import numpy as np

CODEBASE_VERSION = "v3.0"
CHUNK_FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE_PATTERN + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE_PATTERN + ".parquet"
DEFAULT_CHUNK_SIZE = 1000
DEFAULT_DATA_FILE_SIZE_IN_MB = 100
DEFAULT_VIDEO_FILE_SIZE_IN_MB = 200
QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}

# Appended after the user's features, as LeRobotDataset.create does.
DEFAULT_FEATURES = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}


class DatasetWriteError(Exception):
    """One clear line naming the file/input and what was expected."""


def _next_chunk_file(chunk: int, file: int, chunks_size: int) -> tuple[int, int]:
    if file == chunks_size - 1:
        return chunk + 1, 0
    return chunk, file + 1


def _sample_indices(n: int) -> np.ndarray:
    """lerobot compute_stats.sample_indices: all frames below 100, else max(100, n**0.75) evenly spaced."""
    num = n if n < 100 else max(100, min(int(n**0.75), 10_000))
    return np.round(np.linspace(0, n - 1, num)).astype(int)


def _feature_stats(x: np.ndarray, axis, keepdims: bool) -> dict[str, np.ndarray]:
    st = {
        "min": np.min(x, axis=axis, keepdims=keepdims),
        "max": np.max(x, axis=axis, keepdims=keepdims),
        "mean": np.mean(x, axis=axis, keepdims=keepdims, dtype=np.float64),
        "std": np.std(x, axis=axis, keepdims=keepdims, dtype=np.float64),
        "count": np.array([x.shape[0]], dtype=np.int64),
    }
    for k, q in QUANTILES.items():
        st[k] = np.quantile(x.astype(np.float64), q, axis=axis, keepdims=keepdims)
    return st


def episode_stats(columns: dict[str, np.ndarray], videos: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
    """Per-episode stats in LeRobot's shapes: vectors [D], scalars [1], images [3, 1, 1]."""
    out = {}
    for key, arr in columns.items():
        out[key] = _feature_stats(arr, axis=0, keepdims=arr.ndim == 1)
    for key, frames in videos.items():
        sub = frames[_sample_indices(len(frames))].transpose(0, 3, 1, 2)  # [N, C, H, W] uint8
        st = _feature_stats(sub, axis=(0, 2, 3), keepdims=True)
        out[key] = {k: v if k == "count" else np.squeeze(v.astype(np.float64) / 255.0, axis=0) for k, v in st.items()}
    return out


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """lerobot compute_stats.aggregate_stats: count-weighted mean/variance, min/max, weighted quantiles."""
    out = {}
    for key in per_episode[0]:
        sts = [s[key] for s in per_episode]
        means = np.stack([s["mean"] for s in sts])
        var = np.stack([s["std"] for s in sts]) ** 2
        counts = np.stack([s["count"] for s in sts]).astype(np.float64)
        total = counts.sum(axis=0)
        while counts.ndim < means.ndim:
            counts = counts[..., None]
        mean = (means * counts).sum(axis=0) / total
        variance = ((var + (means - mean) ** 2) * counts).sum(axis=0) / total
        agg = {
            "min": np.min(np.stack([s["min"] for s in sts]), axis=0),
            "max": np.max(np.stack([s["max"] for s in sts]), axis=0),
            "mean": mean,
            "std": np.sqrt(variance),
            "count": total.astype(np.int64),
        }
        for q in QUANTILES:
            agg[q] = (np.stack([s[q] for s in sts]) * counts).sum(axis=0) / total
        out[key] = agg
    return out


def _jsonable(stats: dict) -> dict:
    return {k: {s: np.asarray(v).tolist() for s, v in d.items()} for k, d in stats.items()}


class LeRobotV3Writer:
    """Writes one LeRobot v3.0 dataset.

    features: LeRobot feature dict for the user features (vectors: {"dtype": "float32",
    "shape": [D], "names": [...]}, videos: {"dtype": "video", "shape": [H, W, 3],
    "names": ["height", "width", "channels"]}). The default index features are appended.

    add_episode(columns={key: [T, D] array}, videos={key: [T, H, W, 3] uint8}, task=str)
    finalize() writes the metadata; the dataset is complete (and readable) only after it.
    """

    def __init__(
        self,
        root: Path,
        fps: int,
        features: dict,
        robot_type: str | None = None,
        vcodec: str = "h264",
        crf: int = 23,
        gop: int = 2,
        pix_fmt: str = "yuv420p",
        chunks_size: int = DEFAULT_CHUNK_SIZE,
        data_files_size_in_mb: float = DEFAULT_DATA_FILE_SIZE_IN_MB,
        video_files_size_in_mb: float = DEFAULT_VIDEO_FILE_SIZE_IN_MB,
    ):
        self.root = Path(root)
        if (self.root / "meta" / "info.json").exists():
            raise DatasetWriteError(f"{self.root}: a dataset already exists here (remove it or pick another --out)")
        self.fps = int(fps)
        self.features = {**features, **DEFAULT_FEATURES}
        for k, ft in self.features.items():
            if ft["dtype"] == "video" and (len(ft["shape"]) != 3 or ft["shape"][2] != 3):
                raise DatasetWriteError(f"feature {k!r}: video shape must be [H, W, 3], got {ft['shape']}")
        self.video_keys = [k for k, ft in self.features.items() if ft["dtype"] == "video"]
        self.vector_keys = [k for k, ft in features.items() if ft["dtype"] not in ("video", "image")]
        self.robot_type = robot_type
        self.vcodec = vcodec
        self.crf = crf
        self.gop = gop
        if pix_fmt not in ("yuv420p", "yuv444p"):
            raise DatasetWriteError(f"pix_fmt {pix_fmt!r}: expected yuv420p or yuv444p")
        self.pix_fmt = pix_fmt
        self.chunks_size = chunks_size
        self.data_mb = data_files_size_in_mb
        self.video_mb = video_files_size_in_mb
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict] = []
        self.ep_stats: list[dict] = []
        self.total_frames = 0
        # Current data file: rows buffered until the file is full or finalize().
        self._data_ci, self._data_fi = 0, 0
        self._data_rows: list[dict[str, np.ndarray]] = []
        self._data_bytes = 0
        self._data_file_frames = 0
        # Current video file per key.
        self._vid: dict[str, dict] = {}
        self.root.mkdir(parents=True, exist_ok=True)

    # -- video ------------------------------------------------------------------------------
    def _open_video(self, key: str, ci: int, fi: int) -> dict:
        import av

        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=ci, file_index=fi)
        path.parent.mkdir(parents=True, exist_ok=True)
        h, w, _ = self.features[key]["shape"]
        codec = {"h264": "libx264", "av1": "libsvtav1", "hevc": "libx265"}.get(self.vcodec, self.vcodec)
        c = av.open(str(path), mode="w")
        st = c.add_stream(codec, rate=self.fps)
        st.width, st.height, st.pix_fmt = w, h, self.pix_fmt
        st.codec_context.time_base = Fraction(1, self.fps)
        st.options = {"crf": str(self.crf), "g": str(self.gop)}
        if codec == "libx264":
            # No B-frames: with g=2 a B-frame between two key frames makes LeRobot's torchcodec reader (approximate
            # seeking by frame index) return the next frame (tools/lerobot/check_compat.py catches it).
            st.options["bf"] = "0"
        return {"container": c, "stream": st, "path": path, "ci": ci, "fi": fi, "frames": 0}

    def _encode(self, v: dict, frames: np.ndarray) -> None:
        import av

        for img in frames:
            f = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
            f.pts = v["frames"]
            f.time_base = Fraction(1, self.fps)
            v["frames"] += 1
            for pkt in v["stream"].encode(f):
                v["container"].mux(pkt)

    @staticmethod
    def _close_video(v: dict) -> None:
        for pkt in v["stream"].encode(None):
            v["container"].mux(pkt)
        v["container"].close()

    # -- episodes ---------------------------------------------------------------------------
    def add_episode(self, columns: dict[str, np.ndarray], videos: dict[str, np.ndarray], task: str) -> int:
        ep = len(self.episodes)
        missing = [k for k in self.vector_keys if k not in columns] + [k for k in self.video_keys if k not in videos]
        if missing:
            raise DatasetWriteError(f"episode {ep}: missing features {missing}")
        n = len(next(iter(videos.values()))) if videos else len(columns[self.vector_keys[0]])
        if n == 0:
            raise DatasetWriteError(f"episode {ep}: no frames")
        cols = {}
        for k in self.vector_keys:
            ft = self.features[k]
            a = np.asarray(columns[k], dtype=ft["dtype"])
            if a.shape != (n, *ft["shape"]):
                raise DatasetWriteError(f"episode {ep}: {k!r} has shape {a.shape}, expected {(n, *ft['shape'])}")
            if not np.all(np.isfinite(a)):
                raise DatasetWriteError(f"episode {ep}: {k!r} has non-finite values")
            cols[k] = a
        for k in self.video_keys:
            if videos[k].shape != (n, *self.features[k]["shape"]) or videos[k].dtype != np.uint8:
                raise DatasetWriteError(
                    f"episode {ep}: video {k!r} is {videos[k].dtype}{videos[k].shape}, expected uint8{(n, *self.features[k]['shape'])}"
                )
        task_index = self.tasks.setdefault(task, len(self.tasks))
        frame_index = np.arange(n, dtype=np.int64)
        cols["timestamp"] = (frame_index / self.fps).astype(np.float32)
        cols["frame_index"] = frame_index
        cols["episode_index"] = np.full(n, ep, dtype=np.int64)
        cols["index"] = np.arange(self.total_frames, self.total_frames + n, dtype=np.int64)
        cols["task_index"] = np.full(n, task_index, dtype=np.int64)
        self.ep_stats.append(episode_stats(cols, {k: videos[k] for k in self.video_keys}))

        # Data file: roll over when the current file would pass the size limit.
        ep_bytes = sum(a.nbytes for a in cols.values())
        if self._data_rows and (self._data_bytes + ep_bytes) / 2**20 >= self.data_mb:
            self._flush_data()
            self._data_ci, self._data_fi = _next_chunk_file(self._data_ci, self._data_fi, self.chunks_size)
        meta = {
            "episode_index": ep,
            "tasks": [task],
            "length": n,
            "data/chunk_index": self._data_ci,
            "data/file_index": self._data_fi,
            "dataset_from_index": self.total_frames,
            "dataset_to_index": self.total_frames + n,
        }
        self._data_rows.append(cols)
        self._data_bytes += ep_bytes
        self._data_file_frames += n

        for k in self.video_keys:
            v = self._vid.get(k)
            if v is None:
                v = self._vid[k] = self._open_video(k, 0, 0)
            elif os.path.getsize(v["path"]) / 2**20 >= self.video_mb:
                self._close_video(v)
                ci, fi = _next_chunk_file(v["ci"], v["fi"], self.chunks_size)
                v = self._vid[k] = self._open_video(k, ci, fi)
            start = v["frames"]
            self._encode(v, videos[k])
            meta[f"videos/{k}/chunk_index"] = v["ci"]
            meta[f"videos/{k}/file_index"] = v["fi"]
            meta[f"videos/{k}/from_timestamp"] = start / self.fps
            meta[f"videos/{k}/to_timestamp"] = (start + n) / self.fps
        self.episodes.append(meta)
        self.total_frames += n
        return ep

    def _flush_data(self) -> None:
        import pandas as pd

        if not self._data_rows:
            return
        path = self.root / DATA_PATH.format(chunk_index=self._data_ci, file_index=self._data_fi)
        path.parent.mkdir(parents=True, exist_ok=True)
        df = {}
        for k in [k for k in self.features if self.features[k]["dtype"] not in ("video", "image")]:
            a = np.concatenate([r[k] for r in self._data_rows])
            df[k] = list(a) if a.ndim > 1 else a
        pd.DataFrame(df).to_parquet(path)
        self._data_rows, self._data_bytes, self._data_file_frames = [], 0, 0

    # -- metadata ---------------------------------------------------------------------------
    def finalize(self) -> dict:
        import pandas as pd
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.episodes:
            raise DatasetWriteError(f"{self.root}: no episodes were added (nothing to write)")
        self._flush_data()
        for v in self._vid.values():
            self._close_video(v)
        self._vid = {}
        meta_dir = self.root / "meta"
        meta_dir.mkdir(parents=True, exist_ok=True)

        # tasks.parquet: pandas frame indexed by the task string, as LeRobot's write_tasks.
        tasks_df = pd.DataFrame(
            {"task_index": np.array(list(self.tasks.values()), dtype=np.int64)},
            index=pd.Index(list(self.tasks.keys()), name="task"),
        )
        tasks_df.to_parquet(meta_dir / "tasks.parquet")

        # Episodes: LeRobot's column order (episode metadata, flattened stats, meta/episodes/*).
        rows = []
        for meta, st in zip(self.episodes, self.ep_stats):
            row = dict(meta)
            for key, d in st.items():
                for s, v in d.items():
                    row[f"stats/{key}/{s}"] = np.asarray(v).tolist()
            row["meta/episodes/chunk_index"] = 0
            row["meta/episodes/file_index"] = 0
            rows.append(row)
        ep_path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        ep_path.parent.mkdir(parents=True, exist_ok=True)
        table = pa.Table.from_pandas(pd.DataFrame(rows), preserve_index=False)
        pq.write_table(table, ep_path)

        stats = aggregate_stats(self.ep_stats)
        (meta_dir / "stats.json").write_text(json.dumps(_jsonable(stats), indent=4))

        features = json.loads(json.dumps(self.features))
        for k in self.video_keys:
            h, w, c = features[k]["shape"]
            features[k]["info"] = {
                "video.height": h,
                "video.width": w,
                "video.codec": self.vcodec,
                "video.pix_fmt": self.pix_fmt,
                "video.is_depth_map": False,
                "video.fps": self.fps,
                "video.channels": c,
                "has_audio": False,
            }
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": self.chunks_size,
            "data_files_size_in_mb": self.data_mb,
            "video_files_size_in_mb": self.video_mb,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.video_keys else None,
            "features": features,
        }
        (meta_dir / "info.json").write_text(json.dumps(info, indent=4))
        return info
