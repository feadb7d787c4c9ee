//! The controller-side closed loop (no libtorch). The controller calls `Executor::tick` at its
//! control rate; the executor hands out one action per tick, replans in the background (every
//! `replan_every` actions, or when the observed pose is off the plan by `deviation_m`), freezes
//! the actions that will run while a replan is out (from the measured replan latency; the first,
//! cold, plan does not count), merges an arriving plan at the index the robot has reached, and
//! never hands out an action of a plan past its `valid_until`: it holds the last pose instead.
//! A robot found farther than `reanchor_m` from its last command (pushed, pulled, stopped) is
//! held where it is (or, with `hold_margin_m`, moved clear of the safety profile's keep-out
//! boxes) and planned for afresh: the old plan's next targets would be a jump. A warm
//! replan whose hand-over (its first new action) would step farther than `max_handover_step_m`
//! (as one that overran its frozen prefix can) is refused: the old plan runs on and a new replan
//! starts at once. A session whose commands have held still for `stall_ticks` ticks (a warm
//! replan keeps the previous plan's mode, e.g. hovering beside a part it let go of too early)
//! takes its next due replan cold.
//!
//! Replans are warm-started from the previous plan and carry it whole, so any replica serves
//! them (README, "Closed-loop control"; docs/sampler.md, "Warm starts").

use std::sync::{Arc, Mutex};
use std::time::Instant;

use tokio::sync::oneshot;
use tonic::Status;

use crate::{proto as pb, Client};

/// The controller's clock, in ns (any epoch; monotonic).
pub type ControllerClock = Arc<dyn Fn() -> i64 + Send + Sync>;

#[derive(Debug, Clone)]
pub struct ExecutorOptions {
    /// The plan request: goal and options (each plan's start is the latest observation).
    pub request: pb::PlanRequest,
    /// Replan after this many actions of the current plan ran (k).
    pub replan_every: usize,
    /// Also replan when the observed position is farther than this from the last commanded one
    /// (metres; infinite: never).
    pub deviation_m: f64,
    /// When the observed position is farther than this from the last commanded one (metres;
    /// infinite: never), drop the plan and any replan in flight, hold the observed pose and plan
    /// cold from there. Set it to the cell's step limit (the safety profile's
    /// `max_translation_step_m`).
    pub reanchor_m: f64,
    /// Refuse an arriving warm replan whose hand-over, its first new action, steps farther than
    /// this from the action before it (metres; infinite: never): keep running the current plan
    /// and replan at once. Set it to the cell's step limit too. The server's gate bounds the step
    /// from the last frozen action; a replan that arrives after its frozen prefix ran out (an
    /// overrun) hands over from the last command instead, which nothing else bounds.
    pub max_handover_step_m: f64,
    /// `ReplanContext.warm_start_level`; `None`: the server's default (0.3).
    pub warm_start_level: Option<f32>,
    /// Frozen actions while neither a replan latency nor a cold plan's is measured yet. Once a
    /// cold plan arrived, the first replan's latency is predicted from it: its seconds per
    /// denoising step times the steps a warm start runs (level × the first plan's steps).
    pub initial_frozen: u32,
    /// The frozen prefix covers `latency_margin ×` the longest of the last replan latencies.
    pub latency_margin: f64,
    /// SyncClock exchanges at start (the shortest round trip is kept).
    pub clock_samples: usize,
    /// Cold plans (the first, a re-anchor's, one after the plan ran out) ask for this many
    /// samples at once, which the server batches, and take the first in order that its safety
    /// gate lets out: a refused sample (through a keep-out box) then costs no second wait. A seed
    /// the request fixes gives the samples that seed, +1, +2 …
    pub cold_candidates: usize,
    /// Sampling steps of the cold plans after the first (a re-anchor's, one after the plan ran
    /// out), while the robot holds; `None`: the request's. Fewer steps end the hold sooner, and
    /// the server's gate still refuses a rougher sample that would run into a keep-out box.
    pub cold_sampling_steps: Option<u32>,
    /// When the commands have held still for this many ticks (within 4 cm of the first of them,
    /// the gripper within 0.5 of its), the next due replan is a cold plan, sampled afresh
    /// rather than warm-started from a plan that holds still; `None`: never. A warm replan keeps
    /// its plan's mode: on the demo cell, one that let the cube go a few cm short of the goal
    /// hovers beside it, where a cold plan may grasp it again (docs/results.md, "Closed loop").
    pub stall_ticks: Option<usize>,
    /// When the robot was pushed off its plan (`reanchor_m`), hold the observed position moved
    /// away from the safety profile's keep-out boxes to their clearance + this margin and into
    /// its workspace shrunk by it, at most one step (`cvp_safety::hold_clear`); `None`: hold
    /// where observed. The profile is the client's local one (`ClientOptions::safety`), else the
    /// server's default. Set it to two or three times the cell's tracking error: a hold lasts
    /// the whole cold plan, and beside a wall the tracking error meets it on one of those ticks.
    pub hold_margin_m: Option<f64>,
}

