//! Client library for controller code: connect to one or several cvp-server replicas, plan
//! with a progress callback, and get actions back. Depends on the proto crate only (no
//! libtorch): `cargo tree -p cvp-client` shows no tch/torch-sys.
//!
//! All endpoints feed one balanced channel (tonic's `Channel::balance_channel`, power of two
//! choices). With `expand_dns` a URL whose host is a name (e.g. a Kubernetes headless Service)
//! becomes one endpoint per address it resolves to, and the name is resolved again every
//! `resolve_every`: replicas an autoscaler adds start getting plans, and addresses that
//! disappear stop getting new ones, without recreating the client. An address found through a
//! name still verifies TLS against the name (and sends it as `:authority`). IP-literal URLs are
//! added once. A failed or empty resolution keeps the last known addresses.
//!
//! A plan that fails with UNAVAILABLE (replica gone, draining, connection refused) is retried
//! with jittered exponential backoff (`backon`) until the per-plan deadline; the retry goes
//! through the balancer again. INVALID_ARGUMENT and every other code are returned at once.

use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use backon::{BackoffBuilder, ExponentialBuilder};
use cvp_proto::v1::{self as pb, planner_client::PlannerClient};
use futures::StreamExt;
use tokio::sync::mpsc::Sender;
use tonic::codec::CompressionEncoding;
use tonic::metadata::MetadataValue;
use tonic::transport::channel::Change;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Status};

pub use cvp_proto::v1 as proto;

pub mod executor;
pub use executor::{Command, Executor, ExecutorOptions, ExecutorStats, HoldReason};

#[derive(Debug, Clone, Default)]
pub struct TlsOptions {
    pub ca_pem: Option<Vec<u8>>,
    /// Client certificate and key (mutual TLS).
    pub identity_pem: Option<(Vec<u8>, Vec<u8>)>,
    pub domain: Option<String>,
}

#[derive(Debug, Clone)]
pub struct ClientOptions {
    pub tls: Option<TlsOptions>,
    pub bearer_token: Option<String>,
    /// Per-plan deadline, retries included; also sent as `grpc-timeout`.
    pub deadline: Duration,
    pub connect_timeout: Duration,
    /// First retry delay; it doubles up to 5 s, and each delay gets up to 100 % random jitter.
    pub initial_backoff: Duration,
    pub max_message_bytes: usize,
    /// A URL whose host is a name becomes one endpoint per address the name resolves to (e.g.
    /// the pods behind a Kubernetes headless Service), re-resolved every `resolve_every`, so
    /// plans spread over every replica behind the name as it scales. Off: the URL is one
    /// endpoint and the name is resolved only when a connection is made.
    pub expand_dns: bool,
    /// How often names are resolved again (with `expand_dns`); zero: only once, at start.
    pub resolve_every: Duration,
    /// Compress requests (gzip) once a server's `grpc-accept-encoding` says it takes gzip (read
    /// from the first GetModelInfo answer); responses are accepted gzip- or zstd-compressed.
    pub compress: bool,
    /// The controller's own safety gate (cvp-safety, the server's math): every plan `plan`
    /// hands out is checked against it, whatever the server did. Policy reject (or NaN/Inf):
    /// the plan is an error, FAILED_PRECONDITION with the verdict in its details
    /// (`cvp_safety::verdict_of`); clip: offending actions are projected and marked `clipped`;
    /// annotate: violations are logged. `Client::local_profile` reads one from a TOML file.
    pub safety: Option<Arc<cvp_safety::Profile>>,
}

impl Default for ClientOptions {
    fn default() -> Self {
        Self {
            tls: None,
            bearer_token: None,
            deadline: Duration::from_secs(600),
            connect_timeout: Duration::from_secs(5),
            initial_backoff: Duration::from_millis(100),
            max_message_bytes: 64 << 20,
            expand_dns: true,
            resolve_every: Duration::from_secs(30),
            compress: true,
            safety: None,
        }
    }
}

