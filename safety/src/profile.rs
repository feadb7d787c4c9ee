//! Safety profiles: the limits of one cell, as written in TOML (`ProfileFile`, every field
//! optional) and as resolved against the cell's defaults (`Profile`). docs/operations.md,
//! "Action safety gate", lists every field, its default and where the number comes from.

use std::path::Path;

use serde::{Deserialize, Serialize};

/// What the gate does with a plan that breaks a limit. NaN/Inf is rejected whatever the policy.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Policy {
    /// The plan fails (FAILED_PRECONDITION) with the list of violations.
    Reject,
    /// Each offending action is projected onto the limits, step by step from the last safe
    /// pose (so the trajectory stays continuous), and marked; the violations are reported.
    Clip,
    /// The plan is returned unchanged with its violations.
    Annotate,
}

impl Policy {
    pub fn label(self) -> &'static str {
        match self {
            Policy::Reject => "reject",
            Policy::Clip => "clip",
            Policy::Annotate => "annotate",
        }
    }
}

/// Half of libfranka's Cartesian limits for the Panda (translation 1.7 m/s, 13 m/s²; rotation
/// 2.5 rad/s, 25 rad/s²): the defaults of every profile.
pub mod panda_half {
    pub const LINEAR_VELOCITY_M_S: f64 = 0.85;
    pub const LINEAR_ACCELERATION_M_S2: f64 = 6.5;
    pub const ANGULAR_VELOCITY_RAD_S: f64 = 1.25;
    pub const ANGULAR_ACCELERATION_RAD_S2: f64 = 12.5;
}

/// Defaults that are not the Panda's: the largest first-target distance from the current pose,
/// and how far a quaternion's norm may be from 1.
pub const DEFAULT_MAX_START_DISTANCE_M: f64 = 0.05;
pub const DEFAULT_QUATERNION_NORM_TOLERANCE: f64 = 0.01;

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Workspace {
    /// `[x, y, z]` in metres.
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// A box the tool must keep clear of (a wall, a fixture, a fence), in metres: no target within
/// `keep_out_clearance_m` of it, and no straight move between targets through that margin.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KeepOut {
    /// Named in violations [default: `keep_out[i]`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// `[x, y, z]` in metres.
    pub min: [f64; 3],
    pub max: [f64; 3],
}

/// At most this many keep-out boxes a profile (each is checked on every step of every plan).
pub const MAX_KEEP_OUT: usize = 64;
const _: () = assert!(MAX_KEEP_OUT == 64, "the error message says 64");

/// A profile as written (TOML). Unset fields take the defaults when resolved.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProfileFile {
    pub name: Option<String>,
    pub policy: Option<Policy>,
    /// Actions per second the limits are applied at [default: the bundle's control_rate_hz].
    pub control_rate_hz: Option<f64>,
    /// [default: the bundle's action range for x, y, z]
    pub workspace: Option<Workspace>,
    /// Largest translation between consecutive targets, in metres [default: none beyond the
    /// velocity limit, i.e. max_linear_velocity / control_rate_hz].
    pub max_translation_step_m: Option<f64>,
    /// Largest rotation between consecutive targets, in radians [default: as for translation].
    pub max_rotation_step_rad: Option<f64>,
    pub max_linear_velocity_m_s: Option<f64>,
    pub max_linear_acceleration_m_s2: Option<f64>,
    pub max_angular_velocity_rad_s: Option<f64>,
    pub max_angular_acceleration_rad_s2: Option<f64>,
    /// `[min, max]` opening [default: the bundle's action range for gripper].
    pub gripper: Option<[f64; 2]>,
    pub quaternion_norm_tolerance: Option<f64>,
    /// Largest distance of the first target from the current end-effector pose, when the request
    /// carries it, in metres.
    pub max_start_distance_m: Option<f64>,
    /// Distance the tool's centre keeps from every keep-out box (its radius, and a margin), in
    /// metres [default: 0].
    pub keep_out_clearance_m: Option<f64>,
    /// [default: none]
    pub keep_out: Option<Vec<KeepOut>>,
}

