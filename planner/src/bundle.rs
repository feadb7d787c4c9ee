//! Model bundle: a directory with `bundle.toml` and TorchScript modules (docs/bundle-format.md).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use serde::Deserialize;
use sha2::{Digest, Sha256};
use tch::{CModule, Device, IValue, Kind, Tensor};

use crate::error::{PlannerError, Result};
use crate::schedule::CosineSchedule;

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    #[default]
    Float32,
    Bfloat16,
    Float16,
}

impl Precision {
    pub fn kind(self) -> Kind {
        match self {
            Precision::Float32 => Kind::Float,
            Precision::Bfloat16 => Kind::BFloat16,
            Precision::Float16 => Kind::Half,
        }
    }
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Manifest {
    pub name: String,
    #[serde(default)]
    pub version: String,
    pub tokenizer: TokenizerManifest,
    pub denoiser: DenoiserManifest,
    pub inverse_dynamics: InverseDynamicsManifest,
    #[serde(default)]
    pub training: Option<toml::Table>,
    /// The cell's default safety profile (read by the server's gate, docs/operations.md).
    #[serde(default)]
    pub safety: Option<toml::Table>,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "lowercase", deny_unknown_fields)]
pub enum TokenizerManifest {
    Cosmos {
        encoder: PathBuf,
        decoder: PathBuf,
        input_height: u32,
        input_width: u32,
        #[serde(default = "one")]
        latent_scale: f64,
        #[serde(default)]
        precision: Precision,
    },
    None,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DenoiserManifest {
    pub ema: PathBuf,
    #[serde(default)]
    pub online: Option<PathBuf>,
    pub clip_frames: usize,
    pub latent_shape: [i64; 3],
    #[serde(default = "default_steps")]
    pub default_sampling_steps: usize,
    pub schedule: ScheduleManifest,
    #[serde(default)]
    pub precision: Precision,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScheduleManifest {
    pub kind: String,
    pub train_steps: usize,
}

#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InverseDynamicsManifest {
    pub model: PathBuf,
    pub action_min: Vec<f32>,
    pub action_max: Vec<f32>,
    #[serde(default = "default_layout")]
    pub action_layout: Vec<String>,
    pub control_rate_hz: f64,
    #[serde(default)]
    pub precision: Precision,
}

fn one() -> f64 {
    1.0
}
fn default_steps() -> usize {
    50
}
fn default_layout() -> Vec<String> {
    ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]
        .map(String::from)
        .to_vec()
}

impl Manifest {
    /// Parses `bundle.toml` and checks what the loader relies on; the error says what is wrong.
    pub fn parse(text: &str) -> std::result::Result<Manifest, String> {
        let m: Manifest = toml::from_str(text).map_err(|e| format!("invalid manifest: {e}"))?;
        let d = &m.denoiser;
        if d.schedule.kind != "cosine" {
            return Err(format!(
                "schedule kind '{}' unsupported (expected 'cosine')",
                d.schedule.kind
            ));
        }
        if d.clip_frames < 2 || d.schedule.train_steps < 2 || d.latent_shape.iter().any(|&s| s < 1)
        {
            return Err(
                "need clip_frames >= 2, train_steps >= 2 and a positive latent_shape".into(),
            );
        }
        if !(1..=d.schedule.train_steps).contains(&d.default_sampling_steps) {
            return Err("default_sampling_steps must be in 1..=train_steps".into());
        }
        let idm = &m.inverse_dynamics;
        let a = idm.action_layout.len();
        if a == 0 || idm.action_min.len() != a || idm.action_max.len() != a {
            return Err(format!(
                "action_min ({}), action_max ({}) and action_layout ({a}) must have the same non-zero length",
                idm.action_min.len(), idm.action_max.len()));
        }
        if !(idm.control_rate_hz.is_finite() && idm.control_rate_hz > 0.0) {
            return Err("control_rate_hz must be positive and finite".into());
        }
        Ok(m)
    }
}

/// A TorchScript module on a device, run in its precision with float32 in and out.
pub struct TorchModule {
    pub name: &'static str,
    pub path: PathBuf,
    module: CModule,
    kind: Kind,
}

