//! The process group: a c10d TCPStore rendezvous plus a Gloo (CPU) or NCCL (CUDA) backend, or a no-op
//! group when the world has one rank.
use std::time::Duration;

use crate::ffi::{self, RawGroup, ReduceOp};
use crate::{DistError, Result};
use wog_nn::{Device, Kind, Tensor};

/// Which c10d backend carries the collectives.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// ProcessGroupGloo: CPU tensors (TCP between ranks).
    Gloo,
    /// ProcessGroupNCCL: CUDA tensors, one GPU per rank (`cuda:LOCAL_RANK`).
    Nccl,
}

impl Backend {
    /// Parses "gloo" or "nccl".
    pub fn parse(s: &str) -> Result<Self> {
        match s.to_ascii_lowercase().as_str() {
            "gloo" => Ok(Backend::Gloo),
            "nccl" => Ok(Backend::Nccl),
            other => Err(DistError::Env { var: "WOG_DIST_BACKEND", msg: format!("`{other}`: expected gloo or nccl") }),
        }
    }
}

/// Whether this build of wog-dist contains the NCCL backend (it needs CUDA + NCCL headers at build time).
pub fn nccl_available() -> bool {
    ffi::nccl_built()
}

/// Where and how to rendezvous: what torchrun / `wog launch` / Slurm put in the environment.
#[derive(Debug, Clone)]
pub struct DistConfig {
    /// Global rank, 0..world_size.
    pub rank: usize,
    pub world_size: usize,
    /// Rank within this node (picks the GPU under NCCL).
    pub local_rank: usize,
    /// Host of rank 0, which serves the TCPStore.
    pub master_addr: String,
    pub master_port: u16,
    pub backend: Backend,
    /// Limit for the rendezvous and for every collective; a dead peer surfaces as an error after at most this.
    pub timeout: Duration,
}

fn env_str(var: &'static str) -> Result<String> {
    match std::env::var(var) {
        Ok(v) if !v.trim().is_empty() => Ok(v.trim().to_string()),
        Ok(_) => Err(DistError::Env { var, msg: "is empty".into() }),
        Err(std::env::VarError::NotPresent) => Err(DistError::Env { var, msg: "is not set".into() }),
        Err(std::env::VarError::NotUnicode(_)) => Err(DistError::Env { var, msg: "is not valid UTF-8".into() }),
    }
}

fn env_parse<T: std::str::FromStr>(var: &'static str, what: &str) -> Result<T> {
    let v = env_str(var)?;
    v.parse().map_err(|_| DistError::Env { var, msg: format!("`{v}` is not {what}") })
}

impl DistConfig {
    /// Reads `RANK`, `WORLD_SIZE`, `LOCAL_RANK` (default: `RANK`), `MASTER_ADDR`, `MASTER_PORT`, plus the
    /// optional `WOG_DIST_BACKEND` (gloo | nccl; default nccl when CUDA is visible and NCCL was built, else
    /// gloo) and `WOG_DIST_TIMEOUT_S` (default 300). Returns `None` when `WORLD_SIZE` is unset (not launched
    /// distributed). Each missing or malformed variable gives an error that names it.
    pub fn from_env() -> Result<Option<Self>> {
        if std::env::var_os("WORLD_SIZE").is_none() {
            return Ok(None);
        }
        let world_size: usize = env_parse("WORLD_SIZE", "a positive integer")?;
        if world_size == 0 {
            return Err(DistError::Env { var: "WORLD_SIZE", msg: "is 0: expected a positive integer".into() });
        }
        let rank: usize = match std::env::var_os("RANK") {
            None if world_size == 1 => 0,
            _ => env_parse("RANK", "a non-negative integer")?,
        };
        if rank >= world_size {
            return Err(DistError::Env { var: "RANK", msg: format!("{rank} is not below WORLD_SIZE={world_size}") });
        }
        let local_rank: usize = match std::env::var_os("LOCAL_RANK") {
            None => rank,
            Some(_) => env_parse("LOCAL_RANK", "a non-negative integer")?,
        };
        let timeout_s: f64 = match std::env::var_os("WOG_DIST_TIMEOUT_S") {
            None => 300.0,
            Some(_) => env_parse("WOG_DIST_TIMEOUT_S", "a number of seconds")?,
        };
        if !(timeout_s > 0.0 && timeout_s.is_finite()) {
            return Err(DistError::Env { var: "WOG_DIST_TIMEOUT_S", msg: format!("{timeout_s} is not > 0") });
        }
        let backend = match std::env::var("WOG_DIST_BACKEND") {
            Ok(b) => Backend::parse(&b)?,
            Err(_) if nccl_available() && wog_nn::best_device() != Device::Cpu => Backend::Nccl,
            Err(_) => Backend::Gloo,
        };
        let (master_addr, master_port) = if world_size == 1 {
            // A single rank needs no rendezvous: tolerate unset address/port.
            (std::env::var("MASTER_ADDR").unwrap_or_else(|_| "127.0.0.1".into()), 0)
        } else {
            let addr = env_str("MASTER_ADDR")?;
            let port: u16 = env_parse("MASTER_PORT", "a TCP port (1-65535)")?;
            if port == 0 {
                return Err(DistError::Env { var: "MASTER_PORT", msg: "is 0: expected a TCP port (1-65535)".into() });
            }
            (addr, port)
        };
        Ok(Some(Self {
            rank,
            world_size,
            local_rank,
            master_addr,
            master_port,
            backend,
            timeout: Duration::from_secs_f64(timeout_s),
        }))
    }
}

