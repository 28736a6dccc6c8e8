//! The engine boundary of wog.
//!
//! Every other crate reaches libtorch only through the names exported here: tensors, the parameter
//! store, the shared layers (linear, norms, attention, MLPs, convolutions) and checkpoint I/O.
//! Swapping the engine means re-implementing this crate, not the model code.

pub mod attention;
pub mod autocast;
pub mod conv;
pub mod cpu;
pub mod int8;
pub mod io;
pub mod layers;
pub mod onednn;
pub mod params;

pub use tch::{nn::Init, nn::Path, nn::VarStore, no_grad, no_grad_guard, Device, Kind, TchError, Tensor};

/// Errors of the engine layer: checkpoint files, shapes, parameters.
#[derive(Debug, thiserror::Error)]
pub enum NnError {
    #[error("{file}: {msg}")]
    File { file: String, msg: String },
    #[error("{file}: tensor `{name}` is missing")]
    MissingTensor { file: String, name: String },
    #[error("{file}: tensor `{name}` has shape {got:?}, expected {expected:?}")]
    ShapeMismatch { file: String, name: String, got: Vec<i64>, expected: Vec<i64> },
    #[error("{file}: tensor `{name}` has unsupported dtype {dtype}")]
    Dtype { file: String, name: String, dtype: String },
    #[error("shape error: {0}")]
    Shape(String),
    #[error("bad device `{0}`: expected cpu, auto, cuda or cuda:N")]
    BadDevice(String),
    #[error("bad dtype `{0}`: expected f32, bf16, f16 or (where a policy acts) auto")]
    BadDtype(String),
    #[error("torch: {0}")]
    Torch(#[from] tch::TchError),
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
}

pub type Result<T> = std::result::Result<T, NnError>;

/// Seeds libtorch's global generator (CPU and CUDA). Waits for [`with_global_rng`]'s holder, so a seed set on
/// one thread never resets another's seeded sequence halfway.
pub fn manual_seed(seed: u64) {
    with_global_rng(|| tch::manual_seed(seed as i64));
}

static GLOBAL_RNG: std::sync::Mutex<()> = std::sync::Mutex::new(());

thread_local! {
    static HOLDS_GLOBAL_RNG: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Runs `f` as the only user of libtorch's global generator among the callers of `with_global_rng`, so a
/// seed-then-draw sequence (a seeded model's initialisation) is not interleaved with another thread's draws.
/// Re-entrant: a nested call on the same thread runs `f` directly.
pub fn with_global_rng<T>(f: impl FnOnce() -> T) -> T {
    if HOLDS_GLOBAL_RNG.with(|h| h.get()) {
        return f();
    }
    struct Held<'a>(#[allow(dead_code)] std::sync::MutexGuard<'a, ()>);
    impl Drop for Held<'_> {
        fn drop(&mut self) {
            HOLDS_GLOBAL_RNG.with(|h| h.set(false));
        }
    }
    let _held = Held(GLOBAL_RNG.lock().unwrap_or_else(|e| e.into_inner()));
    HOLDS_GLOBAL_RNG.with(|h| h.set(true));
    f()
}

/// Sets the number of intra-op threads libtorch uses on CPU.
pub fn set_num_threads(n: usize) {
    tch::set_num_threads(n as i32);
}

/// Number of intra-op threads libtorch uses on CPU.
pub fn get_num_threads() -> usize {
    tch::get_num_threads().max(1) as usize
}

/// The best available device: the first CUDA device when libtorch sees one, else the CPU.
pub fn best_device() -> Device {
    Device::cuda_if_available()
}

/// Parses "cpu", "cuda", "cuda:N" or "auto".
pub fn parse_device(s: &str) -> Result<Device> {
    match s {
        "cpu" => Ok(Device::Cpu),
        "auto" => Ok(best_device()),
        "cuda" => Ok(Device::Cuda(0)),
        s if s.starts_with("cuda:") => {
            s[5..].parse::<usize>().map(Device::Cuda).map_err(|_| NnError::BadDevice(s.to_string()))
        }
        s => Err(NnError::BadDevice(s.to_string())),
    }
}

/// Parses "f32", "bf16", "f16".
pub fn parse_kind(s: &str) -> Result<Kind> {
    match s {
        "f32" | "float32" => Ok(Kind::Float),
        "bf16" | "bfloat16" => Ok(Kind::BFloat16),
        "f16" | "float16" => Ok(Kind::Half),
        s => Err(NnError::BadDtype(s.to_string())),
    }
}

/// Checks that `t` has exactly `expected` dims, where -1 matches any size; `what` names the input.
pub fn check_shape(what: &str, t: &Tensor, expected: &[i64]) -> Result<()> {
    let got = t.size();
    let ok = got.len() == expected.len() && got.iter().zip(expected).all(|(g, e)| *e < 0 || g == e);
    if ok {
        Ok(())
    } else {
        let exp: Vec<String> = expected.iter().map(|e| if *e < 0 { "_".into() } else { e.to_string() }).collect();
        Err(NnError::Shape(format!("{what}: got shape {got:?}, expected [{}]", exp.join(", "))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_device_and_dtype_strings_are_named_as_such() {
        assert!(matches!(parse_device("cuda:1"), Ok(Device::Cuda(1))));
        for bad in ["gpu", "cuda:x", ""] {
            let e = parse_device(bad).unwrap_err();
            assert!(matches!(e, NnError::BadDevice(_)), "{bad}: {e}");
            assert!(e.to_string().starts_with(&format!("bad device `{bad}`")), "{e}");
        }
        assert!(matches!(parse_kind("bf16"), Ok(Kind::BFloat16)));
        assert!(matches!(parse_kind("fp8"), Err(NnError::BadDtype(_))));
    }
}
