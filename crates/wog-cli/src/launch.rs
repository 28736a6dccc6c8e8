//! `wog launch --nproc N -- <wog args…>`: N local ranks of this same binary on libtorch's c10d (see wog-dist).
//! Multi-node: run `wog train …` under torchrun or Slurm with RANK, WORLD_SIZE, LOCAL_RANK, MASTER_ADDR and
//! MASTER_PORT set; each rank reads them as torchrun sets them.

use anyhow::{bail, Context, Result};

pub fn run(nproc: usize, args: &[String]) -> Result<()> {
    if args.is_empty() {
        bail!("wog launch: nothing to run; expected `wog launch --nproc N -- train --config …`");
    }
    let exe = std::env::current_exe().context("cannot find the wog executable")?;
    let status = wog_dist::launch_local(nproc, &exe, args)?;
    if !status.success() {
        bail!("rank 0 exited with {status}");
    }
    Ok(())
}
