//! Which libtorch device the learner computes on.
//!
//! `auto` picks the first CUDA GPU when libtorch sees one and the CPU
//! otherwise; `cpu`, `cuda` and `cuda:N` insist, and asking for a GPU that is
//! not there is an error that says why (CPU-only libtorch, or no GPU visible).

use anyhow::{bail, Result};
use serde::Serialize;
use tch::{Device, Kind, Tensor};

pub use cdp_shared::schema::DeviceChoice;

/// The libtorch variant this binary was built against (`cpu` or `cuda`), as
/// recorded by deploy/setup.sh.
pub const TORCH_VARIANT: &str = match option_env!("CDP_TORCH_VARIANT") {
    Some(v) => v,
    None => "unknown",
};

/// Whether libtorch_cuda.so was linked in (the CUDA libtorch was found at build time).
pub const LINKED_TORCH_CUDA: bool = cfg!(cdp_torch_cuda);

/// The device `choice` names, or why it cannot be had.
pub fn resolve(choice: DeviceChoice) -> Result<Device> {
    let gpus = if tch::Cuda::is_available() { tch::Cuda::device_count() as usize } else { 0 };
    match choice {
        DeviceChoice::Cpu => Ok(Device::Cpu),
        DeviceChoice::Auto if gpus > 0 => Ok(Device::Cuda(0)),
        DeviceChoice::Auto => Ok(Device::Cpu),
        DeviceChoice::Cuda(n) if n < gpus => Ok(Device::Cuda(n)),
        DeviceChoice::Cuda(n) if !LINKED_TORCH_CUDA => bail!(
            "device cuda:{n} asked for, but this build links the CPU-only libtorch \
             (set up with `deploy/setup.sh --cuda` and rebuild)"
        ),
        DeviceChoice::Cuda(n) => bail!("device cuda:{n} asked for, but libtorch sees {gpus} CUDA device(s)"),
    }
}

/// What `cdp-learner device` reports.
#[derive(Debug, Serialize)]
pub struct DeviceReport {
    pub torch_variant: &'static str,
    pub linked_torch_cuda: bool,
    pub cuda_available: bool,
    pub cudnn_available: bool,
    pub cuda_devices: i64,
    pub cpu_threads: i32,
    pub chosen: String,
    /// A 256x256 matmul on the chosen device matched the CPU result.
    pub matmul_check: bool,
}

/// Probe libtorch and run one small computation on `choice`'s device.
/// Set up libtorch for a run of `config`: CPU tuning, the device it names
/// (refused if absent), and its matmul precision; returns (device, bf16 inputs).
pub fn prepare(config: &cdp_shared::schema::RunConfig) -> Result<(Device, bool)> {
    crate::cpu::tune_for_tensors();
    let device = resolve(config.device.parse::<DeviceChoice>().map_err(anyhow::Error::msg)?)?;
    let bf16 = crate::cpu::apply_matmul(config.matmul, device)?;
    Ok((device, bf16))
}

pub fn report(choice: DeviceChoice) -> Result<DeviceReport> {
    let device = resolve(choice)?;
    let a = Tensor::randn([256, 256], (Kind::Float, Device::Cpu));
    let expected = a.matmul(&a);
    let on_device = a.to_device(device);
    let got = on_device.matmul(&on_device).to_device(Device::Cpu);
    let max_err = (got - expected).abs().max().double_value(&[]);
    Ok(DeviceReport {
        torch_variant: TORCH_VARIANT,
        linked_torch_cuda: LINKED_TORCH_CUDA,
        cuda_available: tch::Cuda::is_available(),
        cudnn_available: tch::Cuda::cudnn_is_available(),
        cuda_devices: tch::Cuda::device_count(),
        cpu_threads: tch::get_num_threads(),
        chosen: format!("{device:?}"),
        matmul_check: max_err < 1e-2,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_refuses_device_names() {
        assert_eq!("cuda:1".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(1)));
        assert_eq!("cuda".parse::<DeviceChoice>(), Ok(DeviceChoice::Cuda(0)));
        let err = "gpu".parse::<DeviceChoice>().unwrap_err();
        assert!(err.contains("'gpu'") && err.contains("cuda:N"), "{err}");
        assert_eq!(resolve(DeviceChoice::Cpu).unwrap(), Device::Cpu);
    }

    #[test]
    fn a_missing_gpu_is_an_error_not_a_fallback() {
        if tch::Cuda::is_available() {
            return; // On a GPU machine cuda:0 exists; the check below is for CPU machines.
        }
        let err = resolve(DeviceChoice::Cuda(0)).unwrap_err().to_string();
        assert!(err.contains("cuda:0"), "{err}");
        assert_eq!(resolve(DeviceChoice::Auto).unwrap(), Device::Cpu);
    }
}
