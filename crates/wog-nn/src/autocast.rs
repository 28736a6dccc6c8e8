//! Mixed precision by libtorch's autocast, on CPU as well as CUDA.
//!
//! tch only exposes the CUDA autocast switch, so this module calls libtorch's own per-device
//! functions (`at::autocast::set_autocast_enabled(DeviceType, bool)` and friends, exported by
//! libtorch_cpu, which tch already links). Inside an [`AutocastGuard`] the matmul-type ops (linear,
//! matmul, bmm, conv, scaled-dot-product attention) compute in the chosen low-precision dtype from f32
//! master weights, while reductions and losses stay in f32; gradients of f32 parameters are f32.
//!
//! The symbols are C++ free functions taking `enum class : int8_t` arguments and a bool, whose calling
//! convention on x86-64/aarch64 Linux is the C one; the mangled names are those of torch 2.x.

use crate::{Device, Kind, NnError, Result, Tensor};

extern "C" {
    #[link_name = "_ZN2at8autocast20set_autocast_enabledEN3c1010DeviceTypeEb"]
    fn at_set_autocast_enabled(device: i8, enabled: bool);
    #[link_name = "_ZN2at8autocast19is_autocast_enabledEN3c1010DeviceTypeE"]
    fn at_is_autocast_enabled(device: i8) -> bool;
    #[link_name = "_ZN2at8autocast18set_autocast_dtypeEN3c1010DeviceTypeENS1_10ScalarTypeE"]
    fn at_set_autocast_dtype(device: i8, dtype: i8);
    #[link_name = "_ZN2at8autocast18get_autocast_dtypeEN3c1010DeviceTypeE"]
    fn at_get_autocast_dtype(device: i8) -> i8;
    #[link_name = "_ZN2at8autocast17increment_nestingEv"]
    fn at_increment_nesting() -> i32;
    #[link_name = "_ZN2at8autocast17decrement_nestingEv"]
    fn at_decrement_nesting() -> i32;
    #[link_name = "_ZN2at8autocast11clear_cacheEv"]
    fn at_clear_cache();
}

/// c10::DeviceType of a device.
fn device_type(d: Device) -> Result<i8> {
    match d {
        Device::Cpu => Ok(0),
        Device::Cuda(_) => Ok(1),
        other => Err(NnError::Shape(format!("autocast: device {other:?} is not supported (cpu or cuda)"))),
    }
}

/// c10::ScalarType of the low-precision kinds autocast accepts.
fn scalar_type(k: Kind) -> Result<i8> {
    match k {
        Kind::Half => Ok(5),
        Kind::BFloat16 => Ok(15),
        other => Err(NnError::Shape(format!("autocast: dtype {other:?} is not a low-precision dtype (bf16 or f16)"))),
    }
}

/// A compute dtype name (`f32`/`float32`, or `bf16`/`bfloat16` for autocast from f32 weights) as its kind; `None`
/// for anything else (callers name their own option in the error).
pub fn compute_kind(name: &str) -> Option<Kind> {
    match crate::parse_kind(name) {
        Ok(k @ (Kind::Float | Kind::BFloat16)) => Some(k),
        _ => None,
    }
}

/// Autocast to `kind` on `device` while alive (thread-local, like libtorch's); the previous state is
/// restored on drop and the cast cache is cleared when the outermost guard ends.
pub struct AutocastGuard {
    device: i8,
    prev_enabled: bool,
    prev_dtype: i8,
}

impl AutocastGuard {
    /// Enables autocast to `kind` (bf16 or f16) for `device`'s type.
    pub fn new(device: Device, kind: Kind) -> Result<Self> {
        let (dt, st) = (device_type(device)?, scalar_type(kind)?);
        // SAFETY: plain setters/getters of libtorch's thread-local autocast state.
        unsafe {
            let g =
                Self { device: dt, prev_enabled: at_is_autocast_enabled(dt), prev_dtype: at_get_autocast_dtype(dt) };
            at_set_autocast_dtype(dt, st);
            at_set_autocast_enabled(dt, true);
            at_increment_nesting();
            Ok(g)
        }
    }
}

impl Drop for AutocastGuard {
    fn drop(&mut self) {
        // SAFETY: restores the state read in `new`.
        unsafe {
            if at_decrement_nesting() == 0 {
                at_clear_cache();
            }
            at_set_autocast_enabled(self.device, self.prev_enabled);
            at_set_autocast_dtype(self.device, self.prev_dtype);
        }
    }
}

/// Whether autocast is on for `device`'s type in this thread.
pub fn is_enabled(device: Device) -> bool {
    device_type(device).map(|d| unsafe { at_is_autocast_enabled(d) }).unwrap_or(false)
}

/// Runs `f` under autocast to `kind` on `device`; `kind` = f32 runs it as is.
pub fn with_autocast<T>(device: Device, kind: Kind, f: impl FnOnce() -> T) -> Result<T> {
    if kind == Kind::Float {
        return Ok(f());
    }
    let _g = AutocastGuard::new(device, kind)?;
    Ok(f())
}

