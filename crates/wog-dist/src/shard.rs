//! Deterministic disjoint sharding of a sample stream across ranks.
//!
//! Rank `r` of `w` takes the stream's items `r, r + w, r + 2w, …` (strided). With a per-rank batch `B`, the
//! `k`-th global step then covers exactly the single-process stream's items `[k·w·B, (k+1)·w·B)`, so
//! `w` ranks × batch `B` see the same samples per step as 1 rank × batch `w·B`, and resuming at local
//! position `p` is resuming the single-process stream at [`global_index`]`(p, r, w)`.

/// How many items of a stream of `len` rank `rank` of `world` gets (`len / world`, plus one for the first
/// `len % world` ranks).
pub fn shard_len(len: usize, rank: usize, world: usize) -> usize {
    assert!(world > 0 && rank < world, "shard_len: rank {rank} of world {world}");
    len / world + usize::from(rank < len % world)
}

/// The indices of a stream of `len` items that rank `rank` of `world` reads, in order. The shards of all
/// ranks are disjoint and their union is `0..len`.
pub fn shard_indices(len: usize, rank: usize, world: usize) -> Vec<usize> {
    assert!(world > 0 && rank < world, "shard_indices: rank {rank} of world {world}");
    (rank..len).step_by(world).collect()
}

/// The single-process stream position of this rank's `local`-th item.
pub fn global_index(local: usize, rank: usize, world: usize) -> usize {
    local * world + rank
}

/// An iterator over one rank's share of another iterator (see the module docs).
pub struct Sharded<I> {
    inner: I,
    rank: usize,
    world: usize,
    started: bool,
}

impl<I: Iterator> Iterator for Sharded<I> {
    type Item = I::Item;

    fn next(&mut self) -> Option<I::Item> {
        if !self.started {
            self.started = true;
            return self.inner.nth(self.rank);
        }
        self.inner.nth(self.world - 1)
    }
}

/// `.shard(rank, world)` on any iterator (e.g. a seeded mixture sampler's index stream).
pub trait ShardExt: Iterator + Sized {
    /// This rank's share: items `rank, rank + world, …`. Panics if `rank >= world` or `world == 0`
    /// (a programming error; [`crate::DistConfig::from_env`] validates the environment).
    fn shard(self, rank: usize, world: usize) -> Sharded<Self> {
        assert!(world > 0 && rank < world, "shard: rank {rank} of world {world}");
        Sharded { inner: self, rank, world, started: false }
    }
}

impl<I: Iterator> ShardExt for I {}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    #[test]
    fn shards_are_disjoint_and_cover_the_stream() {
        for len in [0usize, 1, 7, 64, 101] {
            for world in 1..=5 {
                let mut union = BTreeSet::new();
                let mut total = 0;
                for rank in 0..world {
                    let idx = shard_indices(len, rank, world);
                    assert_eq!(idx.len(), shard_len(len, rank, world));
                    for (local, &g) in idx.iter().enumerate() {
                        assert_eq!(g, global_index(local, rank, world));
                    }
                    total += idx.len();
                    union.extend(idx);
                }
                assert_eq!(total, len, "shards overlap for len {len} world {world}");
                assert_eq!(union, (0..len).collect::<BTreeSet<_>>());
            }
        }
    }

    #[test]
    fn iterator_shard_matches_indices_and_step_batches() {
        // A seeded, non-trivial stream: the iterator adapter must pick the same items as shard_indices.
        let stream: Vec<u64> = (0..50u64).map(|i| i.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40).collect();
        let world = 3;
        for rank in 0..world {
            let got: Vec<u64> = stream.iter().copied().shard(rank, world).collect();
            let want: Vec<u64> = shard_indices(stream.len(), rank, world).into_iter().map(|i| stream[i]).collect();
            assert_eq!(got, want);
        }
        // Per global step of batch B per rank, the ranks together read the single-process batch of w*B.
        let (b, w) = (4usize, 2usize);
        let shards: Vec<Vec<usize>> = (0..w).map(|r| shard_indices(64, r, w)).collect();
        for step in 0..(64 / (b * w)) {
            let mut got: Vec<usize> = shards.iter().flat_map(|s| s[step * b..(step + 1) * b].to_vec()).collect();
            got.sort();
            assert_eq!(got, (step * b * w..(step + 1) * b * w).collect::<Vec<_>>());
        }
    }
}
