//! LeRobot datasets: format v3.0 (read and write) and v2.1 (read).

pub mod info;
pub mod pq;
pub mod reader;
pub mod stats;
pub mod video;
pub mod writer;

pub use info::{Feature, Features, Info};
pub use reader::{Column, EpisodeMeta, LeRobotDataset, VideoSegment};
pub use video::{EncodeOptions, VideoCodec};
pub use writer::{ImageStorage, LeRobotWriter};
