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
