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

/// FNV-1a 64 offset basis and one step over `bytes`.
const FNV_BASIS: u64 = 0xcbf2_9ce4_8422_2325;
fn fnv(mut h: u64, bytes: &[u8]) -> u64 {
    for b in bytes {
        h ^= *b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// A fingerprint of every variable's name, shape, dtype and bytes (FNV-1a 64, hex): keys caches of
/// features computed by frozen weights, so other weights are never mistaken for these.
pub fn fingerprint(vs: &VarStore) -> String {
    let mut h = FNV_BASIS;
    for (name, t) in crate::io::named_variables(vs) {
        h = fnv(h, name.as_bytes());
        h = fnv(h, format!("{:?}{:?}", t.size(), t.kind()).as_bytes());
        h = fnv(h, &crate::io::tensor_bytes(&t));
    }
    format!("{h:016x}")
}

/// A fingerprint of text parts (FNV-1a 64, hex), e.g. a weights fingerprint with what else decides the
/// features (the input resolution).
pub fn fingerprint_parts(parts: &[&str]) -> String {
    let h = parts.iter().fold(FNV_BASIS, |h, p| fnv(fnv(h, p.as_bytes()), &[0]));
    format!("{h:016x}")
}
