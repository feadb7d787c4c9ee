//! The online denoiser's forward on a thread of its own, so that it overlaps the EMA forward
//! on the caller's thread (the two are independent until the losses of Algorithm 1), and the
//! thread plan that decides when: in small steps, where two single-team forwards side by side
//! beat one after the other with all the cores (libtorch's intra-op parallelism gains little on
//! small GEMMs, and its OpenMP team spins at every barrier). See docs/sampler.md, "Overlapped
//! denoisers", and docs/operations.md, "CPU threads".

use std::cell::{Cell, RefCell};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use tch::{Device, Tensor};

use crate::bundle::TorchModule;
use crate::error::{PlannerError, Result};
use crate::execution::{Execution, Lanes};

/// How a sampler shares libtorch's CPU threads (`Sampler::share_threads`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ThreadPlan {
    /// libtorch threads in all.
    pub threads: i32,
    /// Guided steps of at most this many factors run the online forward on its own thread
    /// beside the EMA forward, each thread with half of `threads`; larger steps and everything
    /// else use all of them on the caller's thread (0: never overlap). Fast execution only.
    pub overlap_max_factors: usize,
    /// Replay-exact: fixed-shape blocks of calls (`replay_block_factors`) on `threads` lanes of
    /// one libtorch thread each (and one on the caller's); fast: the batched calls and the
    /// overlap above.
    pub execution: Execution,
    /// Replay-exact: the factors of one fixed-shape model call (the step's factors in blocks of
    /// this many, padded); 0: one call per request.
    pub replay_block_factors: usize,
}

impl ThreadPlan {
    pub fn half(&self) -> i32 {
        (self.threads / 2).max(1)
    }
}

/// A sampler's thread plan at work: its online thread (fast) or its lanes (replay-exact), and
/// the caller thread's libtorch thread count as last set here (set only when it changes).
pub(crate) struct ThreadSharing {
    plan: ThreadPlan,
    online: Option<OnlineThread>,
    lanes: Option<Lanes>,
    /// `plan.replay_block_factors` as in use: 0 after a failed start-up check of the blocks.
    block: Cell<usize>,
    now: Cell<i32>,
}

impl ThreadSharing {
    /// No overlap (and no thread) without an online module; no overlap in replay-exact.
    pub(crate) fn new(plan: ThreadPlan, online: Option<&Arc<TorchModule>>, device: Device) -> Self {
        let replay = plan.execution == Execution::ReplayExact;
        let online = online
            .filter(|_| plan.overlap_max_factors > 0 && !replay)
            .map(|m| OnlineThread::spawn(m.clone(), device, plan.half()));
        if replay && device != Device::Cpu {
            crate::execution::deterministic_device_kernels();
        }
        let lanes = replay.then(|| Lanes::new(plan.threads.max(1) as usize));
        let plan = ThreadPlan {
            overlap_max_factors: if online.is_some() {
                plan.overlap_max_factors
            } else {
                0
            },
            ..plan
        };
        let me = Self {
            plan,
            online,
            lanes,
            block: Cell::new(plan.replay_block_factors),
            now: Cell::new(0),
        };
        me.use_all();
        me
    }

    pub(crate) fn plan(&self) -> ThreadPlan {
        ThreadPlan {
            replay_block_factors: self.block.get(),
            ..self.plan
        }
    }

    /// Replay-exact calls per request from now on (the blocks failed their check).
    pub(crate) fn unblock(&self) {
        self.block.set(0);
    }

    pub(crate) fn lanes(&self) -> Option<&Lanes> {
        self.lanes.as_ref()
    }

    fn set(&self, n: i32) {
        if self.now.replace(n) != n {
            tch::set_num_threads(n);
        }
    }

    /// All the threads on the caller's: everything but an overlapped step (replay-exact: one,
    /// so that encoding and finishing a plan do not depend on `threads` either). Also frees
    /// what the last overlapped step left for the online thread (a plan ends, or requests
    /// arrive), so that nothing waits there for a step that may not come.
    pub(crate) fn use_all(&self) {
        self.set(if self.lanes.is_some() {
            1
        } else {
            self.plan.threads
        });
        if let Some(thread) = &self.online {
            drop(thread.released.take());
        }
    }

    /// Drops the tensors of a step of `factors` on the online thread after its next forward if
    /// the step overlapped (the next one then likely does too), else here.
    pub(crate) fn release(&self, tensors: Vec<Tensor>, factors: usize) {
        match self.overlap_thread(factors) {
            Some(online) => online.release(tensors),
            None => drop(tensors),
        }
    }

    fn overlap_thread(&self, factors: usize) -> Option<&OnlineThread> {
        (self.online.as_ref()).filter(|_| factors <= self.plan.overlap_max_factors)
    }

    /// The online thread if a step of `factors` overlaps its forwards, after setting the
    /// caller's threads for the step.
    pub(crate) fn overlapping(&self, factors: usize) -> Option<&OnlineThread> {
        let online = self.overlap_thread(factors);
        match online {
            Some(_) => self.set(self.plan.half()),
            None => self.use_all(), // also frees what the last overlapped step left
        }
        online
    }
}

