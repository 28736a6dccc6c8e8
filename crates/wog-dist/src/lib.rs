//! Data-parallel training for wog on PyTorch's own distributed engine, c10d.
//!
//! tch has no bindings for `torch.distributed`, so csrc/shim.cpp wraps libtorch's C++ c10d directly
//! (a `TCPStore` rendezvous plus `ProcessGroupGloo` on CPU or `ProcessGroupNCCL` on CUDA) behind a C ABI
//! that never throws; this crate turns it into [`ProcessGroup`] and the pieces a trainer needs:
//!
//! - [`ProcessGroup::from_env`]: joins the group torchrun / `wog launch` / Slurm describe;
//! - [`broadcast_parameters`]: rank 0's initial weights to every rank;
//! - [`GradBucketer`]: gradients flattened into buckets, averaged across ranks, copied back;
//! - [`shard_indices`] / [`ShardExt::shard`]: each rank's disjoint share of the sample stream;
//! - [`launch_local`]: starts N ranks on this machine and supervises them.
//!
//! # The environment
//!
//! A rank reads `RANK`, `WORLD_SIZE`, `LOCAL_RANK` (defaults to `RANK`), `MASTER_ADDR` and `MASTER_PORT`,
//! the variables torchrun sets. Optional: `WOG_DIST_BACKEND` (`gloo` | `nccl`; default NCCL when CUDA is
//! visible and NCCL was built in), `WOG_DIST_TIMEOUT_S` (rendezvous and per-collective limit, default 300;
//! a dead peer surfaces as an error after at most this), `GLOO_SOCKET_IFNAME` (the interface Gloo binds).
//! Without `WORLD_SIZE`, or with `WORLD_SIZE=1`, the group is a no-op and needs no store.
//!
//! # One machine
//!
//! `wog launch --nproc 2 -- train --config run.toml` (which calls [`launch_local`]) picks a free port,
//! sets the variables, prefixes each rank's output with `[rank N]`, and when one rank fails kills the
//! others and reports which rank failed and how.
//!
//! # Several machines
//!
//! Run one launcher per node with the same `MASTER_ADDR` (an address of node 0 that every node can reach)
//! and `MASTER_PORT`, and per-process `RANK = node_rank * nproc_per_node + local_rank`,
//! `LOCAL_RANK = local_rank`, `WORLD_SIZE = nodes * nproc_per_node`. torchrun does exactly that:
//!
//! ```text
//! torchrun --nnodes 2 --nproc-per-node 8 --node-rank $NODE --master-addr node0 --master-port 29500 \
//!     --no-python wog train --config run.toml
//! ```
//!
//! Under Slurm (one task per GPU, `srun --ntasks-per-node 8`), map its variables before `wog train`:
//!
//! ```text
//! export MASTER_ADDR=$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n1) MASTER_PORT=29500
//! export RANK=$SLURM_PROCID WORLD_SIZE=$SLURM_NTASKS LOCAL_RANK=$SLURM_LOCALID
//! ```
//!
//! With several network interfaces set `GLOO_SOCKET_IFNAME` (Gloo) or `NCCL_SOCKET_IFNAME` (NCCL).
//!
//! # Building
//!
//! build.rs finds libtorch like torch-sys (`LIBTORCH_USE_PYTORCH=1` + the venv's python, or `LIBTORCH`),
//! compiles the shim with the wheel's headers and ABI flag, and links libtorch_cpu / c10 (libtorch_cuda
//! too when the NCCL half is built, which needs the CUDA + NCCL headers of the wheel's nvidia-* packages
//! including nvidia-cuda-crt and nvidia-cuda-cccl; without them the crate is Gloo-only and says so).

mod dp;
mod ffi;
mod group;
mod launch;
mod shard;

pub use dp::{broadcast_parameters, GradBucketer};
pub use group::{nccl_available, Backend, DistConfig, ProcessGroup, Reduce};
pub use launch::{launch_local, launch_local_with, LaunchOptions};
pub use shard::{global_index, shard_indices, shard_len, ShardExt, Sharded};

/// Errors of wog-dist: the environment, c10d, the launcher.
#[derive(Debug, thiserror::Error)]
pub enum DistError {
    #[error("environment variable {var} {msg}")]
    Env { var: &'static str, msg: String },
    #[error("c10d {op}: {msg}")]
    C10d { op: &'static str, msg: String },
    #[error("{0}")]
    Config(String),
    #[error("rank {rank} of {world} failed: {status}")]
    RankFailed { rank: usize, world: usize, status: String },
    #[error("launch `{program}`: {msg}")]
    Launch { program: String, msg: String },
    #[error(transparent)]
    Nn(#[from] wog_nn::NnError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

pub type Result<T> = std::result::Result<T, DistError>;
