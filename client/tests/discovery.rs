//! The client follows the fleet behind a name: fake planners on 127.0.0.1 and a fake resolver
//! whose answer the tests change while one `Client` lives. No libtorch, no cvp-server.

use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use cvp_client::{proto as pb, Client, ClientOptions, Resolver};
use futures::StreamExt;
use pb::planner_server::{Planner, PlannerServer};
use tonic::{Request, Response, Status};

/// Generous: the machine running this may be small and busy.
const PATIENCE: Duration = Duration::from_secs(60);

struct Fake {
    calls: Arc<AtomicUsize>,
}

fn result() -> pb::PlanResult {
    pb::PlanResult {
        request_id: "fake".into(),
        ..Default::default()
    }
}

#[tonic::async_trait]
impl Planner for Fake {
    type PlanStream = futures::stream::BoxStream<'static, Result<pb::PlanEvent, Status>>;

    async fn plan(
        &self,
        request: Request<pb::PlanRequest>,
    ) -> Result<Response<Self::PlanStream>, Status> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        if request.get_ref().request_id == "bad" {
            return Err(Status::invalid_argument("bad request"));
        }
        let event = pb::PlanEvent {
            event: Some(pb::plan_event::Event::Result(result())),
        };
        Ok(Response::new(futures::stream::iter([Ok(event)]).boxed()))
    }

    async fn plan_once(
        &self,
        _: Request<pb::PlanRequest>,
    ) -> Result<Response<pb::PlanResult>, Status> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        Ok(Response::new(result()))
    }

    async fn sync_clock(
        &self,
        request: Request<pb::SyncClockRequest>,
    ) -> Result<Response<pb::SyncClockReply>, Status> {
        let t = request.into_inner().client_send_ns;
        Ok(Response::new(pb::SyncClockReply {
            client_send_ns: t,
            server_receive_ns: t,
            server_send_ns: t,
        }))
    }

    async fn get_model_info(
        &self,
        _: Request<pb::GetModelInfoRequest>,
    ) -> Result<Response<pb::ModelInfo>, Status> {
        self.calls.fetch_add(1, Ordering::SeqCst);
        Ok(Response::new(pb::ModelInfo::default()))
    }
}

struct FakeServer {
    addr: SocketAddr,
    calls: Arc<AtomicUsize>,
    task: tokio::task::JoinHandle<()>,
}

impl FakeServer {
    async fn start() -> Self {
        Self::start_with(tonic::transport::Server::builder()).await
    }

    async fn start_with(mut builder: tonic::transport::Server) -> Self {
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let incoming = futures::stream::unfold(listener, |l| async move {
            let conn = l.accept().await.map(|(s, _)| s);
            Some((conn, l))
        });
        let calls = Arc::new(AtomicUsize::new(0));
        let service = PlannerServer::new(Fake {
            calls: calls.clone(),
        });
        let task = tokio::spawn(async move {
            builder
                .add_service(service)
                .serve_with_incoming(incoming)
                .await
                .unwrap();
        });
        Self { addr, calls, task }
    }

    fn calls(&self) -> usize {
        self.calls.load(Ordering::SeqCst)
    }

    fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for FakeServer {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// A resolver whose answer the test sets; counts how often it is asked.
#[derive(Clone)]
struct FakeDns {
    /// `Err`: the resolution fails with this message.
    answer: Arc<Mutex<Result<Vec<SocketAddr>, String>>>,
    asked: Arc<AtomicUsize>,
}

impl FakeDns {
    fn new(addrs: &[SocketAddr]) -> Self {
        Self {
            answer: Arc::new(Mutex::new(Ok(addrs.to_vec()))),
            asked: Arc::default(),
        }
    }

    fn set(&self, addrs: &[SocketAddr]) {
        *self.answer.lock().unwrap() = Ok(addrs.to_vec());
    }

    fn fail(&self) {
        *self.answer.lock().unwrap() = Err("SERVFAIL".into());
    }

    fn asked(&self) -> usize {
        self.asked.load(Ordering::SeqCst)
    }

    fn resolver(&self) -> Resolver {
        let dns = self.clone();
        Arc::new(move |host, _port| {
            assert_eq!(host, "replicas.test");
            dns.asked.fetch_add(1, Ordering::SeqCst);
            dns.answer
                .lock()
                .unwrap()
                .clone()
                .map_err(std::io::Error::other)
        })
    }
}

fn options() -> ClientOptions {
    ClientOptions {
        resolve_every: Duration::from_millis(100),
        deadline: Duration::from_secs(30),
        // The fakes count every call; compression's GetModelInfo before the first plan would
        // be one more (it is tested against the real server, tests/serving.rs).
        compress: false,
        ..Default::default()
    }
}

fn name_client(dns: &FakeDns) -> Client {
    Client::with_resolver(
        &["http://replicas.test:50051".to_string()],
        options(),
        dns.resolver(),
    )
    .unwrap()
}

fn request() -> pb::PlanRequest {
    pb::PlanRequest::default()
}

async fn plan(client: &Client) {
    let r = client.plan(request(), |_| {}).await.unwrap();
    assert_eq!(r.request_id, "fake");
}

/// Polls `done` until it holds, failing after `PATIENCE`.
async fn eventually(what: &str, mut done: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < PATIENCE, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

/// Plans one at a time until `done` holds, failing after `PATIENCE`.
async fn plan_until(client: &Client, what: &str, done: impl Fn() -> bool) {
    let t0 = Instant::now();
    while !done() {
        assert!(t0.elapsed() < PATIENCE, "timed out waiting for {what}");
        plan(client).await;
    }
}

fn sorted(mut v: Vec<String>) -> Vec<String> {
    v.sort();
    v
}

#[tokio::test]
async fn a_replica_added_behind_a_name_starts_getting_plans() {
    let (a, b) = (FakeServer::start().await, FakeServer::start().await);
    let dns = FakeDns::new(&[a.addr]);
    let client = name_client(&dns);
    assert_eq!(client.endpoints(), vec![a.url()]);
    for _ in 0..5 {
        plan(&client).await;
    }
    assert_eq!((a.calls(), b.calls()), (5, 0));

    // The autoscaler adds B behind the name; the same client finds it on a later resolution.
    dns.set(&[a.addr, b.addr]);
    let c = client.clone();
    eventually("B in the endpoints", || c.endpoints().len() == 2).await;
    assert_eq!(client.endpoints(), sorted(vec![a.url(), b.url()]));
    let before = a.calls();
    plan_until(&client, "both replicas to get plans", || {
        b.calls() > 0 && a.calls() > before
    })
    .await;
    client.model_info().await.unwrap();
    assert_eq!(client.health().await.len(), 2);
}

#[tokio::test]
async fn an_address_gone_from_the_name_stops_getting_plans() {
    let (a, b) = (FakeServer::start().await, FakeServer::start().await);
    let dns = FakeDns::new(&[a.addr, b.addr]);
    let client = name_client(&dns);
    assert_eq!(client.endpoints().len(), 2);
    plan_until(&client, "both replicas to get plans", || {
        a.calls() > 0 && b.calls() > 0
    })
    .await;

    // A is scaled away: its address leaves the name (the process still answers, so any plan
    // it got now would be counted).
    dns.set(&[b.addr]);
    let c = client.clone();
    eventually("A to leave the endpoints", || {
        c.endpoints() == vec![b.url()]
    })
    .await;
    let (a_before, b_before) = (a.calls(), b.calls());
    for _ in 0..20 {
        plan(&client).await;
    }
    assert_eq!(a.calls(), a_before, "a removed address still got plans");
    assert_eq!(b.calls(), b_before + 20);
}

#[tokio::test]
async fn a_failing_resolution_keeps_the_known_addresses() {
    let (a, b) = (FakeServer::start().await, FakeServer::start().await);
    let dns = FakeDns::new(&[a.addr, b.addr]);
    let client = name_client(&dns);
    dns.fail();
    let asked = dns.asked();
    eventually("two failed resolutions", || dns.asked() >= asked + 2).await;
    assert_eq!(client.endpoints(), sorted(vec![a.url(), b.url()]));
    dns.set(&[]); // no address at all: also kept
    let asked = dns.asked();
    eventually("two empty resolutions", || dns.asked() >= asked + 2).await;
    assert_eq!(client.endpoints().len(), 2);
    plan_until(&client, "both replicas to get plans", || {
        a.calls() > 0 && b.calls() > 0
    })
    .await;
}

#[tokio::test]
async fn a_name_that_does_not_resolve_at_start_is_picked_up_later() {
    let a = FakeServer::start().await;
    let dns = FakeDns::new(&[]);
    dns.fail();
    let client = name_client(&dns);
    // Unresolved: the URL itself stands in (the connector would resolve it when connecting).
    assert_eq!(
        client.endpoints(),
        vec!["http://replicas.test:50051".to_string()]
    );
    dns.set(&[a.addr]);
    let c = client.clone();
    eventually("the name's address", || c.endpoints() == vec![a.url()]).await;
    plan(&client).await;
    assert_eq!(a.calls(), 1);
}

#[tokio::test]
async fn ip_literal_urls_are_never_resolved() {
    let a = FakeServer::start().await;
    let dns = FakeDns::new(&[]);
    let client = Client::with_resolver(&[a.url()], options(), dns.resolver()).unwrap();
    plan(&client).await;
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(dns.asked(), 0);
    assert_eq!(client.endpoints(), vec![a.url()]);
}

#[tokio::test]
async fn re_resolution_stops_when_the_last_client_is_dropped() {
    let a = FakeServer::start().await;
    let dns = FakeDns::new(&[a.addr]);
    let client = name_client(&dns);
    let copy = client.clone();
    plan(&copy).await;
    let asked = dns.asked();
    eventually("a re-resolution", || dns.asked() > asked).await;
    drop(client);
    // One clone left: still resolving.
    let asked = dns.asked();
    eventually("a re-resolution", || dns.asked() > asked).await;
    drop(copy);
    // The task (and with it the resolver it holds) goes away.
    eventually("the refresh task to drop the resolver", || {
        Arc::strong_count(&dns.asked) == 1
    })
    .await;
}

#[tokio::test]
async fn a_plan_retried_on_a_dead_address_completes_on_a_replica_added_later() {
    let dead = {
        let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        l.local_addr().unwrap()
    }; // closed again: connections are refused (UNAVAILABLE)
    let a = FakeServer::start().await;
    let dns = FakeDns::new(&[dead]);
    let client = name_client(&dns);
    let (retrying_tx, retrying_rx) = tokio::sync::oneshot::channel();
    let c = client.clone();
    let plan = tokio::spawn(async move {
        let mut tx = Some(retrying_tx);
        c.plan(request(), move |u| {
            if let cvp_client::PlanUpdate::Retrying { endpoint, status } = u {
                assert_eq!(endpoint, "http://replicas.test:50051");
                assert_eq!(status.code(), tonic::Code::Unavailable, "{status:?}");
                if let Some(tx) = tx.take() {
                    let _ = tx.send(());
                }
            }
        })
        .await
    });
    tokio::time::timeout(PATIENCE, retrying_rx)
        .await
        .expect("a retry")
        .expect("a retry before the plan ended");
    dns.set(&[a.addr]);
    let r = tokio::time::timeout(PATIENCE, plan)
        .await
        .expect("the plan completes")
        .unwrap()
        .unwrap();
    assert_eq!(r.request_id, "fake");
    assert_eq!(a.calls(), 1);

    // Not UNAVAILABLE: returned at once, not retried.
    let mut bad = request();
    bad.request_id = "bad".into();
    let err = client.plan(bad, |_| {}).await.unwrap_err();
    assert_eq!(err.code(), tonic::Code::InvalidArgument);
    assert_eq!(a.calls(), 2);
}

#[tokio::test]
async fn an_address_found_through_a_name_verifies_tls_against_the_name() {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    let mut ca_params = CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    let ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    let key = KeyPair::generate().unwrap();
    // The certificate names the service only, no IP address.
    let cert = CertificateParams::new(vec!["replicas.test".to_string()])
        .unwrap()
        .signed_by(&key, &ca)
        .unwrap();
    let tls = tonic::transport::ServerTlsConfig::new().identity(
        tonic::transport::Identity::from_pem(cert.pem(), key.serialize_pem()),
    );
    let a =
        FakeServer::start_with(tonic::transport::Server::builder().tls_config(tls).unwrap()).await;
    let dns = FakeDns::new(&[a.addr]);
    let client = Client::with_resolver(
        &["https://replicas.test:50051".to_string()],
        ClientOptions {
            tls: Some(cvp_client::TlsOptions {
                ca_pem: Some(ca.pem().into_bytes()),
                ..Default::default()
            }),
            ..options()
        },
        dns.resolver(),
    )
    .unwrap();
    assert_eq!(client.endpoints(), vec![format!("https://{}", a.addr)]);
    plan(&client).await;
    assert_eq!(a.calls(), 1);
    // An explicit domain still wins over the name: this one is not in the certificate.
    let wrong = Client::with_resolver(
        &["https://replicas.test:50051".to_string()],
        ClientOptions {
            tls: Some(cvp_client::TlsOptions {
                ca_pem: Some(ca.pem().into_bytes()),
                domain: Some("elsewhere.test".into()),
                ..Default::default()
            }),
            ..options()
        },
        dns.resolver(),
    )
    .unwrap();
    assert!(wrong.model_info().await.is_err());
    assert_eq!(a.calls(), 1);
}
