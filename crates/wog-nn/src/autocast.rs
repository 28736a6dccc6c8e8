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

use crate::{Device, Kind, NnError, Result};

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
