//! cvp-server: proto -> planner core (cvp-planner) -> engine (one thread owns the models) ->
//! gRPC service -> binary. `serve` wires them together; the binary and the integration tests
//! both call it.

pub mod config;
pub mod convert;
pub mod deadline;
pub mod engine;
pub mod error;
pub mod fuzzing;
pub mod metrics;
pub mod safety;
pub mod schedule;
pub mod service;
pub mod validation;

use std::future::Future;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use cvp_planner::bundle::TokenizerManifest;
use cvp_planner::observation::ImageLimits;
use cvp_planner::Manifest;
use cvp_proto::v1::{self as pb, planner_server::PlannerServer};
use tokio::net::TcpListener;
use tokio::sync::Semaphore;
use tonic::codec::CompressionEncoding;
use tonic::transport::{Certificate, Identity, Server, ServerTlsConfig};
use tonic::{Request, Status};

pub use config::{ServerArgs, ServerConfig};
use service::{Loaded, PlannerService, Shared};
use validation::Limits;

/// jemalloc for every process that links the server (the binary, `cvp-bench`, the integration
/// tests), libtorch's CPU tensors included (its `malloc`/`free` are exported unprefixed): glibc's
/// allocator spent ~8 % of the engine thread (docs/benchmarks.md).
#[global_allocator]
static ALLOCATOR: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

const PLANNER_SERVICE: &str = "cvp.planner.v1.Planner";

/// The bundle's limits and description, from the manifest the engine loaded, with the warm-up's
/// findings.
fn loaded(
    config: &ServerConfig,
    device: &str,
    manifest: &Manifest,
    bundle_hash: String,
    warm_up: engine::WarmUp,
) -> anyhow::Result<Loaded> {
    let d = &manifest.denoiser;
    let image_size = match &manifest.tokenizer {
        TokenizerManifest::Cosmos {
            input_height,
            input_width,
            ..
        } => Some((*input_height, *input_width)),
        TokenizerManifest::None => None,
    };
    let safety = safety::SafetyProfiles::load(
        &manifest.inverse_dynamics,
        manifest.safety.as_ref(),
        &config.safety_profiles,
        config.default_safety_profile.as_deref(),
    )?;
    let limits = Limits {
        max_factors: config.max_factors,
        train_steps: d.schedule.train_steps as u32,
        default_steps: d.default_sampling_steps as u32,
        latent_shape: d.latent_shape,
        image_size,
        image: ImageLimits {
            max_pixels: config.max_image_pixels,
            max_bytes: config.max_image_bytes,
        },
        safety: Arc::new(safety),
        clip_frames: d.clip_frames as u32,
        control_rate_hz: manifest.inverse_dynamics.control_rate_hz,
        bundle_hash: bundle_hash.clone(),
    };
    let idm = &manifest.inverse_dynamics;
    let info = pb::ModelInfo {
        bundle_name: manifest.name.clone(),
        bundle_version: manifest.version.clone(),
        bundle_hash,
        device: device.to_string(),
        has_tokenizer: image_size.is_some(),
        input_height: image_size.map(|s| s.0).unwrap_or(0),
        input_width: image_size.map(|s| s.1).unwrap_or(0),
        latent_shape: d.latent_shape.to_vec(),
        clip_frames: d.clip_frames as u32,
        train_steps: d.schedule.train_steps as u32,
        action_dim: idm.action_layout.len() as u32,
        action_layout: idm.action_layout.clone(),
        control_rate_hz: idm.control_rate_hz,
        option_ranges: limits.option_ranges(),
        max_image_pixels: config.max_image_pixels,
        max_image_bytes: config.max_image_bytes,
        batch_invariant: warm_up.batch_invariant,
        overlap_max_factors: warm_up.overlap_max_factors as u32,
        execution: warm_up.execution.label().into(),
        replay_block_factors: warm_up.replay_block_factors as u32,
        max_batch_factors: config.max_batch_factors as u32,
        safety_profiles: limits.safety.info(),
        default_safety_profile: limits.safety.default_name().to_string(),
    };
    Ok(Loaded {
        limits,
        info,
        warm_up,
    })
}

