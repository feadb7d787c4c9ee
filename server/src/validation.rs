//! Validation at the edge: proto requests become `ValidPlanRequest`s or a `ValidationError` that
//! names the field and the limit. Images are decoded and resized here, never in the engine.

use cvp_planner::observation::{self, ImageLimits, Observation};
use cvp_planner::plan::defaults;
use cvp_planner::{HostTensor, PlanSpec, WarmStart};
use cvp_proto::v1 as pb;

use std::sync::Arc;

use crate::convert;
pub use crate::engine::ValidPlanRequest;
pub use crate::error::ValidationError;
use crate::safety::{SafetyProfiles, SafetyRequest};
use crate::schedule::{self, Schedule};

/// Longest `request_id`, in characters (the proto's limit).
pub const MAX_REQUEST_ID_CHARS: usize = 128;

/// What the loaded bundle and the server configuration allow.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_factors: u32,
    pub train_steps: u32,
    pub default_steps: u32,
    pub latent_shape: [i64; 3],
    /// Tokenizer input `(height, width)`; `None` for state-space bundles.
    pub image_size: Option<(u32, u32)>,
    pub image: ImageLimits,
    pub safety: Arc<SafetyProfiles>,
    pub clip_frames: u32,
    /// The bundle's control rate (Hz): a plan's actions run one per period.
    pub control_rate_hz: f64,
    /// Replans name their previous plan by an id that includes it (`convert::plan_id`).
    pub bundle_hash: String,
}

/// A validated `ReplanContext`.
struct Replan {
    warm: WarmStart,
    /// The new plan's first actions: the previous plan's, bit for bit.
    frozen_actions: Vec<Vec<f32>>,
    /// Session index of the new plan's first action.
    first_action_index: u32,
}

/// Largest magnitude of a latent value a request may carry (a latent observation, or the previous
/// plan's latents, the warm start's prior): the tokenizers' latents are of order 1-10; far beyond,
/// the sampler's f32 arithmetic overflows.
pub const MAX_LATENT_ABS: f32 = 1e4;

fn latent_values_ok(data: &[f32]) -> bool {
    data.iter().all(|v| v.abs() <= MAX_LATENT_ABS) // false for NaN too
}

pub use cvp_proto::DEFAULT_WARM_START_LEVEL;

impl Limits {
    /// Factors when a request gives none: the paper's 3, at most `max_factors`.
    pub fn default_factors(&self) -> u32 {
        defaults::FACTORS.min(self.max_factors)
    }

    pub fn option_ranges(&self) -> Vec<pb::OptionRange> {
        let r = |name: &str, min: f64, max: f64, default_value: f64| pb::OptionRange {
            name: name.into(),
            min,
            max,
            default_value,
        };
        vec![
            r(
                "factors",
                1.0,
                self.max_factors as f64,
                self.default_factors() as f64,
            ),
            r(
                "sampling_steps",
                1.0,
                self.train_steps as f64,
                self.default_steps as f64,
            ),
            r(
                "guidance_weight",
                0.0,
                1.0,
                defaults::GUIDANCE_WEIGHT as f64,
            ),
            r("discount", 0.0, 1.0, defaults::DISCOUNT as f64),
        ]
    }