/// The defaults a cell (the bundle) gives a profile that leaves them out.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CellDefaults {
    pub workspace: Option<Workspace>,
    pub gripper: Option<[f64; 2]>,
    pub control_rate_hz: Option<f64>,
}

/// A resolved profile: every limit known.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Profile {
    pub name: String,
    pub policy: Policy,
    pub control_rate_hz: f64,
    pub workspace: Workspace,
    pub max_translation_step_m: f64,
    pub max_rotation_step_rad: f64,
    pub max_linear_velocity_m_s: f64,
    pub max_linear_acceleration_m_s2: f64,
    pub max_angular_velocity_rad_s: f64,
    pub max_angular_acceleration_rad_s2: f64,
    pub gripper: [f64; 2],
    pub quaternion_norm_tolerance: f64,
    pub max_start_distance_m: f64,
    pub keep_out_clearance_m: f64,
    /// Each with its name.
    pub keep_out: Vec<KeepOut>,
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ProfileError {
    #[error("{file}: {message}")]
    Parse { file: String, message: String },
    #[error("{file}: {field} missing (no default for this cell)")]
    Missing { file: String, field: &'static str },
    #[error("{file}: {field} = {value} must be {rule}")]
    Invalid {
        file: String,
        field: &'static str,
        value: String,
        rule: &'static str,
    },
}

impl ProfileFile {
    pub fn parse(text: &str, file: &str) -> Result<Self, ProfileError> {
        toml::from_str(text).map_err(|e| ProfileError::Parse {
            file: file.into(),
            message: e.to_string(),
        })
    }

    pub fn read(path: &Path) -> Result<Self, ProfileError> {
        let file = path.display().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| ProfileError::Parse {
            file: file.clone(),
            message: e.to_string(),
        })?;
        Self::parse(&text, &file)
    }

    /// Every limit, from the file or the defaults; `file` names the source in errors.
    pub fn resolve(&self, cell: &CellDefaults, file: &str) -> Result<Profile, ProfileError> {
        let missing = |field| ProfileError::Missing {
            file: file.into(),
            field,
        };
        let invalid = |field, value: String, rule| ProfileError::Invalid {
            file: file.into(),
            field,
            value,
            rule,
        };
        let positive = |field, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(value)
            } else {
                Err(invalid(field, value.to_string(), "finite and > 0"))
            }
        };
        let name = self.name.clone().ok_or_else(|| missing("name"))?;
        if !is_printable_name(&name) {
            return Err(invalid(
                "name",
                format!("{name:?}"),
                "1 to 64 printable characters",
            ));
        }
        let rate = positive(
            "control_rate_hz",
            self.control_rate_hz
                .or(cell.control_rate_hz)
                .ok_or_else(|| missing("control_rate_hz"))?,
        )?;
        let workspace = self
            .workspace
            .or(cell.workspace)
            .ok_or_else(|| missing("workspace"))?;
        if !is_box(workspace.min, workspace.max) {
            return Err(invalid(
                "workspace",
                format!("{workspace:?}"),
                "finite with min <= max",
            ));
        }
        let gripper = self
            .gripper
            .or(cell.gripper)
            .ok_or_else(|| missing("gripper"))?;
        if !(gripper[0].is_finite() && gripper[1].is_finite() && gripper[0] <= gripper[1]) {
            return Err(invalid(
                "gripper",
                format!("{gripper:?}"),
                "finite with min <= max",
            ));
        }
        let v = positive(
            "max_linear_velocity_m_s",
            self.max_linear_velocity_m_s
                .unwrap_or(panda_half::LINEAR_VELOCITY_M_S),
        )?;
        let w = positive(
            "max_angular_velocity_rad_s",
            self.max_angular_velocity_rad_s
                .unwrap_or(panda_half::ANGULAR_VELOCITY_RAD_S),
        )?;
        let tolerance = self
            .quaternion_norm_tolerance
            .unwrap_or(DEFAULT_QUATERNION_NORM_TOLERANCE);
        if !(tolerance > 0.0 && tolerance < 1.0) {
            return Err(invalid(
                "quaternion_norm_tolerance",
                tolerance.to_string(),
                "in (0, 1)",
            ));
        }
        let keep_out_clearance_m = self.keep_out_clearance_m.unwrap_or(0.0);
        if !(keep_out_clearance_m.is_finite() && keep_out_clearance_m >= 0.0) {
            return Err(invalid(
                "keep_out_clearance_m",
                keep_out_clearance_m.to_string(),
                "finite and >= 0",
            ));
        }
        let keep_out = self.keep_out.clone().unwrap_or_default();
        if keep_out.len() > MAX_KEEP_OUT {
            return Err(invalid(
                "keep_out",
                format!("{} boxes", keep_out.len()),
                "at most 64 boxes",
            ));
        }
        let keep_out = keep_out
            .into_iter()
            .enumerate()
            .map(|(i, zone)| {
                let name = zone
                    .name
                    .clone()
                    .unwrap_or_else(|| format!("keep_out[{i}]"));
                if !is_printable_name(&name) {
                    return Err(invalid(
                        "keep_out",
                        format!("[{i}] name {name:?}"),
                        "1 to 64 printable characters",
                    ));
                }
                if !is_box(zone.min, zone.max) {
                    return Err(invalid(
                        "keep_out",
                        format!("[{i}] {zone:?}"),
                        "finite with min <= max",
                    ));
                }
                Ok(KeepOut {
                    name: Some(name),
                    ..zone
                })
            })
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Profile {
            name,
            policy: self.policy.unwrap_or(Policy::Reject),
            control_rate_hz: rate,
            workspace,
            max_translation_step_m: positive(
                "max_translation_step_m",
                self.max_translation_step_m.unwrap_or(v / rate),
            )?,
            max_rotation_step_rad: positive(
                "max_rotation_step_rad",
                self.max_rotation_step_rad.unwrap_or(w / rate),
            )?,
            max_linear_velocity_m_s: v,
            max_linear_acceleration_m_s2: positive(
                "max_linear_acceleration_m_s2",
                self.max_linear_acceleration_m_s2
                    .unwrap_or(panda_half::LINEAR_ACCELERATION_M_S2),
            )?,
            max_angular_velocity_rad_s: w,
            max_angular_acceleration_rad_s2: positive(
                "max_angular_acceleration_rad_s2",
                self.max_angular_acceleration_rad_s2
                    .unwrap_or(panda_half::ANGULAR_ACCELERATION_RAD_S2),
            )?,
            gripper,
            quaternion_norm_tolerance: tolerance,
            max_start_distance_m: positive(
                "max_start_distance_m",
                self.max_start_distance_m
                    .unwrap_or(DEFAULT_MAX_START_DISTANCE_M),
            )?,
            keep_out_clearance_m,
            keep_out,
        })
    }
}

