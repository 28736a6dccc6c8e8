//! A trained policy in one type (issue 15): what turns a checkpoint folder into a robot policy.
//!
//! - [`checkpoint`]: the folder format the trainer writes (weights, optimizer state with the EMA, resolved and
//!   model configs, normalisation statistics, run state) with its manifest of sizes and hashes;
//! - [`norm::ActionNorm`]: the checkpoint's `norm_stats.json` — how actions (and a state input) were normalised;
//! - [`TrainedPolicy`]: model + normalisation + inference dtype behind one `act`, answering chunks in the robot's
//!   units. `wog serve` (it implements [`wog_serve::PolicyBackend`]), `wog act`, the probes, the benches and a
//!   user's own control loop all go through it.
//!
//! ```no_run
//! use wog_policy::{Observation, ReplanExecutor, TrainedPolicy};
//! # fn camera() -> wog_serve::ImageU8 { unimplemented!() }
//! # fn send_to_robot(_: &[f32]) {}
//! let policy = TrainedPolicy::load("runs/main/stage2".as_ref(), "cpu", "f32")?;
//! let mut exec = ReplanExecutor::paper(); // execute 8 of every 16-step chunk, then re-plan
//! for _ in 0..200 {
//!     if exec.needs_plan() {
//!         let obs = Observation::new(camera(), "open the drawer");
//!         exec.set_plan(policy.act(&obs)?)?;
//!     }
//!     send_to_robot(&exec.next_action().expect("a plan"));
//! }
//! # Ok::<(), wog_policy::PolicyError>(())
//! ```

pub mod checkpoint;
pub mod int8;
pub mod norm;
pub mod trained;

pub use checkpoint::Checkpoint;
pub use norm::{ActionNorm, StateNorm};
pub use trained::{apply_ema, load_weights, TrainedPolicy, Weights, AUTO_CHUNK_BF16_MAX_RATIO, AUTO_PROBE_ROUNDS};
pub use wog_serve::{ActionChunk, AdaptiveEnsembler, ImageU8, Observation, ReplanExecutor, ServerMetadata};

#[derive(Debug, thiserror::Error)]
pub enum PolicyError {
    #[error("checkpoint: {0}")]
    Checkpoint(String),
    #[error("normalisation: {0}")]
    Norm(String),
    #[error("observation {index}: {msg}")]
    Observation { index: usize, msg: String },
    #[error("policy output: {0}")]
    Output(String),
    #[error("--dtype: got `{0}`, expected f32, bf16, int8 or auto")]
    Dtype(String),
    #[error(transparent)]
    Model(#[from] wog_model::PolicyError),
    #[error(transparent)]
    Serve(#[from] wog_serve::ServeError),
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
}

pub type Result<T> = std::result::Result<T, PolicyError>;