    pub fn validate(&self, req: pb::PlanRequest) -> Result<ValidPlanRequest, ValidationError> {
        let o = req.options.unwrap_or_default();
        let method = convert::method_from_proto(o.method, o.message_passing)?;
        let in_range = |field, value: u32, max: u32, why| {
            if (1..=max).contains(&value) {
                Ok(value)
            } else {
                Err(ValidationError::OutOfRange {
                    field,
                    value,
                    min: 1,
                    max,
                    why,
                })
            }
        };
        let factors = in_range(
            "options.factors",
            o.factors.unwrap_or(self.default_factors()),
            self.max_factors,
            "",
        )?;
        let steps = in_range(
            "options.sampling_steps",
            o.sampling_steps.unwrap_or(self.default_steps),
            self.train_steps,
            " (the bundle's train_steps)",
        )?;
        let g_r = o.guidance_weight.unwrap_or(defaults::GUIDANCE_WEIGHT);
        if !(0.0..=1.0).contains(&g_r) {
            return Err(ValidationError::RealOutOfRange {
                field: "options.guidance_weight",
                value: g_r,
                range: "[0, 1]",
            });
        }
        let gamma = o.discount.unwrap_or(defaults::DISCOUNT);
        if !(gamma > 0.0 && gamma <= 1.0) {
            return Err(ValidationError::RealOutOfRange {
                field: "options.discount",
                value: gamma,
                range: "(0, 1]",
            });
        }
        // Event periods, in steps: at most the plan's length.
        let every = |field, value: u32| {
            if value > steps {
                return Err(ValidationError::PeriodTooLong {
                    field,
                    value,
                    sampling_steps: steps,
                });
            }
            Ok(value as usize)
        };
        let preview_every = every("options.preview_every", o.preview_every)?;
        let progress_every = every("options.progress_every", o.progress_every.unwrap_or(1))?;
        if o.return_frames && self.image_size.is_none() {
            return Err(ValidationError::NeedsTokenizer {
                field: "options.return_frames",
                reason: "the bundle has no tokenizer to decode frames",
            });
        }
        let chars = req.request_id.chars().count();
        if chars > MAX_REQUEST_ID_CHARS {
            return Err(ValidationError::TooLong {
                field: "request_id",
                chars,
                limit: MAX_REQUEST_ID_CHARS,
            });
        }
        // It is logged as given: a control character (newline, ESC, NUL...) could forge lines.
        if let Some(character) = req.request_id.chars().find(|c| c.is_control()) {
            return Err(ValidationError::ControlCharacter {
                field: "request_id",
                character,
            });
        }
        let request_id = if req.request_id.is_empty() {
            uuid::Uuid::new_v4().to_string()
        } else {
            req.request_id
        };
        let (warm, frozen_actions, first_action_index) = match req.replan {
            None => (None, vec![], 0),
            Some(r) => {
                let r = self.replan(r, factors)?;
                (Some(r.warm), r.frozen_actions, r.first_action_index)
            }
        };
        let actions = factors as f64 * (self.clip_frames as f64 - 1.0);
        let schedule = Schedule::new(
            req.clock,
            first_action_index,
            warm.is_some(),
            (actions * 1e9 / self.control_rate_hz).round() as i64,
            schedule::server_now_ns(),
        )?;
        let safety = SafetyRequest {
            profile: self.safety.select(&o.safety_profile)?,
            current_pose: self.current_pose(req.current_pose)?,
        };
        let seed = o
            .seed
            .unwrap_or_else(|| uuid::Uuid::new_v4().as_u64_pair().0);
        Ok(ValidPlanRequest {
            request_id,
            spec: PlanSpec {
                method,
                factors: factors as usize,
                sampling_steps: steps as usize,
                guidance_weight: g_r as f64,
                discount: gamma as f64,
                seed,
                warm,
            },
            start: self.observation("start", req.start)?,
            goal: self.observation("goal", req.goal)?,
            preview_every,
            progress_every,
            return_frames: o.return_frames,
            safety,
            frozen_actions,
            schedule,
        })
    }

