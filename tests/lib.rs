//! Helpers for the integration tests: random-weight bundles (generated once per machine by
//! `scripts/make-random-bundle.py`), a real server on 127.0.0.1:0, requests and images.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use clap::Parser;
use cvp_proto::v1::{self as pb, planner_client::PlannerClient};
use cvp_server::ServerArgs;
use tonic::transport::Channel;

pub use cvp_proto::v1 as proto;

pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

fn python() -> PathBuf {
    let venv = std::env::var_os("CVP_VENV")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo_root().join(".venv"));
    venv.join("bin/python")
}

/// A tiny random-weight bundle with the real interfaces: `"cosmos"` (image tokenizer) or
/// `"none"` (state-space). Generated atomically so parallel test binaries can share it.
pub fn random_bundle(tokenizer: &str) -> PathBuf {
    generated_bundle(tokenizer, &["--tokenizer", tokenizer])
}

/// A state-space bundle (latent [8, 1, 1]) whose inverse dynamics emits faults on demand
/// (`AdversarialInverseDynamics` in scripts/make-random-bundle.py): the goal latent's last
/// channel at 100 k gives the last action fault k (1 NaN, 2 jump, 3 outside the box,
/// 4 non-unit quaternion, 5 quaternion sign flip).
pub fn adversarial_bundle() -> PathBuf {
    generated_bundle(
        "adversarial",
        &[
            "--tokenizer",
            "none",
            "--state-dim",
            "8",
            "--idm",
            "adversarial",
        ],
    )
}

/// `scripts/make-random-bundle.py ARGS` into target/test-bundles/NAME-KEY, once per machine and
/// version of the script (KEY hashes the script and the arguments).
fn generated_bundle(name: &str, args: &[&str]) -> PathBuf {
    use std::hash::{Hash, Hasher};
    let script = repo_root().join("scripts/make-random-bundle.py");
    let mut key = std::collections::hash_map::DefaultHasher::new();
    std::fs::read(&script)
        .expect("scripts/make-random-bundle.py")
        .hash(&mut key);
    args.hash(&mut key);
    let dir = repo_root()
        .join("target/test-bundles")
        .join(format!("{name}-{:016x}", key.finish()));
    static GENERATE: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _one_at_a_time = GENERATE.lock().unwrap_or_else(|e| e.into_inner());
    if dir.join("bundle.toml").is_file() {
        return dir;
    }
    let tmp = dir.with_extension(format!("tmp-{}", std::process::id()));
    let status = Command::new(python())
        .arg(&script)
        .arg(&tmp)
        .args(args)
        .status()
        .expect("run scripts/make-random-bundle.py with the project venv (scripts/setup-venv.sh)");
    assert!(status.success(), "make-random-bundle.py failed");
    if std::fs::rename(&tmp, &dir).is_err() {
        let _ = std::fs::remove_dir_all(&tmp); // another test binary won the race
    }
    assert!(dir.join("bundle.toml").is_file());
    dir
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub url: String,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    pub task: tokio::task::JoinHandle<anyhow::Result<()>>,
}

impl TestServer {
    /// Starts `serve` on 127.0.0.1:0 with the given extra flags and waits until it is SERVING.
    pub async fn start(bundle: &Path, extra: &[&str]) -> TestServer {
        let mut argv = vec!["cvp-server", "--bundle", bundle.to_str().unwrap()];
        if !extra.contains(&"--threads") {
            argv.extend(["--threads", "1"]);
        }
        if !extra.contains(&"--metrics-listen") {
            argv.extend(["--metrics-listen", "off"]);
        }
        argv.extend_from_slice(extra);
        let server = Self::start_with(ServerArgs::parse_from(&argv), "http").await;
        server.wait_serving().await;
        server
    }

    /// Starts without waiting for SERVING (`scheme` is "http" or "https").
    pub async fn start_with(args: ServerArgs, scheme: &str) -> TestServer {
        let config = args.resolve().expect("valid test config");
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let task = tokio::spawn(cvp_server::serve(config, listener, async {
            let _ = rx.await;
        }));
        TestServer {
            addr,
            url: format!("{scheme}://{addr}"),
            stop: Some(tx),
            task,
        }
    }