/// What a dtype request resolved to on a device: the compute kind, and the measurement behind it when one
/// was taken (`auto`, or `bf16` on a CPU).
#[derive(Debug, Clone)]
pub struct DtypeChoice {
    pub kind: Kind,
    /// Median time of a bf16 matmul over that of the same f32 matmul on this device (< 1: bf16 is faster).
    pub bf16_over_f32: Option<f64>,
    /// One line for the log: what was chosen and why.
    pub reason: String,
}

/// bf16 is chosen by `auto` only where its matmul takes at most this fraction of the f32 time.
pub const AUTO_BF16_MAX_RATIO: f64 = 0.8;

/// Median time of a [256, 512] × [512, 512] matmul in bf16 over the same in f32 on `device` (7 timed calls
/// each after 2 warm-ups, ~0.1 GFLOP per call: a few ms where bf16 is native, up to ~1 s where it is emulated).
pub fn bf16_matmul_ratio(device: Device) -> f64 {
    let _g = crate::no_grad_guard();
    let time = |kind: Kind| {
        let a = Tensor::randn([256, 512], (kind, device));
        let b = Tensor::randn([512, 512], (kind, device));
        let mut t = Vec::with_capacity(7);
        for i in 0..9 {
            let t0 = std::time::Instant::now();
            // Reading a value back waits for the device.
            let _ = a.matmul(&b).sum(Kind::Float).double_value(&[]);
            if i >= 2 {
                t.push(t0.elapsed().as_secs_f64());
            }
        }
        t.sort_by(f64::total_cmp);
        t[t.len() / 2]
    };
    let f32_s = time(Kind::Float);
    time(Kind::BFloat16) / f32_s.max(1e-9)
}

/// Resolves a compute dtype name for `device`: `f32`; `bf16` (autocast from f32 weights; on a CPU measured, and
/// the reason says how much slower it is where it is not native); or `auto`, which measures and picks bf16 only
/// where its matmul is at least 1 / [`AUTO_BF16_MAX_RATIO`] times faster than f32.
pub fn resolve_dtype(name: &str, device: Device) -> Result<DtypeChoice> {
    if name == "auto" {
        let r = bf16_matmul_ratio(device);
        let kind = if r <= AUTO_BF16_MAX_RATIO { Kind::BFloat16 } else { Kind::Float };
        let reason = match kind {
            Kind::BFloat16 => format!("dtype auto: bf16 (its matmul takes {r:.2}x the f32 time on {device:?})"),
            _ if r >= 1.0 => format!("dtype auto: f32 (bf16 matmul is {r:.1}x slower than f32 on {device:?})"),
            _ => format!(
                "dtype auto: f32 (bf16 matmul takes {r:.2}x the f32 time on {device:?}: under the {:.2}x that pays for its casts)",
                AUTO_BF16_MAX_RATIO
            ),
        };
        return Ok(DtypeChoice { kind, bf16_over_f32: Some(r), reason });
    }
    let kind = compute_kind(name).ok_or_else(|| NnError::BadDtype(name.to_string()))?;
    if kind == Kind::BFloat16 && device == Device::Cpu {
        let r = bf16_matmul_ratio(device);
        let reason = if r > 1.0 {
            format!("dtype bf16 as asked, but this CPU has no fast bf16: its matmul is {r:.1}x slower than f32 (try --dtype auto)")
        } else {
            format!("dtype bf16 (its matmul takes {r:.2}x the f32 time on this CPU)")
        };
        return Ok(DtypeChoice { kind, bf16_over_f32: Some(r), reason });
    }
    Ok(DtypeChoice { kind, bf16_over_f32: None, reason: format!("dtype {name}") })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_names_resolve_and_auto_follows_the_measured_ratio() {
        let f = resolve_dtype("f32", Device::Cpu).unwrap();
        assert_eq!((f.kind, f.bf16_over_f32), (Kind::Float, None));
        let a = resolve_dtype("auto", Device::Cpu).unwrap();
        let r = a.bf16_over_f32.expect("auto measures");
        assert!(r.is_finite() && r > 0.0, "{r}");
        assert_eq!(a.kind == Kind::BFloat16, r <= AUTO_BF16_MAX_RATIO, "{}", a.reason);
        assert!(a.reason.starts_with("dtype auto: "), "{}", a.reason);
        let b = resolve_dtype("bf16", Device::Cpu).unwrap();
        assert_eq!(b.kind, Kind::BFloat16);
        assert!(b.bf16_over_f32.is_some() && (b.bf16_over_f32.unwrap() <= 1.0 || b.reason.contains("slower")));
        assert!(matches!(resolve_dtype("fp8", Device::Cpu), Err(NnError::BadDtype(_))));
    }
}
