//! The WoG trainer: one loop for stage I, stage II, fine-tuning and every ablation.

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

#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    #[error("config: {0}")]
    Config(String),
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("data: {0}")]
    Data(String),
    #[error("distributed: {0}")]
    Dist(String),
    #[error("diverged: {0}")]
    Diverged(String),
    #[error("io: {0}")]
    Io(String),
    #[error(transparent)]
    Policy(#[from] wog_model::PolicyError),
    #[error(transparent)]
    Trained(#[from] wog_policy::PolicyError),
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
}

pub type Result<T> = std::result::Result<T, TrainError>;