/// A forward's inputs; they go back with the output, so that the tensors the engine thread made
/// are freed there too (cross-thread frees cost the allocator's caches), except the autograd
/// graphs it hands over with `release`, whose freeing is worth moving off the step's path.
struct Inputs {
    x: Tensor,
    t: Tensor,
}

/// A forward, and tensors of the caller's last step to drop here once the output is sent (an
/// autograd graph, whose hundreds of nodes take tens of microseconds to free), so that the
/// caller's step goes on meanwhile and no extra wake-up is paid for them.
struct Job {
    inputs: Inputs,
    release: Vec<Tensor>,
}

type Reply = (Result<Tensor>, Duration, Inputs);

/// A thread that owns nothing but a handle on the online module and runs its forward on request,
/// one at a time.
pub(crate) struct OnlineThread {
    jobs: Option<mpsc::Sender<Job>>,
    /// Tensors for the next job to drop (`release`).
    released: RefCell<Vec<Tensor>>,
    replies: mpsc::Receiver<Reply>,
    thread: Option<std::thread::JoinHandle<()>>,
}

/// A submitted forward; `wait` gives its output and the time the thread spent on it. Dropped
/// unwaited (the caller's step panicked), it still takes the reply, so that the next forward
/// does not read this one's.
pub(crate) struct PendingForward<'a>(Option<&'a mpsc::Receiver<Reply>>);

impl PendingForward<'_> {
    pub(crate) fn wait(mut self) -> (Result<Tensor>, Duration) {
        match self.0.take().expect("waited once").recv() {
            Ok((out, busy, _inputs)) => (out, busy),
            Err(_) => (
                Err(PlannerError::Device(
                    "the online denoiser's thread has stopped".into(),
                )),
                Duration::ZERO,
            ),
        }
    }
}

impl Drop for PendingForward<'_> {
    fn drop(&mut self) {
        if let Some(replies) = self.0.take() {
            let _ = replies.recv();
        }
    }
}

impl OnlineThread {
    /// Starts the thread with `intra_op_threads` libtorch threads of its own.
    pub(crate) fn spawn(module: Arc<TorchModule>, device: Device, intra_op_threads: i32) -> Self {
        let (jobs, rx) = mpsc::channel::<Job>();
        let (reply, replies) = mpsc::channel::<Reply>();
        let thread = std::thread::Builder::new()
            .name("cvp-online".into())
            .spawn(move || {
                crate::execution::configure_thread(intra_op_threads);
                let _guard = tch::no_grad_guard();
                for Job { inputs, release } in rx {
                    // A panic in the forward or the device sync after it (a tensor op's, e.g.
                    // out of memory) fails this forward only; the thread stays up for the next.
                    let (out, busy) =
                        std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                            crate::device::timed(device, || module.run(&[&inputs.x, &inputs.t]))
                        }))
                        .unwrap_or_else(|panic| {
                            let message = crate::panic_message(panic.as_ref());
                            let e = format!("the online denoiser's forward panicked: {message}");
                            (Err(PlannerError::Device(e)), Duration::ZERO)
                        });
                    if reply.send((out, busy, inputs)).is_err() {
                        return;
                    }
                    drop(release);
                }
            })
            .expect("spawn the online denoiser's thread");
        Self {
            jobs: Some(jobs),
            released: RefCell::default(),
            replies,
            thread: Some(thread),
        }
    }

    /// Starts the forward of `x` (no autograd) at timesteps `t`; one at a time (wait for it
    /// before the next).
    pub(crate) fn submit(&self, x: &Tensor, t: &Tensor) -> PendingForward<'_> {
        let job = Job {
            inputs: Inputs {
                x: x.detach(),
                t: t.shallow_clone(),
            },
            release: self.released.take(),
        };
        // A send error means the thread stopped; `wait` then reports it.
        let _ = self.jobs.as_ref().expect("open until drop").send(job);
        PendingForward(Some(&self.replies))
    }

    /// Drops `tensors` on this thread after its next forward.
    fn release(&self, tensors: Vec<Tensor>) {
        self.released.borrow_mut().extend(tensors);
    }
}

impl Drop for OnlineThread {
    fn drop(&mut self) {
        drop(self.jobs.take());
        if let Some(thread) = self.thread.take() {
            let _ = thread.join();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Bundle;

    #[test]
    fn a_forward_dropped_unwaited_does_not_answer_the_next_one() {
        let demo = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../bundles/demo");
        let bundle = Bundle::load(&demo, Device::Cpu).unwrap();
        let online = bundle
            .online
            .clone()
            .expect("the demo bundle has an online denoiser");
        let mut shape = vec![1, bundle.manifest.denoiser.clip_frames as i64];
        shape.extend(bundle.latent_shape());
        let x = |v: f64| Tensor::full(&shape[..], v, (tch::Kind::Float, Device::Cpu));
        let t = Tensor::from_slice(&[10i64]);
        let want = {
            let _guard = tch::no_grad_guard();
            online.run(&[&x(0.25), &t]).unwrap()
        };
        let thread = OnlineThread::spawn(online, Device::Cpu, 1);
        drop(thread.submit(&x(-1.0), &t)); // as when the caller's step panics before `wait`
        let (got, _) = thread.submit(&x(0.25), &t).wait();
        assert!(
            got.unwrap().equal(&want),
            "the reply to the second forward, not the first"
        );
    }
}