    /// A replan's warm start, frozen actions and first action index, checked against the
    /// previous plan it carries.
    fn replan(&self, r: pb::ReplanContext, factors: u32) -> Result<Replan, ValidationError> {
        let invalid = |field, reason: String| ValidationError::Replan { field, reason };
        let previous = r.previous.ok_or_else(|| {
            invalid(
                "replan.previous",
                "missing (the previous plan's result)".into(),
            )
        })?;
        let latent = previous.latent_plan.clone().unwrap_or_default();
        if convert::plan_id(&self.bundle_hash, &latent, &previous.actions) != previous.plan_id {
            return Err(invalid(
                "replan.previous.plan_id",
                "does not match the plan's latent_plan and actions on this bundle (a plan of \
                 another bundle, or changed)"
                    .into(),
            ));
        }
        self.previous_actions(&previous.actions)?;
        let actions = previous.actions.len();
        let frame: i64 = self.latent_shape.iter().product();
        let frames = latent.shape.first().copied().unwrap_or(0);
        if latent.shape.len() != 4
            || latent.shape[1..] != self.latent_shape[..]
            || frames != actions as i64 + 1
            || latent.data.len() as i64 != frames * frame
        {
            return Err(invalid(
                "replan.previous.latent_plan",
                format!(
                    "shape {:?}, expected [{}, {:?}] (one frame more than its actions)",
                    latent.shape,
                    actions + 1,
                    self.latent_shape
                ),
            ));
        }
        let k = r.executed_actions as usize;
        if k > actions {
            return Err(invalid(
                "replan.executed_actions",
                format!("{k} is beyond the previous plan's {actions} actions"),
            ));
        }
        let f = r.frozen_actions as usize;
        let new_actions = factors as usize * (self.clip_frames as usize - 1);
        // The warm start's prior: the previous plan's frames from the observation on, padded
        // with the goal to the new plan's length (never cut).
        let left = frames as usize - k;
        if left > new_actions + 1 {
            let need = (left - 1).div_ceil(self.clip_frames as usize - 1);
            return Err(invalid(
                "replan.executed_actions",
                format!(
                    "{k} leaves {left} frames of the previous plan, more than the {} of a plan \
                     of {factors} factors: ask for at least {need} factors, or replan later",
                    new_actions + 1
                ),
            ));
        }
        let most = (actions - k).min(new_actions - 1);
        if f > most {
            return Err(invalid(
                "replan.frozen_actions",
                format!("{f} is more than {most} (the previous plan's actions left after the executed ones, and the new plan's actions - 1)"),
            ));
        }
        let level = r.warm_start_level.unwrap_or(DEFAULT_WARM_START_LEVEL);
        if !(level > 0.0 && level <= 1.0) {
            return Err(ValidationError::RealOutOfRange {
                field: "replan.warm_start_level",
                value: level,
                range: "(0, 1]",
            });
        }
        let prior = HostTensor {
            shape: [vec![frames - k as i64], self.latent_shape.to_vec()].concat(),
            data: latent.data[k * frame as usize..].to_vec(),
        };
        if !latent_values_ok(&prior.data) {
            return Err(ValidationError::LatentValue {
                field: "replan.previous.latent_plan",
                limit: MAX_LATENT_ABS,
            });
        }
        let frozen: Vec<Vec<f32>> = previous.actions[k..k + f]
            .iter()
            .map(|a| a.values.clone())
            .collect();
        let warm = WarmStart {
            prior,
            level: level as f64,
            frozen_frames: f,
        };
        let first_action_index = previous
            .actions
            .first()
            .map_or(0, |a| a.index)
            .checked_add(k as u32)
            .filter(|first| first.checked_add(new_actions as u32).is_some())
            .ok_or_else(|| invalid("replan.previous.actions", "index overflows".into()))?;
        Ok(Replan {
            warm,
            frozen_actions: frozen,
            first_action_index,
        })
    }

    /// A previous plan's actions: at least one, each with one finite value per action
    /// component, indexed consecutively (its id covers the values, not the indices).
    fn previous_actions(&self, actions: &[pb::Action]) -> Result<(), ValidationError> {
        let invalid = |reason: String| ValidationError::Replan {
            field: "replan.previous.actions",
            reason,
        };
        let Some(first) = actions.first().map(|a| a.index) else {
            return Err(invalid("empty: a plan has at least one action".into()));
        };
        let dim = self.safety.layout.dim();
        for (i, a) in actions.iter().enumerate() {
            if a.values.len() != dim {
                return Err(invalid(format!(
                    "action {i} has {} values, expected {dim} (the bundle's action_layout)",
                    a.values.len()
                )));
            }
            if let Some(v) = a.values.iter().find(|v| !v.is_finite()) {
                return Err(invalid(format!("action {i} has a non-finite value ({v})")));
            }
            if first.checked_add(i as u32) != Some(a.index) {
                return Err(invalid(format!(
                    "action {i} has index {}, expected {} (consecutive from the first action's)",
                    a.index,
                    first as u64 + i as u64
                )));
            }
        }
        Ok(())
    }

    /// `current_pose`: absent (empty), or one finite value per action component.
    fn current_pose(&self, pose: Vec<f32>) -> Result<Option<Vec<f32>>, ValidationError> {
        let field = "current_pose";
        if pose.is_empty() {
            return Ok(None);
        }
        let expected = self.safety.layout.dim();
        if pose.len() != expected {
            return Err(ValidationError::PoseLength {
                field,
                values: pose.len(),
                expected,
            });
        }
        if pose.iter().any(|v| !v.is_finite()) {
            return Err(ValidationError::NotFinite { field });
        }
        // Any other norm is normalised (clients echo annotated actions); zero has no orientation.
        if let Some(q) = self.safety.layout.quaternion() {
            let norm = cvp_safety::geometry::quat_norm(q.map(|i| pose[i] as f64));
            if norm <= cvp_safety::MIN_QUATERNION_NORM {
                return Err(ValidationError::ZeroQuaternion {
                    field,
                    norm,
                    min: cvp_safety::MIN_QUATERNION_NORM,
                });
            }
        }
        Ok(Some(pose))
    }

