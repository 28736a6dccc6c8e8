//! wog-data: the training data path, from LeRobot files on disk to stacked CPU batches.
//!
//! `LeRobotDataset` reads LeRobot v3.0/v2.1 (parquet + mp4 h264/AV1 or PNG), `LeRobotWriter` writes v3.0,
//! `Sample`s carry the WoG fields (current frame, instruction, the action chunk with its mask, the future frames
//! with their clamps, `has_actions`), `NormStats` normalises, `Mixture` samples datasets by weight,
//! `FeatureCache` stores frozen-encoder features, and `Loader` prefetches batches on worker threads.
//! Nothing here depends on the tensor engine: the trainer converts `Batch` buffers to tensors.

pub mod augment;
pub mod cache;
pub mod cli;
pub mod error;
pub mod image;
pub mod lerobot;
pub mod loader;
pub mod mixture;
pub mod norm;
pub mod sample;

pub use augment::Augment;
pub use cache::{CacheViews, FeatureCache};
pub use error::{DataError, Result};
pub use image::Image;
pub use lerobot::{EpisodeMeta, LeRobotDataset, LeRobotWriter};
pub use loader::{episode_split, Batch, Loader, LoaderConfig, LoaderState, Source};
pub use mixture::{ActionTransform, DatasetEntry, MixMode, Mixture, MixtureConfig};
pub use norm::{FeatureStats, NormMode, NormStats, StreamingStats};
pub use sample::{build_sample, Sample, SampleSpec};