impl TorchModule {
    fn load(
        name: &'static str,
        path: PathBuf,
        device: Device,
        precision: Precision,
    ) -> Result<Self> {
        if !path.is_file() {
            return Err(PlannerError::bundle(
                &path,
                format!("{name}: file not found"),
            ));
        }
        let mut module = CModule::load_on_device(&path, device).map_err(|e| {
            PlannerError::bundle(&path, format!("{name}: not a TorchScript module: {e}"))
        })?;
        module.set_eval();
        if precision != Precision::Float32 {
            if device == Device::Cpu {
                return Err(PlannerError::bundle(
                    &path,
                    format!("{name}: {precision:?} needs a CUDA device"),
                ));
            }
            module.to(device, precision.kind(), false);
        }
        // Inference only: the guidance gradient is taken w.r.t. x_t, never the weights.
        for (_, p) in module.named_parameters()? {
            let _ = p.set_requires_grad(false);
        }
        Ok(Self {
            name,
            path,
            module,
            kind: precision.kind(),
        })
    }

    fn cast_in(&self, x: &Tensor) -> Tensor {
        if self.kind == Kind::Float {
            x.shallow_clone()
        } else {
            x.to_kind(self.kind)
        }
    }

    fn output_tensor(&self, out: IValue) -> Result<Tensor> {
        let t = match out {
            IValue::Tensor(t) => t,
            // Cosmos CI encoders return a tuple whose first element is the latent.
            IValue::Tuple(mut items) if !items.is_empty() => match items.swap_remove(0) {
                IValue::Tensor(t) => t,
                other => {
                    return Err(self.interface(format!(
                        "first tuple element is {other:?}, expected a tensor"
                    )))
                }
            },
            _ => {
                return Err(self.interface(
                    "expected a tensor or a tuple whose first element is a tensor".into(),
                ))
            }
        };
        Ok(if t.kind() == Kind::Float {
            t
        } else {
            t.to_kind(Kind::Float)
        })
    }

    /// Runs the module on tensors and returns its (first) output tensor as float32.
    pub fn run(&self, inputs: &[&Tensor]) -> Result<Tensor> {
        let args: Vec<IValue> = inputs
            .iter()
            .map(|t| {
                IValue::Tensor(if t.is_floating_point() {
                    self.cast_in(t)
                } else {
                    t.shallow_clone()
                })
            })
            .collect();
        let out = self
            .module
            .forward_is(&args)
            .map_err(|e| PlannerError::Model {
                module: self.name,
                source: e,
            })?;
        self.output_tensor(out)
    }

    fn interface(&self, message: String) -> PlannerError {
        PlannerError::bundle(&self.path, format!("{}: {message}", self.name))
    }

    /// Warm-up forward that checks the output shape.
    fn check(&self, inputs: &[&Tensor], expected: &[i64]) -> Result<()> {
        let out = self.run(inputs).map_err(|e| match e {
            PlannerError::Model { source, .. } => self.interface(format!(
                "warm-up forward failed for inputs {:?}: {source}",
                inputs.iter().map(|t| t.size()).collect::<Vec<_>>()
            )),
            other => other,
        })?;
        if out.size() != expected {
            return Err(self.interface(format!(
                "output shape {:?}, expected {expected:?}",
                out.size()
            )));
        }
        Ok(())
    }
}

pub struct Tokenizer {
    pub encoder: TorchModule,
    pub decoder: TorchModule,
    pub input_height: u32,
    pub input_width: u32,
    pub latent_scale: f64,
}

pub struct InverseDynamics {
    pub model: TorchModule,
    pub action_min: Tensor,
    pub action_range: Tensor,
    pub action_layout: Vec<String>,
    pub control_rate_hz: f64,
}

/// A loaded, validated bundle resident on one device.
pub struct Bundle {
    pub dir: PathBuf,
    pub manifest: Manifest,
    pub hash: String,
    pub device: Device,
    pub tokenizer: Option<Tokenizer>,
    pub ema: TorchModule,
    /// `None`: the online role is played by the EMA module (a bundle with a single denoiser).
    /// Shared with the sampler's `OnlineThread` when the two forwards overlap.
    pub online: Option<Arc<TorchModule>>,
    pub inverse_dynamics: InverseDynamics,
    pub schedule: CosineSchedule,
}

impl Bundle {
    pub fn clip_frames(&self) -> usize {
        self.manifest.denoiser.clip_frames
    }
    pub fn latent_shape(&self) -> [i64; 3] {
        self.manifest.denoiser.latent_shape
    }
    pub fn action_dim(&self) -> usize {
        self.inverse_dynamics.action_layout.len()
    }

