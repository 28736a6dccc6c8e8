//! The inference worker: one dedicated OS thread owns the calls into the [`PolicyBackend`], off the tokio I/O
//! threads. Connections submit observations over a bounded channel; the worker fuses requests that arrive
//! within `batch_timeout_ms` of each other (up to `max_batch`) into one `infer_batch` call. Every chunk goes back
//! to the connection that sent its observation, so batching never changes an answer for a backend whose rows
//! are independent; a failed batch is retried row by row, so one bad observation fails only its own client.

use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::oneshot;

use crate::error::ServeError;
use crate::protocol::{ActionChunk, Observation, ServerMetadata};

/// The policy being served. Implemented by the integrator for the real WoG policy (in the `wog` binary) and by
/// [`crate::testing::DeterministicBackend`] for tests and benchmarks.
pub trait PolicyBackend: Send + Sync + 'static {
    /// Sent to every client on connect.
    fn metadata(&self) -> ServerMetadata;
    /// One forward pass for several observations; returns one un-normalised `[horizon, action_dim]` chunk per
    /// observation, in the same order. An `Err` is sent to the client as its error line (its `Display`).
    fn infer_batch(&self, obs: &[Observation]) -> Result<Vec<ActionChunk>, BackendError>;
}

/// What a [`PolicyBackend`] fails with: its own error type, boxed (the server only shows it to the client).
pub type BackendError = Box<dyn std::error::Error + Send + Sync>;

/// What the worker sends back for one observation: the chunk and the backend's forward time in ms.
pub type JobResult = Result<(ActionChunk, f64), ServeError>;

struct Job {
    obs: Observation,
    reply: oneshot::Sender<JobResult>,
}

/// Handle to submit observations to the worker thread (cheap to clone).
#[derive(Clone)]
pub struct InferenceQueue {
    tx: SyncSender<Job>,
    capacity: usize,
}

impl InferenceQueue {
    /// Starts the worker thread. `max_batch` >= 1; `batch_timeout` is how long to wait for a batch to fill.
    pub fn start(backend: Arc<dyn PolicyBackend>, max_batch: usize, batch_timeout: Duration, capacity: usize) -> Self {
        let (tx, rx) = mpsc::sync_channel::<Job>(capacity.max(1));
        let max_batch = max_batch.max(1);
        std::thread::Builder::new()
            .name("wog-serve-infer".into())
            .spawn(move || {
                while let Ok(first) = rx.recv() {
                    let mut batch = vec![first];
                    let deadline = Instant::now() + batch_timeout;
                    while batch.len() < max_batch {
                        let left = deadline.saturating_duration_since(Instant::now());
                        match rx.try_recv() {
                            Ok(j) => batch.push(j),
                            Err(_) if left.is_zero() => break,
                            Err(_) => match rx.recv_timeout(left) {
                                Ok(j) => batch.push(j),
                                Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => break,
                            },
                        }
                    }
                    run_batch(backend.as_ref(), batch);
                }
                tracing::debug!("inference worker: all queues closed, exiting");
            })
            .expect("spawning the inference thread");
        Self { tx, capacity }
    }

    /// Queues one observation; the answer arrives on the returned receiver.
    pub fn submit(&self, obs: Observation) -> Result<oneshot::Receiver<JobResult>, ServeError> {
        let (reply, rx) = oneshot::channel();
        match self.tx.try_send(Job { obs, reply }) {
            Ok(()) => Ok(rx),
            Err(TrySendError::Full(_)) => Err(ServeError::Overloaded(self.capacity)),
            Err(TrySendError::Disconnected(_)) => Err(ServeError::WorkerGone),
        }
    }
}

/// Calls the backend, converting panics and malformed outputs into errors.
fn call(backend: &dyn PolicyBackend, obs: &[Observation]) -> Result<(Vec<ActionChunk>, f64), String> {
    let t0 = Instant::now();
    let out = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| backend.infer_batch(obs)))
        .map_err(|p| {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "unknown panic".into());
            format!("policy backend panicked: {msg}")
        })?
        .map_err(|e| e.to_string())?;
    let ms = t0.elapsed().as_secs_f64() * 1e3;
    if out.len() != obs.len() {
        return Err(format!("policy backend returned {} chunks for {} observations", out.len(), obs.len()));
    }
    for c in &out {
        if c.data.len() != c.horizon * c.action_dim {
            return Err(format!(
                "policy backend returned a chunk [{}, {}] with {} values",
                c.horizon,
                c.action_dim,
                c.data.len()
            ));
        }
    }
    Ok((out, ms))
}

fn run_batch(backend: &dyn PolicyBackend, batch: Vec<Job>) {
    let (obs, replies): (Vec<Observation>, Vec<oneshot::Sender<JobResult>>) =
        batch.into_iter().map(|j| (j.obs, j.reply)).unzip();
    match call(backend, &obs) {
        Ok((chunks, ms)) => {
            for (c, r) in chunks.into_iter().zip(replies) {
                let _ = r.send(Ok((c, ms)));
            }
        }
        Err(e) if obs.len() == 1 => {
            let _ = replies.into_iter().next().map(|r| r.send(Err(ServeError::Inference(e))));
        }
        Err(e) => {
            tracing::warn!("batch of {} failed ({e}); retrying one by one", obs.len());
            for (o, r) in obs.into_iter().zip(replies) {
                let res = call(backend, std::slice::from_ref(&o))
                    .map(|(mut c, ms)| (c.remove(0), ms))
                    .map_err(ServeError::Inference);
                let _ = r.send(res);
            }
        }
    }
}
