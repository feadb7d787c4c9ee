//! The action safety gate, one implementation for the server and the thin client (no libtorch):
//! `profile` (limits per cell, TOML), `gate` (check, clip, the policy), and here the mapping to
//! the API (`cvp.planner.v1` verdicts and the FAILED_PRECONDITION status of a rejection).

pub mod gate;
pub mod geometry;
pub mod profile;

pub use gate::{
    check, clip, gate, gate_after_prefix, hold_clear, ActionLayout, Outcome, Verdict, Violation,
    ViolationKind, MIN_QUATERNION_NORM,
};
pub use profile::{CellDefaults, KeepOut, Policy, Profile, ProfileError, ProfileFile, Workspace};

use cvp_proto::v1 as pb;
use prost::Message;

/// The `type_url` of a verdict in a status's details.
pub const VERDICT_TYPE_URL: &str = "type.googleapis.com/cvp.planner.v1.SafetyVerdict";

pub fn policy_to_proto(p: Policy) -> pb::SafetyPolicy {
    match p {
        Policy::Reject => pb::SafetyPolicy::Reject,
        Policy::Clip => pb::SafetyPolicy::Clip,
        Policy::Annotate => pb::SafetyPolicy::Annotate,
    }
}

pub fn kind_to_proto(k: ViolationKind) -> pb::ViolationKind {
    use pb::ViolationKind as P;
    match k {
        ViolationKind::NonFinite => P::NonFinite,
        ViolationKind::Malformed => P::Malformed,
        ViolationKind::Workspace => P::Workspace,
        ViolationKind::TranslationStep => P::TranslationStep,
        ViolationKind::LinearVelocity => P::LinearVelocity,
        ViolationKind::LinearAcceleration => P::LinearAcceleration,
        ViolationKind::RotationStep => P::RotationStep,
        ViolationKind::AngularVelocity => P::AngularVelocity,
        ViolationKind::AngularAcceleration => P::AngularAcceleration,
        ViolationKind::GripperRange => P::GripperRange,
        ViolationKind::QuaternionNorm => P::QuaternionNorm,
        ViolationKind::QuaternionSign => P::QuaternionSign,
        ViolationKind::StartDistance => P::StartDistance,
        ViolationKind::KeepOut => P::KeepOut,
        ViolationKind::Unclippable => P::Unclippable,
    }
}

pub fn verdict_to_proto(v: &Verdict) -> pb::SafetyVerdict {
    pb::SafetyVerdict {
        profile: v.profile.clone(),
        policy: policy_to_proto(v.policy) as i32,
        outcome: match v.outcome {
            Outcome::Passed => pb::SafetyOutcome::Passed,
            Outcome::Annotated => pb::SafetyOutcome::Annotated,
            Outcome::Clipped => pb::SafetyOutcome::Clipped,
            Outcome::Rejected => pb::SafetyOutcome::Rejected,
        } as i32,
        violations: v
            .violations
            .iter()
            .map(|x| pb::SafetyViolation {
                action_index: x.action as u32,
                kind: kind_to_proto(x.kind) as i32,
                component: x.component.clone(),
                value: x.value,
                limit: x.limit,
            })
            .collect(),
        clipped_actions: v.clipped.iter().map(|&k| k as u32).collect(),
    }
}

/// A rejected plan as a gRPC status: FAILED_PRECONDITION, the violations in the message
/// (`who` says which gate: "server" or "client"), and the verdict in the details.
pub fn rejection_status(who: &str, v: &Verdict) -> tonic::Status {
    let message = format!("plan rejected by the {who} safety gate: {}", v.summary());
    let details = cvp_proto::rpc::Status {
        code: tonic::Code::FailedPrecondition as i32,
        message: message.clone(),
        details: vec![cvp_proto::rpc::Any {
            type_url: VERDICT_TYPE_URL.into(),
            value: verdict_to_proto(v).encode_to_vec(),
        }],
    };
    tonic::Status::with_details(
        tonic::Code::FailedPrecondition,
        message,
        details.encode_to_vec().into(),
    )
}

/// The verdict in a status's details, if it carries one.
pub fn verdict_of(status: &tonic::Status) -> Option<pb::SafetyVerdict> {
    let s = cvp_proto::rpc::Status::decode(status.details()).ok()?;
    s.details
        .iter()
        .find(|a| a.type_url == VERDICT_TYPE_URL)
        .and_then(|a| pb::SafetyVerdict::decode(a.value.as_slice()).ok())
}

/// The actions of a plan result as the gate takes them.
pub fn actions_of(result: &pb::PlanResult) -> Vec<Vec<f32>> {
    result.actions.iter().map(|a| a.values.clone()).collect()
}

#[cfg(test)]
mod tests;
