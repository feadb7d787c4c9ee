//! Validation at the edge: proto requests become `ValidPlanRequest`s or an INVALID_ARGUMENT that
//! names the field and the limit. Images are decoded and resized here, never in the engine.

use cvp_planner::observation::{self, ImageLimits, Observation};
use cvp_planner::{MessagePassing, Method, PlanSpec};
use cvp_proto::v1 as pb;

use crate::error::ServiceError;

/// What the loaded bundle and the server configuration allow.
#[derive(Debug, Clone)]
pub struct Limits {
    pub max_factors: u32,
    pub train_steps: u32,
    pub default_steps: u32,
    pub default_factors: u32,
    pub default_guidance_weight: f32,
    pub default_discount: f32,
    pub latent_shape: [i64; 3],
    /// Tokenizer input `(height, width)`; `None` for state-space bundles.
    pub image_size: Option<(u32, u32)>,
    pub image: ImageLimits,
}

#[derive(Debug, Clone)]
pub struct ValidPlanRequest {
    pub request_id: String,
    pub spec: PlanSpec,
    pub start: Observation,
    pub goal: Observation,
    pub preview_every: usize,
    /// 0: no Progress events; K: after every K-th step and the last.
    pub progress_every: usize,
    pub return_frames: bool,
}

fn invalid(field: &'static str, message: impl Into<String>) -> ServiceError {
    ServiceError::InvalidArgument {
        field,
        message: message.into(),
    }
}

impl Limits {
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
                self.default_factors as f64,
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
                self.default_guidance_weight as f64,
            ),
            r("discount", 0.0, 1.0, self.default_discount as f64),
        ]
    }

    pub fn validate(&self, req: pb::PlanRequest) -> Result<ValidPlanRequest, ServiceError> {
        let o = req.options.unwrap_or_default();
        // Checked whatever the method (the baselines ignore a known value).
        let mp = match pb::MessagePassing::try_from(o.message_passing) {
            Ok(pb::MessagePassing::Unspecified | pb::MessagePassing::SyncAsync) => {
                MessagePassing::SyncAsync
            }
            Ok(pb::MessagePassing::Sync) => MessagePassing::Sync,
            Ok(pb::MessagePassing::Async) => MessagePassing::Async,
            Err(_) => {
                return Err(invalid(
                    "options.message_passing",
                    format!("unknown value {}", o.message_passing),
                ))
            }
        };
        let method = match pb::Method::try_from(o.method) {
            Ok(pb::Method::Unspecified | pb::Method::Compositional) => Method::Compositional(mp),
            Ok(pb::Method::Diffcollage) => Method::DiffCollage,
            Ok(pb::Method::Unguided) => Method::Unguided,
            Err(_) => {
                return Err(invalid(
                    "options.method",
                    format!("unknown value {}", o.method),
                ))
            }
        };
        let factors = o.factors.unwrap_or(self.default_factors);
        if !(1..=self.max_factors).contains(&factors) {
            return Err(invalid(
                "options.factors",
                format!("{factors} is outside 1..={}", self.max_factors),
            ));
        }
        let steps = o.sampling_steps.unwrap_or(self.default_steps);
        if !(1..=self.train_steps).contains(&steps) {
            return Err(invalid(
                "options.sampling_steps",
                format!(
                    "{steps} is outside 1..={} (the bundle's train_steps)",
                    self.train_steps
                ),
            ));
        }
        let g_r = o.guidance_weight.unwrap_or(self.default_guidance_weight);
        if !(0.0..=1.0).contains(&g_r) {
            return Err(invalid(
                "options.guidance_weight",
                format!("{g_r} is outside [0, 1]"),
            ));
        }
        let gamma = o.discount.unwrap_or(self.default_discount);
        if !(gamma > 0.0 && gamma <= 1.0) {
            return Err(invalid(
                "options.discount",
                format!("{gamma} is outside (0, 1]"),
            ));
        }
        // Event periods, in steps: at most the plan's length.
        let every = |field, k: u32| {
            if k > steps {
                return Err(invalid(
                    field,
                    format!("{k} is larger than sampling_steps {steps}"),
                ));
            }
            Ok(k as usize)
        };
        let preview_every = every("options.preview_every", o.preview_every)?;
        let progress_every = every("options.progress_every", o.progress_every.unwrap_or(1))?;
        if o.return_frames && self.image_size.is_none() {
            return Err(invalid(
                "options.return_frames",
                "the bundle has no tokenizer to decode frames",
            ));
        }
        let chars = req.request_id.chars().count();
        if chars > 128 {
            return Err(invalid(
                "request_id",
                format!("{chars} characters, limit 128"),
            ));
        }
        // It is logged as given: a control character (newline, ESC, NUL...) could forge lines.
        if let Some(c) = req.request_id.chars().find(|c| c.is_control()) {
            return Err(invalid(
                "request_id",
                format!("control character {:?} not allowed", c),
            ));
        }
        let request_id = if req.request_id.is_empty() {
            uuid::Uuid::new_v4().to_string()
        } else {
            req.request_id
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
            },
            start: self.observation("start", req.start)?,
            goal: self.observation("goal", req.goal)?,
            preview_every,
            progress_every,
            return_frames: o.return_frames,
        })
    }

    fn observation(
        &self,
        field: &'static str,
        obs: Option<pb::Observation>,
    ) -> Result<Observation, ServiceError> {
        let kind = obs.and_then(|o| o.kind).ok_or_else(|| {
            invalid(
                field,
                "missing (give an encoded image, a raw image or a latent)",
            )
        })?;
        let pixels = |img: image::RgbImage| match self.image_size {
            Some((h, w)) => Ok(observation::to_pixels(&img, h, w)),
            None => Err(invalid(
                field,
                "this bundle has no tokenizer: give a latent observation",
            )),
        };
        match kind {
            pb::observation::Kind::EncodedImage(bytes) => {
                pixels(observation::decode_image(field, &bytes, self.image)?)
            }
            pb::observation::Kind::RawImage(raw) => pixels(observation::raw_image(
                field, raw.width, raw.height, raw.rgb8, self.image,
            )?),
            pb::observation::Kind::Latent(t) => {
                if t.shape != self.latent_shape {
                    return Err(invalid(
                        field,
                        format!(
                            "latent shape {:?}, expected {:?}",
                            t.shape, self.latent_shape
                        ),
                    ));
                }
                let numel: i64 = self.latent_shape.iter().product();
                if t.data.len() as i64 != numel {
                    return Err(invalid(
                        field,
                        format!("latent has {} values, expected {numel}", t.data.len()),
                    ));
                }
                if t.data.iter().any(|v| !v.is_finite()) {
                    return Err(invalid(field, "latent contains NaN or Inf"));
                }
                Ok(Observation::Latent(t.data))
            }
        }
    }
}
