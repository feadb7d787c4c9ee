//! What the worker needs of the models: encode, start, step, preview, finish. The sampler
//! implements it; the worker's tests use a fake.

use cvp_planner::observation::Observation;
use cvp_planner::{
    FinishedPlan, HostTensor, PlanSpec, PlanState, Sampler, StepReport, StepTimings,
};

pub trait Backend {
    /// The start and goal latents of one request.
    type Latents;
    /// One plan's sampling state between steps.
    type State;

    /// Encodes one request's start and goal (one call per request: a request's latents must not
    /// depend on what arrived with it).
    fn encode(&self, start: &Observation, goal: &Observation)
        -> cvp_planner::Result<Self::Latents>;
    fn start(&self, spec: PlanSpec, latents: Self::Latents) -> cvp_planner::Result<Self::State>;
    /// One step of every state: the outer error fails the batch, the inner ones single plans.
    #[allow(clippy::type_complexity)]
    fn step(
        &self,
        states: &mut [&mut Self::State],
    ) -> cvp_planner::Result<(Vec<cvp_planner::Result<StepReport>>, StepTimings)>;
    /// The merged Tweedie estimate after the last step, and its frames where there are any.
    fn preview(&self, state: &Self::State) -> Option<(HostTensor, Vec<Vec<u8>>)>;
    fn finish(
        &self,
        states: &[&Self::State],
        decode: &[bool],
    ) -> cvp_planner::Result<Vec<FinishedPlan<HostTensor>>>;
    /// Back to the idle state after a failed step.
    fn recover(&self);

    fn spec(state: &Self::State) -> &PlanSpec;
    fn is_done(state: &Self::State) -> bool;
}

impl Backend for Sampler {
    type Latents = (tch::Tensor, tch::Tensor);
    type State = PlanState;

    fn encode(
        &self,
        start: &Observation,
        goal: &Observation,
    ) -> cvp_planner::Result<Self::Latents> {
        let mut latents = Sampler::encode(self, &[start, goal])?.into_iter();
        Ok((
            latents.next().expect("start"),
            latents.next().expect("goal"),
        ))
    }

    fn start(
        &self,
        spec: PlanSpec,
        (start, goal): Self::Latents,
    ) -> cvp_planner::Result<PlanState> {
        Sampler::start(self, spec, start, goal)
    }

    fn step(
        &self,
        states: &mut [&mut PlanState],
    ) -> cvp_planner::Result<(Vec<cvp_planner::Result<StepReport>>, StepTimings)> {
        Sampler::step(self, states)
    }

    fn preview(&self, state: &PlanState) -> Option<(HostTensor, Vec<Vec<u8>>)> {
        let tweedie = state.merged_tweedie()?;
        let frames_png = self.decode_frames(&tweedie).unwrap_or_default();
        Some((HostTensor::of(&tweedie), frames_png))
    }

    fn finish(
        &self,
        states: &[&PlanState],
        decode: &[bool],
    ) -> cvp_planner::Result<Vec<FinishedPlan<HostTensor>>> {
        let plans = Sampler::finish(self, states, decode)?;
        Ok(plans.into_iter().map(FinishedPlan::to_host).collect())
    }

    fn recover(&self) {
        Sampler::recover(self)
    }

    fn spec(state: &PlanState) -> &PlanSpec {
        &state.spec
    }

    fn is_done(state: &PlanState) -> bool {
        state.is_done()
    }
}
