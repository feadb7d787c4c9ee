//! Compositional visual planning core: the model bundle, the diffusion schedule and the sampler
//! math of "Compositional Visual Planning via Inference-Time Diffusion Scaling" (Algorithm 1),
//! plus its DiffCollage/GSC and unguided baselines. Synchronous code only: no tokio, no gRPC.
//! The exact computation is specified in `docs/sampler.md`.

pub mod batch;
pub mod bundle;
pub mod device;
pub mod error;
pub mod execution;
pub mod guidance;
pub mod host;
pub mod layout;
pub mod noise;
pub mod observation;
pub mod online_thread;
pub mod plan;
pub mod sampler;
pub mod schedule;

pub use bundle::{Bundle, Manifest, Precision};
pub use device::{device_name, parse_device};
pub use error::{PlannerError, Result};
pub use execution::{configure_thread, Execution};
pub use host::HostTensor;
pub use online_thread::ThreadPlan;
pub use plan::{MessagePassing, Method, PlanSpec, WarmStart};
pub use sampler::{FinishedPlan, PlanState, Sampler, StepReport, StepTimings};
pub use tch::Device;

/// Environment for reproducible kernels, each unless already set: MKL's conditional numerical
/// reproducibility in strict mode (`MKL_CBWR=AUTO,STRICT`: on Intel CPUs a GEMM row's result then
/// does not depend on how many rows share the call, which helps fast execution there; replay-exact
/// execution does not need it), and cuBLAS's fixed workspace (`CUBLAS_WORKSPACE_CONFIG=:4096:8`,
/// which its deterministic mode requires). The libraries read them when they first run, so call
/// this before any tensor op and before other threads start (docs/sampler.md).
pub fn configure_reproducibility() {
    for (name, value) in [
        ("MKL_CBWR", "AUTO,STRICT"),
        ("CUBLAS_WORKSPACE_CONFIG", ":4096:8"),
    ] {
        if std::env::var_os(name).is_none() {
            std::env::set_var(name, value);
        }
    }
}

/// The message of a caught panic (`std::panic::catch_unwind`'s payload).
pub fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    match (
        payload.downcast_ref::<&str>(),
        payload.downcast_ref::<String>(),
    ) {
        (Some(s), _) => (*s).to_string(),
        (_, Some(s)) => s.clone(),
        _ => "a panic without a message".into(),
    }
}
