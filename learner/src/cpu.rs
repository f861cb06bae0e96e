//! Process-wide CPU settings for libtorch, applied once at start-up, before
//! any tensor exists: [`tune_for_tensors`] does both.
//!
//! 1. Flush subnormal floats to zero. As SAC trains, Adam's second moments
//!    and small gradients decay into the subnormal range (below 1.2e-38),
//!    where x86 arithmetic takes a microcode assist per operation: measured
//!    here, one thread's SAC update slowed from 8.9 to 12.9 ms after 800
//!    updates and stayed there. The FTZ and DAZ bits of MXCSR make those
//!    values zero, as `torch.set_flush_denormal(True)` does. The bits belong
//!    to a thread, and a new thread inherits its creator's floating-point
//!    environment (pthread_create(3)), so setting them on the main thread
//!    before libtorch starts its thread pool covers every worker.
//! 2. glibc malloc settings for libtorch's traffic of short-lived large tensors.
//!
//! libtorch's CPU allocator is plain `malloc`. A SAC update creates and frees
//! hundreds of tensors of 0.3-0.6 MB; with glibc's defaults many of them are
//! served by fresh `mmap`s (or the heap is trimmed and regrown), so every
//! update pays page faults and page zeroing. Raising the mmap and trim
//! thresholds keeps that memory in the heap for reuse: measured here, a SAC
//! update went from 8.0 ms to 5.8 ms (see README).

/// Largest mmap threshold glibc accepts on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Never give freed heap memory back below this much free at the top.
const TRIM_THRESHOLD: i32 = 1 << 30;
/// Grow the heap in steps of this much.
const TOP_PAD: i32 = 64 << 20;

/// Apply both settings; returns false if any could not be applied (nothing
/// breaks then, it is only slower).
pub fn tune_for_tensors() -> bool {
    let ftz = flush_denormals();
    tune_malloc() && ftz
}

/// Set flush-to-zero and denormals-are-zero on this thread (and so on every
/// thread it starts afterwards). False on a CPU without these bits.
pub fn flush_denormals() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        // FTZ (bit 15) and DAZ (bit 6) of MXCSR; SSE2 is part of x86_64.
        // SAFETY: only the rounding of subnormal results changes; no memory is touched.
        #[allow(deprecated)]
        unsafe {
            use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
            _mm_setcsr(_mm_getcsr() | (1 << 15) | (1 << 6));
        }
        true
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// The malloc settings; false if glibc refused any.
pub fn tune_malloc() -> bool {
    // SAFETY: mallopt only changes allocator parameters; it is called before
    // other threads allocate and with values inside glibc's documented ranges.
    unsafe {
        let a = libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        let b = libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        let c = libc::mallopt(libc::M_TOP_PAD, TOP_PAD);
        a == 1 && b == 1 && c == 1
    }
}

/// The same settings as environment variables, for child processes that are
/// not ours (the PyTorch baseline of the SAC benchmark).
pub fn env_vars() -> [(&'static str, String); 3] {
    [
        ("MALLOC_MMAP_THRESHOLD_", MMAP_THRESHOLD.to_string()),
        ("MALLOC_TRIM_THRESHOLD_", TRIM_THRESHOLD.to_string()),
        ("MALLOC_TOP_PAD_", TOP_PAD.to_string()),
    ]
}

#[cfg(test)]
mod tests {
    use tch::Tensor;

    /// 1e-30 * 1e-10 is subnormal in f32: kept without the setting, zero with
    /// it, and zero in a thread started after it.
    fn product() -> f32 {
        (Tensor::from(1e-30f32) * 1e-10).double_value(&[]) as f32
    }

    #[test]
    fn subnormals_flush_on_this_thread_and_its_children() {
        let plain = std::thread::spawn(product).join().unwrap();
        assert!(plain > 0.0 && plain < f32::MIN_POSITIVE, "a fresh thread keeps subnormals: {plain}");
        let (here, child) = std::thread::spawn(|| {
            assert!(super::flush_denormals());
            (product(), std::thread::spawn(product).join().unwrap())
        })
        .join()
        .unwrap();
        assert_eq!(here, 0.0);
        assert_eq!(child, 0.0);
    }
}
