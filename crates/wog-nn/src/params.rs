//! Parameter bookkeeping: counting, freezing by name, snapshots.

use crate::{Tensor, VarStore};

/// Total number of scalar parameters in the store.
pub fn count(vs: &VarStore) -> u64 {
    vs.variables().values().map(|t| t.numel() as u64).sum()
}

/// Number of parameters whose name passes `pred`.
pub fn count_where(vs: &VarStore, pred: impl Fn(&str) -> bool) -> u64 {
    vs.variables().iter().filter(|(n, _)| pred(n)).map(|(_, t)| t.numel() as u64).sum()
}

/// Sets `requires_grad` on every variable from `trainable(name)`; returns how many train.
pub fn set_trainable(vs: &VarStore, trainable: impl Fn(&str) -> bool) -> usize {
    let mut n = 0;
    for (name, t) in vs.variables() {
        let on = trainable(&name);
        let _ = t.set_requires_grad(on);
        n += on as usize;
    }
    n
}

/// Deep copies of all variables (for before/after comparisons and EMA).
pub fn snapshot(vs: &VarStore) -> Vec<(String, Tensor)> {
    crate::io::named_variables(vs).into_iter().map(|(n, t)| (n, t.detach().copy())).collect()
}

/// A fingerprint of every variable's name, shape, dtype and bytes (FNV-1a 64, hex): keys caches of
/// features computed by frozen weights, so other weights are never mistaken for these.
pub fn fingerprint(vs: &VarStore) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= *b as u64;
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for (name, t) in crate::io::named_variables(vs) {
        eat(name.as_bytes());
        eat(format!("{:?}{:?}", t.size(), t.kind()).as_bytes());
        eat(&crate::io::tensor_bytes(&t));
    }
    format!("{h:016x}")
}