    pub fn read_manifest(dir: &Path) -> Result<Manifest> {
        let path = dir.join("bundle.toml");
        let text = std::fs::read_to_string(&path)
            .map_err(|e| PlannerError::bundle(&path, format!("cannot read manifest: {e}")))?;
        Manifest::parse(&text).map_err(|e| PlannerError::bundle(&path, e))
    }

    /// Loads every module on `device` and validates the interfaces with a warm-up forward.
    pub fn load(dir: impl AsRef<Path>, device: Device) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        let manifest = Self::read_manifest(&dir)?;
        let d = &manifest.denoiser;
        let idm = &manifest.inverse_dynamics;
        let a = idm.action_layout.len();
        let hash = bundle_hash(&dir, &manifest)?;
        let [c, h, w] = d.latent_shape;
        let t = d.clip_frames as i64;
        let opts = (Kind::Float, device);

        let tokenizer = match &manifest.tokenizer {
            TokenizerManifest::None => None,
            TokenizerManifest::Cosmos {
                encoder,
                decoder,
                input_height,
                input_width,
                latent_scale,
                precision,
            } => {
                let enc =
                    TorchModule::load("tokenizer encoder", dir.join(encoder), device, *precision)?;
                let dec =
                    TorchModule::load("tokenizer decoder", dir.join(decoder), device, *precision)?;
                let (ih, iw) = (*input_height as i64, *input_width as i64);
                enc.check(&[&Tensor::zeros([1, 3, ih, iw], opts)], &[1, c, h, w])?;
                dec.check(&[&Tensor::zeros([1, c, h, w], opts)], &[1, 3, ih, iw])?;
                Some(Tokenizer {
                    encoder: enc,
                    decoder: dec,
                    input_height: *input_height,
                    input_width: *input_width,
                    latent_scale: *latent_scale,
                })
            }
        };

        let ema = TorchModule::load("denoiser ema", dir.join(&d.ema), device, d.precision)?;
        let online = match &d.online {
            Some(p) if *p != d.ema => Some(Arc::new(TorchModule::load(
                "denoiser online",
                dir.join(p),
                device,
                d.precision,
            )?)),
            _ => None,
        };
        let x = Tensor::zeros([2, t, c, h, w], opts);
        let ts = Tensor::from_slice(&[0i64, d.schedule.train_steps as i64 - 1]).to_device(device);
        for m in std::iter::once(&ema).chain(online.as_deref()) {
            m.check(&[&x, &ts], &[2, t, c, h, w])?;
        }

        let model = TorchModule::load(
            "inverse dynamics",
            dir.join(&idm.model),
            device,
            idm.precision,
        )?;
        let z = Tensor::zeros([2, c, h, w], opts);
        model.check(&[&z, &z], &[2, a as i64])?;
        let action_min = Tensor::from_slice(&idm.action_min).to_device(device);
        let action_range = Tensor::from_slice(&idm.action_max).to_device(device) - &action_min;

        Ok(Self {
            schedule: CosineSchedule::new(d.schedule.train_steps),
            inverse_dynamics: InverseDynamics {
                model,
                action_min,
                action_range,
                action_layout: idm.action_layout.clone(),
                control_rate_hz: idm.control_rate_hz,
            },
            dir,
            hash,
            device,
            tokenizer,
            ema,
            online,
            manifest,
        })
    }
}

/// SHA-256 over the manifest and every referenced file (docs/bundle-format.md).
pub fn bundle_hash(dir: &Path, manifest: &Manifest) -> Result<String> {
    let mut hasher = Sha256::new();
    let manifest_path = dir.join("bundle.toml");
    hasher.update(
        std::fs::read(&manifest_path)
            .map_err(|e| PlannerError::bundle(&manifest_path, e.to_string()))?,
    );
    let mut files: Vec<&PathBuf> = Vec::new();
    if let TokenizerManifest::Cosmos {
        encoder, decoder, ..
    } = &manifest.tokenizer
    {
        files.extend([encoder, decoder]);
    }
    files.push(&manifest.denoiser.ema);
    files.extend(manifest.denoiser.online.as_ref());
    files.push(&manifest.inverse_dynamics.model);
    for rel in files {
        let path = dir.join(rel);
        let bytes = std::fs::read(&path).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => PlannerError::bundle(&path, "file not found"),
            _ => PlannerError::bundle(&path, format!("cannot read: {e}")),
        })?;
        hasher.update(rel.to_string_lossy().as_bytes());
        hasher.update([0u8]);
        hasher.update(&bytes);
    }
    Ok(hex::encode(hasher.finalize()))
}