/// Reductions for [`ProcessGroup::all_reduce`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Reduce {
    Sum,
    /// Sum divided by the world size (native on NCCL; sum + in-place divide on Gloo).
    Avg,
    Max,
    Min,
}

/// A set of ranks that run collectives together. With one rank every collective is a no-op.
pub struct ProcessGroup {
    rank: usize,
    world_size: usize,
    local_rank: usize,
    backend: Backend,
    raw: Option<RawGroup>,
}

fn is_loopback(addr: &str) -> bool {
    addr == "localhost" || addr.starts_with("127.") || addr == "::1"
}

impl ProcessGroup {
    /// The group the environment describes (see [`DistConfig::from_env`]); a single no-op rank when the
    /// process was not launched distributed or `WORLD_SIZE=1`.
    pub fn from_env() -> Result<Self> {
        match DistConfig::from_env()? {
            None => Ok(Self::single()),
            Some(cfg) => Self::new(&cfg),
        }
    }

    /// The one-rank group: no store, no backend, every collective returns at once.
    pub fn single() -> Self {
        Self { rank: 0, world_size: 1, local_rank: 0, backend: Backend::Gloo, raw: None }
    }

    /// Rendezvous through a TCPStore at `master_addr:master_port` (rank 0 serves it) and builds the backend.
    /// Blocks until all ranks joined or `timeout` passed.
    pub fn new(cfg: &DistConfig) -> Result<Self> {
        if cfg.world_size <= 1 {
            return Ok(Self { local_rank: cfg.local_rank, backend: cfg.backend, ..Self::single() });
        }
        if cfg.backend == Backend::Nccl && !nccl_available() {
            return Err(DistError::Config(
                "backend nccl requested but this build of wog-dist has no NCCL: rebuild with the CUDA + NCCL headers \
                 (pip install nvidia-cuda-crt nvidia-cuda-cccl; WOG_DIST_NCCL=1 makes their absence a build error)"
                    .into(),
            ));
        }
        // Gloo binds its own socket: GLOO_SOCKET_IFNAME wins; a loopback master means a one-machine run, so
        // bind loopback; otherwise Gloo resolves this machine's hostname (torch's default).
        let iface = std::env::var("GLOO_SOCKET_IFNAME").unwrap_or_default();
        let host = if iface.is_empty() && is_loopback(&cfg.master_addr) { "127.0.0.1" } else { "" };
        let timeout_ms = cfg.timeout.as_millis().min(i64::MAX as u128) as i64;
        tracing::info!(
            rank = cfg.rank,
            world = cfg.world_size,
            backend = ?cfg.backend,
            "joining process group at {}:{}",
            cfg.master_addr,
            cfg.master_port
        );
        let raw = RawGroup::new(
            cfg.backend == Backend::Nccl,
            &cfg.master_addr,
            cfg.master_port,
            cfg.rank,
            cfg.world_size,
            timeout_ms,
            &iface,
            host,
        )
        .map_err(|e| match e {
            DistError::C10d { msg, .. } => DistError::C10d {
                op: "init",
                msg: format!("rank {}/{} at {}:{}: {msg}", cfg.rank, cfg.world_size, cfg.master_addr, cfg.master_port),
            },
            e => e,
        })?;
        Ok(Self {
            rank: cfg.rank,
            world_size: cfg.world_size,
            local_rank: cfg.local_rank,
            backend: cfg.backend,
            raw: Some(raw),
        })
    }

