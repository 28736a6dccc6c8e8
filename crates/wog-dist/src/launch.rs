//! Starts N ranks of a program on this machine and supervises them (what `wog launch` runs).
use std::ffi::OsStr;
use std::io::{BufRead, BufReader, Read};
use std::net::{Ipv4Addr, TcpListener};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::{DistError, Result};

/// Options for [`launch_local_with`].
#[derive(Debug, Clone)]
pub struct LaunchOptions {
    /// Number of ranks (>= 1).
    pub nproc: usize,
    /// Port of rank 0's TCPStore; `None` picks a free one.
    pub master_port: Option<u16>,
    /// Give up on the whole job after this long (kills every rank); `None` waits forever.
    pub timeout: Option<Duration>,
    /// Extra environment for every rank.
    pub env: Vec<(String, String)>,
}

impl LaunchOptions {
    pub fn new(nproc: usize) -> Self {
        Self { nproc, master_port: None, timeout: None, env: Vec::new() }
    }
}

/// Runs `program args…` as `nproc` local ranks (`RANK`, `LOCAL_RANK`, `WORLD_SIZE`, `LOCAL_WORLD_SIZE`,
/// `MASTER_ADDR=127.0.0.1`, `MASTER_PORT` = a free port, and `OMP_NUM_THREADS` = cores / nproc unless
/// set), prefixing each line of their stdout / stderr with `[rank N]`. Returns rank 0's status when every
/// rank exits successfully. As soon as one rank fails, the others are killed and the error names the
/// first failed rank and its exit status.
pub fn launch_local<S: AsRef<OsStr>>(nproc: usize, program: impl AsRef<OsStr>, args: &[S]) -> Result<ExitStatus> {
    launch_local_with(&LaunchOptions::new(nproc), program, args)
}

/// A port that was free a moment ago on 127.0.0.1.
fn free_port() -> std::io::Result<u16> {
    let l = TcpListener::bind((Ipv4Addr::LOCALHOST, 0))?;
    Ok(l.local_addr()?.port())
}

fn forward<R: Read + Send + 'static>(src: R, rank: usize, to_stderr: bool) -> JoinHandle<()> {
    std::thread::spawn(move || {
        let mut reader = BufReader::new(src);
        let mut line = Vec::new();
        loop {
            line.clear();
            match reader.read_until(b'\n', &mut line) {
                Ok(0) | Err(_) => break,
                Ok(_) => {
                    // print!/eprint! (not raw writes) so a test harness's output capture applies.
                    let text = String::from_utf8_lossy(&line);
                    let text = text.trim_end_matches(['\n', '\r']);
                    if to_stderr {
                        eprintln!("[rank {rank}] {text}");
                    } else {
                        println!("[rank {rank}] {text}");
                    }
                }
            }
        }
    })
}

fn describe(status: &ExitStatus) -> String {
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        if let Some(sig) = status.signal() {
            return format!("killed by signal {sig}");
        }
    }
    match status.code() {
        Some(c) => format!("exit code {c}"),
        None => status.to_string(),
    }
}

fn kill_all(children: &mut [Option<Child>]) {
    for c in children.iter_mut().flatten() {
        let _ = c.kill();
    }
    for c in children.iter_mut().flatten() {
        let _ = c.wait();
    }
}

/// [`launch_local`] with a fixed port, an overall timeout or extra environment.
pub fn launch_local_with<S: AsRef<OsStr>>(
    opts: &LaunchOptions,
    program: impl AsRef<OsStr>,
    args: &[S],
) -> Result<ExitStatus> {
    let program = program.as_ref();
    let prog_name = program.to_string_lossy().to_string();
    let err = |msg: String| DistError::Launch { program: prog_name.clone(), msg };
    if opts.nproc == 0 {
        return Err(err("--nproc 0: expected at least one rank".into()));
    }
    let port = match opts.master_port {
        Some(p) => p,
        None => free_port().map_err(|e| err(format!("no free port on 127.0.0.1: {e}")))?,
    };
    let threads = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1);
    let omp = (threads / opts.nproc).max(1).to_string();
    tracing::info!(nproc = opts.nproc, port, "launching {prog_name}");
    let mut children: Vec<Option<Child>> = Vec::with_capacity(opts.nproc);
    let mut pumps = Vec::new();
    for rank in 0..opts.nproc {
        let mut cmd = Command::new(program);
        cmd.args(args)
            .env("RANK", rank.to_string())
            .env("LOCAL_RANK", rank.to_string())
            .env("WORLD_SIZE", opts.nproc.to_string())
            .env("LOCAL_WORLD_SIZE", opts.nproc.to_string())
            .env("MASTER_ADDR", "127.0.0.1")
            .env("MASTER_PORT", port.to_string())
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if std::env::var_os("OMP_NUM_THREADS").is_none() {
            cmd.env("OMP_NUM_THREADS", &omp);
        }
        for (k, v) in &opts.env {
            cmd.env(k, v);
        }
        match cmd.spawn() {
            Ok(mut child) => {
                pumps.push(forward(child.stdout.take().expect("piped stdout"), rank, false));
                pumps.push(forward(child.stderr.take().expect("piped stderr"), rank, true));
                children.push(Some(child));
            }
            Err(e) => {
                kill_all(&mut children);
                return Err(err(format!("cannot start rank {rank}: {e}")));
            }
        }
    }
    let start = Instant::now();
    let mut statuses: Vec<Option<ExitStatus>> = vec![None; opts.nproc];
    let result = loop {
        let mut failed = None;
        for (rank, slot) in children.iter_mut().enumerate() {
            if let Some(child) = slot {
                match child.try_wait() {
                    Ok(Some(st)) => {
                        statuses[rank] = Some(st);
                        *slot = None;
                        if !st.success() && failed.is_none() {
                            failed = Some((rank, describe(&st)));
                        }
                    }
                    Ok(None) => {}
                    Err(e) => {
                        failed.get_or_insert((rank, format!("cannot be waited for: {e}")));
                    }
                }
            }
        }
        if let Some((rank, status)) = failed {
            let alive = children.iter().filter(|c| c.is_some()).count();
            tracing::error!(rank, "rank {rank} failed ({status}); stopping the {alive} other running rank(s)");
            kill_all(&mut children);
            break Err(DistError::RankFailed { rank, world: opts.nproc, status });
        }
        if children.iter().all(|c| c.is_none()) {
            break Ok(statuses[0].expect("rank 0 finished"));
        }
        if let Some(t) = opts.timeout {
            if start.elapsed() > t {
                kill_all(&mut children);
                break Err(err(format!("not finished after {:.1} s: all ranks killed", t.as_secs_f64())));
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    for p in pumps {
        let _ = p.join();
    }
    result
}
