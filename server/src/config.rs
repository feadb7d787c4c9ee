//! Configuration: flags, then `CVP_*` environment variables, then the TOML file (`--config`),
//! then defaults. Every option is documented in `--help`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use clap::Parser;
use serde::Deserialize;

/// Upper bounds on the operator's settings (past them a setting is a mistake, and would overflow
/// a timer or the admission semaphore).
pub const MAX_QUEUE_LIMIT: usize = 1 << 20;
pub const MAX_DRAIN_GRACE_SECONDS: f64 = 86_400.0;
pub const MAX_FACTORS_LIMIT: u32 = 1024;
pub const MAX_BATCH_FACTORS_LIMIT: usize = 1 << 16;
/// Replay-exact blocks: on the demo bundle, 8 requests of 3 factors in blocks of 12 ran at the
/// fast execution's throughput (1.04x) where blocks of 8 ran at 0.86x and of 16 at 0.96x; a lone
/// request pays for the padding (latency 1.58x, 1.28x with 8; docs/benchmarks.md, "Replay-exact
/// vs fast execution").
pub const DEFAULT_REPLAY_BLOCK_FACTORS: usize = 12;

/// The defaults of the options that have one, used by `resolve`; the `[default: ...]` of each
/// option's help is checked against them (`help_states_the_defaults_in_use`).
pub mod defaults {
    pub const DEVICE: &str = "cpu";
    pub const LISTEN: &str = "0.0.0.0:50051";
    pub const METRICS_LISTEN: &str = "0.0.0.0:9400";
    pub const MAX_QUEUE: usize = 64;
    pub const MAX_BATCH_FACTORS: usize = 32;
    pub const MAX_FACTORS: u32 = 16;
    pub const MAX_IMAGE_PIXELS: u64 = 4096 * 4096;
    pub const MAX_IMAGE_BYTES: u64 = 16 << 20;
    pub const MAX_MESSAGE_BYTES: usize = 64 << 20;
    pub const DRAIN_GRACE_SECONDS: f64 = 30.0;
    pub const REPLAY_BLOCK_FACTORS: usize = super::DEFAULT_REPLAY_BLOCK_FACTORS;
    pub const LOG_FORMAT: &str = "plain";
}

