//! The pending queue and the admission rule, apart from the models: first in, first out within
//! the batch's factor budget. Pure functions over the queue, tested without a model.

use std::collections::VecDeque;
use std::time::Instant;

use super::Job;

/// Whether `job` stays at a step boundary `now`: not if its client went away (its event receiver
/// is closed; dropped silently) or its deadline passed (failed with DEADLINE_EXCEEDED).
pub fn stays(job: &Job, now: Instant) -> bool {
    if job.events.is_closed() {
        tracing::debug!(parent: &job.span, "client gone; leaving");
        return false;
    }
    if let Some(e) = job.expired(now) {
        job.fail(e);
        return false;
    }
    true
}

/// How many of the queued requests (their factor counts, front first) join a batch already
/// stepping `running_factors` factors of `running` requests, within `max_batch_factors`: FIFO
/// while they fit; one larger than the whole budget runs, alone, when nothing else does.
pub fn admissible(
    queued: impl IntoIterator<Item = usize>,
    running: usize,
    running_factors: usize,
    max_batch_factors: usize,
) -> usize {
    let mut budget = max_batch_factors.saturating_sub(running_factors);
    let mut taken = 0;
    for f in queued {
        if f <= budget || (running == 0 && taken == 0) {
            budget = budget.saturating_sub(f);
            taken += 1;
        } else {
            break;
        }
    }
    taken
}

/// The requests waiting for the engine, in arrival order.
#[derive(Default)]
pub struct Queue {
    pending: VecDeque<Job>,
}

impl Queue {
    pub fn push(&mut self, job: Job) {
        self.pending.push_back(job);
    }

    pub fn is_empty(&self) -> bool {
        self.pending.is_empty()
    }

    /// Drops those that do not `stay`; returns how many left the queue.
    pub fn evict(&mut self, now: Instant) -> usize {
        let before = self.pending.len();
        self.pending.retain(|job| stays(job, now));
        before - self.pending.len()
    }

    /// Takes the `admissible` requests from the front.
    pub fn take_admissible(
        &mut self,
        running: usize,
        running_factors: usize,
        max_batch_factors: usize,
    ) -> Vec<Job> {
        let n = admissible(
            self.pending.iter().map(|j| j.request.spec.factors),
            running,
            running_factors,
            max_batch_factors,
        );
        self.pending.drain(..n).collect()
    }

    /// Empties the queue.
    pub fn take_all(&mut self) -> Vec<Job> {
        self.pending.drain(..).collect()
    }
}

#[cfg(test)]
pub(super) mod tests {
    use super::*;
    use crate::deadline::Timing;
    use crate::engine::EngineEvent;
    use crate::engine::ValidPlanRequest;
    use crate::error::ServiceError;
    use cvp_planner::observation::Observation;
    use cvp_planner::{MessagePassing, Method, PlanSpec};
    use std::time::Duration;
    use tokio::sync::mpsc;

    /// A job of `factors` factors and the receiver of its events; `seed` tells jobs apart.
    pub fn job(seed: u64, factors: usize) -> (Job, mpsc::UnboundedReceiver<EngineEvent>) {
        let (events, rx) = mpsc::unbounded_channel();
        let request = ValidPlanRequest {
            request_id: format!("seed-{seed}"),
            spec: PlanSpec {
                method: Method::Compositional(MessagePassing::SyncAsync),
                factors,
                sampling_steps: 4,
                guidance_weight: 0.6,
                discount: 0.6,
                seed,
                warm: None,
            },
            start: Observation::Latent(vec![-0.5; 64]),
            goal: Observation::Latent(vec![0.5; 64]),
            preview_every: 0,
            progress_every: 1,
            return_frames: false,
            frozen_actions: vec![],
            schedule: Default::default(),
            safety: crate::safety::test_request(),
        };
        let timing = Timing {
            arrived: Instant::now(),
            deadline: None,
        };
        let job = Job {
            request,
            timing,
            events,
            preview: Default::default(),
            span: tracing::Span::none(),
        };
        (job, rx)
    }

    fn seeds(jobs: &[Job]) -> Vec<u64> {
        jobs.iter().map(|j| j.request.spec.seed).collect()
    }

    #[test]
    fn admission_is_first_in_first_out_within_the_factor_budget() {
        // Budget 8, nothing running: 3 + 3 fit, the 4 would not, and the 1 behind it waits
        // its turn (no overtaking).
        assert_eq!(admissible([3, 3, 4, 1], 0, 0, 8), 2);
        // With 6 factors running only 2 are left.
        assert_eq!(admissible([3, 2], 1, 6, 8), 0);
        assert_eq!(admissible([2, 1], 1, 6, 8), 1);
        // Exactly the budget.
        assert_eq!(admissible([4, 4], 0, 0, 8), 2);
        // A request larger than the whole budget runs alone when nothing else runs ...
        assert_eq!(admissible([20, 1], 0, 0, 8), 1);
        // ... and waits while something does.
        assert_eq!(admissible([20], 1, 2, 8), 0);
        // Over budget already (a large request running): nothing joins.
        assert_eq!(admissible([1], 1, 20, 8), 0);
        assert_eq!(admissible([], 0, 0, 8), 0);
    }

    #[test]
    fn the_queue_hands_out_its_front_in_order() {
        let mut q = Queue::default();
        let mut receivers = Vec::new();
        for (seed, f) in [(1, 3), (2, 3), (3, 4), (4, 1)] {
            let (j, rx) = job(seed, f);
            q.push(j);
            receivers.push(rx);
        }
        assert_eq!(seeds(&q.take_admissible(0, 0, 8)), [1, 2]);
        assert_eq!(seeds(&q.take_admissible(2, 6, 8)), Vec::<u64>::new());
        assert_eq!(seeds(&q.take_admissible(0, 0, 8)), [3, 4]);
        assert!(q.is_empty());
    }

    #[test]
    fn eviction_drops_gone_clients_and_fails_expired_requests() {
        let now = Instant::now();
        let mut q = Queue::default();
        let (kept, mut kept_rx) = job(1, 1);
        let (gone, gone_rx) = job(2, 1);
        let (mut late, mut late_rx) = job(3, 1);
        late.timing.deadline = Some(now);
        let (mut early, mut early_rx) = job(4, 1);
        early.timing.deadline = Some(now + Duration::from_secs(60));
        for j in [kept, gone, late, early] {
            q.push(j);
        }
        drop(gone_rx);
        assert_eq!(q.evict(now), 2);
        assert_eq!(seeds(&q.take_all()), [1, 4]);
        match late_rx.try_recv() {
            Ok(EngineEvent::Failed(ServiceError::DeadlineExceeded { .. })) => {}
            other => panic!("expected DEADLINE_EXCEEDED, got {other:?}"),
        }
        assert!(kept_rx.try_recv().is_err(), "the kept one hears nothing");
        assert!(early_rx.try_recv().is_err());
    }
}
