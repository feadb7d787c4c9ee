//! Devices: parsing the `--device` value, naming it, and timing work on it.

use std::time::{Duration, Instant};

use tch::Device;

use crate::error::{PlannerError, Result};

/// Parses `cpu`, `cuda` or `cuda:N`; fails with a clear message when CUDA is asked for and absent.
pub fn parse_device(name: &str) -> Result<Device> {
    let device = match name {
        "cpu" => Device::Cpu,
        "cuda" => Device::Cuda(0),
        other => match other.strip_prefix("cuda:").map(str::parse::<usize>) {
            Some(Ok(i)) => Device::Cuda(i),
            _ => {
                return Err(PlannerError::Device(format!(
                    "unknown device '{name}': expected 'cpu', 'cuda' or 'cuda:N'"
                )))
            }
        },
    };
    if let Device::Cuda(i) = device {
        let count = tch::Cuda::device_count();
        if !tch::Cuda::is_available() || i as i64 >= count {
            return Err(PlannerError::Device(format!(
                "device '{name}' requested but CUDA reports {count} usable device(s) \
                 (is libtorch_cuda linked and a GPU visible?)"
            )));
        }
    }
    Ok(device)
}

/// Human-readable device name, as reported in metrics and GetModelInfo.
pub fn device_name(device: Device) -> String {
    match device {
        Device::Cpu => "cpu".into(),
        Device::Cuda(i) => format!("cuda:{i}"),
        Device::Mps => "mps".into(),
        Device::Vulkan => "vulkan".into(),
    }
}

/// Waits for the device's queued work (CUDA kernels run asynchronously).
pub(crate) fn sync(device: Device) {
    if let Device::Cuda(i) = device {
        tch::Cuda::synchronize(i as i64);
    }
}

/// `f`'s result and its wall time on `device`, its queued kernels included.
pub(crate) fn timed<T>(device: Device, f: impl FnOnce() -> T) -> (T, Duration) {
    let t0 = Instant::now();
    let out = f();
    sync(device);
    (out, t0.elapsed())
}