#[derive(Debug, Clone, Default, Parser, Deserialize)]
#[command(
    name = "cvp-server",
    version,
    about = "Compositional visual planning gRPC server"
)]
#[serde(default, deny_unknown_fields)]
pub struct ServerArgs {
    /// TOML file with any of the options below (snake_case keys); flags and env override it.
    #[arg(long, env = "CVP_CONFIG")]
    #[serde(skip)]
    pub config: Option<PathBuf>,
    /// Model bundle directory [default: bundles/demo, looked up from the working directory and
    /// next to the executable].
    #[arg(long, env = "CVP_BUNDLE")]
    pub bundle: Option<PathBuf>,
    /// Device for every model: cpu, cuda or cuda:N [default: cpu].
    #[arg(long, env = "CVP_DEVICE")]
    pub device: Option<String>,
    /// gRPC listen address [default: 0.0.0.0:50051].
    #[arg(long, env = "CVP_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Prometheus /metrics listen address [default: 0.0.0.0:9400]; "off" disables it.
    #[arg(long, env = "CVP_METRICS_LISTEN")]
    pub metrics_listen: Option<String>,
    /// Plan requests queued, running or being validated at once, 1 ..= 1048576; past it
    /// RESOURCE_EXHAUSTED [default: 64].
    #[arg(long, env = "CVP_MAX_QUEUE")]
    pub max_queue: Option<usize>,
    /// Most factors stepped together in one batched model call, 1 ..= 65536 [default: 32].
    #[arg(long, env = "CVP_MAX_BATCH_FACTORS")]
    pub max_batch_factors: Option<usize>,
    /// Most factors one request may ask for, 1 ..= 1024 [default: 16].
    #[arg(long, env = "CVP_MAX_FACTORS")]
    pub max_factors: Option<u32>,
    /// Largest accepted image, in pixels (decompression-bomb guard) [default: 16777216].
    #[arg(long, env = "CVP_MAX_IMAGE_PIXELS")]
    pub max_image_pixels: Option<u64>,
    /// Largest accepted encoded image, in bytes [default: 16777216].
    #[arg(long, env = "CVP_MAX_IMAGE_BYTES")]
    pub max_image_bytes: Option<u64>,
    /// Largest gRPC message, in bytes, both directions [default: 67108864].
    #[arg(long, env = "CVP_MAX_MESSAGE_BYTES")]
    pub max_message_bytes: Option<usize>,
    /// On SIGTERM/SIGINT, how long in-flight plans may run before they get UNAVAILABLE and the
    /// server exits, 0 ..= 86400 [default: 30].
    #[arg(long, env = "CVP_DRAIN_GRACE_SECONDS")]
    pub drain_grace_seconds: Option<f64>,
    /// libtorch's CPU threads [default: libtorch's choice, one per core].
    #[arg(long, env = "CVP_THREADS")]
    pub threads: Option<i32>,
    /// Guided steps of at most this many factors run the online denoiser's forward on a thread
    /// of its own beside the EMA forward, each with half the threads; 0: never [default: 8 on
    /// the CPU with at least 2 threads, else 0].
    #[arg(long, env = "CVP_OVERLAP_MAX_FACTORS")]
    pub overlap_max_factors: Option<usize>,
    /// How steps run their model calls: replay-exact (every request's calls on their own, one
    /// libtorch thread each, requests side by side on --threads lanes: a plan's bits depend only
    /// on bundle, request, seed and device kind) or fast (one batched call per model and step,
    /// the denoisers overlapped as --overlap-max-factors says; a plan's last bits may depend on
    /// its batch) [default: replay-exact].
    #[arg(long, env = "CVP_EXECUTION")]
    pub execution: Option<cvp_planner::Execution>,
    /// Replay-exact execution: guided steps run their model calls on fixed-shape blocks of this
    /// many factors (padded), 0 ..= 1024; 0: one call per request. A replay-exact plan's bits
    /// depend on this value [default: 12].
    #[arg(long, env = "CVP_REPLAY_BLOCK_FACTORS")]
    pub replay_block_factors: Option<usize>,
    /// Safety profile files (TOML, one profile each; docs/operations.md, "Action safety gate"),
    /// offered besides the bundle's own profile and builtin-panda-half; repeat the flag, or
    /// separate with commas in the environment.
    #[arg(
        long = "safety-profile",
        env = "CVP_SAFETY_PROFILES",
        value_delimiter = ','
    )]
    pub safety_profiles: Option<Vec<PathBuf>>,
    /// The safety profile of requests that name none [default: the bundle's profile, else
    /// builtin-panda-half].
    #[arg(long, env = "CVP_DEFAULT_SAFETY_PROFILE")]
    pub default_safety_profile: Option<String>,
    /// Log format: plain or json [default: plain].
    #[arg(long, env = "CVP_LOG_FORMAT")]
    pub log_format: Option<String>,
    /// PEM certificate chain: enables TLS on the gRPC port.
    #[arg(long, env = "CVP_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key for --tls-cert.
    #[arg(long, env = "CVP_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: require client certificates signed by it (mutual TLS).
    #[arg(long, env = "CVP_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Require `authorization: Bearer <token>` on Planner calls (health and reflection stay open).
    #[arg(long, env = "CVP_AUTH_TOKEN", hide_env_values = true)]
    pub auth_token: Option<String>,
}

#[derive(Debug, Clone)]
pub struct ServerConfig {
    pub bundle: PathBuf,
    pub device: String,
    pub listen: SocketAddr,
    pub metrics_listen: Option<SocketAddr>,
    pub max_queue: usize,
    pub max_batch_factors: usize,
    pub max_factors: u32,
    pub max_image_pixels: u64,
    pub max_image_bytes: u64,
    pub max_message_bytes: usize,
    pub drain_grace: std::time::Duration,
    pub threads: Option<i32>,
    pub overlap_max_factors: Option<usize>,
    pub execution: cvp_planner::Execution,
    pub replay_block_factors: usize,
    pub json_logs: bool,
    pub safety_profiles: Vec<PathBuf>,
    pub default_safety_profile: Option<String>,
    pub tls: Option<TlsFiles>,
    pub auth_token: Option<String>,
}

