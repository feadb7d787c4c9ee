//! Between the proto and the planner's and engine's own types, both ways, in one place.

use cvp_planner::{HostTensor, MessagePassing, Method, StepReport};
use cvp_proto::v1 as pb;

use crate::engine::{PlanOutput, PlanPreview, ValidPlanRequest};
use crate::error::ValidationError;
use crate::schedule::{server_now_ns, Schedule};

/// The request's method and message passing (unspecified: the paper's sync+async); the message
/// passing is checked whatever the method (the baselines ignore a known value).
pub fn method_from_proto(method: i32, message_passing: i32) -> Result<Method, ValidationError> {
    let mp = match pb::MessagePassing::try_from(message_passing) {
        Ok(pb::MessagePassing::Unspecified | pb::MessagePassing::SyncAsync) => {
            MessagePassing::SyncAsync
        }
        Ok(pb::MessagePassing::Sync) => MessagePassing::Sync,
        Ok(pb::MessagePassing::Async) => MessagePassing::Async,
        Err(_) => {
            return Err(ValidationError::UnknownValue {
                field: "options.message_passing",
                value: message_passing,
            })
        }
    };
    match pb::Method::try_from(method) {
        Ok(pb::Method::Unspecified | pb::Method::Compositional) => Ok(Method::Compositional(mp)),
        Ok(pb::Method::Diffcollage) => Ok(Method::DiffCollage),
        Ok(pb::Method::Unguided) => Ok(Method::Unguided),
        Err(_) => Err(ValidationError::UnknownValue {
            field: "options.method",
            value: method,
        }),
    }
}

pub fn method_to_proto(method: Method) -> (pb::Method, pb::MessagePassing) {
    match method {
        Method::Compositional(mp) => (
            pb::Method::Compositional,
            match mp {
                MessagePassing::SyncAsync => pb::MessagePassing::SyncAsync,
                MessagePassing::Sync => pb::MessagePassing::Sync,
                MessagePassing::Async => pb::MessagePassing::Async,
            },
        ),
        Method::DiffCollage => (pb::Method::Diffcollage, pb::MessagePassing::Unspecified),
        Method::Unguided => (pb::Method::Unguided, pb::MessagePassing::Unspecified),
    }
}

/// The first event of a plan: what the server made of the request.
pub fn accepted(
    valid: &ValidPlanRequest,
    info: &pb::ModelInfo,
    replay_exact: bool,
) -> pb::Accepted {
    let spec = &valid.spec;
    let (method, message_passing) = method_to_proto(spec.method);
    let merged_frames = spec.merged_frames(info.clip_frames as usize);
    pb::Accepted {
        request_id: valid.request_id.clone(),
        options: Some(pb::ResolvedOptions {
            method: method as i32,
            message_passing: message_passing as i32,
            factors: spec.factors as u32,
            sampling_steps: spec.sampling_steps as u32,
            guidance_weight: spec.guidance_weight as f32,
            discount: spec.discount as f32,
            seed: spec.seed,
            preview_every: valid.preview_every as u32,
            progress_every: Some(valid.progress_every as u32),
            return_frames: valid.return_frames,
            safety_profile: valid.safety.profile.name.clone(),
            safety_policy: cvp_safety::policy_to_proto(valid.safety.profile.policy) as i32,
        }),
        bundle_name: info.bundle_name.clone(),
        bundle_hash: info.bundle_hash.clone(),
        merged_frames: merged_frames as u32,
        action_count: (merged_frames - 1) as u32,
        replay_exact,
    }
}

pub fn tensor(t: HostTensor) -> pb::Tensor {
    pb::Tensor {
        shape: t.shape,
        data: t.data,
    }
}

pub fn progress(r: &StepReport) -> pb::Progress {
    pb::Progress {
        step: r.step as u32,
        total_steps: r.total_steps as u32,
        timestep: r.timestep as i32,
        boundary_residual: r.boundary_residual as f32,
        loss: r.loss as f32,
    }
}

