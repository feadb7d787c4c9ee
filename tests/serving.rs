//! Serving-engine behaviour: admission, deadlines, cancellation, numerical failures, batch
//! invariance, terminal events under concurrency, metrics, drain, TLS and bearer tokens.

use std::time::{Duration, Instant};

use clap::Parser;
use cvp_integration_tests::*;
use futures::StreamExt;
use proto::plan_event::Event;
use tonic::Code;

async fn server(extra: &[&str]) -> TestServer {
    server_on(&random_bundle("cosmos"), extra).await
}

async fn server_on(bundle: &std::path::Path, extra: &[&str]) -> TestServer {
    let addr = format!("127.0.0.1:{}", metrics_port());
    let mut args: Vec<&str> = vec!["--metrics-listen", &addr];
    args.extend_from_slice(extra);
    TestServer::start(bundle, &args).await
}

fn long_request(seed: u64) -> proto::PlanRequest {
    image_request(options(16, 500, seed))
}

#[tokio::test]
async fn full_queue_is_resource_exhausted_at_once_and_cancel_frees_the_slot() {
    let srv = server(&["--max-queue", "1", "--max-batch-factors", "16"]).await;
    let mut client = srv.client().await;
    // A: long plan; hold its stream after the first progress.
    let mut a = accepted_stream(&mut client, long_request(1)).await;
    assert!(matches!(
        a.next().await.unwrap().unwrap().event,
        Some(Event::Progress(_))
    ));
    let t0 = Instant::now();
    let err = client
        .plan_once(image_request(options(1, 2, 2)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::ResourceExhausted);
    assert!(err.message().contains("limit 1"), "{}", err.message());
    assert!(
        t0.elapsed() < Duration::from_secs(2),
        "refused at once, not after a wait"
    );

    // Time A alone would need: a full plan of the same size, measured afterwards.
    drop(a);
    // C needs the whole factor budget, so it only starts once A has left the batch.
    let cancelled_at = Instant::now();
    let c = loop {
        match client.plan(long_request(3)).await {
            Ok(s) => break s.into_inner(),
            Err(s)
                if s.code() == Code::ResourceExhausted
                    && cancelled_at.elapsed() < Duration::from_secs(5) =>
            {
                tokio::time::sleep(Duration::from_millis(5)).await
            }
            Err(s) => panic!("{s:?}"),
        }
    };
    let mut c = c;
    c.next().await.unwrap().unwrap(); // accepted
    c.next().await.unwrap().unwrap(); // first progress: A is gone from the batch
    let c_first_progress = cancelled_at.elapsed();
    let mut steps = 1;
    let full_start = Instant::now();
    while let Some(e) = c.next().await {
        if matches!(e.unwrap().event, Some(Event::Progress(_))) {
            steps += 1;
        }
    }
    let full_plan = full_start.elapsed();
    assert_eq!(steps, 500);
    assert!(
        c_first_progress * 4 < full_plan,
        "cancelled A must leave within a step: C started after {c_first_progress:?}, a full plan takes {full_plan:?}"
    );
    srv.stop().await.unwrap();
}

/// A `Plan` stream, read up to its `Accepted` event.
async fn accepted_stream(
    client: &mut proto::planner_client::PlannerClient<tonic::transport::Channel>,
    request: proto::PlanRequest,
) -> tonic::Streaming<proto::PlanEvent> {
    let mut stream = client.plan(request).await.unwrap().into_inner();
    assert!(matches!(
        stream.next().await.unwrap().unwrap().event,
        Some(Event::Accepted(_))
    ));
    stream
}

/// `request` with only the `grpc-timeout` header (no client-side timer): the server enforces it.
fn with_deadline(request: proto::PlanRequest, timeout: &str) -> tonic::Request<proto::PlanRequest> {
    let mut req = tonic::Request::new(request);
    req.metadata_mut()
        .insert("grpc-timeout", timeout.parse().unwrap());
    req
}

/// The server (`--max-queue 1`) has its slot free again: a small plan is accepted.
async fn slot_is_free(
    client: &mut proto::planner_client::PlannerClient<tonic::transport::Channel>,
) {
    let r = client
        .plan_once(image_request(options(1, 2, 1)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.actions.len(), 3);
}

#[tokio::test]
async fn client_deadline_is_deadline_exceeded_and_leaves_the_batch() {
    let srv = server(&["--max-queue", "1"]).await;
    let mut client = srv.client().await;
    let t0 = Instant::now();
    let (events, status) = match client.plan(with_deadline(long_request(5), "150m")).await {
        Ok(s) => {
            let mut s = s.into_inner();
            let mut events = Vec::new();
            let mut status = None;
            while let Some(item) = s.next().await {
                match item {
                    Ok(e) => events.push(e.event.unwrap()),
                    Err(e) => status = Some(e),
                }
            }
            (events, status)
        }
        Err(e) => (Vec::new(), Some(e)),
    };
    let status = status.expect("the stream must end in an error");
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(!events.iter().any(|e| matches!(e, Event::Result(_))));
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "enforced near the deadline, took {:?}",
        t0.elapsed()
    );
    slot_is_free(&mut client).await;

    // PlanOnce too: DEADLINE_EXCEEDED (tonic's own timer would say CANCELLED at the deadline).
    let t0 = Instant::now();
    let status = client
        .plan_once(with_deadline(long_request(6), "150m"))
        .await
        .unwrap_err();
    assert_eq!(status.code(), Code::DeadlineExceeded, "{status:?}");
    assert!(status.message().contains("deadline 150 ms"), "{status:?}");
    assert!(
        t0.elapsed() < Duration::from_secs(3),
        "took {:?}",
        t0.elapsed()
    );
    slot_is_free(&mut client).await;
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn nan_in_one_request_fails_it_with_internal_and_the_batch_goes_on() {
    let srv = server(&[]).await;
    let mut c1 = srv.client().await;
    let mut c2 = srv.client().await;
    let mut c3 = srv.client().await;
    let info = model_info(&mut c1).await;
    // Latents within the edge bound (±1e4) but far outside any tokenizer's range: DiffCollage
    // inpaints them into the noisy chain, and the test bundle's denoiser answers NaN for an input
    // beyond 1e3, as a real model overflowing would (NAN_ABOVE in scripts/make-random-bundle.py).
    // Beside it, a healthy DiffCollage request (the same unguided step) and a guided one.
    let diffcollage = |factors, seed| {
        let mut o = options(factors, 200, seed);
        o.method = proto::Method::Diffcollage as i32;
        o
    };
    let healthy =
        tokio::spawn(async move { c2.plan_once(image_request(options(3, 200, 1))).await });
    let healthy_plain =
        tokio::spawn(async move { c3.plan_once(image_request(diffcollage(2, 3))).await });
    let poisoned_options = diffcollage(2, 2);
    let poisoned = proto::PlanRequest {
        start: Some(latent_obs(&info.latent_shape, 5.0e3)),
        goal: Some(latent_obs(&info.latent_shape, -5.0e3)),
        options: Some(poisoned_options),
        request_id: String::new(),
        current_pose: vec![],
        replan: None,
        clock: None,
    };
    let (events, status) = collect_plan(&mut c1, poisoned).await.unwrap();
    let status = status.expect("poisoned request must fail");
    assert_eq!(status.code(), Code::Internal);
    assert!(
        status.message().contains("non-finite"),
        "{}",
        status.message()
    );
    assert!(matches!(events[0], Event::Accepted(_)));
    let ok = healthy
        .await
        .unwrap()
        .expect("the healthy request in the same batch succeeds");
    assert_eq!(ok.into_inner().actions.len(), 9);
    let ok = (healthy_plain.await.unwrap())
        .expect("the healthy request in the same unguided step succeeds");
    assert_eq!(ok.into_inner().actions.len(), 6);
    srv.stop().await.unwrap();
}

/// The probe's result alone, then beside four others of other sizes, methods (the last
/// compositional one with async message passing only, so guided requests mix), guidance weights
/// and step counts that overlap it in the batch.
async fn alone_and_beside_others(
    srv: &TestServer,
    probe: proto::PlanRequest,
) -> (proto::PlanResult, proto::PlanResult) {
    let mut client = srv.client().await;
    let alone = client.plan_once(probe.clone()).await.unwrap().into_inner();
    let mut others = Vec::new();
    for (i, m) in [
        proto::Method::Compositional,
        proto::Method::Diffcollage,
        proto::Method::Unguided,
        proto::Method::Compositional,
    ]
    .into_iter()
    .enumerate()
    {
        let mut c = srv.client().await;
        let mut o = options(1 + i as u32 * 2, 40 + 10 * i as u32, 100 + i as u64);
        o.method = m as i32;
        o.guidance_weight = Some(0.3 + 0.1 * i as f32);
        if i == 3 {
            o.message_passing = proto::MessagePassing::Async as i32;
        }
        others.push(tokio::spawn(
            async move { c.plan_once(image_request(o)).await },
        ));
    }
    tokio::time::sleep(Duration::from_millis(20)).await;
    let together = client.plan_once(probe).await.unwrap().into_inner();
    for o in others {
        o.await.unwrap().unwrap();
    }
    (alone, together)
}

fn plan_data(r: &proto::PlanResult) -> &[f32] {
    &r.latent_plan.as_ref().unwrap().data
}

/// Replay-exact execution (the default), on a random-weight bundle and on the trained demo
/// bundle, whose guided sampler turns a 1e-7 difference in one step into percent-level
/// differences of the plan: a plan alone and beside others is bit-identical, with one lane (the
/// denoisers one after the other) and with two (side by side), and the same on both; with
/// fixed-shape blocks (the default) and with one call per request. The tests
/// run with MKL's reproducibility mode relaxed (`.cargo/config.toml`: MKL_CBWR=AUTO), where the
/// fast execution's batched calls are batch-dependent on Intel CPUs as on AMD ones: the mode
/// leans on no vendor setting.
#[tokio::test]
async fn replay_exact_plans_are_bit_identical_alone_batched_and_on_one_or_two_lanes() {
    for (bundle, steps) in [
        (random_bundle("cosmos"), 60),
        (repo_root().join("bundles/demo"), 50),
    ] {
        let mut alone_plans = Vec::new();
        for extra in [
            &["--threads", "1"][..],
            &["--threads", "2"],
            &["--threads", "2", "--replay-block-factors", "0"],
        ] {
            // The probes are synthetic images, not scenes of the demo cell, whose profile (its
            // walls as keep-out boxes) would refuse their plans: bits are what is tested here.
            let mut args = vec![
                "--max-batch-factors",
                "64",
                "--default-safety-profile",
                "builtin-panda-half",
            ];
            args.extend_from_slice(extra);
            let srv = server_on(&bundle, &args).await;
            let info = model_info(&mut srv.client().await).await;
            let what = format!("{} {extra:?}", bundle.display());
            // 12 (the default) unless the blocks failed their start-up check on this CPU.
            eprintln!("{what}: replay_block_factors {}", info.replay_block_factors);
            assert_eq!(info.execution, "replay-exact", "{what}");
            assert!(info.batch_invariant, "start-up check failed for {what}");
            assert_eq!(info.overlap_max_factors, 0, "{what}");
            let probe = image_request(options(3, steps, 42));
            let (events, status) = collect_plan(&mut srv.client().await, probe.clone())
                .await
                .unwrap();
            assert!(status.is_none(), "{what}: {status:?}");
            assert!(accepted_of(&events).replay_exact, "{what}");
            let (alone, together) = alone_and_beside_others(&srv, probe).await;
            assert!(alone.stats.as_ref().unwrap().replay_exact, "{what}");
            let d = max_rel_diff(plan_data(&alone), plan_data(&together));
            assert_eq!(d, 0.0, "{what}: relative difference {d} alone vs batched");
            assert_eq!(alone.actions, together.actions, "{what}: actions");
            alone_plans.push((info.replay_block_factors, alone));
            srv.stop().await.unwrap();
        }
        // The same blocks give the same bits on one lane and on two.
        assert_eq!(alone_plans[0].0, alone_plans[1].0);
        assert_eq!(
            plan_data(&alone_plans[0].1),
            plan_data(&alone_plans[1].1),
            "{}: one lane vs two",
            bundle.display()
        );
    }
}

/// Fast execution promises less and says so: the same request alone twice gives the same bits,
/// no plan claims to be replay-exact, and GetModelInfo names the execution and the thread plan.
#[tokio::test]
async fn fast_execution_asserts_only_what_it_guarantees() {
    let overlapped = [
        "--execution",
        "fast",
        "--threads",
        "2",
        "--overlap-max-factors",
        "4",
    ];
    let srv = server(&overlapped).await;
    let info = model_info(&mut srv.client().await).await;
    assert_eq!(info.execution, "fast");
    assert_eq!(info.overlap_max_factors, 4);
    let probe = image_request(options(3, 30, 42));
    let (events, _) = collect_plan(&mut srv.client().await, probe.clone())
        .await
        .unwrap();
    assert!(!accepted_of(&events).replay_exact);
    let (first, beside) = alone_and_beside_others(&srv, probe.clone()).await;
    let again = srv
        .client()
        .await
        .plan_once(probe)
        .await
        .unwrap()
        .into_inner();
    assert_eq!(plan_data(&first), plan_data(&again), "alone twice");
    assert!(!first.stats.as_ref().unwrap().replay_exact);
    // Batched, the plan may or may not differ (MKL and the CPU decide); it is still a plan.
    assert_eq!(plan_data(&beside).len(), plan_data(&first).len());
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn every_accepted_request_ends_with_exactly_one_terminal_event() {
    let srv = server(&["--max-batch-factors", "12", "--max-queue", "32"]).await;
    let mut tasks = Vec::new();
    for i in 0..16u64 {
        let mut client = srv.client().await;
        tasks.push(tokio::spawn(async move {
            let mut req = tonic::Request::new(image_request(options(
                1 + (i % 4) as u32,
                30 + (i % 3) as u32 * 20,
                i,
            )));
            if i % 4 == 1 {
                req.metadata_mut()
                    .insert("grpc-timeout", "30m".parse().unwrap());
            }
            let mut stream = match client.plan(req).await {
                Ok(s) => s.into_inner(),
                Err(s) => return (i, vec![], Some(s.code()), false),
            };
            let mut events = Vec::new();
            let mut terminal = None;
            while let Some(item) = stream.next().await {
                assert!(
                    terminal.is_none(),
                    "request {i}: event after the terminal status"
                );
                match item {
                    Ok(e) => events.push(e.event.unwrap()),
                    Err(s) => terminal = Some(s.code()),
                }
                if i % 4 == 3 && events.len() == 3 {
                    return (i, events, None, true); // cancel mid-plan
                }
            }
            (i, events, terminal, false)
        }));
    }
    for t in tasks {
        let (i, events, terminal, cancelled) = tokio::time::timeout(Duration::from_secs(60), t)
            .await
            .expect("no hang")
            .unwrap();
        if cancelled {
            continue;
        }
        let results = events
            .iter()
            .filter(|e| matches!(e, Event::Result(_)))
            .count();
        match terminal {
            None => assert_eq!(
                results, 1,
                "request {i}: a clean end has exactly one result"
            ),
            Some(code) => {
                assert_eq!(
                    results, 0,
                    "request {i}: an error ends a stream without a result"
                );
                // DEADLINE_EXCEEDED from the engine; tonic itself answers CANCELLED ("Timeout
                // expired") when the deadline passes before the response headers are sent.
                assert!(
                    matches!(code, Code::DeadlineExceeded | Code::Cancelled),
                    "request {i}: {code:?}"
                );
            }
        }
    }
    // Every slot is free again: max-queue plans at once are accepted.
    let mut client = srv.client().await;
    client
        .plan_once(image_request(options(1, 2, 0)))
        .await
        .unwrap();
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn metrics_endpoint_has_the_named_series_after_plans() {
    let srv = server(&[]).await;
    let mut client = srv.client().await;
    // One streamed plan (progress events: time to first progress), two PlanOnce.
    let mut stream = client
        .plan(image_request(options(2, 6, 0)))
        .await
        .unwrap()
        .into_inner();
    while let Some(e) = stream.next().await {
        e.unwrap();
    }
    for seed in 1..3 {
        tokio::time::timeout(
            Duration::from_secs(30),
            client.plan_once(image_request(options(2, 6, seed))),
        )
        .await
        .expect("plan within 30 s")
        .unwrap();
    }
    let _ = client
        .plan_once(image_request(options(0, 6, 0)))
        .await
        .unwrap_err();
    let text = scrape(metrics_port()).await;
    for name in [
        "cvp_requests_total{method=\"compositional_sync_async\",outcome=\"ok\"}",
        "cvp_requests_total{method=\"unknown\",outcome=\"invalid_argument\"}",
        "cvp_request_duration_seconds_bucket",
        "cvp_queue_duration_seconds_bucket",
        "cvp_time_to_first_progress_seconds_bucket",
        "cvp_step_duration_seconds_bucket",
        "cvp_denoiser_forward_seconds_bucket{model=\"ema\"",
        "cvp_denoiser_forward_seconds_bucket{model=\"online\"",
        "cvp_denoiser_backward_seconds_bucket",
        "cvp_batch_factors_bucket",
        "cvp_batch_requests_bucket",
        "cvp_queue_depth",
        "cvp_active_requests",
        "cvp_final_boundary_residual_bucket",
        "cvp_bundle_info{",
        "cvp_batch_invariant 1",
        "cvp_max_batch_factors ",
        "cvp_max_queue ",
    ] {
        assert!(text.contains(name), "missing {name} in /metrics:\n{text}");
    }
    let ok: f64 = text
        .lines()
        .find(|l| {
            l.starts_with("cvp_requests_total{method=\"compositional_sync_async\",outcome=\"ok\"}")
        })
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(ok >= 3.0, "ok counter {ok}");
    let count: f64 = text
        .lines()
        .find(|l| l.starts_with("cvp_step_duration_seconds_count"))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
        .unwrap();
    assert!(count >= 18.0, "at least 3 plans x 6 steps, got {count}");
    assert!(text.contains("# TYPE cvp_request_duration_seconds histogram"));
    assert!(text.contains("# HELP cvp_requests_total"));
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn drain_finishes_in_flight_plans_refuses_new_ones_and_reports_not_serving() {
    let srv = server(&["--drain-grace-seconds", "30"]).await;
    let mut client = srv.client().await;
    let mut stream = accepted_stream(&mut client, image_request(options(4, 400, 9))).await;
    let channel = tonic::transport::Channel::from_shared(srv.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel.clone());
    let url = srv.url.clone();
    let stopping = tokio::spawn(srv.stop());
    // NOT_SERVING and UNAVAILABLE while draining.
    let mut saw_not_serving = false;
    for _ in 0..200 {
        let s = health
            .check(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await;
        if let Ok(r) = s {
            if r.into_inner().status
                == tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
            {
                saw_not_serving = true;
                break;
            }
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert!(saw_not_serving, "health must be NOT_SERVING while draining");
    let mut c2 = proto::planner_client::PlannerClient::new(channel);
    let refused = c2
        .plan_once(image_request(options(1, 2, 0)))
        .await
        .unwrap_err();
    assert_eq!(refused.code(), Code::Unavailable, "{refused:?} ({url})");
    // The in-flight plan still completes.
    let mut result = None;
    while let Some(e) = stream.next().await {
        if let Some(Event::Result(r)) = e.unwrap().event {
            result = Some(r);
        }
    }
    assert_eq!(
        result
            .expect("in-flight plan finishes during the drain")
            .actions
            .len(),
        12
    );
    stopping.await.unwrap().unwrap();
}

#[tokio::test]
async fn drain_past_its_grace_fails_in_flight_plans_with_unavailable_and_answers_new_connections() {
    // Four long plans, two at a time (32 factors per batch): two run, two wait in the queue.
    let srv = server(&["--drain-grace-seconds", "0.5", "--max-batch-factors", "32"]).await;
    let mut streams = Vec::new();
    for seed in 0..4 {
        let mut client = srv.client().await;
        streams.push(accepted_stream(&mut client, long_request(20 + seed)).await);
    }
    let url = srv.url.clone();
    let stop_at = Instant::now();
    let stopping = tokio::spawn(srv.stop());
    tokio::time::sleep(Duration::from_millis(50)).await;
    // A connection made during the drain is served (NOT_SERVING), not left hanging.
    let channel = tokio::time::timeout(
        Duration::from_secs(1),
        tonic::transport::Channel::from_shared(url)
            .unwrap()
            .connect(),
    )
    .await
    .expect("a new connection during the drain is accepted at once")
    .unwrap();
    let status = tokio::time::timeout(
        Duration::from_secs(1),
        tonic_health::pb::health_client::HealthClient::new(channel).check(
            tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            },
        ),
    )
    .await
    .expect("health answers during the drain")
    .unwrap()
    .into_inner()
    .status;
    assert_eq!(
        status,
        tonic_health::pb::health_check_response::ServingStatus::NotServing as i32
    );
    // Plans that outlive the grace period end with UNAVAILABLE, each its one terminal event.
    let mut unavailable = 0;
    for mut stream in streams {
        let mut terminal = Vec::new();
        while let Some(item) = stream.next().await {
            match item {
                Ok(e) => {
                    if let Some(Event::Result(_)) = e.event {
                        terminal.push(Ok(()));
                    }
                }
                Err(status) => terminal.push(Err(status)),
            }
        }
        assert_eq!(terminal.len(), 1, "{terminal:?}");
        if let Err(status) = terminal.pop().unwrap() {
            assert_eq!(status.code(), Code::Unavailable, "{status:?}");
            assert!(
                status.message().contains("drain grace period"),
                "{status:?}"
            );
            unavailable += 1;
        }
    }
    assert!(
        unavailable >= 2,
        "the queued plans at least: {unavailable} of 4"
    );
    assert!(stop_at.elapsed() >= Duration::from_millis(500));
    stopping.await.unwrap().unwrap();
    assert!(
        stop_at.elapsed() < Duration::from_secs(10),
        "{:?}",
        stop_at.elapsed()
    );
}

#[tokio::test]
async fn bearer_token_is_required_when_configured() {
    let srv = server(&["--auth-token", "s3cret"]).await;
    let mut client = srv.client().await;
    let err = client
        .plan_once(image_request(options(1, 2, 0)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::Unauthenticated);
    let mut req = tonic::Request::new(image_request(options(1, 2, 0)));
    req.metadata_mut()
        .insert("authorization", "Bearer wrong".parse().unwrap());
    assert_eq!(
        client.plan_once(req).await.unwrap_err().code(),
        Code::Unauthenticated
    );
    let mut req = tonic::Request::new(proto::GetModelInfoRequest {});
    req.metadata_mut()
        .insert("authorization", "Bearer s3cret".parse().unwrap());
    client.get_model_info(req).await.unwrap();
    // The thin client sends it too.
    let c = cvp_client::Client::new(
        std::slice::from_ref(&srv.url),
        cvp_client::ClientOptions {
            bearer_token: Some("s3cret".into()),
            ..Default::default()
        },
    )
    .unwrap();
    let r = c
        .plan(image_request(options(1, 2, 0)), |_| {})
        .await
        .unwrap();
    assert_eq!(r.actions.len(), 3);
    srv.stop().await.unwrap();
}

struct Pki {
    ca: String,
    server: (String, String),
    client: (String, String),
    stranger: (String, String),
}

fn pki() -> Pki {
    use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, IsCa, KeyPair};
    let ca_params = {
        let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
        p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
        p
    };
    let ca = CertifiedIssuer::self_signed(ca_params.clone(), KeyPair::generate().unwrap()).unwrap();
    let leaf = |names: Vec<String>, issuer: &CertifiedIssuer<'_, KeyPair>| {
        let key = KeyPair::generate().unwrap();
        let cert = CertificateParams::new(names)
            .unwrap()
            .signed_by(&key, issuer)
            .unwrap();
        (cert.pem(), key.serialize_pem())
    };
    let other_ca = CertifiedIssuer::self_signed(ca_params, KeyPair::generate().unwrap()).unwrap();
    Pki {
        ca: ca.pem(),
        server: leaf(vec!["localhost".into()], &ca),
        client: leaf(vec!["robot-cell-7".into()], &ca),
        stranger: leaf(vec!["intruder".into()], &other_ca),
    }
}

#[tokio::test]
async fn mutual_tls_admits_trusted_clients_only() {
    let pki = pki();
    let dir = std::env::temp_dir().join(format!("cvp-tls-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let write = |name: &str, body: &str| {
        let p = dir.join(name);
        std::fs::write(&p, body).unwrap();
        p.to_str().unwrap().to_string()
    };
    let (cert, key, ca) = (
        write("server.pem", &pki.server.0),
        write("server.key", &pki.server.1),
        write("ca.pem", &pki.ca),
    );
    let mut argv = vec!["cvp-server", "--bundle"];
    let bundle = random_bundle("cosmos");
    argv.push(bundle.to_str().unwrap());
    let metrics = format!("127.0.0.1:{}", metrics_port());
    argv.extend([
        "--metrics-listen",
        &metrics,
        "--threads",
        "1",
        "--tls-cert",
        &cert,
        "--tls-key",
        &key,
        "--tls-client-ca",
        &ca,
    ]);
    let srv = TestServer::start_with(
        <cvp_server::ServerArgs as clap::Parser>::parse_from(&argv),
        "https",
    )
    .await;
    let url = format!("https://localhost:{}", srv.addr.port());
    let tls = |identity: Option<(String, String)>| cvp_client::TlsOptions {
        ca_pem: Some(pki.ca.clone().into_bytes()),
        identity_pem: identity.map(|(c, k)| (c.into_bytes(), k.into_bytes())),
        domain: Some("localhost".into()),
    };
    let opts = |identity| cvp_client::ClientOptions {
        tls: Some(tls(identity)),
        deadline: Duration::from_secs(60),
        ..Default::default()
    };
    // Trusted client certificate: served (retry until warm-up is done).
    let trusted =
        cvp_client::Client::new(std::slice::from_ref(&url), opts(Some(pki.client.clone())))
            .unwrap();
    let t0 = Instant::now();
    loop {
        match trusted.health().await.pop().unwrap().1 {
            Ok(true) => break,
            _ if t0.elapsed() < Duration::from_secs(60) => {
                tokio::time::sleep(Duration::from_millis(50)).await
            }
            other => panic!("TLS server never became healthy: {other:?}"),
        }
    }
    let r = trusted
        .plan(image_request(options(1, 2, 0)), |_| {})
        .await
        .unwrap();
    assert_eq!(r.actions.len(), 3);
    // No client certificate, or one from another CA: refused before reaching the service.
    for identity in [None, Some(pki.stranger.clone())] {
        let c = cvp_client::Client::new(
            std::slice::from_ref(&url),
            cvp_client::ClientOptions {
                deadline: Duration::from_secs(2),
                ..opts(identity)
            },
        )
        .unwrap();
        let err = c.model_info().await.unwrap_err();
        assert!(
            matches!(
                err.code(),
                Code::Unavailable | Code::Unknown | Code::Unauthenticated
            ),
            "{err:?}"
        );
    }
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn reflection_lists_the_planner_and_health_services() {
    use tonic_reflection::pb::v1::{
        server_reflection_client::ServerReflectionClient,
        server_reflection_request::MessageRequest, server_reflection_response::MessageResponse,
        ServerReflectionRequest,
    };
    let srv = server(&[]).await;
    let channel = tonic::transport::Channel::from_shared(srv.url.clone())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut client = ServerReflectionClient::new(channel);
    let request = ServerReflectionRequest {
        host: String::new(),
        message_request: Some(MessageRequest::ListServices(String::new())),
    };
    let mut responses = client
        .server_reflection_info(futures::stream::iter(vec![request]))
        .await
        .unwrap()
        .into_inner();
    let Some(MessageResponse::ListServicesResponse(list)) =
        responses.next().await.unwrap().unwrap().message_response
    else {
        panic!("expected a service list")
    };
    let names: Vec<String> = list.service.into_iter().map(|s| s.name).collect();
    assert!(
        names.contains(&"cvp.planner.v1.Planner".to_string()),
        "{names:?}"
    );
    assert!(
        names.contains(&"grpc.health.v1.Health".to_string()),
        "{names:?}"
    );
    srv.stop().await.unwrap();
}

/// GetModelInfo during warm-up answers UNAVAILABLE (retried, as plans are), not placeholder
/// values: every answer before the first OK is UNAVAILABLE, and health is SERVING by then.
#[tokio::test]
async fn model_info_is_unavailable_until_the_warm_up_is_done() {
    let bundle = repo_root().join("bundles/demo");
    let args = cvp_server::ServerArgs::parse_from([
        "cvp-server",
        "--bundle",
        bundle.to_str().unwrap(),
        "--threads",
        "1",
        "--metrics-listen",
        "off",
    ]);
    let srv = TestServer::start_with(args, "http").await;
    let deadline = Instant::now() + Duration::from_secs(120);
    let (mut unavailable, mut client) = (0, None);
    let info = loop {
        assert!(
            Instant::now() < deadline,
            "no GetModelInfo answer within 120 s"
        );
        if client.is_none() {
            client = tonic::transport::Channel::from_shared(srv.url.clone())
                .unwrap()
                .connect()
                .await
                .ok()
                .map(proto::planner_client::PlannerClient::new);
        }
        let Some(c) = client.as_mut() else {
            tokio::time::sleep(Duration::from_millis(10)).await;
            continue;
        };
        match c.get_model_info(proto::GetModelInfoRequest {}).await {
            Ok(r) => break r.into_inner(),
            Err(s) => {
                assert_eq!(s.code(), Code::Unavailable, "{s:?}");
                unavailable += 1;
                tokio::time::sleep(Duration::from_millis(10)).await;
            }
        }
    };
    eprintln!("{unavailable} UNAVAILABLE answers during warm-up");
    assert_eq!(info.execution, "replay-exact");
    srv.wait_serving().await;
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn gzip_and_zstd_requests_are_accepted_and_responses_compressed_on_request() {
    use tonic::codec::CompressionEncoding;
    let srv = server(&[]).await;
    let info = srv
        .client()
        .await
        .get_model_info(proto::GetModelInfoRequest {})
        .await
        .unwrap();
    let accepted = info
        .metadata()
        .get("grpc-accept-encoding")
        .unwrap()
        .to_str()
        .unwrap()
        .to_string();
    assert!(
        accepted.contains("gzip") && accepted.contains("zstd"),
        "{accepted}"
    );
    let shape = info.into_inner().latent_shape;
    let request = proto::PlanRequest {
        start: Some(latent_obs(&shape, -0.5)),
        goal: Some(latent_obs(&shape, 0.5)),
        options: Some(options(2, 3, 5)),
        request_id: String::new(),
        current_pose: vec![],
        replan: None,
        clock: None,
    };
    let plain = srv.client().await.plan_once(request.clone()).await.unwrap();
    assert!(
        plain.metadata().get("grpc-encoding").is_none(),
        "not asked for: not compressed"
    );
    let plain = plain.into_inner();
    for (encoding, name) in [
        (CompressionEncoding::Gzip, "gzip"),
        (CompressionEncoding::Zstd, "zstd"),
    ] {
        let mut client = srv
            .client()
            .await
            .send_compressed(encoding)
            .accept_compressed(encoding);
        let r = client.plan_once(request.clone()).await.unwrap();
        assert_eq!(r.metadata().get("grpc-encoding").unwrap(), name);
        assert_eq!(r.into_inner().latent_plan, plain.latent_plan, "{name}");
        // The stream too.
        let (events, status) = collect_plan(&mut client, request.clone()).await.unwrap();
        assert!(status.is_none(), "{name}: {status:?}");
        assert!(events.iter().any(|e| matches!(e, Event::Result(_))));
    }
    // The library client compresses its requests once the server says it takes gzip.
    let c = cvp_client::Client::new(std::slice::from_ref(&srv.url), Default::default()).unwrap();
    assert!(!c.compresses_requests());
    let r = c.plan(request.clone(), |_| {}).await.unwrap();
    assert!(c.compresses_requests());
    assert_eq!(r.latent_plan, plain.latent_plan);
    srv.stop().await.unwrap();
}
