//! `cvp_device_memory_used_bytes` from NVML (loaded at run time; absent on CPU-only machines).

use std::time::{Duration, Instant};

use cvp_planner::Device;

use crate::metrics as m;

pub struct DeviceMemory {
    nvml: nvml_wrapper::Nvml,
    index: u32,
    label: String,
    last: Instant,
}

impl DeviceMemory {
    pub fn new(device: Device) -> Option<Self> {
        let Device::Cuda(i) = device else { return None };
        match nvml_wrapper::Nvml::init() {
            Ok(nvml) => Some(Self {
                nvml,
                index: i as u32,
                label: format!("cuda:{i}"),
                last: Instant::now() - Duration::from_secs(60),
            }),
            Err(e) => {
                tracing::warn!(error = %e, "NVML unavailable: no cvp_device_memory_used_bytes");
                None
            }
        }
    }

    /// Sets the gauge, at most once a second.
    pub fn update(&mut self) {
        if self.last.elapsed() < Duration::from_secs(1) {
            return;
        }
        self.last = Instant::now();
        if let Ok(info) = self
            .nvml
            .device_by_index(self.index)
            .and_then(|d| d.memory_info())
        {
            metrics::gauge!(m::DEVICE_MEMORY, "device" => self.label.clone()).set(info.used as f64);
        }
    }
}
