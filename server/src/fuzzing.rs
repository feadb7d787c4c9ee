//! Entry points of the fuzz targets (`fuzz/`, `scripts/fuzz.sh`) and of the corpus replay test:
//! each takes arbitrary bytes and must return, without a panic, within bounded time and memory.
//! A refusal is fine; a refusal that does not name its field is a finding (it panics).

use std::sync::{Arc, OnceLock};

use cvp_planner::observation::{self, ImageLimits};
use cvp_planner::Manifest;
use cvp_proto::v1 as pb;
use prost::Message;

use crate::config::defaults;
use crate::safety::SafetyProfiles;
use crate::validation::Limits;

/// The demo bundle's action bounds, for the gate that validation checks profiles against.
const DEMO_IDM: &str = r#"model = "idm.jit"
action_min = [-0.5, -0.5, 0.0, -1.0, -1.0, -1.0, -1.0, 0.0]
action_max = [0.5, 0.5, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0]
control_rate_hz = 10.0"#;

/// The demo bundle's safety profiles: its cell profile (clip) and the builtin one.
pub fn demo_profiles() -> SafetyProfiles {
    let idm: cvp_planner::bundle::InverseDynamicsManifest =
        toml::from_str(DEMO_IDM).expect("demo IDM manifest");
    let cell: toml::Table = toml::from_str("name = \"cell\"\npolicy = \"clip\"").expect("cell");
    SafetyProfiles::load(&idm, Some(&cell), &[], None).expect("demo profiles")
}

/// The demo bundle's limits (64x64 images when `tokenizer`, latent frames [4, 4, 4], 500 train
/// steps, 8-frame clips) with the given image limits.
pub fn demo_limits(tokenizer: bool, image: ImageLimits) -> Limits {
    Limits {
        max_factors: 16,
        train_steps: 500,
        default_steps: 50,
        latent_shape: [4, 4, 4],
        image_size: tokenizer.then_some((64, 64)),
        image,
        safety: Arc::new(demo_profiles()),
        clip_frames: 8,
        control_rate_hz: 10.0,
        bundle_hash: "test-bundle".into(),
    }
}

/// The server's default image limits.
pub fn server_image_limits() -> ImageLimits {
    ImageLimits {
        max_pixels: defaults::MAX_IMAGE_PIXELS,
        max_bytes: defaults::MAX_IMAGE_BYTES,
    }
}

/// Validates `request`; a refusal must name its field, and what is accepted is also stamped
/// (the longest plan's actions) without overflowing.
pub fn validate_and_stamp(limits: &Limits, request: pb::PlanRequest) {
    match limits.validate(request) {
        Err(e) => {
            let (field, message) = (e.field(), e.to_string());
            assert!(
                !field.is_empty() && message.contains(field),
                "a refusal that does not name its field: {message}"
            );
        }
        Ok(v) => {
            let mut actions = vec![pb::Action::default(); limits.max_factors as usize * 7];
            v.schedule
                .stamp(&mut actions, 10.0, crate::schedule::server_now_ns());
        }
    }
}

/// `PlanRequest` bytes -> decode -> validation, for a bundle with a tokenizer and one without.
pub fn plan_request(data: &[u8]) {
    static LIMITS: OnceLock<[Limits; 2]> = OnceLock::new();
    let Ok(request) = pb::PlanRequest::decode(data) else {
        return;
    };
    let limits =
        LIMITS.get_or_init(|| [true, false].map(|t| demo_limits(t, server_image_limits())));
    for l in limits {
        validate_and_stamp(l, request.clone());
    }
}

/// Image bytes -> decode (PNG/JPEG; a first byte of 0 selects raw RGB8 with a u16 width and
/// height, little-endian) -> resize to the tokenizer's 64x64, under the server's default limits.
pub fn image(data: &[u8]) {
    let limits = server_image_limits();
    let decoded = match data {
        [0, w0, w1, h0, h1, rgb8 @ ..] => observation::raw_image(
            u16::from_le_bytes([*w0, *w1]) as u32,
            u16::from_le_bytes([*h0, *h1]) as u32,
            rgb8.to_vec(),
            limits,
        ),
        _ => observation::decode_image(data, limits),
    };
    if let Ok(img) = decoded {
        let observation::Observation::Pixels { chw, .. } = observation::to_pixels(&img, 64, 64)
        else {
            unreachable!("to_pixels gives pixels")
        };
        assert!(chw.iter().all(|v| (-1.0..=1.0).contains(v)));
    }
}

/// `bundle.toml` text -> manifest -> the cell's safety profile, as the loader reads them.
pub fn manifest(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(m) = Manifest::parse(text) {
        let _ = SafetyProfiles::load(&m.inverse_dynamics, m.safety.as_ref(), &[], None);
    }
}

/// A fuzz target: arbitrary bytes in, a panic on a finding.
pub type Target = fn(&[u8]);

/// The fuzz targets by name, as `fuzz/` builds them and `corpus/<name>/` holds their inputs.
pub const TARGETS: [(&str, Target); 3] = [
    ("plan_request", plan_request),
    ("image", image),
    ("manifest", manifest),
];

#[cfg(test)]
mod tests {
    use std::path::Path;

    /// Every seed and committed corpus input, and every crash input fixed since
    /// (`fuzz/regressions/`), replays through its target under `cargo test`.
    #[test]
    fn corpus_replays() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
        for (name, target) in super::TARGETS {
            let mut n = 0;
            for dir in ["seeds", "corpus", "regressions"].map(|d| root.join(d).join(name)) {
                let Ok(entries) = std::fs::read_dir(&dir) else {
                    continue;
                };
                for entry in entries {
                    let path = entry.unwrap().path();
                    target(&std::fs::read(&path).unwrap());
                    n += 1;
                }
            }
            assert!(
                n > 0,
                "no corpus for fuzz target {name} under {}",
                root.display()
            );
        }
    }
}