/// Events a caller sees while a plan streams.
pub enum PlanUpdate<'a> {
    Accepted(&'a pb::Accepted),
    Progress(&'a pb::Progress),
    Preview(&'a pb::Preview),
    /// The attempt failed with UNAVAILABLE; the plan restarts on a replica the balancer picks.
    /// `endpoint` describes the balanced set (the configured URLs): the failed replica is not
    /// known once requests go through the balancer.
    Retrying {
        endpoint: &'a str,
        status: &'a Status,
    },
}

/// Resolves a host name and port to socket addresses (blocking; run off the async threads).
pub type Resolver = Arc<dyn Fn(&str, u16) -> std::io::Result<Vec<SocketAddr>> + Send + Sync>;

fn system_resolver() -> Resolver {
    Arc::new(|host, port| {
        use std::net::ToSocketAddrs;
        Ok((host, port).to_socket_addrs()?.collect())
    })
}

#[derive(Clone)]
pub struct Client {
    inner: Arc<Inner>,
    /// The local safety gate (from `ClientOptions::safety`, or `with_safety`).
    safety: Option<Arc<cvp_safety::Profile>>,
}

struct Inner {
    /// Balanced over every known endpoint.
    channel: Channel,
    /// The endpoints behind `channel`, each with its own lazy channel for health checks.
    members: Arc<Mutex<Members>>,
    /// The configured URLs, for messages.
    description: String,
    options: ClientOptions,
    /// Stops the re-resolution task when the last `Client` clone goes.
    _refresh: Option<AbortOnDrop>,
    /// Whether the servers take gzip requests, once a GetModelInfo answer said.
    gzip_accepted: tokio::sync::OnceCell<bool>,
}

struct AbortOnDrop(tokio::task::AbortHandle);

impl Drop for AbortOnDrop {
    fn drop(&mut self) {
        self.0.abort();
    }
}

/// A balancer entry: the configured URL it came from and the address it was resolved to (none:
/// the URL itself, an IP literal or a name left to the connector).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
struct Key {
    source: usize,
    addr: Option<SocketAddr>,
}

struct Member {
    url: String,
    channel: Channel,
}

type Members = BTreeMap<Key, Member>;

/// One configured URL.
struct Source {
    url: String,
    scheme: String,
    /// Host name and port to resolve (with `expand_dns`, when the host is not an IP literal).
    name: Option<(String, u16)>,
}

impl Source {
    fn parse(url: &str, expand_dns: bool) -> anyhow::Result<Self> {
        let uri: tonic::codegen::http::Uri = url
            .parse()
            .map_err(|e| anyhow::anyhow!("bad server URL '{url}': {e}"))?;
        let scheme = uri.scheme_str().unwrap_or("http").to_string();
        let name = uri.host().filter(|_| expand_dns).and_then(|host| {
            let literal = host.starts_with('[') || host.parse::<std::net::IpAddr>().is_ok();
            let port = uri.port_u16().or(match scheme.as_str() {
                "https" => Some(443),
                "http" => Some(80),
                _ => None,
            })?;
            (!literal).then(|| (host.to_string(), port))
        });
        Ok(Self {
            url: url.to_string(),
            scheme,
            name,
        })
    }

    /// The URL and endpoint for one balancer entry.
    fn endpoint(
        &self,
        addr: Option<SocketAddr>,
        options: &ClientOptions,
    ) -> anyhow::Result<(String, Endpoint)> {
        let url = match addr {
            Some(a) => format!("{}://{a}", self.scheme),
            None => self.url.clone(),
        };
        let mut ep = Endpoint::from_shared(url.clone())
            .map_err(|e| anyhow::anyhow!("bad server URL '{url}': {e}"))?
            .connect_timeout(options.connect_timeout)
            .tcp_nodelay(true);
        let name = self
            .name
            .as_ref()
            .filter(|_| addr.is_some())
            .map(|(h, _)| h);
        if let Some(host) = name {
            // The replica is reached by address but still addressed (and verified) by name.
            let port = addr.map(|a| a.port()).unwrap_or_default();
            if let Ok(origin) = format!("{}://{host}:{port}", self.scheme).parse() {
                ep = ep.origin(origin);
            }
        }
        if let Some(tls) = &options.tls {
            let mut cfg = ClientTlsConfig::new();
            if let Some(ca) = &tls.ca_pem {
                cfg = cfg.ca_certificate(Certificate::from_pem(ca));
            }
            if let Some((cert, key)) = &tls.identity_pem {
                cfg = cfg.identity(Identity::from_pem(cert, key));
            }
            if let Some(d) = tls.domain.as_ref().or(name) {
                cfg = cfg.domain_name(d.clone());
            }
            ep = ep.tls_config(cfg)?;
        }
        Ok((url, ep))
    }
}

fn retryable(status: &Status) -> bool {
    // UNAVAILABLE: replica down, draining or unreachable. A status with a transport-error source
    // was made locally because the connection broke (the replica died mid-plan), not sent by a
    // server, so the plan never reached a verdict there.
    status.code() == Code::Unavailable
        || (matches!(status.code(), Code::Cancelled | Code::Unknown)
            && std::error::Error::source(status).is_some())
}

/// Sorted, deduplicated addresses of `host:port`; `None` on failure or no address at all (the
/// caller keeps what it had).
fn resolve(resolver: &Resolver, host: &str, port: u16) -> Option<Vec<SocketAddr>> {
    match resolver(host, port) {
        Ok(mut addrs) if !addrs.is_empty() => {
            addrs.sort();
            addrs.dedup();
            Some(addrs)
        }
        Ok(_) => {
            tracing::warn!(%host, "name resolved to no address; keeping the known ones");
            None
        }
        Err(e) => {
            tracing::warn!(%host, error = %e, "name resolution failed; keeping the known ones");
            None
        }
    }
}

/// Brings the entries of source `i` to `addrs` (none: leave them), inserting before removing so
/// the balancer never runs empty. `Err`: the balancer is gone.
async fn apply(
    i: usize,
    source: &Source,
    addrs: Option<Vec<SocketAddr>>,
    options: &ClientOptions,
    members: &Mutex<Members>,
    tx: &Sender<Change<Key, Endpoint>>,
) -> Result<(), ()> {
    let Some(addrs) = addrs else { return Ok(()) };
    let wanted: Vec<Key> = addrs
        .into_iter()
        .map(|a| Key {
            source: i,
            addr: Some(a),
        })
        .collect();
    let (insert, remove): (Vec<Key>, Vec<Key>) = {
        let m = members.lock().unwrap();
        (
            wanted
                .iter()
                .filter(|k| !m.contains_key(k))
                .copied()
                .collect(),
            m.keys()
                .filter(|k| k.source == i && !wanted.contains(k))
                .copied()
                .collect(),
        )
    };
    for key in insert {
        match source.endpoint(key.addr, options) {
            Ok((url, ep)) => {
                tracing::info!(endpoint = %url, name = %source.url, "replica found");
                let channel = ep.connect_lazy();
                tx.send(Change::Insert(key, ep)).await.map_err(|_| ())?;
                members.lock().unwrap().insert(key, Member { url, channel });
            }
            Err(e) => tracing::warn!(error = %e, "skipping a resolved address"),
        }
    }
    for key in remove {
        tx.send(Change::Remove(key)).await.map_err(|_| ())?;
        if let Some(m) = members.lock().unwrap().remove(&key) {
            tracing::info!(endpoint = %m.url, name = %source.url, "replica gone from DNS");
        }
    }
    Ok(())
}

async fn refresh_loop(
    sources: Vec<Source>,
    resolver: Resolver,
    options: ClientOptions,
    members: Arc<Mutex<Members>>,
    tx: Sender<Change<Key, Endpoint>>,
) {
    loop {
        tokio::time::sleep(options.resolve_every).await;
        for (i, source) in sources.iter().enumerate() {
            let Some((host, port)) = source.name.clone() else {
                continue;
            };
            let r = resolver.clone();
            let addrs = tokio::task::spawn_blocking(move || resolve(&r, &host, port))
                .await
                .ok()
                .flatten();
            if apply(i, source, addrs, &options, &members, &tx)
                .await
                .is_err()
            {
                return;
            }
        }
    }
}

impl Client {
    /// `urls` like `http://host:50051` or `https://…`; connections are made lazily. Names are
    /// resolved here (blocking) and then in the background; call it inside a Tokio runtime.
    pub fn new(urls: &[String], options: ClientOptions) -> anyhow::Result<Self> {
        Self::with_resolver(urls, options, system_resolver())
    }

    /// Like [`Client::new`] with a custom name resolver (service discovery of your own, tests).
    pub fn with_resolver(
        urls: &[String],
        options: ClientOptions,
        resolver: Resolver,
    ) -> anyhow::Result<Self> {
        anyhow::ensure!(!urls.is_empty(), "at least one server URL is needed");
        anyhow::ensure!(
            tokio::runtime::Handle::try_current().is_ok(),
            "cvp_client::Client must be created inside a Tokio runtime"
        );
        let sources = urls
            .iter()
            .map(|u| Source::parse(u, options.expand_dns))
            .collect::<anyhow::Result<Vec<_>>>()?;
        let mut initial = Vec::new();
        for (i, source) in sources.iter().enumerate() {
            let addrs = match &source.name {
                Some((host, port)) => resolve(&resolver, host, *port),
                None => None,
            };
            // Not resolved (or not to be): the URL as it is, the connector resolves any name.
            let addrs: Vec<Option<SocketAddr>> = match addrs {
                Some(list) => list.into_iter().map(Some).collect(),
                None => vec![None],
            };
            for addr in addrs {
                let (url, ep) = source.endpoint(addr, &options)?;
                initial.push((Key { source: i, addr }, url, ep));
            }
        }
        let (channel, tx) = Channel::balance_channel(initial.len() + 64);
        let mut members = Members::new();
        for (key, url, ep) in initial {
            let health = ep.connect_lazy();
            tx.try_send(Change::Insert(key, ep))
                .map_err(|e| anyhow::anyhow!("balancer: {e}"))?;
            members.insert(
                key,
                Member {
                    url,
                    channel: health,
                },
            );
        }
        let members = Arc::new(Mutex::new(members));
        let refresh = (!options.resolve_every.is_zero()
            && sources.iter().any(|s| s.name.is_some()))
        .then(|| {
            let task = tokio::spawn(refresh_loop(
                sources,
                resolver,
                options.clone(),
                members.clone(),
                tx,
            ));
            AbortOnDrop(task.abort_handle())
        });
        Ok(Self {
            safety: options.safety.clone(),
            inner: Arc::new(Inner {
                channel,
                members,
                description: urls.join(", "),
                options,
                _refresh: refresh,
                gzip_accepted: tokio::sync::OnceCell::new(),
            }),
        })
    }

    /// The endpoints plans are balanced over now (after DNS expansion; changes as names
    /// resolve to other addresses).
    pub fn endpoints(&self) -> Vec<String> {
        let members = self.inner.members.lock().unwrap();
        members.values().map(|m| m.url.clone()).collect()
    }

    fn stub(&self) -> PlannerClient<Channel> {
        let stub = PlannerClient::new(self.inner.channel.clone())
            .max_decoding_message_size(self.inner.options.max_message_bytes)
            .max_encoding_message_size(self.inner.options.max_message_bytes);
        if !self.inner.options.compress {
            return stub;
        }
        let stub = stub
            .accept_compressed(CompressionEncoding::Gzip)
            .accept_compressed(CompressionEncoding::Zstd);
        match self.inner.gzip_accepted.get() {
            Some(true) => stub.send_compressed(CompressionEncoding::Gzip),
            _ => stub,
        }
    }

    /// Notes from an answer's `grpc-accept-encoding` whether the servers take gzip requests
    /// (the first answer decides).
    fn note_encodings(&self, metadata: &tonic::metadata::MetadataMap) {
        if self.inner.options.compress {
            let gzip = (metadata.get("grpc-accept-encoding"))
                .and_then(|v| v.to_str().ok())
                .is_some_and(|v| v.split(',').any(|e| e.trim() == "gzip"));
            let _ = self.inner.gzip_accepted.set(gzip);
        }
    }

    /// Before the first plan: a GetModelInfo call to learn the servers' encodings (a failed
    /// call leaves them unknown, and requests uncompressed).
    async fn negotiate_compression(&self) {
        if !self.inner.options.compress || self.inner.gzip_accepted.initialized() {
            return;
        }
        let timeout = self.inner.options.connect_timeout;
        let mut stub = self.stub();
        let call = stub.get_model_info(self.request(pb::GetModelInfoRequest {}, timeout));
        if let Ok(Ok(response)) = tokio::time::timeout(timeout, call).await {
            self.note_encodings(response.metadata());
        }
    }

    /// Whether requests go out gzip-compressed (after the first plan or `model_info`).
    pub fn compresses_requests(&self) -> bool {
        self.inner.gzip_accepted.get() == Some(&true)
    }

    fn request<T>(&self, body: T, timeout: Duration) -> tonic::Request<T> {
        let mut req = tonic::Request::new(body);
        req.set_timeout(timeout);
        if let Some(token) = &self.inner.options.bearer_token {
            if let Ok(v) = MetadataValue::try_from(format!("Bearer {token}")) {
                req.metadata_mut().insert("authorization", v);
            }
        }
        req
    }

    pub async fn model_info(&self) -> Result<pb::ModelInfo, Status> {
        let deadline = self.inner.options.deadline;
        let mut stub = self.stub();
        let call = stub.get_model_info(self.request(pb::GetModelInfoRequest {}, deadline));
        match tokio::time::timeout(deadline, call).await {
            Ok(r) => {
                let r = r?;
                self.note_encodings(r.metadata());
                Ok(r.into_inner())
            }
            Err(_) => Err(Status::deadline_exceeded("model info deadline exceeded")),
        }
    }

    /// The controller clock's offset from the server's, NTP-style: `samples` SyncClock
    /// exchanges (t0 and t3 read from `now_ns`, the controller's clock; t1 and t2 the
    /// server's), the one with the shortest round trip kept. `observation_time_ns` is left 0:
    /// set it per plan.
    pub async fn sync_clock(
        &self,
        now_ns: impl Fn() -> i64,
        samples: usize,
    ) -> Result<pb::ControllerClock, Status> {
        let timeout = self.inner.options.connect_timeout;
        let mut best: Option<pb::ControllerClock> = None;
        for _ in 0..samples.max(1) {
            let t0 = now_ns();
            let mut stub = self.stub();
            let call =
                stub.sync_clock(self.request(pb::SyncClockRequest { client_send_ns: t0 }, timeout));
            let r = match tokio::time::timeout(timeout, call).await {
                Ok(r) => r?.into_inner(),
                Err(_) => return Err(Status::deadline_exceeded("clock exchange timed out")),
            };
            let t3 = now_ns();
            let (t1, t2) = (r.server_receive_ns, r.server_send_ns);
            // Saturating: a server's nonsense times must not overflow.
            let sample = pb::ControllerClock {
                offset_ns: (t1.saturating_sub(t0) / 2).saturating_add(t2.saturating_sub(t3) / 2),
                round_trip_ns: (t3.saturating_sub(t0))
                    .saturating_sub(t2.saturating_sub(t1))
                    .max(0),
                observation_time_ns: 0,
            };
            if best.is_none_or(|b| sample.round_trip_ns < b.round_trip_ns) {
                best = Some(sample);
            }
        }
        Ok(best.expect("at least one sample"))
    }

    /// gRPC health (service "") of every endpoint known now: true when SERVING.
    pub async fn health(&self) -> Vec<(String, Result<bool, Status>)> {
        let members: Vec<(String, Channel)> = {
            let m = self.inner.members.lock().unwrap();
            m.values()
                .map(|m| (m.url.clone(), m.channel.clone()))
                .collect()
        };
        let timeout = self.inner.options.connect_timeout;
        futures::future::join_all(members.into_iter().map(|(url, ch)| async move {
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch);
            let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            });
            req.set_timeout(timeout);
            let r = match tokio::time::timeout(timeout, h.check(req)).await {
                Ok(r) => r.map(|r| {
                    r.into_inner().status
                        == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
                }),
                Err(_) => Err(Status::deadline_exceeded("health check timed out")),
            };
            (url, r)
        }))
        .await
    }

    /// Streams one plan, calling `on_update` for each event, and returns the final result.
    pub async fn plan(
        &self,
        request: pb::PlanRequest,
        mut on_update: impl FnMut(PlanUpdate<'_>),
    ) -> Result<pb::PlanResult, Status> {
        let options = &self.inner.options;
        let started = Instant::now();
        self.negotiate_compression().await;
        let mut delays = ExponentialBuilder::new()
            .with_min_delay(options.initial_backoff)
            .with_max_delay(Duration::from_secs(5).max(options.initial_backoff))
            .with_factor(2.0)
            .with_jitter()
            .without_max_times()
            .build();
        let exceeded = || Status::deadline_exceeded("plan deadline exceeded (retries included)");
        loop {
            let left = options.deadline.saturating_sub(started.elapsed());
            if left.is_zero() {
                return Err(exceeded());
            }
            let attempt = self.plan_once(request.clone(), left, &mut on_update);
            let status = match tokio::time::timeout(left, attempt).await {
                Err(_) => return Err(exceeded()),
                Ok(Ok(result)) => return self.gate(&request, result),
                Ok(Err(s)) if retryable(&s) => s,
                Ok(Err(s)) => return Err(s),
            };
            let delay = delays.next().unwrap_or(Duration::from_secs(5));
            if started.elapsed() + delay >= options.deadline {
                return Err(status);
            }
            let endpoint = self.inner.description.as_str();
            on_update(PlanUpdate::Retrying {
                endpoint,
                status: &status,
            });
            tracing::warn!(%endpoint, code = ?status.code(), ?delay, "replica unavailable; retrying");
            tokio::time::sleep(delay).await;
        }
    }

    /// The local safety gate (`ClientOptions::safety`) on a plan about to be handed out.
    fn gate(
        &self,
        request: &pb::PlanRequest,
        mut result: pb::PlanResult,
    ) -> Result<pb::PlanResult, Status> {
        let Some(profile) = &self.safety else {
            return Ok(result);
        };
        let layout = cvp_safety::ActionLayout::from_names(&result.action_layout);
        let current = (!request.current_pose.is_empty()).then_some(request.current_pose.as_slice());
        let mut actions = cvp_safety::actions_of(&result);
        let frozen = result.frozen_actions as usize;
        let verdict =
            cvp_safety::gate_after_prefix(profile, &layout, current, &mut actions, frozen);
        match verdict.outcome {
            cvp_safety::Outcome::Rejected => {
                return Err(cvp_safety::rejection_status("client", &verdict))
            }
            cvp_safety::Outcome::Clipped => {
                for (a, values) in result.actions.iter_mut().zip(actions) {
                    a.values = values;
                }
                for &k in &verdict.clipped {
                    result.actions[k].clipped = true;
                }
                tracing::warn!("client safety gate clipped the plan: {}", verdict.summary());
            }
            cvp_safety::Outcome::Annotated => {
                tracing::warn!("client safety gate: {}", verdict.summary())
            }
            cvp_safety::Outcome::Passed => {}
        }
        Ok(result)
    }

    /// A local safety profile from a TOML file (docs/operations.md, "Action safety gate"):
    /// workspace and gripper must be given; control_rate_hz, when absent, is the server's
    /// (GetModelInfo).
    pub async fn local_profile(
        &self,
        path: &std::path::Path,
    ) -> anyhow::Result<cvp_safety::Profile> {
        let file = cvp_safety::ProfileFile::read(path)?;
        let control_rate_hz = match file.control_rate_hz {
            Some(r) => Some(r),
            None => Some(
                self.model_info()
                    .await
                    .map_err(|s| {
                        anyhow::anyhow!(
                            "{}: control_rate_hz not given, and GetModelInfo failed: {}",
                            path.display(),
                            s.message()
                        )
                    })?
                    .control_rate_hz,
            ),
        };
        let cell = cvp_safety::CellDefaults {
            control_rate_hz,
            ..Default::default()
        };
        Ok(file.resolve(&cell, &path.display().to_string())?)
    }

    /// This client (same connections) with `profile` as its local safety gate.
    pub fn with_safety(mut self, profile: cvp_safety::Profile) -> Self {
        self.safety = Some(Arc::new(profile));
        self
    }

    async fn plan_once(
        &self,
        request: pb::PlanRequest,
        timeout: Duration,
        on_update: &mut impl FnMut(PlanUpdate<'_>),
    ) -> Result<pb::PlanResult, Status> {
        use pb::plan_event::Event;
        let mut stream = self
            .stub()
            .plan(self.request(request, timeout))
            .await?
            .into_inner();
        while let Some(event) = stream.next().await {
            match event?.event {
                Some(Event::Accepted(a)) => on_update(PlanUpdate::Accepted(&a)),
                Some(Event::Progress(p)) => on_update(PlanUpdate::Progress(&p)),
                Some(Event::Preview(p)) => on_update(PlanUpdate::Preview(&p)),
                Some(Event::Result(r)) => return Ok(r),
                None => {}
            }
        }
        Err(Status::unavailable("stream ended without a result"))
    }
}

/// An observation from an image file's bytes (PNG/JPEG; the server resizes it).
pub fn image_observation(bytes: Vec<u8>) -> pb::Observation {
    pb::Observation {
        kind: Some(pb::observation::Kind::EncodedImage(bytes)),
    }
}

/// Lays frames out left to right, top to bottom, `columns` per row.
pub fn contact_sheet(frames_png: &[Vec<u8>], columns: u32) -> anyhow::Result<image::RgbImage> {
    anyhow::ensure!(!frames_png.is_empty(), "no frames to lay out");
    let frames: Vec<image::RgbImage> = frames_png
        .iter()
        .map(|b| Ok(image::load_from_memory(b)?.to_rgb8()))
        .collect::<anyhow::Result<_>>()?;
    let (w, h) = frames[0].dimensions();
    let cols = columns.clamp(1, frames.len() as u32);
    let rows = (frames.len() as u32).div_ceil(cols);
    let gap = 2;
    let mut sheet = image::RgbImage::from_pixel(
        cols * (w + gap) - gap,
        rows * (h + gap) - gap,
        image::Rgb([255, 255, 255]),
    );
    for (i, f) in frames.iter().enumerate() {
        let (c, r) = (i as u32 % cols, i as u32 / cols);
        image::imageops::replace(
            &mut sheet,
            f,
            (c * (w + gap)) as i64,
            (r * (h + gap)) as i64,
        );
    }
    Ok(sheet)
}

/// Actions as CSV: `time_s,<layout...>`.
pub fn actions_csv(result: &pb::PlanResult) -> String {
    let mut out = format!("time_s,{}\n", result.action_layout.join(","));
    for a in &result.actions {
        let values: Vec<String> = a.values.iter().map(|v| v.to_string()).collect();
        out.push_str(&format!("{},{}\n", a.time_s, values.join(",")));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn name(url: &str, expand_dns: bool) -> Option<(String, u16)> {
        Source::parse(url, expand_dns).unwrap().name
    }

    #[test]
    fn names_are_resolved_and_ip_literals_are_not() {
        let svc = Some(("svc.ns".to_string(), 50051));
        assert_eq!(name("http://svc.ns:50051", true), svc);
        assert_eq!(name("https://svc.ns:50051/", true), svc);
        assert_eq!(name("https://svc.ns", true), Some(("svc.ns".into(), 443)));
        assert_eq!(name("http://svc.ns", true), Some(("svc.ns".into(), 80)));
        assert_eq!(name("http://svc.ns:50051", false), None);
        assert_eq!(name("http://10.1.2.3:50051", true), None);
        assert_eq!(name("http://[::1]:50051", true), None);
        assert!(Source::parse("http://bad host", true).is_err());
    }

    #[test]
    fn an_address_from_a_name_gets_a_url_of_its_own() {
        let source = Source::parse("http://svc.ns:50051", true).unwrap();
        let addr: SocketAddr = "10.0.0.7:50051".parse().unwrap();
        let options = ClientOptions::default();
        let (url, ep) = source.endpoint(Some(addr), &options).unwrap();
        assert_eq!(url, "http://10.0.0.7:50051");
        assert_eq!(ep.uri().to_string(), "http://10.0.0.7:50051/");
        let v6: SocketAddr = "[fd00::7]:50051".parse().unwrap();
        assert_eq!(
            source.endpoint(Some(v6), &options).unwrap().0,
            "http://[fd00::7]:50051"
        );
        assert_eq!(
            source.endpoint(None, &options).unwrap().0,
            "http://svc.ns:50051"
        );
    }
}
