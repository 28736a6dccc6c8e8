//! Data-parallel helpers: identical start weights, averaged gradients.
use crate::group::{ProcessGroup, Reduce};
use crate::{DistError, Result};
use wog_nn::{Device, Kind, Tensor};

/// Copies rank 0's values of `params` into every rank's `params`, in place (call once after building the
/// model, before the first step). Every rank must pass the same tensors in the same order.
pub fn broadcast_parameters(pg: &ProcessGroup, params: &[Tensor]) -> Result<()> {
    if pg.world_size() == 1 {
        return Ok(());
    }
    let _g = wog_nn::no_grad_guard();
    for (i, p) in params.iter().enumerate() {
        if p.is_contiguous() {
            pg.broadcast(p, 0)?;
        } else {
            let tmp = p.contiguous();
            pg.broadcast(&tmp, 0)?;
            p.shallow_clone().f_copy_(&tmp).map_err(|e| DistError::Config(format!("parameter {i}: {e}")))?;
        }
    }
    Ok(())
}

/// One flat buffer and the slices of it that belong to each parameter.
struct Bucket {
    /// Indices into the bucketer's parameter list.
    members: Vec<usize>,
    /// [sum of members' numel]
    buffer: Tensor,
}

/// Averages gradients across ranks in buckets of about `bucket_mb` MB: each bucket's gradients are copied
/// into one flat buffer, all-reduced (average) in one collective, and copied back into `.grad()`.
///
/// Parameters are bucketed in the order given, grouped by dtype and device. Call [`GradBucketer::all_reduce`]
/// after `backward()` and before the optimizer step (and before gradient clipping, so every rank clips the
/// same averaged gradient). A parameter that got no gradient on this rank contributes zeros; if it has no
/// `.grad()` tensor at all its averaged value cannot be stored and is dropped (a warning says which).
pub struct GradBucketer {
    params: Vec<Tensor>,
    buckets: Vec<Bucket>,
    /// Parameters already warned about (once each, not every step).
    warned: Vec<bool>,
}

impl GradBucketer {
    /// Plans the buckets for the parameters that require grad. `bucket_mb` must be > 0 (25 is DDP's default).
    pub fn new(params: &[Tensor], bucket_mb: f64) -> Result<Self> {
        if !(bucket_mb > 0.0 && bucket_mb.is_finite()) {
            return Err(DistError::Config(format!("bucket size {bucket_mb} MB: expected a positive number")));
        }
        let cap = (bucket_mb * 1024.0 * 1024.0) as usize;
        let params: Vec<Tensor> = params.iter().filter(|p| p.requires_grad()).map(|p| p.shallow_clone()).collect();
        let mut buckets = Vec::new();
        let mut open: Vec<(Kind, Device, Vec<usize>, usize)> = Vec::new();
        for (i, p) in params.iter().enumerate() {
            let (kind, dev) = (p.kind(), p.device());
            let bytes = p.numel() * kind.elt_size_in_bytes();
            let slot = match open.iter().position(|(k, d, _, _)| *k == kind && *d == dev) {
                Some(s) => s,
                None => {
                    open.push((kind, dev, Vec::new(), 0));
                    open.len() - 1
                }
            };
            if !open[slot].2.is_empty() && open[slot].3 + bytes > cap {
                let (k, d, members, _) = std::mem::replace(&mut open[slot], (kind, dev, Vec::new(), 0));
                buckets.push(Self::make_bucket(&params, members, k, d));
            }
            open[slot].2.push(i);
            open[slot].3 += bytes;
        }
        for (k, d, members, _) in open {
            if !members.is_empty() {
                buckets.push(Self::make_bucket(&params, members, k, d));
            }
        }
        let warned = vec![false; params.len()];
        Ok(Self { params, buckets, warned })
    }

    fn make_bucket(params: &[Tensor], members: Vec<usize>, kind: Kind, dev: Device) -> Bucket {
        let n: usize = members.iter().map(|&i| params[i].numel()).sum();
        Bucket { members, buffer: Tensor::zeros([n as i64], (kind, dev)) }
    }

    pub fn num_buckets(&self) -> usize {
        self.buckets.len()
    }

    /// Total elements of all bucketed parameters.
    pub fn numel(&self) -> usize {
        self.params.iter().map(|p| p.numel()).sum()
    }

    /// Replaces every bucketed parameter's gradient by its average over the group (a no-op for one rank).
    pub fn all_reduce(&mut self, pg: &ProcessGroup) -> Result<()> {
        if pg.world_size() == 1 {
            return Ok(());
        }
        let _g = wog_nn::no_grad_guard();
        for bucket in &mut self.buckets {
            let mut off = 0i64;
            let mut grads = Vec::with_capacity(bucket.members.len());
            for &i in &bucket.members {
                let n = self.params[i].numel() as i64;
                let mut dst = bucket.buffer.narrow(0, off, n);
                let g = self.params[i].grad();
                if g.defined() {
                    dst.copy_(&g.reshape([-1]));
                } else {
                    let _ = dst.zero_();
                }
                grads.push((i, g, off, n));
                off += n;
            }
            pg.all_reduce(&bucket.buffer, Reduce::Avg)?;
            for (i, mut g, off, n) in grads {
                if g.defined() {
                    g.copy_(&bucket.buffer.narrow(0, off, n).view_as(&g));
                } else if !std::mem::replace(&mut self.warned[i], true) {
                    tracing::warn!(
                        param = i,
                        "parameter has no .grad() on this rank: its averaged gradient is dropped (warned once)"
                    );
                }
            }
        }
        Ok(())
    }
}