    fn observation(
        &self,
        field: &'static str,
        obs: Option<pb::Observation>,
    ) -> Result<Observation, ValidationError> {
        let kind = obs
            .and_then(|o| o.kind)
            .ok_or(ValidationError::MissingObservation { field })?;
        let image = |source| ValidationError::Image { field, source };
        let pixels = |img: image::RgbImage| match self.image_size {
            Some((h, w)) => Ok(observation::to_pixels(&img, h, w)),
            None => Err(ValidationError::NeedsTokenizer {
                field,
                reason: "this bundle has no tokenizer: give a latent observation",
            }),
        };
        match kind {
            pb::observation::Kind::EncodedImage(bytes) => {
                pixels(observation::decode_image(&bytes, self.image).map_err(image)?)
            }
            pb::observation::Kind::RawImage(raw) => pixels(
                observation::raw_image(raw.width, raw.height, raw.rgb8, self.image)
                    .map_err(image)?,
            ),
            pb::observation::Kind::Latent(t) => {
                if t.shape != self.latent_shape {
                    return Err(ValidationError::LatentShape {
                        field,
                        shape: t.shape,
                        expected: self.latent_shape,
                    });
                }
                let expected: i64 = self.latent_shape.iter().product();
                if t.data.len() as i64 != expected {
                    return Err(ValidationError::LatentLength {
                        field,
                        values: t.data.len(),
                        expected,
                    });
                }
                if !latent_values_ok(&t.data) {
                    return Err(ValidationError::LatentValue {
                        field,
                        limit: MAX_LATENT_ABS,
                    });
                }
                Ok(Observation::Latent(t.data))
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use cvp_planner::observation::ImageError;
    use cvp_planner::{MessagePassing, Method};
    use pb::observation::Kind;

    /// The demo bundle's shape: 64x64 images, latent frames [4, 4, 4], 500 train steps.
    fn limits(tokenizer: bool) -> Limits {
        crate::fuzzing::demo_limits(
            tokenizer,
            ImageLimits {
                max_pixels: 4096,
                max_bytes: 1 << 16,
            },
        )
    }

    fn latent(shape: &[i64], value: f32) -> Option<pb::Observation> {
        let n = shape.iter().product::<i64>().max(0) as usize;
        Some(pb::Observation {
            kind: Some(Kind::Latent(pb::Tensor {
                shape: shape.to_vec(),
                data: vec![value; n],
            })),
        })
    }

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut out = Vec::new();
        image::RgbImage::new(width, height)
            .write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
            .unwrap();
        out
    }

    fn encoded(bytes: Vec<u8>) -> Option<pb::Observation> {
        Some(pb::Observation {
            kind: Some(Kind::EncodedImage(bytes)),
        })
    }

    fn request(options: pb::PlanOptions) -> pb::PlanRequest {
        pb::PlanRequest {
            request_id: String::new(),
            current_pose: vec![],
            replan: None,
            clock: None,
            start: latent(&[4, 4, 4], -0.5),
            goal: latent(&[4, 4, 4], 0.5),
            options: Some(options),
        }
    }

    fn options(f: impl Fn(&mut pb::PlanOptions)) -> pb::PlanRequest {
        let mut o = pb::PlanOptions {
            sampling_steps: Some(4),
            ..Default::default()
        };
        f(&mut o);
        request(o)
    }

    #[test]
    fn the_safety_profile_and_current_pose_are_checked() {
        let l = limits(true);
        let v = l.validate(request(Default::default())).unwrap();
        assert_eq!(
            v.safety.profile.name, "cell",
            "the bundle's profile is the default"
        );
        assert!(v.safety.current_pose.is_none());
        let named = l
            .validate(options(|o| o.safety_profile = "builtin-panda-half".into()))
            .unwrap();
        assert_eq!(named.safety.profile.name, "builtin-panda-half");
        let e = l
            .validate(options(|o| o.safety_profile = "nope".into()))
            .unwrap_err();
        assert_eq!(e.field(), "options.safety_profile");
        assert!(e.to_string().contains("cell, builtin-panda-half"), "{e}");
        for (pose, why) in [
            (vec![0.0; 7], "7 values, expected 8"),
            (vec![f32::INFINITY; 8], "NaN or Inf"),
            (
                vec![0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0, 0.5],
                "has norm 0e0, below 1e-6",
            ),
        ] {
            let e = l
                .validate(pb::PlanRequest {
                    current_pose: pose,
                    replan: None,
                    ..request(Default::default())
                })
                .unwrap_err();
            assert_eq!(e.field(), "current_pose");
            assert!(e.to_string().contains(why), "{e}");
        }
        // a quaternion off unit norm is taken too (normalised by the gate), as annotated actions are
        for qw in [1.0, 0.1] {
            let pose = vec![0.0, 0.0, 0.1, 0.0, 0.0, 0.0, qw, 0.5];
            let v = l
                .validate(pb::PlanRequest {
                    current_pose: pose.clone(),
                    replan: None,
                    ..request(Default::default())
                })
                .unwrap();
            assert_eq!(v.safety.current_pose, Some(pose));
        }
    }

    #[test]
    fn defaults_fill_what_the_request_leaves_out() {
        let v = limits(true).validate(request(Default::default())).unwrap();
        assert_eq!(
            v.spec.method,
            Method::Compositional(MessagePassing::SyncAsync)
        );
        assert_eq!(v.spec.factors, 3);
        assert_eq!(v.spec.sampling_steps, 50);
        assert_eq!(v.spec.guidance_weight, defaults::GUIDANCE_WEIGHT as f64);
        assert_eq!(v.spec.discount, defaults::DISCOUNT as f64);
        assert_eq!((v.progress_every, v.preview_every), (1, 0));
        assert!(!v.request_id.is_empty(), "a request id is made up");
        // The default factors never exceed the server's limit.
        let small = Limits {
            max_factors: 2,
            ..limits(true)
        };
        assert_eq!(
            small
                .validate(request(Default::default()))
                .unwrap()
                .spec
                .factors,
            2
        );
    }

    #[test]
    fn every_invalid_field_is_named_with_its_limit() {
        let mut corrupt = png(8, 8);
        corrupt.truncate(corrupt.len() / 2);
        let raw = |width, height, bytes| {
            Some(pb::Observation {
                kind: Some(Kind::RawImage(pb::RawImage {
                    width,
                    height,
                    rgb8: vec![0; bytes],
                })),
            })
        };
        use ValidationError as E;
        let image = |field, source| E::Image { field, source };
        let cases: Vec<(pb::PlanRequest, ValidationError)> = vec![
            (
                options(|o| o.factors = Some(0)),
                E::OutOfRange {
                    field: "options.factors",
                    value: 0,
                    min: 1,
                    max: 16,
                    why: "",
                },
            ),
            (
                options(|o| o.factors = Some(17)),
                E::OutOfRange {
                    field: "options.factors",
                    value: 17,
                    min: 1,
                    max: 16,
                    why: "",
                },
            ),
            (
                options(|o| o.sampling_steps = Some(0)),
                E::OutOfRange {
                    field: "options.sampling_steps",
                    value: 0,
                    min: 1,
                    max: 500,
                    why: " (the bundle's train_steps)",
                },
            ),
            (
                options(|o| o.sampling_steps = Some(501)),
                E::OutOfRange {
                    field: "options.sampling_steps",
                    value: 501,
                    min: 1,
                    max: 500,
                    why: " (the bundle's train_steps)",
                },
            ),
            (
                options(|o| o.guidance_weight = Some(1.5)),
                E::RealOutOfRange {
                    field: "options.guidance_weight",
                    value: 1.5,
                    range: "[0, 1]",
                },
            ),
            (
                options(|o| o.discount = Some(0.0)),
                E::RealOutOfRange {
                    field: "options.discount",
                    value: 0.0,
                    range: "(0, 1]",
                },
            ),
            (
                options(|o| o.discount = Some(1.01)),
                E::RealOutOfRange {
                    field: "options.discount",
                    value: 1.01,
                    range: "(0, 1]",
                },
            ),
            (
                options(|o| o.preview_every = 5),
                E::PeriodTooLong {
                    field: "options.preview_every",
                    value: 5,
                    sampling_steps: 4,
                },
            ),
            (
                options(|o| o.progress_every = Some(5)),
                E::PeriodTooLong {
                    field: "options.progress_every",
                    value: 5,
                    sampling_steps: 4,
                },
            ),
            (
                options(|o| o.method = 99),
                E::UnknownValue {
                    field: "options.method",
                    value: 99,
                },
            ),
            (
                options(|o| o.message_passing = 42),
                E::UnknownValue {
                    field: "options.message_passing",
                    value: 42,
                },
            ),
            (
                // Checked whatever the method.
                options(|o| {
                    o.method = pb::Method::Diffcollage as i32;
                    o.message_passing = 99;
                }),
                E::UnknownValue {
                    field: "options.message_passing",
                    value: 99,
                },
            ),
            (
                pb::PlanRequest {
                    request_id: "x".repeat(129),
                    ..options(|_| {})
                },
                E::TooLong {
                    field: "request_id",
                    chars: 129,
                    limit: 128,
                },
            ),
            (
                pb::PlanRequest {
                    request_id: "ok\nFAKE LOG LINE".into(),
                    ..options(|_| {})
                },
                E::ControlCharacter {
                    field: "request_id",
                    character: '\n',
                },
            ),
            (
                pb::PlanRequest {
                    request_id: "esc\u{1b}[31m".into(),
                    ..options(|_| {})
                },
                E::ControlCharacter {
                    field: "request_id",
                    character: '\u{1b}',
                },
            ),
            (
                pb::PlanRequest {
                    start: None,
                    ..options(|_| {})
                },
                E::MissingObservation { field: "start" },
            ),
            (
                pb::PlanRequest {
                    goal: encoded(b"GIF89a-not-really".to_vec()),
                    ..options(|_| {})
                },
                image("goal", ImageError::NotPngOrJpeg),
            ),
            (
                pb::PlanRequest {
                    goal: raw(4, 4, 47),
                    ..options(|_| {})
                },
                image(
                    "goal",
                    ImageError::RawLength {
                        bytes: 47,
                        expected: 48,
                    },
                ),
            ),
            (
                pb::PlanRequest {
                    start: raw(100_000, 100_000, 0),
                    ..options(|_| {})
                },
                image(
                    "start",
                    ImageError::Pixels {
                        width: 100_000,
                        height: 100_000,
                        pixels: 10_000_000_000,
                        limit: 4096,
                    },
                ),
            ),
            (
                pb::PlanRequest {
                    start: encoded(vec![0; (1 << 16) + 1]),
                    ..options(|_| {})
                },
                image(
                    "start",
                    ImageError::TooManyBytes {
                        bytes: 65537,
                        limit: 65536,
                    },
                ),
            ),
            (
                pb::PlanRequest {
                    start: latent(&[1, 2, 3], 0.0),
                    ..options(|_| {})
                },
                E::LatentShape {
                    field: "start",
                    shape: vec![1, 2, 3],
                    expected: [4, 4, 4],
                },
            ),
            (
                pb::PlanRequest {
                    goal: Some(pb::Observation {
                        kind: Some(Kind::Latent(pb::Tensor {
                            shape: vec![4, 4, 4],
                            data: vec![0.0; 3],
                        })),
                    }),
                    ..options(|_| {})
                },
                E::LatentLength {
                    field: "goal",
                    values: 3,
                    expected: 64,
                },
            ),
            (
                pb::PlanRequest {
                    goal: latent(&[4, 4, 4], f32::INFINITY),
                    ..options(|_| {})
                },
                E::LatentValue {
                    field: "goal",
                    limit: MAX_LATENT_ABS,
                },
            ),
            (
                pb::PlanRequest {
                    start: latent(&[4, 4, 4], -2.0e4),
                    ..options(|_| {})
                },
                E::LatentValue {
                    field: "start",
                    limit: MAX_LATENT_ABS,
                },
            ),
        ];
        let limits = limits(true);
        for (req, want) in cases {
            let got = limits.validate(req).unwrap_err();
            assert_eq!(got, want);
            let message = got.to_string();
            assert!(message.contains(got.field()), "{message}");
        }
        // NaN compares unequal to itself: matched by shape.
        let nan = limits.validate(options(|o| o.guidance_weight = Some(f32::NAN)));
        assert!(matches!(
            nan,
            Err(E::RealOutOfRange {
                field: "options.guidance_weight",
                ..
            })
        ));
        // A corrupt PNG is named, whatever the decoder says about it.
        let corrupt = limits.validate(pb::PlanRequest {
            start: encoded(corrupt),
            ..options(|_| {})
        });
        assert!(matches!(
            corrupt,
            Err(E::Image {
                field: "start",
                source: ImageError::Corrupt(_)
            })
        ));
        // The limit is stated in the message.
        let message = limits
            .validate(options(|o| o.factors = Some(17)))
            .unwrap_err()
            .to_string();
        assert_eq!(message, "invalid options.factors: 17 is outside 1..=16");
    }

    #[test]
    fn a_bundle_without_tokenizer_wants_latents_and_no_frames() {
        let limits = limits(false);
        let frames = limits
            .validate(options(|o| o.return_frames = true))
            .unwrap_err();
        assert_eq!(frames.field(), "options.return_frames");
        let image = limits
            .validate(pb::PlanRequest {
                start: encoded(png(8, 8)),
                ..options(|_| {})
            })
            .unwrap_err();
        assert!(matches!(
            image,
            ValidationError::NeedsTokenizer { field: "start", .. }
        ));
        // Images of any aspect are resized to the tokenizer's input where there is one.
        let v = self::limits(true)
            .validate(pb::PlanRequest {
                start: encoded(png(60, 1)),
                ..options(|_| {})
            })
            .unwrap();
        match v.start {
            Observation::Pixels {
                height: 64,
                width: 64,
                chw,
            } => assert_eq!(chw.len(), 3 * 64 * 64),
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn request_ids_count_characters_not_bytes() {
        let id = "é".repeat(128);
        let v = limits(true)
            .validate(pb::PlanRequest {
                request_id: id.clone(),
                ..options(|_| {})
            })
            .unwrap();
        assert_eq!(v.request_id, id);
    }

    /// Hostile requests at the edge (property-based fuzzing: random bytes, mutated valid
    /// requests, and structured requests with extreme values): validation never panics, and
    /// every refusal names its field.
    mod hostile {
        use super::*;
        use proptest::prelude::*;
        use prost::Message;

        fn check(request: pb::PlanRequest) {
            for tokenizer in [true, false] {
                crate::fuzzing::validate_and_stamp(&limits(tokenizer), request.clone());
            }
        }

        /// A valid replan (of a cold plan of 2 factors) with the controller clock set.
        fn valid_replan() -> pb::PlanRequest {
            let l = limits(false);
            let plan = pb::Tensor {
                shape: vec![15, 4, 4, 4],
                data: vec![0.25; 15 * 64],
            };
            let actions: Vec<pb::Action> = (0..14)
                .map(|k| pb::Action {
                    index: k,
                    values: vec![0.1; 8],
                    ..Default::default()
                })
                .collect();
            let plan_id = convert::plan_id(&l.bundle_hash, &plan, &actions);
            let now = crate::schedule::server_now_ns();
            pb::PlanRequest {
                start: latent(&[4, 4, 4], 0.0),
                goal: latent(&[4, 4, 4], 1.0),
                options: Some(pb::PlanOptions {
                    factors: Some(2),
                    sampling_steps: Some(20),
                    ..Default::default()
                }),
                current_pose: vec![0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0, 1.0],
                replan: Some(pb::ReplanContext {
                    previous: Some(pb::PreviousPlan {
                        plan_id,
                        latent_plan: Some(plan),
                        actions,
                    }),
                    executed_actions: 4,
                    frozen_actions: 3,
                    warm_start_level: Some(0.3),
                }),
                clock: Some(pb::ControllerClock {
                    offset_ns: now - 5_000_000_000,
                    round_trip_ns: 1_000_000,
                    observation_time_ns: 5_000_000_000,
                }),
                ..Default::default()
            }
        }

        #[test]
        fn the_seed_request_is_valid() {
            let v = limits(false).validate(valid_replan()).unwrap();
            assert_eq!(v.schedule.first_action_index, 4);
            assert_eq!(v.frozen_actions.len(), 3);
        }

        #[test]
        fn a_previous_plans_actions_and_frames_are_checked() {
            let l = limits(false);
            // Changed the way a client could (the id recomputed): still refused.
            let with = |edit: &dyn Fn(&mut pb::PreviousPlan), factors: u32| {
                let mut request = valid_replan();
                request.options.as_mut().unwrap().factors = Some(factors);
                let previous = request.replan.as_mut().unwrap().previous.as_mut().unwrap();
                edit(previous);
                let plan = previous.latent_plan.clone().unwrap_or_default();
                previous.plan_id = convert::plan_id(&l.bundle_hash, &plan, &previous.actions);
                l.validate(request).map(|_| ()).unwrap_err()
            };
            let cases: Vec<(ValidationError, &str, &str)> = vec![
                (
                    with(&|p| p.actions[5].values[1] = f32::NAN, 2),
                    "replan.previous.actions",
                    "action 5 has a non-finite",
                ),
                (
                    with(&|p| p.actions[6].values.truncate(7), 2),
                    "replan.previous.actions",
                    "7 values, expected 8",
                ),
                (
                    with(&|p| p.actions[3].index = 9, 2),
                    "replan.previous.actions",
                    "index 9, expected 3",
                ),
                (
                    with(
                        &|p| {
                            p.actions.clear();
                            p.latent_plan = Some(pb::Tensor {
                                shape: vec![1, 4, 4, 4],
                                data: vec![0.0; 64],
                            });
                        },
                        2,
                    ),
                    "replan.previous.actions",
                    "empty",
                ),
                (
                    with(&|p| p.latent_plan.as_mut().unwrap().data[900] = 1e5, 2),
                    "replan.previous.latent_plan",
                    "beyond",
                ),
                // 14 actions, 4 executed: 11 frames left, more than a plan of 1 factor holds (8).
                (
                    with(&|_| {}, 1),
                    "replan.executed_actions",
                    "at least 2 factors",
                ),
            ];
            for (e, field, says) in cases {
                assert_eq!(e.field(), field, "{e}");
                assert!(e.to_string().contains(says), "{e}");
            }
            // A latent observation is bound as the prior is.
            let mut big = valid_replan();
            big.start = latent(&[4, 4, 4], -2e4);
            assert_eq!(
                l.validate(big).unwrap_err(),
                ValidationError::LatentValue {
                    field: "start",
                    limit: MAX_LATENT_ABS
                }
            );
        }

        fn extreme_f32() -> impl Strategy<Value = f32> {
            prop_oneof![
                Just(f32::NAN),
                Just(f32::INFINITY),
                Just(-0.0),
                Just(f32::MAX),
                any::<f32>(),
                -2.0f32..2.0,
            ]
        }

        proptest! {
            // 512 cases per property in CI; PROPTEST_CASES=N for a longer hunt.
            #![proptest_config(ProptestConfig {
                cases: std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(512),
                ..ProptestConfig::default()
            })]

            #[test]
            fn random_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..600)) {
                if let Ok(request) = pb::PlanRequest::decode(bytes.as_slice()) {
                    check(request);
                }
            }

            #[test]
            fn mutated_valid_requests(
                flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..12),
                cut in any::<usize>(),
            ) {
                let mut bytes = valid_replan().encode_to_vec();
                for (at, value) in flips {
                    let n = bytes.len();
                    bytes[at % n] = value;
                }
                bytes.truncate(bytes.len() - cut % 8);
                if let Ok(request) = pb::PlanRequest::decode(bytes.as_slice()) {
                    check(request);
                }
            }