    /// Waits for gRPC health SERVING over plaintext.
    pub async fn wait_serving(&self) {
        let deadline = tokio::time::Instant::now() + Duration::from_secs(120);
        loop {
            if let Ok(ch) = Channel::from_shared(self.url.clone())
                .unwrap()
                .connect()
                .await
            {
                let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
                if let Ok(r) = h
                    .check(tonic_health::pb::HealthCheckRequest {
                        service: String::new(),
                    })
                    .await
                {
                    if r.into_inner().status
                        == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
                    {
                        return;
                    }
                }
            }
            assert!(!self.task.is_finished(), "server exited during start-up");
            assert!(
                tokio::time::Instant::now() < deadline,
                "server not SERVING within 120 s"
            );
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub async fn client(&self) -> PlannerClient<Channel> {
        let ch = Channel::from_shared(self.url.clone())
            .unwrap()
            .connect()
            .await
            .unwrap();
        PlannerClient::new(ch).max_decoding_message_size(64 << 20)
    }

    /// Triggers the drain and waits for `serve` to return.
    pub async fn stop(mut self) -> anyhow::Result<()> {
        let _ = self.stop.take().unwrap().send(());
        (&mut self.task).await.unwrap()
    }
}

/// Two replicas of the random "cosmos" bundle and one client library balanced over both.
pub async fn two_replicas(
    options: cvp_client::ClientOptions,
) -> (TestServer, TestServer, cvp_client::Client) {
    let bundle = random_bundle("cosmos");
    let a = TestServer::start(&bundle, &[]).await;
    let b = TestServer::start(&bundle, &[]).await;
    let client = cvp_client::Client::new(&[a.url.clone(), b.url.clone()], options).unwrap();
    (a, b, client)
}

pub async fn model_info(client: &mut PlannerClient<Channel>) -> pb::ModelInfo {
    client
        .get_model_info(pb::GetModelInfoRequest {})
        .await
        .unwrap()
        .into_inner()
}

/// A binary of the workspace (built by `cargo build --workspace --bins`, as scripts/test.sh does).
pub fn binary(name: &str) -> PathBuf {
    // target/<profile>/deps/<test> -> target/<profile>/<name>
    let exe = std::env::current_exe().unwrap();
    let path = exe.parent().unwrap().parent().unwrap().join(name);
    assert!(
        path.is_file(),
        "{} not built: run `cargo build --workspace --bins` first",
        path.display()
    );
    path
}

/// A free loopback port (bound, read, released).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// One metrics exporter per test process (the recorder is global): every server here uses it.
pub fn metrics_port() -> u16 {
    static PORT: OnceLock<u16> = OnceLock::new();
    *PORT.get_or_init(|| {
        // Install the exporter before any server binds 127.0.0.1:0, so no gRPC listener can
        // be handed the same port in between.
        let port = free_port();
        cvp_server::metrics::install(Some(([127, 0, 0, 1], port).into())).unwrap();
        let t0 = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t0.elapsed() < Duration::from_secs(5),
                "metrics exporter did not start"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        port
    })
}

/// `GET /metrics` from a Prometheus exporter on loopback.
pub async fn scrape(port: u16) -> String {
    use tokio::io::{AsyncReadExt, AsyncWriteExt};
    let mut s = tokio::net::TcpStream::connect(("127.0.0.1", port))
        .await
        .expect("metrics port");
    s.write_all(b"GET /metrics HTTP/1.1\r\nHost: localhost\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut body = String::new();
    tokio::time::timeout(
        std::time::Duration::from_secs(10),
        s.read_to_string(&mut body),
    )
    .await
    .expect("metrics response within 10 s")
    .unwrap();
    body
}

/// A PNG test image: a gradient with a coloured square at `(x, y)`.
pub fn png_image(size: u32, x: u32, y: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(size, size, |i, j| {
        if (i as i64 - x as i64).abs() < 4 && (j as i64 - y as i64).abs() < 4 {
            image::Rgb([220, 30, 30])
        } else {
            image::Rgb([(i * 4) as u8, (j * 4) as u8, 90])
        }
    });
    let mut out = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut out), image::ImageFormat::Png)
        .unwrap();
    out
}

pub fn image_obs(bytes: Vec<u8>) -> pb::Observation {
    pb::Observation {
        kind: Some(pb::observation::Kind::EncodedImage(bytes)),
    }
}

pub fn latent_obs(shape: &[i64], value: f32) -> pb::Observation {
    let n: i64 = shape.iter().product();
    pb::Observation {
        kind: Some(pb::observation::Kind::Latent(pb::Tensor {
            shape: shape.to_vec(),
            data: vec![value; n as usize],
        })),
    }
}

/// A plan request between two images with the given options.
pub fn image_request(options: pb::PlanOptions) -> pb::PlanRequest {
    pb::PlanRequest {
        start: Some(image_obs(png_image(48, 8, 8))),
        goal: Some(image_obs(png_image(48, 40, 40))),
        options: Some(options),
        request_id: String::new(),
        current_pose: vec![],
        replan: None,
        clock: None,
    }
}

pub fn options(factors: u32, steps: u32, seed: u64) -> pb::PlanOptions {
    pb::PlanOptions {
        factors: Some(factors),
        sampling_steps: Some(steps),
        seed: Some(seed),
        ..Default::default()
    }
}

/// Collects a Plan stream: (events in order, terminal status if the stream ended in an error).
pub async fn collect_plan(
    client: &mut PlannerClient<Channel>,
    request: pb::PlanRequest,
) -> Result<(Vec<pb::plan_event::Event>, Option<tonic::Status>), tonic::Status> {
    use futures::StreamExt;
    let mut stream = client.plan(request).await?.into_inner();
    let mut events = Vec::new();
    while let Some(item) = stream.next().await {
        match item {
            Ok(e) => events.push(e.event.expect("event set")),
            Err(status) => return Ok((events, Some(status))),
        }
    }
    Ok((events, None))
}

/// The events of a `Plan` stream that must succeed.
pub async fn plan_events(
    client: &mut PlannerClient<Channel>,
    request: pb::PlanRequest,
) -> Vec<pb::plan_event::Event> {
    let (events, err) = collect_plan(client, request).await.unwrap();
    assert!(err.is_none(), "{err:?}");
    events
}

/// The first event of a stream, which must be `Accepted`.
pub fn accepted_of(events: &[pb::plan_event::Event]) -> &pb::Accepted {
    match events.first() {
        Some(pb::plan_event::Event::Accepted(a)) => a,
        other => panic!("first event must be Accepted: {other:?}"),
    }
}

/// The final result of a stream that must have succeeded.
pub fn result_of(events: &[pb::plan_event::Event]) -> &pb::PlanResult {
    match events.last() {
        Some(pb::plan_event::Event::Result(r)) => r,
        other => panic!("stream did not end with a result: {other:?}"),
    }
}

/// A controller clock for executor sessions: monotonic ns since now, plus one second (any epoch
/// will do; a non-zero start keeps times positive).
pub fn controller_clock() -> std::sync::Arc<dyn Fn() -> i64 + Send + Sync> {
    let epoch = Instant::now();
    std::sync::Arc::new(move || epoch.elapsed().as_nanos() as i64 + 1_000_000_000)
}

/// `n` ticks of an executor session whose robot follows its commands, each a move (else it
/// panics); the pose after the last.
pub fn follow_moves(
    ex: &mut cvp_client::Executor,
    n: usize,
    observe: impl Fn() -> pb::Observation,
) -> Vec<f32> {
    let mut pose = vec![];
    for _ in 0..n {
        match ex.tick(&pose, &observe) {
            cvp_client::Command::Move { values, .. } => pose = values,
            other => panic!("expected a move: {other:?}"),
        }
    }
    pose
}

/// The bit patterns of the actions' values, in order (for "bit for bit" comparisons).
pub fn action_bits(actions: &[pb::Action]) -> Vec<u32> {
    actions
        .iter()
        .flat_map(|a| a.values.iter().map(|v| v.to_bits()))
        .collect()
}

pub fn max_rel_diff(a: &[f32], b: &[f32]) -> f64 {
    assert_eq!(a.len(), b.len());
    let num: f64 = a
        .iter()
        .zip(b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        .sqrt();
    let den: f64 = a
        .iter()
        .map(|x| (*x as f64).powi(2))
        .sum::<f64>()
        .sqrt()
        .max(1e-12);
    num / den
}