#[derive(Debug, Clone)]
pub struct TlsFiles {
    pub cert: PathBuf,
    pub key: PathBuf,
    pub client_ca: Option<PathBuf>,
}

/// The demo bundle shipped with the project, found from the working directory or the binary.
pub fn default_bundle() -> PathBuf {
    let rel = Path::new("bundles/demo");
    let mut candidates = vec![rel.to_path_buf()];
    if let Ok(exe) = std::env::current_exe() {
        if let Some(dir) = exe.parent() {
            candidates.push(dir.join("../../bundles/demo")); // target/{debug,release}/
            candidates.push(dir.join("../share/cvp/bundles/demo")); // installed layout
        }
    }
    candidates
        .iter()
        .find(|p| p.join("bundle.toml").is_file())
        .cloned()
        .unwrap_or_else(|| rel.to_path_buf())
}

impl ServerArgs {
    /// Flags/env first, then the TOML file, then defaults.
    pub fn resolve(self) -> anyhow::Result<ServerConfig> {
        let file: ServerArgs = match &self.config {
            Some(path) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?;
                toml::from_str(&text)
                    .map_err(|e| anyhow::anyhow!("config {}: {e}", path.display()))?
            }
            None => ServerArgs::default(),
        };
        macro_rules! pick {
            ($f:ident) => {
                self.$f.or(file.$f)
            };
        }
        let metrics_listen = match pick!(metrics_listen).as_deref() {
            Some("off") => None,
            Some(a) => Some(
                a.parse()
                    .map_err(|e| anyhow::anyhow!("--metrics-listen '{a}': {e}"))?,
            ),
            None => Some(defaults::METRICS_LISTEN.parse().expect("a socket address")),
        };
        let tls = match (pick!(tls_cert), pick!(tls_key)) {
            (Some(cert), Some(key)) => Some(TlsFiles { cert, key, client_ca: pick!(tls_client_ca) }),
            (None, None) if pick!(tls_client_ca).is_none() => None,
            _ => anyhow::bail!("TLS needs both --tls-cert and --tls-key (and they are required for --tls-client-ca)"),
        };
        let log_format = pick!(log_format).unwrap_or_else(|| defaults::LOG_FORMAT.into());
        anyhow::ensure!(
            matches!(log_format.as_str(), "plain" | "json"),
            "--log-format must be plain or json, got '{log_format}'"
        );
        let drain = pick!(drain_grace_seconds).unwrap_or(defaults::DRAIN_GRACE_SECONDS);
        anyhow::ensure!(
            (0.0..=MAX_DRAIN_GRACE_SECONDS).contains(&drain),
            "--drain-grace-seconds must be in [0, {MAX_DRAIN_GRACE_SECONDS}], got {drain}"
        );
        let max_queue = pick!(max_queue).unwrap_or(defaults::MAX_QUEUE);
        let max_batch_factors = pick!(max_batch_factors).unwrap_or(defaults::MAX_BATCH_FACTORS);
        let max_factors = pick!(max_factors).unwrap_or(defaults::MAX_FACTORS);
        anyhow::ensure!(
            (1..=MAX_QUEUE_LIMIT).contains(&max_queue),
            "--max-queue must be in [1, {MAX_QUEUE_LIMIT}], got {max_queue}"
        );
        anyhow::ensure!(
            (1..=MAX_FACTORS_LIMIT).contains(&max_factors),
            "--max-factors must be in [1, {MAX_FACTORS_LIMIT}], got {max_factors}"
        );
        anyhow::ensure!(
            (1..=MAX_BATCH_FACTORS_LIMIT).contains(&max_batch_factors),
            "--max-batch-factors must be in [1, {MAX_BATCH_FACTORS_LIMIT}], got {max_batch_factors}"
        );
        let replay_block_factors =
            pick!(replay_block_factors).unwrap_or(defaults::REPLAY_BLOCK_FACTORS);
        anyhow::ensure!(
            replay_block_factors <= MAX_FACTORS_LIMIT as usize,
            "--replay-block-factors must be in [0, {MAX_FACTORS_LIMIT}], got {replay_block_factors}"
        );
        let safety_profiles = pick!(safety_profiles).unwrap_or_default();
        // Read now, so that a broken file stops the start at once (resolved against the
        // bundle's defaults once it is loaded).
        for path in &safety_profiles {
            cvp_safety::ProfileFile::read(path)?;
        }
        Ok(ServerConfig {
            bundle: pick!(bundle).unwrap_or_else(default_bundle),
            device: pick!(device).unwrap_or_else(|| defaults::DEVICE.into()),
            listen: pick!(listen)
                .unwrap_or_else(|| defaults::LISTEN.parse().expect("a socket address")),
            metrics_listen,
            max_queue,
            max_batch_factors,
            max_factors,
            max_image_pixels: pick!(max_image_pixels).unwrap_or(defaults::MAX_IMAGE_PIXELS),
            max_image_bytes: pick!(max_image_bytes).unwrap_or(defaults::MAX_IMAGE_BYTES),
            max_message_bytes: pick!(max_message_bytes).unwrap_or(defaults::MAX_MESSAGE_BYTES),
            drain_grace: std::time::Duration::from_secs_f64(drain),
            threads: pick!(threads),
            overlap_max_factors: pick!(overlap_max_factors),
            execution: pick!(execution).unwrap_or_default(),
            replay_block_factors,
            json_logs: log_format == "json",
            safety_profiles,
            default_safety_profile: pick!(default_safety_profile),
            tls,
            auth_token: pick!(auth_token),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flags_override_file_which_overrides_defaults() {
        let dir = std::env::temp_dir().join(format!("cvp-config-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("server.toml");
        std::fs::write(&path, "max_queue = 5\nmax_factors = 4\ndevice = \"cpu\"\n").unwrap();
        let args = ServerArgs::parse_from([
            "cvp-server",
            "--config",
            path.to_str().unwrap(),
            "--max-factors",
            "8",
        ]);
        let c = args.resolve().unwrap();
        assert_eq!(c.max_queue, 5);
        assert_eq!(c.max_factors, 8);
        assert_eq!(c.max_batch_factors, 32);
        std::fs::write(&path, "no_such_key = 1\n").unwrap();
        let err = ServerArgs::parse_from(["cvp-server", "--config", path.to_str().unwrap()])
            .resolve()
            .unwrap_err();
        assert!(err.to_string().contains("no_such_key"), "{err}");
    }

    #[test]
    fn settings_out_of_range_are_refused_naming_the_flag_and_the_limit() {
        for (flag, value, want) in [
            (
                "--max-queue",
                "0",
                "--max-queue must be in [1, 1048576], got 0",
            ),
            (
                "--max-queue",
                "99999999",
                "--max-queue must be in [1, 1048576]",
            ),
            (
                "--max-factors",
                "0",
                "--max-factors must be in [1, 1024], got 0",
            ),
            (
                "--max-factors",
                "5000",
                "--max-factors must be in [1, 1024]",
            ),
            (
                "--max-batch-factors",
                "0",
                "--max-batch-factors must be in [1, 65536]",
            ),
            (
                "--drain-grace-seconds",
                "1e30",
                "--drain-grace-seconds must be in [0, 86400]",
            ),
            (
                "--drain-grace-seconds",
                "-1",
                "--drain-grace-seconds must be in [0, 86400]",
            ),
        ] {
            let err = ServerArgs::parse_from(["cvp-server".to_string(), format!("{flag}={value}")])
                .resolve()
                .unwrap_err();
            assert!(err.to_string().contains(want), "{flag} {value}: {err}");
        }
    }

    /// Each option's `[default: X]` in `--help` against the value `resolve` uses.
    #[test]
    fn help_states_the_defaults_in_use() {
        use clap::CommandFactory;
        let c = ServerArgs::parse_from(["cvp-server"]).resolve().unwrap();
        let want: Vec<(&str, String)> = vec![
            ("device", c.device.clone()),
            ("listen", c.listen.to_string()),
            ("metrics_listen", c.metrics_listen.unwrap().to_string()),
            ("max_queue", c.max_queue.to_string()),
            ("max_batch_factors", c.max_batch_factors.to_string()),
            ("max_factors", c.max_factors.to_string()),
            ("max_image_pixels", c.max_image_pixels.to_string()),
            ("max_image_bytes", c.max_image_bytes.to_string()),
            ("max_message_bytes", c.max_message_bytes.to_string()),
            (
                "drain_grace_seconds",
                c.drain_grace.as_secs_f64().to_string(),
            ),
            ("execution", c.execution.to_string()),
            ("replay_block_factors", c.replay_block_factors.to_string()),
            ("log_format", defaults::LOG_FORMAT.to_string()),
        ];
        let command = ServerArgs::command();
        for (id, value) in want {
            let arg = command
                .get_arguments()
                .find(|a| a.get_id() == id)
                .unwrap_or_else(|| panic!("no option {id}"));
            let help = arg.get_help().map(|h| h.to_string()).unwrap_or_default();
            let stated = help
                .split("[default: ")
                .nth(1)
                .and_then(|rest| rest.split(']').next())
                .unwrap_or_else(|| panic!("--{id}: no [default: ...] in its help: {help}"));
            assert!(
                stated.starts_with(&value),
                "--{id}: help says [default: {stated}], resolve uses {value}"
            );
        }
    }

    /// The TOML keys and `CVP_*` variables of the options, as `deploy/tools/server-options.json`
    /// (read by the deploy checks) lists them: they must not drift.
    fn options_file() -> serde_json::Value {
        use clap::CommandFactory;
        let command = ServerArgs::command();
        let mut keys = Vec::new();
        let mut env = serde_json::Map::new();
        for arg in command.get_arguments() {
            let key = arg.get_id().as_str();
            if matches!(key, "config" | "help" | "version") {
                continue; // not TOML keys (`config` names the file itself)
            }
            keys.push(key.to_string());
            if let Some(var) = arg.get_env() {
                env.insert(var.to_string_lossy().into_owned(), key.into());
            }
        }
        keys.sort();
        serde_json::json!({
            "_comment": "Generated from cvp-server's ServerArgs (server/src/config.rs) by the Rust test `deploy_options_file_is_current`; CVP_UPDATE_SNAPSHOTS=1 cargo test -p cvp-server deploy_options rewrites it.",
            "toml_keys": keys,
            "env": env,
        })
    }

    fn deploy_dir() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../deploy")
    }

    #[test]
    fn deploy_options_file_is_current() {
        let path = deploy_dir().join("tools/server-options.json");
        let want = options_file();
        if std::env::var_os("CVP_UPDATE_SNAPSHOTS").is_some() {
            let text = serde_json::to_string_pretty(&want).unwrap() + "\n";
            std::fs::write(&path, text).unwrap();
        }
        let have: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
        assert_eq!(
            have,
            want,
            "{} is stale: CVP_UPDATE_SNAPSHOTS=1 cargo test -p cvp-server deploy_options",
            path.display()
        );
    }

    /// Every `server.toml` the deployment ships is a valid configuration of this server.
    #[test]
    fn every_deploy_server_toml_is_a_valid_config() {
        let mut found = Vec::new();
        let mut dirs = vec![deploy_dir()];
        while let Some(dir) = dirs.pop() {
            for entry in std::fs::read_dir(&dir).unwrap() {
                let path = entry.unwrap().path();
                if path.is_dir() {
                    dirs.push(path);
                } else if path.file_name().is_some_and(|n| n == "server.toml") {
                    found.push(path);
                }
            }
        }
        assert!(found.len() >= 4, "server.toml files found: {found:?}");
        for path in found {
            let args = ServerArgs::parse_from(["cvp-server", "--config", path.to_str().unwrap()]);
            // The bundle paths are the image's and the pods' own; the rest must resolve.
            let config = args
                .resolve()
                .unwrap_or_else(|e| panic!("{}: {e:#}", path.display()));
            assert!(config.max_queue >= 1, "{}", path.display());
        }
    }
}