            #[test]
            fn extreme_values(
                factors in proptest::option::of(any::<u32>()),
                steps in proptest::option::of(any::<u32>()),
                guidance in proptest::option::of(extreme_f32()),
                every in any::<u32>(),
                executed in prop_oneof![0u32..20, any::<u32>()],
                frozen in prop_oneof![0u32..10, any::<u32>()],
                level in proptest::option::of(extreme_f32()),
                first_index in prop_oneof![Just(0u32), Just(u32::MAX), any::<u32>()],
                clock in proptest::option::of((any::<i64>(), any::<i64>(), any::<i64>())),
                pose in proptest::collection::vec(extreme_f32(), 0..10),
                shape in proptest::collection::vec(-2i64..20, 0..6),
            ) {
                let mut request = valid_replan();
                let o = request.options.as_mut().unwrap();
                (o.factors, o.sampling_steps, o.guidance_weight) = (factors, steps, guidance);
                o.progress_every = Some(every);
                request.current_pose = pose;
                let r = request.replan.as_mut().unwrap();
                (r.executed_actions, r.frozen_actions, r.warm_start_level) = (executed, frozen, level);
                let previous = r.previous.as_mut().unwrap();
                for a in &mut previous.actions {
                    a.index = a.index.wrapping_add(first_index);
                }
                let l = limits(false);
                let plan = previous.latent_plan.clone().unwrap();
                previous.plan_id = convert::plan_id(&l.bundle_hash, &plan, &previous.actions);
                request.clock = clock.map(|(offset_ns, round_trip_ns, observation_time_ns)| {
                    pb::ControllerClock { offset_ns, round_trip_ns, observation_time_ns }
                });
                request.start = latent(&shape, 0.5);
                check(request);
            }
        }
    }
}
