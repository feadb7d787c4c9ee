//! Tensors copied out of libtorch: what leaves the thread that owns the models.

use tch::{Device, Kind, Tensor};

/// A tensor's values as row-major float32 on the host.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct HostTensor {
    pub shape: Vec<i64>,
    pub data: Vec<f32>,
}

impl HostTensor {
    pub fn of(t: &Tensor) -> Self {
        let t = t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
        let mut data = vec![0f32; t.numel()];
        t.copy_data(&mut data, t.numel());
        Self {
            shape: t.size(),
            data,
        }
    }
}
