//! glibc malloc settings for libtorch's traffic of short-lived large tensors.
//!
//! libtorch's CPU allocator is plain `malloc`. A SAC update creates and frees
//! hundreds of tensors of 0.3-0.6 MB; with glibc's defaults many of them are
//! served by fresh `mmap`s (or the heap is trimmed and regrown), so every
//! update pays page faults and page zeroing. Raising the mmap and trim
//! thresholds keeps that memory in the heap for reuse: measured here, a SAC
//! update went from 8.0 ms to 5.8 ms (see README). Call once at start-up,
//! before any tensor exists.

/// Largest mmap threshold glibc accepts on 64-bit (DEFAULT_MMAP_THRESHOLD_MAX).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Never give freed heap memory back below this much free at the top.
const TRIM_THRESHOLD: i32 = 1 << 30;
/// Grow the heap in steps of this much.
const TOP_PAD: i32 = 64 << 20;

/// Apply the settings; returns false if glibc refused any (nothing breaks then,
/// it is only slower).
pub fn tune_for_tensors() -> bool {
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