pub fn preview(p: PlanPreview) -> pb::Preview {
    pb::Preview {
        step: p.step as u32,
        latent_plan: Some(tensor(p.latent_plan)),
        frames_png: p.frames_png,
    }
}

/// A plan's id: the first 128 bits of SHA-256 over the bundle hash, the latent plan (shape and
/// data) and the actions' values, in hex (not their indices or times: a client that keeps only
/// the values, or a replica of the version before them, names the same plan) (replans check their previous plan by it).
pub fn plan_id(bundle_hash: &str, latent: &pb::Tensor, actions: &[pb::Action]) -> String {
    use sha2::{Digest, Sha256};
    let mut h = Sha256::new();
    h.update(bundle_hash.as_bytes());
    for s in &latent.shape {
        h.update(s.to_le_bytes());
    }
    for v in &latent.data {
        h.update(v.to_le_bytes());
    }
    for a in actions {
        h.update((a.values.len() as u64).to_le_bytes());
        for v in &a.values {
            h.update(v.to_le_bytes());
        }
    }
    hex::encode(&h.finalize()[..16])
}

/// The result of a finished plan that passed the safety gate (`verdict`; its actions as the gate
/// left them), stamped by its `schedule`; the bundle's constants (action layout, control rate,
/// hash) come from `info`.
pub fn plan_result(
    out: PlanOutput,
    info: &pb::ModelInfo,
    verdict: &cvp_safety::Verdict,
    schedule: &Schedule,
) -> pb::PlanResult {
    let PlanOutput {
        request_id,
        spec,
        plan,
        timings,
        replay_exact,
    } = out;
    let (method, message_passing) = method_to_proto(spec.method);
    let rate = info.control_rate_hz;
    let denoising_steps = plan.denoising_steps as u32;
    let frozen_actions = spec.warm.as_ref().map_or(0, |w| w.frozen_frames as u32);
    let mut result = pb::PlanResult {
        request_id,
        actions: plan
            .actions
            .into_iter()
            .enumerate()
            .map(|(k, values)| pb::Action {
                time_s: k as f64 / rate,
                values,
                clipped: verdict.clipped.contains(&k),
                ..Default::default()
            })
            .collect(),
        action_layout: info.action_layout.clone(),
        frames_png: plan.frames_png,
        latent_plan: Some(tensor(plan.latent_plan)),
        stats: Some(pb::PlanStats {
            queue_seconds: timings.queue_seconds,
            encode_seconds: timings.encode_seconds,
            sampling_seconds: timings.sampling_seconds,
            decode_seconds: plan.decode_seconds,
            inverse_dynamics_seconds: plan.inverse_dynamics_seconds,
            total_seconds: timings.total_seconds,
            boundary_residual: plan.boundary_residual as f32,
            start_residual: plan.start_residual as f32,
            goal_residual: plan.goal_residual as f32,
            seed: spec.seed,
            method: method as i32,
            message_passing: message_passing as i32,
            sampling_steps: spec.sampling_steps as u32,
            factors: spec.factors as u32,
            replay_exact,
        }),
        bundle_hash: info.bundle_hash.clone(),
        safety: Some(cvp_safety::verdict_to_proto(verdict)),
        plan_id: String::new(),
        denoising_steps,
        frozen_actions,
        schedule: None,
    };
    result.schedule = Some(schedule.stamp(&mut result.actions, rate, server_now_ns()));
    result.plan_id = plan_id(
        &info.bundle_hash,
        result.latent_plan.as_ref().expect("set above"),
        &result.actions,
    );
    result
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn methods_round_trip_through_the_proto() {
        for method in Method::ALL {
            let (m, mp) = method_to_proto(method);
            assert_eq!(method_from_proto(m as i32, mp as i32), Ok(method));
        }
        assert_eq!(
            method_from_proto(0, 0),
            Ok(Method::Compositional(MessagePassing::SyncAsync)),
            "unspecified is the paper's method"
        );
    }
}
