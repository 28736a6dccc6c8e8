//! The C ABI of csrc/shim.cpp and the only place that touches raw tensor pointers: tensors cross as torch-sys's
//! `*mut C_tensor`, which libtch defines as `torch::Tensor*` (`typedef torch::Tensor *tensor;` in
//! libtch/torch_api.h), exactly the `at::Tensor*` the shim dereferences.
use std::ffi::{c_char, c_int, c_void, CStr, CString};

use crate::{DistError, Result};
use wog_nn::Tensor;

extern "C" {
    fn wog_dist_nccl_built() -> c_int;
    fn wog_dist_string_free(s: *mut c_char);
    #[allow(clippy::too_many_arguments)]
    fn wog_dist_group_new(
        backend: c_int,
        master_addr: *const c_char,
        master_port: c_int,
        rank: c_int,
        world: c_int,
        timeout_ms: i64,
        gloo_iface: *const c_char,
        gloo_host: *const c_char,
        out: *mut *mut c_void,
    ) -> *mut c_char;
    fn wog_dist_group_free(g: *mut c_void);
    fn wog_dist_all_reduce(g: *mut c_void, tensors: *mut *mut c_void, n: usize, op: c_int) -> *mut c_char;
    fn wog_dist_broadcast(g: *mut c_void, tensors: *mut *mut c_void, n: usize, root: c_int) -> *mut c_char;
    fn wog_dist_barrier(g: *mut c_void) -> *mut c_char;
    fn wog_dist_all_gather(g: *mut c_void, outputs: *mut *mut c_void, n_out: usize, input: *mut c_void) -> *mut c_char;
}

/// Turns the shim's returned error string (NULL = success) into a Result, freeing it.
fn check(op: &'static str, err: *mut c_char) -> Result<()> {
    if err.is_null() {
        return Ok(());
    }
    // SAFETY: the shim returns either NULL or a NUL-terminated malloc'd string it gives up ownership of.
    let msg = unsafe { CStr::from_ptr(err) }.to_string_lossy().trim().to_string();
    unsafe { wog_dist_string_free(err) };
    Err(DistError::C10d { op, msg })
}

fn cstring(what: &str, s: &str) -> Result<CString> {
    CString::new(s).map_err(|_| DistError::Config(format!("{what} `{s}` contains a NUL byte")))
}

fn raw(t: &Tensor) -> *mut c_void {
    t.as_ptr() as *mut c_void
}

/// Whether the NCCL half of the shim was compiled in.
pub(crate) fn nccl_built() -> bool {
    unsafe { wog_dist_nccl_built() != 0 }
}

/// An owned c10d TCPStore + backend pair (Gloo or NCCL).
pub(crate) struct RawGroup {
    ptr: *mut c_void,
}

// SAFETY: c10d backends are used from one thread at a time here (&mut-free but serialised by the caller's
// collective order); the handle itself is a heap object with no thread affinity.
unsafe impl Send for RawGroup {}

#[derive(Clone, Copy)]
pub(crate) enum ReduceOp {
    Sum = 0,
    Avg = 1,
    Max = 2,
    Min = 3,
}

impl RawGroup {
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn new(
        nccl: bool,
        master_addr: &str,
        master_port: u16,
        rank: usize,
        world: usize,
        timeout_ms: i64,
        gloo_iface: &str,
        gloo_host: &str,
    ) -> Result<Self> {
        let addr = cstring("MASTER_ADDR", master_addr)?;
        let iface = cstring("GLOO_SOCKET_IFNAME", gloo_iface)?;
        let host = cstring("gloo host", gloo_host)?;
        let mut out: *mut c_void = std::ptr::null_mut();
        let err = unsafe {
            wog_dist_group_new(
                nccl as c_int,
                addr.as_ptr(),
                master_port as c_int,
                rank as c_int,
                world as c_int,
                timeout_ms,
                iface.as_ptr(),
                host.as_ptr(),
                &mut out,
            )
        };
        check("init", err)?;
        Ok(Self { ptr: out })
    }

    pub(crate) fn all_reduce(&self, tensors: &[&Tensor], op: ReduceOp) -> Result<()> {
        let mut ptrs: Vec<*mut c_void> = tensors.iter().map(|t| raw(t)).collect();
        check("all_reduce", unsafe { wog_dist_all_reduce(self.ptr, ptrs.as_mut_ptr(), ptrs.len(), op as c_int) })
    }

    pub(crate) fn broadcast(&self, tensors: &[&Tensor], root: usize) -> Result<()> {
        let mut ptrs: Vec<*mut c_void> = tensors.iter().map(|t| raw(t)).collect();
        check("broadcast", unsafe { wog_dist_broadcast(self.ptr, ptrs.as_mut_ptr(), ptrs.len(), root as c_int) })
    }

    pub(crate) fn barrier(&self) -> Result<()> {
        check("barrier", unsafe { wog_dist_barrier(self.ptr) })
    }

    pub(crate) fn all_gather(&self, outputs: &[&Tensor], input: &Tensor) -> Result<()> {
        let mut ptrs: Vec<*mut c_void> = outputs.iter().map(|t| raw(t)).collect();
        check("all_gather", unsafe { wog_dist_all_gather(self.ptr, ptrs.as_mut_ptr(), ptrs.len(), raw(input)) })
    }
}

impl Drop for RawGroup {
    fn drop(&mut self) {
        unsafe { wog_dist_group_free(self.ptr) }
    }
}
