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
//! 3. The run's `matmul` setting ([`apply_matmul`]): on a CPU that multiplies
//!    bfloat16 in hardware, float32 matmuls may take their inputs in bfloat16
//!    through oneDNN (AMX tiles on Sapphire Rapids) and sum in float32. Measured here
//!    (docs/performance.md): a SAC update of batch 256, 2 x 300 in about
//!    two thirds of its float32 time. Everything else stays float32.
//!
//! libtorch's CPU allocator is plain `malloc`. A SAC update creates and frees
//! hundreds of tensors of 0.3-0.6 MB; with glibc's defaults many of them are
//! served by fresh `mmap`s (or the heap is trimmed and regrown), so every
//! update pays page faults and page zeroing. Raising the mmap and trim
//! thresholds keeps that memory in the heap for reuse: measured here, a SAC
//! update went from 8.0 ms to 5.8 ms (see README).

/// Whether float32 matmuls can take their inputs in bfloat16 here: the CPU
/// multiplies bfloat16 in hardware (AMX-BF16 or AVX512-BF16, from
/// `/proc/cpuinfo`) and libtorch's oneDNN actually takes that path
/// ([`set_matmul_bf16`] changes a probe product). The flags alone are not
/// enough: on an AMD EPYC with AVX512-BF16 (no AMX) the setting was accepted
/// and every product stayed float32 (3e-7 from it, where bf16 inputs move a
/// product by about 2e-3). Found once per process; leaves the setting off.
pub fn has_bf16_matmul() -> bool {
    static FOUND: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *FOUND.get_or_init(|| cpu_flags_bf16() && bf16_takes_effect())
}

/// The cores this process may run on (its CPU affinity), at least 1.
pub fn cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}

/// The CPU's model name (`/proc/cpuinfo`), or "unknown".
pub fn model_name() -> String {
    let info = std::fs::read_to_string("/proc/cpuinfo").unwrap_or_default();
    let name = info.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string());
    name.filter(|n| !n.is_empty()).unwrap_or_else(|| "unknown".into())
}

fn cpu_flags_bf16() -> bool {
    std::fs::read_to_string("/proc/cpuinfo").is_ok_and(|info| {
        info.lines().find(|l| l.starts_with("flags")).is_some_and(|l| l.split_whitespace().any(|f| f == "amx_bf16" || f == "avx512_bf16"))
    })
}

/// A product of the learner's size with the setting on and off: rounding the
/// inputs to bfloat16's 8-bit mantissa moves it by about 2e-3 (relative norm),
/// float32 summation order by about 1e-7.
fn bf16_takes_effect() -> bool {
    let input = |rows: i64, cols: i64, step: f64| (tch::Tensor::arange(rows * cols, (tch::Kind::Float, tch::Device::Cpu)) * step).sin().view([rows, cols]);
    let (a, w) = (input(256, 300, 0.618), input(300, 300, 0.377));
    if !set_matmul_bf16(false) {
        return false;
    }
    let full = a.mm(&w);
    let on = set_matmul_bf16(true);
    let got = a.mm(&w);
    set_matmul_bf16(false);
    let moved = (&got - &full).norm().double_value(&[]) / full.norm().double_value(&[]);
    on && moved > 1e-5
}

extern "C" {
    /// `cpp/matmul_precision.cpp`: 1 on success.
    fn cdp_set_cpu_matmul_bf16(on: i32) -> i32;
}

/// Let (or stop) libtorch run float32 matmuls on the CPU (mm, addmm, bmm,
/// baddbmm) through oneDNN in bfloat16: inputs rounded to bfloat16's 8-bit
/// mantissa, products accumulated in float32, results float32, as
/// `torch.backends.mkldnn.matmul.fp32_precision = "bf16"` does in PyTorch.
/// Weights, gradients, optimiser state and every other op stay float32.
/// Process-wide; returns false if libtorch refused.
pub fn set_matmul_bf16(on: bool) -> bool {
    // SAFETY: the shim only writes a field of libtorch's global context and catches every exception.
    unsafe { cdp_set_cpu_matmul_bf16(i32::from(on)) == 1 }
}

/// Apply the run's `matmul` setting for `device`; returns whether float32
/// matmuls now run in bfloat16 on the CPU (and logs it). `bf16` without the
/// hardware is an error that names the setting.
pub fn apply_matmul(choice: cdp_shared::schema::MatmulPrecision, device: tch::Device) -> anyhow::Result<bool> {
    use cdp_shared::schema::MatmulPrecision::*;
    let hardware = has_bf16_matmul();
    let on = match choice {
        Fp32 => false,
        Auto => hardware && device == tch::Device::Cpu,
        Bf16 if !hardware => anyhow::bail!("matmul = \"bf16\" needs a CPU on which libtorch multiplies bfloat16 in hardware (AMX-BF16, or AVX512-BF16 where oneDNN uses it) and this one does not; use \"auto\" or \"fp32\""),
        Bf16 => true,
    };
    anyhow::ensure!(set_matmul_bf16(on), "libtorch refused to set the float32 matmul precision to {}", if on { "bf16" } else { "fp32" });
    tracing::info!(setting = ?choice, bf16 = on, "float32 matmuls on the CPU");
    Ok(on)
}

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
