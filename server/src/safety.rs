//! The server's safety profiles (the bundle's, the configured files', the built-in one), the
//! choice of one per request, and the gate on every finished plan (cvp-safety does the math,
//! the thin client runs the same).

use std::path::PathBuf;
use std::sync::Arc;

use cvp_planner::bundle::InverseDynamicsManifest;
use cvp_proto::v1 as pb;
use cvp_safety::{
    ActionLayout, CellDefaults, Outcome, Policy, Profile, ProfileFile, Verdict, Workspace,
};

use crate::error::ValidationError;
use crate::metrics as m;

/// Always there: half the Panda's Cartesian limits in the bundle's action range, policy annotate
/// (a server knows no cell until it is given one: the bundle's profile or `--safety-profile`;
/// NaN/Inf is rejected all the same).
pub const BUILTIN_PROFILE: &str = "builtin-panda-half";

/// The profiles a server offers, and the one a request gets when it names none.
#[derive(Debug, Clone)]
pub struct SafetyProfiles {
    profiles: Vec<(Arc<Profile>, String)>,
    default: usize,
    pub layout: ActionLayout,
}

/// A request's gate: its profile and, when it gave one, the current end-effector pose.
#[derive(Debug, Clone)]
pub struct SafetyRequest {
    pub profile: Arc<Profile>,
    pub current_pose: Option<Vec<f32>>,
}

impl SafetyProfiles {
    /// The bundle's `[safety]` table (if any), `files` and the built-in profile; `default` names
    /// the default (unset: the bundle's profile, else the built-in one).
    pub fn load(
        idm: &InverseDynamicsManifest,
        bundle_profile: Option<&toml::Table>,
        files: &[PathBuf],
        default: Option<&str>,
    ) -> anyhow::Result<Self> {
        let layout = ActionLayout::from_names(&idm.action_layout);
        let range = |names: &[&str]| -> Option<Vec<(f64, f64)>> {
            names
                .iter()
                .map(|n| {
                    let i = idm.action_layout.iter().position(|x| x == n)?;
                    Some((idm.action_min[i] as f64, idm.action_max[i] as f64))
                })
                .collect()
        };
        let cell = CellDefaults {
            workspace: range(&["x", "y", "z"]).map(|r| Workspace {
                min: [r[0].0, r[1].0, r[2].0],
                max: [r[0].1, r[1].1, r[2].1],
            }),
            gripper: range(&["gripper"]).map(|r| [r[0].0, r[0].1]),
            control_rate_hz: Some(idm.control_rate_hz),
        };
        let mut profiles = vec![];
        if let Some(table) = bundle_profile {
            let file: ProfileFile = toml::Value::Table(table.clone())
                .try_into()
                .map_err(|e| anyhow::anyhow!("bundle.toml [safety]: {e}"))?;
            profiles.push((
                Arc::new(file.resolve(&cell, "bundle.toml [safety]")?),
                "bundle".to_string(),
            ));
        }
        for path in files {
            let source = path.display().to_string();
            let profile = ProfileFile::read(path)?.resolve(&cell, &source)?;
            profiles.push((Arc::new(profile), source));
        }
        let builtin = ProfileFile {
            name: Some(BUILTIN_PROFILE.into()),
            policy: Some(Policy::Annotate),
            ..Default::default()
        };
        // A bundle whose layout has no x/y/z or gripper still gets the velocity limits etc.
        let cell_or_open = CellDefaults {
            workspace: cell.workspace.or(Some(Workspace {
                min: [f64::MIN; 3],
                max: [f64::MAX; 3],
            })),
            gripper: cell.gripper.or(Some([f64::MIN, f64::MAX])),
            ..cell
        };
        profiles.push((
            Arc::new(builtin.resolve(&cell_or_open, "builtin")?),
            "builtin".into(),
        ));
        for (i, (p, source)) in profiles.iter().enumerate() {
            if let Some((_, first)) = profiles[..i].iter().find(|(q, _)| q.name == p.name) {
                anyhow::bail!(
                    "safety profile '{}' defined twice ({first} and {source})",
                    p.name
                );
            }
        }
        let default = match default {
            Some(name) => profiles
                .iter()
                .position(|(p, _)| p.name == name)
                .ok_or_else(|| {
                    anyhow::anyhow!(
                        "--default-safety-profile '{name}': no such profile (have {})",
                        names(&profiles)
                    )
                })?,
            None => 0,
        };
        if profiles[default].0.name == BUILTIN_PROFILE {
            tracing::warn!(
                "no safety profile for this cell (none in the bundle, no --default-safety-profile): \
                 plans are only annotated against {BUILTIN_PROFILE} (NaN/Inf still rejected); \
                 give the cell's limits with --safety-profile FILE --default-safety-profile NAME"
            );
        }
        let unchecked = layout.unchecked();
        if !unchecked.is_empty() {
            tracing::warn!(
                ?unchecked,
                "the bundle's action_layout lacks these groups: the safety gate cannot check them"
            );
        }
        Ok(Self {
            profiles,
            default,
            layout,
        })
    }

    pub fn default_name(&self) -> &str {
        &self.profiles[self.default].0.name
    }

    /// The profile a request names (empty: the default).
    pub fn select(&self, name: &str) -> Result<Arc<Profile>, ValidationError> {
        if name.is_empty() {
            return Ok(self.profiles[self.default].0.clone());
        }
        self.profiles
            .iter()
            .find(|(p, _)| p.name == name)
            .map(|(p, _)| p.clone())
            .ok_or_else(|| ValidationError::UnknownName {
                field: "options.safety_profile",
                value: name.chars().take(64).collect(),
                known: names(&self.profiles),
            })
    }

    pub fn info(&self) -> Vec<pb::SafetyProfileInfo> {
        self.profiles
            .iter()
            .map(|(p, source)| pb::SafetyProfileInfo {
                name: p.name.clone(),
                policy: cvp_safety::policy_to_proto(p.policy) as i32,
                source: source.clone(),
                resolved_toml: p.to_toml(),
            })
            .collect()
    }

    /// Gates `actions` (clipped in place under policy clip) and counts the verdict; a replan's
    /// `frozen` leading actions were gated with its previous plan and stay as they are.
    pub fn apply(
        &self,
        request: &SafetyRequest,
        actions: &mut Vec<Vec<f32>>,
        frozen: usize,
    ) -> Verdict {
        let current = request.current_pose.as_deref();
        let verdict =
            cvp_safety::gate_after_prefix(&request.profile, &self.layout, current, actions, frozen);
        m::count_safety(&verdict);
        verdict
    }
}

fn names(profiles: &[(Arc<Profile>, String)]) -> String {
    profiles
        .iter()
        .map(|(p, _)| p.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Whether the verdict lets the plan out.
pub fn passes(v: &Verdict) -> bool {
    v.outcome != Outcome::Rejected
}

#[cfg(test)]
/// A gate for engine tests: the built-in profile of an 8-D demo-like bundle.
pub fn test_request() -> SafetyRequest {
    let idm: InverseDynamicsManifest = toml::from_str(
        "model = \"idm.jit\"\naction_min = [-1.0, -1.0, -1.0, -1.0, -1.0, -1.0, -1.0, 0.0]\naction_max = [1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]\ncontrol_rate_hz = 10.0",
    )
    .expect("manifest");
    let profiles = SafetyProfiles::load(&idm, None, &[], None).expect("builtin profile");
    SafetyRequest {
        profile: profiles.select("").expect("default"),
        current_pose: None,
    }
}