fn bearer_check(
    token: Option<String>,
) -> impl Fn(Request<()>) -> Result<Request<()>, Status> + Clone {
    move |mut req: Request<()>| {
        // Here the body is not read yet: tonic's own `grpc-timeout` timer has just started.
        req.extensions_mut()
            .insert(deadline::Arrived(std::time::Instant::now()));
        let Some(want) = &token else { return Ok(req) };
        let got = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        match got.and_then(|v| v.strip_prefix("Bearer ")) {
            Some(t) if constant_time_eq(t.as_bytes(), want.as_bytes()) => Ok(req),
            _ => {
                let e =
                    error::ServiceError::Unauthenticated("missing or wrong bearer token".into());
                service::count_rejected("unknown", &e);
                Err(e.into())
            }
        }
    }
}

fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    a.len() == b.len() && a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y)) == 0
}

fn tls_config(files: &config::TlsFiles) -> anyhow::Result<ServerTlsConfig> {
    let read =
        |p: &std::path::Path| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
    let mut tls =
        ServerTlsConfig::new().identity(Identity::from_pem(read(&files.cert)?, read(&files.key)?));
    if let Some(ca) = &files.client_ca {
        tls = tls.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    Ok(tls)
}

/// Health of the whole server ("") and of the Planner service, always set together.
async fn set_health(
    health: &tonic_health::server::HealthReporter,
    status: tonic_health::ServingStatus,
) {
    health.set_service_status("", status).await;
    health.set_service_status(PLANNER_SERVICE, status).await;
}

/// Runs the server on `listener` until `shutdown` resolves, then drains: health goes
/// NOT_SERVING, new plans get UNAVAILABLE, in-flight plans run up to the grace period.
pub async fn serve(
    config: ServerConfig,
    listener: TcpListener,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    let device = cvp_planner::parse_device(&config.device)?;
    let device_name = cvp_planner::device_name(device);
    metrics::install(config.metrics_listen)?;

    let engine::Started {
        handle: engine,
        ready,
        exited: engine_exited,
        ..
    } = engine::start(engine::EngineConfig {
        bundle: config.bundle.clone(),
        device,
        max_batch_factors: config.max_batch_factors,
        threads: config.threads,
        overlap_max_factors: config.overlap_max_factors,
        execution: config.execution,
        replay_block_factors: config.replay_block_factors,
    });
    let shared = Arc::new(Shared {
        engine,
        admission: Arc::new(Semaphore::new(config.max_queue)),
        max_in_flight: config.max_queue,
        loaded: std::sync::OnceLock::new(),
        draining: AtomicBool::new(false),
        in_flight: Arc::new(AtomicUsize::new(0)),
        decode_slots: Arc::new(Semaphore::new(
            std::thread::available_parallelism().map_or(2, |n| n.get()),
        )),
    });

    let (health, health_service) = tonic_health::server::health_reporter();
    set_health(&health, tonic_health::ServingStatus::NotServing).await;
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(cvp_proto::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let planner = PlannerServer::new(PlannerService {
        shared: shared.clone(),
    })
    .max_decoding_message_size(config.max_message_bytes)
    .max_encoding_message_size(config.max_message_bytes)
    // gzip and zstd requests are accepted (and advertised in `grpc-accept-encoding`); a response
    // is compressed when the client's `grpc-accept-encoding` asks for one of them.
    .accept_compressed(CompressionEncoding::Gzip)
    .accept_compressed(CompressionEncoding::Zstd)
    .send_compressed(CompressionEncoding::Gzip)
    .send_compressed(CompressionEncoding::Zstd);
    let planner = tonic::service::interceptor::InterceptedService::new(
        planner,
        bearer_check(config.auth_token.clone()),
    );

    let mut builder = Server::builder().layer(tower::util::MapResponseLayer::new(
        error::edge_response::<tonic::body::Body>,
    ));
    if let Some(files) = &config.tls {
        builder = builder.tls_config(tls_config(files)?)?;
    }
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    // TCP_NODELAY as tonic's own `serve` sets it: small HTTP/2 frames (progress events, the
    // result, stream resets) must not wait for the peer's delayed ACK (Nagle, up to 40 ms).
    let incoming = tonic::transport::server::TcpIncoming::from(listener).with_nodelay(Some(true));
    let server = builder
        .add_service(health_service)
        .add_service(reflection)
        .add_service(planner)
        .serve_with_incoming_shutdown(incoming, async {
            let _ = stop_rx.await;
        });
    tokio::pin!(server);
    tokio::pin!(shutdown);
    tokio::pin!(engine_exited);

    // Phase 1: load + warm-up (health NOT_SERVING).
    tokio::select! {
        r = &mut server => return r.context("gRPC server failed during start-up"),
        r = ready => {
            let ready = r.map_err(|_| anyhow::anyhow!("engine thread died during start-up"))??;
            let warm = ready.warm_up;
            let loaded = loaded(&config, &device_name, &ready.manifest, ready.bundle_hash, warm)?;
            let info = loaded.info.clone();
            let _ = shared.loaded.set(loaded);
            ::metrics::gauge!(metrics::BATCH_INVARIANT).set(warm.batch_invariant as u8 as f64);
            ::metrics::gauge!(metrics::MAX_BATCH_FACTORS).set(config.max_batch_factors as f64);
            ::metrics::gauge!(metrics::MAX_QUEUE).set(config.max_queue as f64);
            match (warm.execution, warm.batch_invariant) {
                (cvp_planner::Execution::Fast, false) => tracing::warn!(
                    "fast execution: the denoiser's results depend on the batch size on this \
                     device, so a plan may differ with what shares its batch; \
                     --execution replay-exact (CVP_EXECUTION, `execution` in the TOML file) \
                     makes every plan replay-exact"
                ),
                (cvp_planner::Execution::ReplayExact, false) => tracing::warn!(
                    "replay-exact execution: the same per-request model calls gave different \
                     bits alone and side by side on this device (a nondeterministic kernel), so \
                     plans are not reported replay-exact; if the lanes interfere, --threads 1 \
                     (CVP_THREADS) runs one lane"
                ),
                _ => {}
            }
            set_health(&health, tonic_health::ServingStatus::Serving).await;
            ::metrics::gauge!(metrics::BUNDLE_INFO, "name" => info.bundle_name.clone(), "hash" => info.bundle_hash.clone(), "device" => device_name.clone()).set(1.0);
            tracing::info!(bundle = %config.bundle.display(), hash = %info.bundle_hash, device = %device_name, "ready");
        }
        _ = &mut shutdown => {
            tracing::info!("shutdown requested during start-up");
            let _ = stop_tx.send(());
            return Ok(());
        }
    }
    // Phase 2: serving. The engine thread ends only when every handle is gone, so before that
    // its end is a failure: exit with an error (the supervisor restarts us) rather than stay up
    // answering UNAVAILABLE with health SERVING.
    tokio::select! {
        r = &mut server => return r.context("gRPC server failed"),
        _ = &mut engine_exited => {
            set_health(&health, tonic_health::ServingStatus::NotServing).await;
            anyhow::bail!("the engine thread stopped unexpectedly (see the panic above)");
        }
        _ = &mut shutdown => {}
    }
    // Phase 3: drain.
    shared.draining.store(true, Ordering::SeqCst);
    set_health(&health, tonic_health::ServingStatus::NotServing).await;
    let in_flight = shared.in_flight.load(Ordering::SeqCst);
    tracing::info!(
        in_flight,
        grace_s = config.drain_grace.as_secs_f64(),
        "draining"
    );
    // The server keeps running meanwhile: streams in flight go on, and new connections get
    // NOT_SERVING from health and UNAVAILABLE from the planner instead of hanging.
    let all_done = || async {
        while shared.in_flight.load(Ordering::SeqCst) > 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    tokio::select! {
        r = &mut server => return r.context("gRPC server failed while draining"),
        done = tokio::time::timeout(config.drain_grace, all_done()) => if done.is_err() {
            tracing::warn!(
                left = shared.in_flight.load(Ordering::SeqCst),
                "grace period over; failing the plans in flight with UNAVAILABLE"
            );
            // Their terminal events go out within a step; then the streams end.
            shared.engine.abort_all();
            tokio::select! {
                r = &mut server => return r.context("gRPC server failed while draining"),
                _ = tokio::time::timeout(Duration::from_secs(5), all_done()) => {}
            }
        }
    }
    let _ = stop_tx.send(());
    let _ = tokio::time::timeout(Duration::from_secs(2), &mut server).await;
    tracing::info!("stopped");
    Ok(())
}

/// Logging: plain or JSON lines, filtered by RUST_LOG (default info).
pub fn init_tracing(json: bool) {
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    let _ = if json {
        builder.json().try_init()
    } else {
        builder.try_init()
    };
}
