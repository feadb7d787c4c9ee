//! Client library for controller code: connect to one or several cvp-server replicas, plan
//! with a progress callback, and get actions back. Depends on the proto crate only (no
//! libtorch): `cargo tree -p cvp-client` shows no tch/torch-sys.
//!
//! Several endpoints are balanced round-robin; a plan that fails with UNAVAILABLE (replica gone,
//! draining, connection refused) is retried on the next replica with exponential backoff until
//! the per-plan deadline. INVALID_ARGUMENT and every other code are returned at once.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, Instant};

use cvp_proto::v1::{self as pb, planner_client::PlannerClient};
use futures::StreamExt;
use tonic::metadata::MetadataValue;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Endpoint, Identity};
use tonic::{Code, Status};

pub use cvp_proto::v1 as proto;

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
    pub initial_backoff: Duration,
    pub max_message_bytes: usize,
    /// A URL whose host name resolves to several addresses (e.g. a Kubernetes headless Service)
    /// becomes one endpoint per address, so plans spread over every replica behind the name.
    pub expand_dns: bool,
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
        }
    }
}

/// Events a caller sees while a plan streams.
pub enum PlanUpdate<'a> {
    Accepted(&'a pb::Accepted),
    Progress(&'a pb::Progress),
    Preview(&'a pb::Preview),
    /// The previous replica failed with UNAVAILABLE; the plan restarts on another one.
    Retrying {
        endpoint: &'a str,
        status: &'a Status,
    },
}

#[derive(Clone)]
pub struct Client {
    endpoints: Vec<(String, Channel)>,
    next: std::sync::Arc<AtomicUsize>,
    options: ClientOptions,
}

fn retryable(status: &Status) -> bool {
    // UNAVAILABLE: replica down, draining or unreachable. A status with a transport-error source
    // was made locally because the connection broke (the replica died mid-plan), not sent by a
    // server, so the plan never reached a verdict there.
    status.code() == Code::Unavailable
        || (matches!(status.code(), Code::Cancelled | Code::Unknown)
            && std::error::Error::source(status).is_some())
}

impl Client {
    /// `urls` like `http://host:50051` or `https://…`; connections are made lazily.
    pub fn new(urls: &[String], options: ClientOptions) -> anyhow::Result<Self> {
        anyhow::ensure!(!urls.is_empty(), "at least one server URL is needed");
        let mut endpoints = Vec::new();
        let mut expanded = Vec::new();
        for url in urls {
            match options.expand_dns.then(|| resolve_all(url)).flatten() {
                Some(list) => expanded.extend(list),
                None => expanded.push((url.clone(), None)),
            }
        }
        for (url, host) in &expanded {
            let mut ep = Endpoint::from_shared(url.clone())
                .map_err(|e| anyhow::anyhow!("bad server URL '{url}': {e}"))?
                .connect_timeout(options.connect_timeout)
                .tcp_nodelay(true);
            if let Some(tls) = &options.tls {
                let mut cfg = ClientTlsConfig::new();
                if let Some(ca) = &tls.ca_pem {
                    cfg = cfg.ca_certificate(Certificate::from_pem(ca));
                }
                if let Some((cert, key)) = &tls.identity_pem {
                    cfg = cfg.identity(Identity::from_pem(cert, key));
                }
                if let Some(d) = tls.domain.as_ref().or(host.as_ref()) {
                    cfg = cfg.domain_name(d.clone());
                }
                ep = ep.tls_config(cfg)?;
            }
            endpoints.push((url.clone(), ep.connect_lazy()));
        }
        Ok(Self {
            endpoints,
            next: Default::default(),
            options,
        })
    }

    /// The endpoints plans are balanced over (after DNS expansion).
    pub fn endpoints(&self) -> Vec<String> {
        self.endpoints.iter().map(|(u, _)| u.clone()).collect()
    }

    fn pick(&self) -> &(String, Channel) {
        &self.endpoints[self.next.fetch_add(1, Ordering::Relaxed) % self.endpoints.len()]
    }

    fn stub(&self, channel: &Channel) -> PlannerClient<Channel> {
        PlannerClient::new(channel.clone())
            .max_decoding_message_size(self.options.max_message_bytes)
            .max_encoding_message_size(self.options.max_message_bytes)
    }

    fn request<T>(&self, body: T, timeout: Duration) -> tonic::Request<T> {
        let mut req = tonic::Request::new(body);
        req.set_timeout(timeout);
        if let Some(token) = &self.options.bearer_token {
            if let Ok(v) = MetadataValue::try_from(format!("Bearer {token}")) {
                req.metadata_mut().insert("authorization", v);
            }
        }
        req
    }

    pub async fn model_info(&self) -> Result<pb::ModelInfo, Status> {
        let (_, ch) = self.pick();
        Ok(self
            .stub(ch)
            .get_model_info(self.request(pb::GetModelInfoRequest {}, self.options.deadline))
            .await?
            .into_inner())
    }

    /// gRPC health of every endpoint (service "" ): true when SERVING.
    pub async fn health(&self) -> Vec<(String, Result<bool, Status>)> {
        let mut out = Vec::new();
        for (url, ch) in &self.endpoints {
            let mut h = tonic_health::pb::health_client::HealthClient::new(ch.clone());
            let mut req = tonic::Request::new(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            });
            req.set_timeout(self.options.connect_timeout);
            let r = h.check(req).await.map(|r| {
                r.into_inner().status
                    == tonic_health::pb::health_check_response::ServingStatus::Serving as i32
            });
            out.push((url.clone(), r));
        }
        out
    }

    /// Streams one plan, calling `on_update` for each event, and returns the final result.
    pub async fn plan(
        &self,
        request: pb::PlanRequest,
        mut on_update: impl FnMut(PlanUpdate<'_>),
    ) -> Result<pb::PlanResult, Status> {
        let started = Instant::now();
        let mut backoff = self.options.initial_backoff;
        loop {
            let left = self.options.deadline.saturating_sub(started.elapsed());
            if left.is_zero() {
                return Err(Status::deadline_exceeded(
                    "plan deadline exceeded (retries included)",
                ));
            }
            let (url, channel) = self.pick();
            let status = match self
                .plan_once_on(channel, request.clone(), left, &mut on_update)
                .await
            {
                Ok(result) => return Ok(result),
                Err(s) if retryable(&s) && self.options.deadline > started.elapsed() + backoff => s,
                Err(s) => return Err(s),
            };
            on_update(PlanUpdate::Retrying {
                endpoint: url,
                status: &status,
            });
            tracing::warn!(endpoint = %url, code = ?status.code(), "replica unavailable; retrying on the next one");
            tokio::time::sleep(backoff).await;
            backoff = (backoff * 2).min(Duration::from_secs(5));
        }
    }

    async fn plan_once_on(
        &self,
        channel: &Channel,
        request: pb::PlanRequest,
        timeout: Duration,
        on_update: &mut impl FnMut(PlanUpdate<'_>),
    ) -> Result<pb::PlanResult, Status> {
        use pb::plan_event::Event;
        let mut stream = self
            .stub(channel)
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

/// `scheme://name:port[/…]` with a host name resolving to 2+ addresses -> one URL per address,
/// each paired with the name (kept for TLS verification). `None`: use the URL as it is.
fn resolve_all(url: &str) -> Option<Vec<(String, Option<String>)>> {
    use std::net::ToSocketAddrs;
    let (scheme, rest) = url.split_once("://")?;
    let authority = rest.split('/').next()?;
    let (host, port) = authority.rsplit_once(':')?;
    if host.parse::<std::net::IpAddr>().is_ok() || host.starts_with('[') {
        return None;
    }
    let mut addrs: Vec<std::net::SocketAddr> = (host, port.parse::<u16>().ok()?)
        .to_socket_addrs()
        .ok()?
        .collect();
    addrs.sort();
    addrs.dedup();
    (addrs.len() > 1).then(|| {
        addrs
            .into_iter()
            .map(|a| (format!("{scheme}://{a}"), Some(host.to_string())))
            .collect()
    })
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