impl Default for ExecutorOptions {
    fn default() -> Self {
        Self {
            request: pb::PlanRequest::default(),
            replan_every: 4,
            deviation_m: 0.05,
            reanchor_m: 0.10,
            max_handover_step_m: 0.10,
            warm_start_level: None,
            initial_frozen: 3,
            latency_margin: 1.25,
            clock_samples: 5,
            cold_candidates: 1,
            cold_sampling_steps: None,
            stall_ticks: None,
            hold_margin_m: None,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// No plan yet (or the last one was dropped).
    NoPlan,
    /// Every action of the plan ran and its successor has not arrived.
    PlanRanOut,
    /// The plan is past its `valid_until`: none of its actions may run any more.
    Stale,
    /// The robot is farther than `reanchor_m` from its last command: held where it is until a
    /// cold plan from there arrives.
    Displaced,
}

/// What the controller does this tick.
#[derive(Debug, Clone, PartialEq)]
pub enum Command {
    /// Run this action (absolute target, in the bundle's action layout).
    Move {
        index: u32,
        values: Vec<f32>,
        /// When it was scheduled to run, controller clock (ns).
        time_ns: i64,
    },
    /// Hold the last commanded pose (`values`; empty before the first action).
    Hold {
        values: Vec<f32>,
        reason: HoldReason,
    },
}

/// What the executor did, for metrics and logs.
#[derive(Debug, Clone, Default)]
pub struct ExecutorStats {
    pub ticks: u64,
    pub moves: u64,
    pub holds: u64,
    /// Plans requested after the first: warm replans and cold ones (a plan that ran out).
    pub replans: u64,
    pub warm_replans: u64,
    pub cold_plans: u64,
    pub failed_replans: u64,
    /// Replans triggered by the pose deviation (the others: every `replan_every` actions).
    pub deviation_replans: u64,
    /// Times the robot was farther than `reanchor_m` from its command (held, planned cold).
    pub reanchors: u64,
    /// Plans that arrived after the robot had passed their last action or their valid_until.
    pub stale_plans: u64,
    /// Replans given up while still out: past the time their plan could have lasted.
    pub abandoned_replans: u64,
    /// SyncClock exchanges after the first (every 30 s, and after a clock error).
    pub clock_resyncs: u64,
    /// Plans that arrived after their frozen prefix ran out (merged further in, or refused).
    pub overruns: u64,
    /// Warm replans refused on arrival: their hand-over would have stepped farther than
    /// `max_handover_step_m`.
    pub refused_handovers: u64,
    /// Due replans made cold because the commands had held still for `stall_ticks` ticks.
    pub stalls: u64,
    /// Wall-clock latency of each replan (s), and its denoising steps.
    pub replan_latencies_s: Vec<f64>,
    pub denoising_steps: Vec<u32>,
    /// The position step (m) from the last action of the old plan to the first new one at
    /// each hand-over.
    pub handover_jumps_m: Vec<f64>,
    pub last_error: Option<String>,
}

impl ExecutorStats {
    pub fn max_handover_jump_m(&self) -> f64 {
        self.handover_jumps_m.iter().copied().fold(0.0, f64::max)
    }
}

/// A replan's latency before any was measured: the last cold plan's seconds per denoising step
/// times the steps a warm start at `level` of the session's first plan (`first_steps`) runs.
fn predicted_replan_s(cold_step_s: f64, first_steps: u32, level: f32) -> f64 {
    cold_step_s * (level as f64 * first_steps as f64).round().max(1.0)
}

/// Commands hold still while they stay within this (m) of the first of them, and their gripper
/// within `STILL_GRIPPER` of its (`ExecutorOptions::stall_ticks`): a plan hovering in place
/// jitters by a few cm, one in motion moves farther, a grasp or a release moves the gripper.
const STILL_RADIUS_M: f64 = 0.04;
const STILL_GRIPPER: f64 = 0.5;

/// How many latencies the frozen prefix is sized from.
const LATENCY_WINDOW: usize = 5;
/// The clock offset is measured again this often (controller clock), and after a clock error.
const RESYNC_EVERY_NS: i64 = 30_000_000_000;

struct Active {
    plan: pb::PlanResult,
    first_index: u32,
    /// 0: the server gave no times (no clock).
    valid_until_ns: i64,
}

type Reply = (Result<pb::PlanResult, Status>, f64);

struct Pending {
    reply: oneshot::Receiver<Reply>,
    task: tokio::task::JoinHandle<()>,
    /// Controller clock: past this the plan could no longer be used (its best valid_until).
    give_up_ns: i64,
    /// Session index of the new plan's first action (a warm replan's), at the observation.
    first: u32,
    frozen: u32,
    warm: bool,
}

pub struct Executor {
    client: Client,
    options: ExecutorOptions,
    now_ns: ControllerClock,
    /// The offset and round trip plans use; replans measure it again (`resync`).
    clock: Arc<Mutex<pb::ControllerClock>>,
    synced_at_ns: i64,
    clock_suspect: bool,
    rate_hz: f64,
    /// Actions per plan (the options' factors; the first plan's length).
    plan_len: usize,
    clip_frames: u32,
    position: Option<[usize; 3]>,
    gripper: Option<usize>,
    active: Option<Active>,
    /// Session index of the next action to run.
    next_index: u32,
    since_replan: usize,
    /// The first command of those that held still, and how many ticks since (`stall_ticks`).
    still_from: Vec<f32>,
    still_ticks: usize,
    pending: Option<Pending>,
    arrived: Option<(Reply, Pending)>,
    /// The index whose move is the hand-over (the first new, not frozen, action).
    handover_at: Option<u32>,
    last: Vec<f32>,
    latencies: Vec<f64>,
    /// Seconds per denoising step of the last cold plan.
    cold_step_s: Option<f64>,
    /// Denoising steps of the session's first plan (the request's sampling steps).
    first_plan_steps: Option<u32>,
    stats: ExecutorStats,
    runtime: tokio::runtime::Handle,
    /// What a displaced hold keeps clear of (with `hold_margin_m`).
    hold_profile: Option<Arc<cvp_safety::Profile>>,
}

impl Executor {
    /// Measures the clock, then makes the session's first (cold) plan from `observation` and
    /// `pose` (the current end-effector pose, in the bundle's layout; may be empty). Must run
    /// inside a tokio runtime; replans then run on it in the background.
    pub async fn start(
        client: Client,
        options: ExecutorOptions,
        now_ns: ControllerClock,
        observation: pb::Observation,
        pose: Vec<f32>,
    ) -> Result<Self, Status> {
        let info = client.model_info().await?;
        let clock = client
            .sync_clock(|| now_ns(), options.clock_samples)
            .await?;
        let layout = cvp_safety::ActionLayout::from_names(&info.action_layout);
        let hold_profile = match options.hold_margin_m {
            None => None,
            Some(m) if !(m.is_finite() && m >= 0.0) => {
                return Err(Status::invalid_argument(format!(
                    "hold_margin_m must be finite and >= 0, got {m}"
                )))
            }
            Some(_) => Some(match &client.safety {
                Some(local) => local.clone(),
                None => Arc::new(server_profile(&info)?),
            }),
        };
        let mut executor = Self {
            position: layout.position(),
            gripper: layout.gripper(),
            rate_hz: info.control_rate_hz,
            clip_frames: info.clip_frames,
            client,
            options,
            synced_at_ns: now_ns(),
            now_ns,
            clock: Arc::new(Mutex::new(clock)),
            clock_suspect: false,
            plan_len: 0,
            active: None,
            next_index: 0,
            since_replan: 0,
            still_from: vec![],
            still_ticks: 0,
            pending: None,
            arrived: None,
            handover_at: None,
            last: pose.clone(),
            latencies: vec![],
            cold_step_s: None,
            first_plan_steps: None,
            stats: ExecutorStats::default(),
            runtime: tokio::runtime::Handle::current(),
            hold_profile,
        };
        let request = executor.request(observation, pose, None);
        let candidates = executor.cold_candidates(request);
        let plan = first_accepted(&executor.client, candidates).await;
        if let Err(status) = &plan {
            executor.refused_cold(status);
        }
        let plan = plan?;
        executor.stats.cold_plans += 1;
        executor.plan_len = plan.actions.len();
        executor.adopt(plan, 0, 0);
        Ok(executor)
    }

    pub fn stats(&self) -> &ExecutorStats {
        &self.stats
    }

    /// The clock offset and round trip the plans use.
    pub fn clock(&self) -> pb::ControllerClock {
        *self.clock.lock().unwrap()
    }

    /// The plan actions are taken from now.
    pub fn plan(&self) -> Option<&pb::PlanResult> {
        self.active.as_ref().map(|a| &a.plan)
    }

    /// One control tick: merge a plan that arrived, start a replan when one is due (calling
    /// `observe` for the current observation), and say what to run now. `pose` is the observed
    /// end-effector pose (may be empty: then no deviation trigger).
    pub fn tick(&mut self, pose: &[f32], observe: impl FnOnce() -> pb::Observation) -> Command {
        let now = (self.now_ns)();
        self.stats.ticks += 1;
        if self.deviation(pose) > self.options.reanchor_m {
            return self.reanchor(pose, observe(), now);
        }
        self.merge_arrived(now);
        if self.pending.is_none() {
            let deviated = self.deviation(pose) > self.options.deviation_m;
            let due = self.since_replan >= self.options.replan_every.max(1);
            let ran_out = self.active.as_ref().is_some_and(|a| {
                self.next_index.saturating_sub(a.first_index) as usize >= a.plan.actions.len()
            });
            if self.active.is_none() || due || deviated || ran_out {
                if deviated && !due {
                    self.stats.deviation_replans += 1;
                }
                let stalled = self
                    .options
                    .stall_ticks
                    .is_some_and(|n| self.active.is_some() && self.still_ticks >= n);
                if stalled {
                    self.stats.stalls += 1;
                }
                self.replan(observe(), pose.to_vec(), now, stalled);
            }
        }
        self.next_command(now)
    }

    /// The robot is far off its last command: drop the plan and any replan in flight, hold the
    /// observed pose and plan cold from here.
    fn reanchor(&mut self, pose: &[f32], observation: pb::Observation, now: i64) -> Command {
        tracing::warn!(
            off_m = self.deviation(pose),
            "the robot is off its plan: holding and planning from here"
        );
        if let Some(p) = self.pending.take() {
            p.task.abort();
            self.stats.abandoned_replans += 1;
        }
        self.arrived = None;
        self.active = None;
        self.handover_at = None;
        self.last = pose.to_vec();
        if let (Some(margin), Some(profile), Some(idx)) = (
            self.options.hold_margin_m,
            &self.hold_profile,
            self.position,
        ) {
            if pose.len() > idx.into_iter().max().unwrap_or(0) {
                let clear = cvp_safety::hold_clear(profile, idx.map(|i| pose[i] as f64), margin);
                for (axis, i) in idx.into_iter().enumerate() {
                    self.last[i] = clear[axis] as f32;
                }
            }
        }
        self.stats.reanchors += 1;
        self.replan(observation, pose.to_vec(), now, true);
        self.stats.holds += 1;
        Command::Hold {
            values: self.last.clone(),
            reason: HoldReason::Displaced,
        }
    }

    /// Waits for the replan in flight, if any (it is merged at the next tick). For simulations
    /// that advance their own clock over a replan's latency.
    pub async fn wait_for_replan(&mut self) {
        if let Some(mut p) = self.pending.take() {
            let reply = (&mut p.reply)
                .await
                .unwrap_or_else(|_| (Err(Status::cancelled("the replan task was dropped")), 0.0));
            self.arrived = Some((reply, p));
        }
    }

    /// Whether a replan is in flight.
    pub fn replanning(&self) -> bool {
        self.pending.is_some()
    }

    fn deviation(&self, pose: &[f32]) -> f64 {
        self.step_m(pose, &self.last)
    }

    /// The position distance between two poses in the action layout (0 when unknown).
    fn step_m(&self, a: &[f32], b: &[f32]) -> f64 {
        match self.position {
            Some(p) if !a.is_empty() && a.len() == b.len() => distance(p, a, b),
            _ => 0.0,
        }
    }

    fn request(
        &self,
        observation: pb::Observation,
        pose: Vec<f32>,
        replan: Option<pb::ReplanContext>,
    ) -> pb::PlanRequest {
        pb::PlanRequest {
            start: Some(observation),
            current_pose: pose,
            replan,
            clock: Some(pb::ControllerClock {
                observation_time_ns: (self.now_ns)(),
                ..self.clock()
            }),
            ..self.options.request.clone()
        }
    }

    /// Frozen actions for a replan: the ticks the expected latency covers, with margin.
    fn frozen_for(&self, remaining: usize, new_actions: usize) -> u32 {
        let level = self
            .options
            .warm_start_level
            .unwrap_or(cvp_proto::DEFAULT_WARM_START_LEVEL);
        let expected = self.latencies.iter().copied().reduce(f64::max).or_else(|| {
            Some(predicted_replan_s(
                self.cold_step_s?,
                self.first_plan_steps?,
                level,
            ))
        });
        let wanted = match expected {
            Some(l) => (l * self.options.latency_margin * self.rate_hz).ceil() as u32,
            None => self.options.initial_frozen,
        };
        wanted
            .max(1)
            .min(remaining as u32)
            .min(new_actions.saturating_sub(1) as u32)
    }

    /// Requests the next plan: a warm replan of the active plan, or a cold plan when there is
    /// none to warm-start from or `cold` says so.
    fn replan(&mut self, observation: pb::Observation, pose: Vec<f32>, now: i64, cold: bool) {
        let active = self.active.as_ref().filter(|_| !cold);
        let context = active.and_then(|a| {
            let executed = self.next_index.saturating_sub(a.first_index) as usize;
            let remaining = a.plan.actions.len().saturating_sub(executed);
            let stale = a.valid_until_ns != 0 && now >= a.valid_until_ns;
            if remaining == 0 || stale {
                return None; // nothing left to warm-start from: a cold plan
            }
            let factors = a.plan.stats.as_ref().map_or(1, |s| s.factors as usize);
            let new_actions = factors * (self.clip_frames as usize).saturating_sub(1);
            Some(pb::ReplanContext {
                previous: Some(pb::PreviousPlan {
                    plan_id: a.plan.plan_id.clone(),
                    latent_plan: a.plan.latent_plan.clone(),
                    actions: a.plan.actions.clone(),
                }),
                executed_actions: executed as u32,
                frozen_actions: self.frozen_for(remaining, new_actions),
                warm_start_level: self.options.warm_start_level,
            })
        });
        let frozen = context.as_ref().map_or(0, |c| c.frozen_actions);
        let warm = context.is_some();
        let first = match (active, &context) {
            (Some(a), Some(c)) => a.first_index + c.executed_actions,
            _ => self.next_index,
        };
        let mut request = self.request(observation, pose, context);
        if let (false, Some(steps)) = (warm, self.options.cold_sampling_steps) {
            request.options.get_or_insert_default().sampling_steps = Some(steps);
        }
        let mut requests = if warm {
            vec![request]
        } else {
            self.cold_candidates(request)
        };
        let resync = self.clock_suspect || now.saturating_sub(self.synced_at_ns) >= RESYNC_EVERY_NS;
        if resync {
            (self.synced_at_ns, self.clock_suspect) = (now, false);
            self.stats.clock_resyncs += 1;
        }
        let (client, clock, now_ns) =
            (self.client.clone(), self.clock.clone(), self.now_ns.clone());
        let samples = self.options.clock_samples;
        let (tx, rx) = oneshot::channel();
        let task = self.runtime.spawn(async move {
            let started = Instant::now();
            if resync {
                match client.sync_clock(|| now_ns(), samples).await {
                    Ok(c) => *clock.lock().unwrap() = c,
                    Err(s) => tracing::warn!("clock exchange failed, keeping the offset: {s}"),
                }
                let c = *clock.lock().unwrap();
                for rc in requests.iter_mut().filter_map(|r| r.clock.as_mut()) {
                    (rc.offset_ns, rc.round_trip_ns) = (c.offset_ns, c.round_trip_ns);
                }
            }
            let result = first_accepted(&client, requests).await;
            let _ = tx.send((result, started.elapsed().as_secs_f64()));
        });
        self.stats.replans += 1;
        self.since_replan = 0;
        let period_ns = (1e9 / self.rate_hz) as i64;
        self.pending = Some(Pending {
            reply: rx,
            task,
            give_up_ns: now.saturating_add(period_ns.saturating_mul(self.plan_len.max(1) as i64)),
            first,
            frozen,
            warm,
        });
    }

    fn merge_arrived(&mut self, now: i64) {
        if self.arrived.is_none() {
            if let Some(p) = &mut self.pending {
                let reply = match p.reply.try_recv() {
                    Ok(reply) => reply,
                    Err(oneshot::error::TryRecvError::Empty) if now >= p.give_up_ns => {
                        // Its plan would be stale on arrival: give up, a new plan can start.
                        p.task.abort();
                        self.pending = None;
                        self.stats.abandoned_replans += 1;
                        return;
                    }
                    Err(oneshot::error::TryRecvError::Empty) => return,
                    Err(oneshot::error::TryRecvError::Closed) => {
                        (Err(Status::cancelled("the replan task was dropped")), 0.0)
                    }
                };
                let p = self.pending.take().expect("just seen");
                self.arrived = Some((reply, p));
            }
        }
        let Some(((result, latency), pending)) = self.arrived.take() else {
            return;
        };
        let Pending {
            first,
            frozen,
            warm,
            ..
        } = pending;
        let plan = match result {
            Ok(plan) => plan,
            Err(status) => {
                tracing::warn!(code = ?status.code(), "replan failed: {}", status.message());
                // A server that finds the clock wrong (another replica's clock, drift): measure
                // it again before the next plan.
                if status.code() == tonic::Code::InvalidArgument
                    && status.message().contains("clock.")
                {
                    self.clock_suspect = true;
                }
                // A cold plan the safety gate refused (through a keep-out box, say) is planned
                // again at the next tick, from the next samples.
                if !warm {
                    self.refused_cold(&status);
                }
                self.stats.failed_replans += 1;
                self.stats.last_error = Some(status.message().to_string());
                return;
            }
        };
        // Warm replans size the frozen prefix (a cold plan's latency is not a replan's; its
        // time per step predicts the first replan's).
        if warm {
            self.latencies.push(latency);
            if self.latencies.len() > LATENCY_WINDOW {
                self.latencies.remove(0);
            }
        } else {
            self.cold_step_s = Some(latency / plan.denoising_steps.max(1) as f64);
            self.first_plan_steps.get_or_insert(plan.denoising_steps);
        }
        self.stats.replan_latencies_s.push(latency);
        self.stats.denoising_steps.push(plan.denoising_steps);
        if warm {
            self.stats.warm_replans += 1;
        } else {
            self.stats.cold_plans += 1;
        }
        let valid_until = plan.schedule.as_ref().map_or(0, |s| s.valid_until_ns);
        // A cold plan starts wherever the robot is: its first action is the next to run.
        let first = if warm { first } else { self.next_index };
        let j = self.next_index.saturating_sub(first) as usize;
        if self.next_index < first
            || j >= plan.actions.len()
            || (warm && valid_until != 0 && now >= valid_until)
        {
            self.stats.stale_plans += 1;
            return;
        }
        if warm && j > frozen as usize {
            self.stats.overruns += 1;
        }
        // A warm replan's hand-over: its first new action after the last frozen one, or, when it
        // arrived after its frozen prefix ran out, after the last command. (A cold plan starts
        // from a hold, where the server's gate bounds its first step from the pose it was
        // planned from.)
        let handover = frozen.max(j as u32) as usize;
        if warm && self.moves_made() && handover < plan.actions.len() {
            let before = match handover.checked_sub(1) {
                Some(h) if j < frozen as usize => &plan.actions[h].values,
                _ => &self.last,
            };
            let step_m = self.step_m(&plan.actions[handover].values, before);
            if step_m > self.options.max_handover_step_m {
                tracing::warn!(
                    step_m,
                    "an arriving plan would jump at its hand-over: refused"
                );
                self.stats.refused_handovers += 1;
                self.since_replan = self.options.replan_every; // replan at once
                return;
            }
        }
        self.since_replan = j;
        if !warm {
            // a fresh plan (a stall's, say): its own stillness counts from here
            (self.still_from, self.still_ticks) = (vec![], 0);
        }
        self.adopt(plan, first, handover as u32);
    }

    /// A cold plan's requests: `cold_candidates` of them, a fixed seed counting up.
    fn cold_candidates(&self, request: pb::PlanRequest) -> Vec<pb::PlanRequest> {
        (0..self.options.cold_candidates.max(1) as u64)
            .map(|c| {
                let mut r = request.clone();
                if let Some(seed) = r.options.as_mut().and_then(|o| o.seed.as_mut()) {
                    *seed = seed.wrapping_add(c);
                }
                r
            })
            .collect()
    }

    /// After every sample of a cold plan was refused by the safety gate: a seed the session
    /// fixed moves past them, so that the next cold plan draws other samples.
    fn refused_cold(&mut self, status: &Status) {
        if status.code() == tonic::Code::FailedPrecondition {
            let n = self.options.cold_candidates.max(1) as u64;
            let options = self.options.request.options.as_mut();
            if let Some(seed) = options.and_then(|o| o.seed.as_mut()) {
                *seed = seed.wrapping_add(n);
            }
        }
    }

    /// Takes `plan` as the plan actions come from, its action 0 at session index `first`; its
    /// action `handover` on is new. (The plan keeps its own indices: replans send it back as is.)
    fn adopt(&mut self, plan: pb::PlanResult, first: u32, handover: u32) {
        let valid_until_ns = plan.schedule.as_ref().map_or(0, |s| s.valid_until_ns);
        self.handover_at = (self.moves_made() && (handover as usize) < plan.actions.len())
            .then_some(first + handover);
        self.active = Some(Active {
            plan,
            first_index: first,
            valid_until_ns,
        });
    }

    /// Counts `command` towards `stall_ticks`: still near the first still command, or the first
    /// of a new run.
    fn count_still(&mut self, command: &[f32]) {
        if !self.still_from.is_empty()
            && holds_still(self.position, self.gripper, command, &self.still_from)
        {
            self.still_ticks += 1;
        } else {
            (self.still_from, self.still_ticks) = (command.to_vec(), 0);
        }
    }

    fn moves_made(&self) -> bool {
        self.stats.moves > 0
    }

    fn next_command(&mut self, now: i64) -> Command {
        let hold = |s: &mut Self, reason| {
            s.stats.holds += 1;
            s.count_still(&s.last.clone());
            Command::Hold {
                values: s.last.clone(),
                reason,
            }
        };
        let Some(a) = &self.active else {
            return hold(self, HoldReason::NoPlan);
        };
        if a.valid_until_ns != 0 && now >= a.valid_until_ns {
            tracing::warn!(plan_id = %a.plan.plan_id, "plan past its valid_until: holding");
            self.active = None;
            return hold(self, HoldReason::Stale);
        }
        let j = self.next_index.saturating_sub(a.first_index) as usize;
        let Some(action) = a.plan.actions.get(j) else {
            return hold(self, HoldReason::PlanRanOut);
        };
        let (index, values, time_ns) = (self.next_index, action.values.clone(), action.time_ns);
        if self.handover_at == Some(index) {
            if let Some(p) = self.position {
                if values.len() == self.last.len() {
                    self.stats
                        .handover_jumps_m
                        .push(distance(p, &values, &self.last));
                }
            }
            self.handover_at = None;
        }
        self.next_index += 1;
        self.since_replan += 1;
        self.stats.moves += 1;
        self.count_still(&values);
        self.last = values.clone();
        Command::Move {
            index,
            values,
            time_ns,
        }
    }
}

/// Sends `requests` together and answers the first, in order, that the server planned and its
/// safety gate let out; when none was, the first error that is not a refusal, else the first
/// refusal (FAILED_PRECONDITION).
async fn first_accepted(
    client: &Client,
    requests: Vec<pb::PlanRequest>,
) -> Result<pb::PlanResult, Status> {
    let results =
        futures::future::join_all(requests.into_iter().map(|r| client.plan(r, |_| {}))).await;
    let (mut failed, mut refused) = (None, None);
    for result in results {
        match result {
            Ok(plan) => return Ok(plan),
            Err(s) if s.code() == tonic::Code::FailedPrecondition => {
                refused.get_or_insert(s);
            }
            Err(s) => {
                failed.get_or_insert(s);
            }
        }
    }
    Err(failed
        .or(refused)
        .unwrap_or_else(|| Status::internal("no plan requested")))
}

/// The server's default safety profile (GetModelInfo), resolved.
fn server_profile(info: &pb::ModelInfo) -> Result<cvp_safety::Profile, Status> {
    let name = &info.default_safety_profile;
    let text = info
        .safety_profiles
        .iter()
        .find(|p| &p.name == name)
        .map(|p| p.resolved_toml.as_str())
        .ok_or_else(|| {
            Status::failed_precondition(format!("the server offers no safety profile {name:?}"))
        })?;
    let source = format!("the server's safety profile {name:?}");
    cvp_safety::ProfileFile::parse(text, &source)
        .and_then(|f| f.resolve(&cvp_safety::CellDefaults::default(), &source))
        .map_err(|e| Status::internal(e.to_string()))
}

/// Whether command `a` is still where `b` was: its position within `STILL_RADIUS_M` and its
/// gripper within `STILL_GRIPPER` (a layout without one of them: that part is not compared).
fn holds_still(position: Option<[usize; 3]>, gripper: Option<usize>, a: &[f32], b: &[f32]) -> bool {
    if a.len() != b.len() {
        return false;
    }
    let moved = position.is_some_and(|p| distance(p, a, b) >= STILL_RADIUS_M);
    let gripped = gripper.is_some_and(|g| (a[g] as f64 - b[g] as f64).abs() >= STILL_GRIPPER);
    !moved && !gripped
}

fn distance(position: [usize; 3], a: &[f32], b: &[f32]) -> f64 {
    position
        .iter()
        .map(|&i| (a[i] as f64 - b[i] as f64).powi(2))
        .sum::<f64>()
        .sqrt()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_replan_is_predicted_from_the_cold_plans_time_per_step() {
        // A 100-step cold plan of 2.4 s: 24 ms a step; a warm start at 0.3 runs 30 steps.
        assert!((predicted_replan_s(0.024, 100, 0.3) - 0.72).abs() < 1e-12);
        assert!((predicted_replan_s(0.024, 100, 1.0) - 2.4).abs() < 1e-12);
        assert_eq!(predicted_replan_s(0.05, 3, 0.1), 0.05, "at least one step");
    }

    #[test]
    fn a_command_holds_still_when_neither_position_nor_gripper_moves_much() {
        let (p, g) = (Some([0, 1, 2]), Some(3));
        let at = |x: f32, grip: f32| vec![x, 0.2, 0.05, grip];
        assert!(holds_still(p, g, &at(0.135, 1.0), &at(0.1, 0.6)));
        assert!(
            !holds_still(p, g, &at(0.141, 1.0), &at(0.1, 1.0)),
            "4.1 cm away"
        );
        assert!(
            !holds_still(p, g, &at(0.1, 0.0), &at(0.1, 0.6)),
            "the gripper closed"
        );
        assert!(
            holds_still(p, None, &at(0.1, 0.0), &at(0.1, 1.0)),
            "no gripper in the layout"
        );
        assert!(
            !holds_still(p, g, &at(0.1, 1.0), &[0.1, 0.2]),
            "other lengths"
        );
    }
}