    pub fn rank(&self) -> usize {
        self.rank
    }

    pub fn world_size(&self) -> usize {
        self.world_size
    }

    pub fn local_rank(&self) -> usize {
        self.local_rank
    }

    /// Rank 0: the one that writes checkpoints and metrics.
    pub fn is_main(&self) -> bool {
        self.rank == 0
    }

    pub fn backend(&self) -> Backend {
        self.backend
    }

    /// The device this rank's tensors must live on: `cuda:LOCAL_RANK` under NCCL, else the CPU.
    pub fn device(&self) -> Device {
        match self.backend {
            Backend::Nccl => Device::Cuda(self.local_rank),
            Backend::Gloo => Device::Cpu,
        }
    }

    /// In-place all-reduce of one dense contiguous tensor (any shape) across the group.
    pub fn all_reduce(&self, t: &Tensor, op: Reduce) -> Result<()> {
        let Some(raw) = &self.raw else { return Ok(()) };
        match (op, self.backend) {
            (Reduce::Avg, Backend::Gloo) => {
                if !matches!(t.kind(), Kind::Float | Kind::Double | Kind::Half | Kind::BFloat16) {
                    return Err(DistError::Config(format!("all_reduce avg needs a float tensor, got {:?}", t.kind())));
                }
                raw.all_reduce(&[t], ReduceOp::Sum)?;
                let _g = wog_nn::no_grad_guard();
                let mut t = t.shallow_clone();
                let _ = t.f_div_scalar_(self.world_size as f64).map_err(wog_nn::NnError::from)?;
                Ok(())
            }
            (Reduce::Avg, Backend::Nccl) => raw.all_reduce(&[t], ReduceOp::Avg),
            (Reduce::Sum, _) => raw.all_reduce(&[t], ReduceOp::Sum),
            (Reduce::Max, _) => raw.all_reduce(&[t], ReduceOp::Max),
            (Reduce::Min, _) => raw.all_reduce(&[t], ReduceOp::Min),
        }
    }

    /// In-place broadcast of `t` from rank `root` to every rank (same shape and dtype everywhere).
    pub fn broadcast(&self, t: &Tensor, root: usize) -> Result<()> {
        if root >= self.world_size {
            return Err(DistError::Config(format!(
                "broadcast root {root} is not below world size {}",
                self.world_size
            )));
        }
        let Some(raw) = &self.raw else { return Ok(()) };
        raw.broadcast(&[t], root)
    }

    /// Blocks until every rank reached the barrier (or the timeout passed).
    pub fn barrier(&self) -> Result<()> {
        match &self.raw {
            None => Ok(()),
            Some(raw) => raw.barrier(),
        }
    }

    /// All ranks' `input` (same shape everywhere), in rank order: `world_size` tensors shaped like `input`.
    pub fn all_gather(&self, input: &Tensor) -> Result<Vec<Tensor>> {
        let outs: Vec<Tensor> = (0..self.world_size).map(|_| input.empty_like()).collect();
        match &self.raw {
            None => {
                let _g = wog_nn::no_grad_guard();
                outs[0].shallow_clone().copy_(input);
            }
            Some(raw) => raw.all_gather(&outs.iter().collect::<Vec<_>>(), input)?,
        }
        Ok(outs)
    }
}
