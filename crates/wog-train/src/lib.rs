//! The WoG trainer: one loop for stage I, stage II, fine-tuning and every ablation.

pub mod bench;
pub mod cache;
pub mod config;
pub mod data;
pub mod dist;
pub mod lerobot;
pub mod metrics;
pub mod optim;
pub mod probe;
pub mod synthetic;
pub mod trainer;

pub use config::TrainConfig;
pub use trainer::{RunSummary, Trainer};

/// Errors of training, named by what went wrong; a message string only where the cause is a bad
/// configuration or input the user must change.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("config: {0}")]
    Config(String),
    /// The latest checkpoint under a run could not be opened for `--resume`; `hint` names an earlier one.
    #[error("resume: {source}{hint}")]
    Resume {
        #[source]
        source: wog_policy::PolicyError,
        hint: String,
    },
    #[error("optimizer state `{key}` is missing (not saved, or not gathered from its ZeRO-1 rank)")]
    MissingState { key: String },
    #[error("optimizer state `{key}` has shape {got:?}, expected {expected:?}")]
    StateShape { key: String, got: Vec<i64>, expected: Vec<i64> },
    #[error("{}: {source}", dir.display())]
    InCheckpoint {
        dir: std::path::PathBuf,
        #[source]
        source: Box<TrainError>,
    },
    #[error("data: {0}")]
    Data(#[from] wog_data::DataError),
    /// A dataset too small or too narrow for a probe.
    #[error("probe: {0}")]
    Probe(String),
    #[error("distributed: joining the process group: {0}")]
    JoinGroup(#[source] wog_dist::DistError),
    #[error(
        "distributed: rank {rank} of {world}: {what}: {source} (a peer rank exited or stalled: its own log says why)"
    )]
    Dist {
        rank: usize,
        world: usize,
        what: String,
        #[source]
        source: wog_dist::DistError,
    },
    #[error("diverged: step {step}: loss is {loss}; lower optim.lr or check the data")]
    Diverged { step: u64, loss: f64 },
    #[error("{}: {source}", path.display())]
    Io {
        path: std::path::PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// A `metrics.jsonl` line (`what` = file:line) that is not what the trainer writes.
    #[error("{what}: {msg}")]
    Metrics { what: String, msg: String },
    #[error("{}:{line}: {source}", path.display())]
    MetricsLine {
        path: std::path::PathBuf,
        line: usize,
        #[source]
        source: serde_json::Error,
    },
    #[error(transparent)]
    Policy(#[from] wog_model::PolicyError),
    #[error(transparent)]
    Trained(#[from] wog_policy::PolicyError),
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
}

impl TrainError {
    /// An I/O error at `path`.
    pub fn io(path: impl Into<std::path::PathBuf>) -> impl FnOnce(std::io::Error) -> TrainError {
        let path = path.into();
        move |source| TrainError::Io { path, source }
    }
}

pub type Result<T> = std::result::Result<T, TrainError>;