/// 1 to 64 bytes, no control characters (a profile's or a keep-out box's name).
fn is_printable_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 64 && !name.chars().any(|c| c.is_control())
}

/// Finite corners with min <= max on every axis.
fn is_box(min: [f64; 3], max: [f64; 3]) -> bool {
    (0..3).all(|i| min[i].is_finite() && max[i].is_finite() && min[i] <= max[i])
}

impl Profile {
    /// The profile as TOML, every field written out (what GetModelInfo reports).
    pub fn to_toml(&self) -> String {
        toml::to_string(self).expect("a profile serialises")
    }

    /// Seconds between two actions.
    pub fn dt(&self) -> f64 {
        1.0 / self.control_rate_hz
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cell() -> CellDefaults {
        CellDefaults {
            workspace: Some(Workspace {
                min: [-0.5, -0.5, 0.0],
                max: [0.5, 0.5, 0.3],
            }),
            gripper: Some([0.0, 1.0]),
            control_rate_hz: Some(10.0),
        }
    }

    #[test]
    fn defaults_are_half_the_pandas_limits_and_the_cells_ranges() {
        let p = ProfileFile::parse("name = \"x\"", "t.toml")
            .unwrap()
            .resolve(&cell(), "t.toml")
            .unwrap();
        assert_eq!(p.max_linear_velocity_m_s, 0.85);
        assert_eq!(p.max_linear_acceleration_m_s2, 6.5);
        assert_eq!(p.max_angular_velocity_rad_s, 1.25);
        assert_eq!(p.max_angular_acceleration_rad_s2, 12.5);
        assert!((p.max_translation_step_m - 0.085).abs() < 1e-12);
        assert_eq!(p.workspace, cell().workspace.unwrap());
        assert_eq!(p.policy, Policy::Reject);
        // round trip through the TOML GetModelInfo reports
        let again: Profile = toml::from_str(&p.to_toml()).unwrap();
        assert_eq!(again, p);
    }

    #[test]
    fn keep_out_boxes_are_named_checked_and_round_trip() {
        let text = "name = \"x\"\nkeep_out_clearance_m = 0.03\nkeep_out = [\n  { name = \"left wall\", min = [-0.2, 0.1, 0.0], max = [-0.1, 0.5, 0.3] },\n  { min = [0.1, 0.1, 0.0], max = [0.2, 0.5, 0.3] },\n]";
        let p = ProfileFile::parse(text, "t.toml")
            .unwrap()
            .resolve(&cell(), "t.toml")
            .unwrap();
        let names: Vec<_> = p.keep_out.iter().map(|z| z.name.clone().unwrap()).collect();
        assert_eq!(names, ["left wall", "keep_out[1]"]);
        assert_eq!(p.keep_out_clearance_m, 0.03);
        let again: Profile = toml::from_str(&p.to_toml()).unwrap();
        assert_eq!(again, p);
        for (bad, what) in [
            (
                "keep_out = [{ min = [0.2, 0.0, 0.0], max = [0.1, 0.1, 0.1] }]",
                "[0]",
            ),
            (
                "keep_out = [{ min = [0.0, 0.0, 0.0], max = [0.1, nan, 0.1] }]",
                "[0]",
            ),
            ("keep_out_clearance_m = -0.01", "keep_out_clearance_m"),
        ] {
            let e = ProfileFile::parse(&format!("name = \"x\"\n{bad}"), "c.toml")
                .unwrap()
                .resolve(&cell(), "c.toml")
                .unwrap_err()
                .to_string();
            assert!(e.contains("c.toml") && e.contains(what), "{bad}: {e}");
        }
        // bounded: every box is checked on every move
        let many = (0..=MAX_KEEP_OUT)
            .map(|_| "{ min = [0.0, 0.0, 0.0], max = [0.1, 0.1, 0.1] }")
            .collect::<Vec<_>>()
            .join(", ");
        let e = ProfileFile::parse(&format!("name = \"x\"\nkeep_out = [{many}]"), "c.toml")
            .unwrap()
            .resolve(&cell(), "c.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("at most 64"), "{e}");
    }

    #[test]
    fn errors_name_the_file_and_the_field() {
        let e = ProfileFile::parse("name = \"x\"\nmax_linear_velocity_m_s = -1", "cell.toml")
            .unwrap()
            .resolve(&cell(), "cell.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cell.toml") && e.contains("max_linear_velocity_m_s"),
            "{e}"
        );
        let e = ProfileFile::parse("name = \"x\"\nspeed = 1", "cell.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("cell.toml") && e.contains("speed"), "{e}");
        let e = ProfileFile::parse("name = \"x\"", "c.toml")
            .unwrap()
            .resolve(&CellDefaults::default(), "c.toml")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("control_rate_hz") || e.contains("workspace"),
            "{e}"
        );
    }
}
