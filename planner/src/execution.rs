//! How a sampler executes the model calls of a step: `ReplayExact` runs every request's calls
//! on its own (shapes fixed by the request alone, one libtorch thread per call, requests and the
//! two denoisers of a request spread over lanes), so that a plan's bits never depend on what
//! shares its batch; `Fast` stacks the factors of all requests into one call per model. See
//! docs/sampler.md, "Replay-exact execution".

use std::fmt;
use std::str::FromStr;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Execution {
    /// A plan depends only on (bundle, request, seed, device kind): per-request model calls.
    #[default]
    ReplayExact,
    /// One batched call per model and step; a plan may differ in its last bits with what
    /// shares its batch (GEMM kernels chosen by shape).
    Fast,
}

impl Execution {
    pub fn label(self) -> &'static str {
        match self {
            Execution::ReplayExact => "replay-exact",
            Execution::Fast => "fast",
        }
    }
}

impl fmt::Display for Execution {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.label())
    }
}

impl FromStr for Execution {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "replay-exact" => Ok(Execution::ReplayExact),
            "fast" => Ok(Execution::Fast),
            other => Err(format!(
                "unknown execution '{other}': expected 'replay-exact' or 'fast'"
            )),
        }
    }
}

mod libtorch {
    use std::ffi::c_void;
    extern "C" {
        // `at::globalContext()` and three of `at::Context`'s setters (ATen/Context.h), which tch
        // does not wrap; a member function takes `this` first.
        #[link_name = "_ZN2at13globalContextEv"]
        pub fn global_context() -> *mut c_void;
        #[link_name = "_ZN2at7Context21setDeterministicCuDNNEb"]
        pub fn set_deterministic_cudnn(context: *mut c_void, on: bool);
        #[link_name = "_ZN2at7Context17setBenchmarkCuDNNEb"]
        pub fn set_benchmark_cudnn(context: *mut c_void, on: bool);
        #[link_name = "_ZN2at7Context26setDeterministicAlgorithmsEbb"]
        pub fn set_deterministic_algorithms(context: *mut c_void, on: bool, warn_only: bool);
        // `torch::jit::setGraphExecutorOptimize(bool)` (torch/csrc/jit/runtime/graph_executor.h),
        // a thread-local switch that tch does not wrap.
        #[link_name = "_ZN5torch3jit24setGraphExecutorOptimizeEb"]
        pub fn set_graph_executor_optimize(optimize: bool);
        #[link_name = "_ZN5torch3jit24getGraphExecutorOptimizeEv"]
        pub fn get_graph_executor_optimize() -> bool;
    }
}

/// Sets up the calling thread for model calls: `intra_op_threads` libtorch threads, and
/// TorchScript's graph optimisation off. With it on, the profiling executor swaps in an
/// optimised graph after the first calls (autodiff subgraphs whose input gradient rounds
/// differently) and falls back for shapes it did not profile, so a call's bits would depend on
/// the calls before it. Off, every call runs the module's graph as written, as the Python
/// reference does (`torch.jit.optimized_execution(False)`). Both settings are per thread: call
/// this on every thread that runs a module, before its first call.
pub fn configure_thread(intra_op_threads: i32) {
    tch::set_num_threads(intra_op_threads.max(1));
    // SAFETY: a plain setter of a thread-local bool in libtorch_cpu, which torch-sys links.
    unsafe { libtorch::set_graph_executor_optimize(false) };
}

/// For replay-exact execution on CUDA (process-wide): cuDNN picks deterministic algorithms by
/// shape without benchmarking, and ATen's deterministic implementations are used where an op
/// has one (warning, not failing, where it has none; the start-up check then shows it). With
/// `CUBLAS_WORKSPACE_CONFIG` set (`configure_reproducibility`) and per-request calls, a GEMM's
/// kernel depends on the request's shapes only.
pub fn deterministic_device_kernels() {
    // SAFETY: plain setters on libtorch's global context, which outlives the process's threads.
    unsafe {
        let context = libtorch::global_context();
        libtorch::set_benchmark_cudnn(context, false);
        libtorch::set_deterministic_cudnn(context, true);
        libtorch::set_deterministic_algorithms(context, true, true);
    }
}

/// Whether TorchScript graph optimisation is on for the calling thread.
pub fn graph_optimisation_enabled() -> bool {
    // SAFETY: a plain getter of a thread-local bool in libtorch_cpu.
    unsafe { libtorch::get_graph_executor_optimize() }
}

/// The worker threads of replay-exact steps: each runs libtorch with one intra-op thread, so
/// a call's result does not depend on how many threads share it, and no OpenMP team waits at a
/// barrier for a core that another process took.
pub(crate) struct Lanes {
    pool: rayon::ThreadPool,
}

impl Lanes {
    pub(crate) fn new(lanes: usize) -> Self {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(lanes.max(1))
            .thread_name(|i| format!("cvp-lane-{i}"))
            .start_handler(|_| configure_thread(1))
            .build()
            .expect("start the replay lanes");
        Self { pool }
    }

    /// Runs `f` on the lanes (its `rayon` calls spread over them); the caller waits.
    pub(crate) fn install<R: Send>(&self, f: impl FnOnce() -> R + Send) -> R {
        self.pool.install(f)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn labels_round_trip_and_configure_thread_turns_optimisation_off() {
        for e in [Execution::ReplayExact, Execution::Fast] {
            assert_eq!(e.label().parse::<Execution>(), Ok(e));
        }
        assert!("exact".parse::<Execution>().is_err());
        std::thread::spawn(|| {
            assert!(graph_optimisation_enabled(), "libtorch's default");
            configure_thread(1);
            assert!(!graph_optimisation_enabled());
            assert_eq!(tch::get_num_threads(), 1);
        })
        .join()
        .unwrap();
    }
}
