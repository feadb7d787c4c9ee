//! The planning API end to end on a random-weight bundle.

use cvp_integration_tests::*;
use proto::plan_event::Event;
use tonic::Code;

/// The `step` of each Progress event, in stream order.
fn progress_steps(events: &[Event]) -> Vec<u32> {
    events
        .iter()
        .filter_map(|e| match e {
            Event::Progress(p) => Some(p.step),
            _ => None,
        })
        .collect()
}

async fn server() -> TestServer {
    TestServer::start(&random_bundle("cosmos"), &[]).await
}

#[tokio::test]
async fn stream_is_accepted_then_progress_then_exactly_one_result() {
    let srv = server().await;
    let mut client = srv.client().await;
    let info = model_info(&mut client).await;
    let t = info.clip_frames as usize;
    let (n, steps) = (3usize, 12u32);
    let mut opts = options(n as u32, steps, 7);
    opts.preview_every = 5;
    let events = plan_events(&mut client, image_request(opts)).await;
    let acc = accepted_of(&events);
    assert_eq!(acc.bundle_hash, info.bundle_hash);
    assert_eq!(acc.merged_frames as usize, n * (t - 1) + 1);
    let o = acc.options.as_ref().unwrap();
    assert_eq!((o.factors, o.sampling_steps, o.seed), (n as u32, steps, 7));
    assert!(
        (o.guidance_weight - 0.6).abs() < 1e-6 && (o.discount - 0.6).abs() < 1e-6,
        "paper defaults"
    );

    let middle = &events[1..events.len() - 1];
    let steps_seen = progress_steps(middle);
    assert_eq!(
        steps_seen,
        (1..=steps).collect::<Vec<_>>(),
        "one progress per step, in order"
    );
    assert!(middle
        .iter()
        .all(|e| matches!(e, Event::Progress(_) | Event::Preview(_))));
    let previews: Vec<&proto::Preview> = middle
        .iter()
        .filter_map(|e| {
            if let Event::Preview(p) = e {
                Some(p)
            } else {
                None
            }
        })
        .collect();
    assert_eq!(
        previews.iter().map(|p| p.step).collect::<Vec<_>>(),
        vec![5, 10]
    );
    assert_eq!(
        previews[0].latent_plan.as_ref().unwrap().shape[0] as usize,
        n * (t - 1) + 1
    );
    assert_eq!(
        previews[0].frames_png.len(),
        n * (t - 1) + 1,
        "decoded previews with a tokenizer"
    );

    let r = result_of(&events);
    assert_eq!(
        events
            .iter()
            .filter(|e| matches!(e, Event::Result(_)))
            .count(),
        1
    );
    let plan = r.latent_plan.as_ref().unwrap();
    let mut want_shape = vec![(n * (t - 1) + 1) as i64];
    want_shape.extend(&info.latent_shape);
    assert_eq!(plan.shape, want_shape);
    assert_eq!(r.actions.len(), n * (t - 1));
    assert!(r
        .actions
        .iter()
        .all(|a| a.values.len() == info.action_dim as usize));
    assert!((r.actions[1].time_s - 1.0 / info.control_rate_hz).abs() < 1e-9);
    assert_eq!(r.action_layout.len(), 8);
    let stats = r.stats.as_ref().unwrap();
    assert_eq!(stats.seed, 7);
    assert!(stats.total_seconds >= stats.sampling_seconds && stats.sampling_seconds > 0.0);
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn progress_every_thins_the_progress_events_and_zero_turns_them_off() {
    let srv = server().await;
    let mut client = srv.client().await;
    for (every, want) in [
        (Some(4), vec![4u32, 8, 10]),
        (Some(0), vec![]),
        (None, (1..=10).collect()),
    ] {
        let mut opts = options(2, 10, 3);
        opts.progress_every = every;
        let events = plan_events(&mut client, image_request(opts)).await;
        assert_eq!(
            accepted_of(&events)
                .options
                .as_ref()
                .unwrap()
                .progress_every,
            Some(every.unwrap_or(1))
        );
        assert_eq!(progress_steps(&events), want, "progress_every {every:?}");
        assert!(
            matches!(events.last(), Some(Event::Result(_))),
            "a result, progress or not"
        );
    }
}

#[tokio::test]
async fn every_method_runs_and_same_seed_gives_the_same_actions() {
    let srv = server().await;
    let mut client = srv.client().await;
    let methods = [
        (
            proto::Method::Compositional,
            proto::MessagePassing::SyncAsync,
        ),
        (proto::Method::Compositional, proto::MessagePassing::Sync),
        (proto::Method::Compositional, proto::MessagePassing::Async),
        (
            proto::Method::Diffcollage,
            proto::MessagePassing::Unspecified,
        ),
        (proto::Method::Unguided, proto::MessagePassing::Unspecified),
    ];
    let mut plans = Vec::new();
    for (m, mp) in methods {
        let mut o = options(2, 8, 11);
        o.method = m as i32;
        o.message_passing = mp as i32;
        let a = client
            .plan_once(image_request(o.clone()))
            .await
            .unwrap()
            .into_inner();
        let b = client
            .plan_once(image_request(o))
            .await
            .unwrap()
            .into_inner();
        assert_eq!(a.actions.len(), 2 * 3, "{m:?}");
        assert_eq!(
            a.actions, b.actions,
            "same seed, same actions for {m:?}/{mp:?}"
        );
        assert_eq!(a.latent_plan, b.latent_plan);
        plans.push(a.latent_plan.unwrap().data);
    }
    for i in 0..plans.len() {
        for j in i + 1..plans.len() {
            assert!(
                max_rel_diff(&plans[i], &plans[j]) > 1e-6,
                "methods {i} and {j} gave the same plan"
            );
        }
    }
    let other = client
        .plan_once(image_request(options(2, 8, 12)))
        .await
        .unwrap()
        .into_inner();
    assert!(
        max_rel_diff(&plans[0], &other.latent_plan.unwrap().data) > 1e-4,
        "another seed, another plan"
    );
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn frames_are_decoded_to_pngs_at_the_tokenizer_size() {
    let srv = server().await;
    let mut client = srv.client().await;
    let info = model_info(&mut client).await;
    let mut o = options(2, 4, 1);
    o.return_frames = true;
    let r = client
        .plan_once(image_request(o))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.frames_png.len(), 2 * (info.clip_frames as usize - 1) + 1);
    let img = image::load_from_memory(&r.frames_png[0]).unwrap();
    assert_eq!(
        (img.width(), img.height()),
        (info.input_width, info.input_height)
    );
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn state_space_bundle_plans_from_latents() {
    let srv = TestServer::start(&random_bundle("none"), &[]).await;
    let mut client = srv.client().await;
    let info = model_info(&mut client).await;
    assert!(!info.has_tokenizer);
    let req = proto::PlanRequest {
        start: Some(latent_obs(&info.latent_shape, -0.5)),
        goal: Some(latent_obs(&info.latent_shape, 0.5)),
        options: Some(options(4, 10, 3)),
        request_id: "state-space".into(),
        ..Default::default()
    };
    let r = client.plan_once(req).await.unwrap().into_inner();
    assert_eq!(r.request_id, "state-space");
    assert_eq!(r.actions.len(), 4 * (info.clip_frames as usize - 1));
    // An image is refused by a bundle without a tokenizer, naming the field.
    let err = client
        .plan_once(image_request(options(2, 4, 1)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), Code::InvalidArgument);
    assert!(err.message().contains("start"), "{}", err.message());
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn invalid_requests_are_invalid_argument_and_the_server_keeps_serving() {
    let srv = server().await;
    let mut client = srv.client().await;
    let base = options(2, 4, 1);
    let with = |f: &dyn Fn(&mut proto::PlanOptions)| {
        let mut o = base.clone();
        f(&mut o);
        image_request(o)
    };
    let mut corrupt = png_image(32, 1, 1);
    corrupt.truncate(corrupt.len() / 2);
    let raw_bad = proto::Observation {
        kind: Some(proto::observation::Kind::RawImage(proto::RawImage {
            width: 4,
            height: 4,
            rgb8: vec![0; 47],
        })),
    };
    let bomb = proto::Observation {
        kind: Some(proto::observation::Kind::RawImage(proto::RawImage {
            width: 100_000,
            height: 100_000,
            rgb8: vec![],
        })),
    };
    let cases: Vec<(&str, proto::PlanRequest)> = vec![
        ("options.factors", with(&|o| o.factors = Some(0))),
        ("options.factors", with(&|o| o.factors = Some(17))),
        (
            "options.sampling_steps",
            with(&|o| o.sampling_steps = Some(0)),
        ),
        (
            "options.sampling_steps",
            with(&|o| o.sampling_steps = Some(501)),
        ),
        (
            "options.guidance_weight",
            with(&|o| o.guidance_weight = Some(1.5)),
        ),
        (
            "options.guidance_weight",
            with(&|o| o.guidance_weight = Some(f32::NAN)),
        ),
        ("options.discount", with(&|o| o.discount = Some(0.0))),
        ("options.discount", with(&|o| o.discount = Some(1.01))),
        ("options.preview_every", with(&|o| o.preview_every = 5)),
        (
            "options.progress_every",
            with(&|o| o.progress_every = Some(5)),
        ),
        ("options.method", with(&|o| o.method = 99)),
        ("options.message_passing", with(&|o| o.message_passing = 42)),
        (
            "options.message_passing",
            with(&|o| {
                o.method = proto::Method::Diffcollage as i32;
                o.message_passing = 99;
            }),
        ),
        (
            "request_id",
            proto::PlanRequest {
                request_id: "x".repeat(129),
                ..image_request(base.clone())
            },
        ),
        (
            "request_id",
            proto::PlanRequest {
                request_id: "ok\n2026-01-01T00:00:00Z  INFO cvp_server: FAKE".into(),
                ..image_request(base.clone())
            },
        ),
        (
            "request_id",
            proto::PlanRequest {
                request_id: "esc\u{1b}[31m".into(),
                ..image_request(base.clone())
            },
        ),
        (
            "start",
            proto::PlanRequest {
                start: None,
                ..image_request(base.clone())
            },
        ),
        (
            "start",
            proto::PlanRequest {
                start: Some(image_obs(corrupt)),
                ..image_request(base.clone())
            },
        ),
        (
            "goal",
            proto::PlanRequest {
                goal: Some(image_obs(b"GIF89a-not-really".to_vec())),
                ..image_request(base.clone())
            },
        ),
        (
            "goal",
            proto::PlanRequest {
                goal: Some(raw_bad),
                ..image_request(base.clone())
            },
        ),
        (
            "start",
            proto::PlanRequest {
                start: Some(bomb),
                ..image_request(base.clone())
            },
        ),
        (
            "start",
            proto::PlanRequest {
                start: Some(latent_obs(&[1, 2, 3], 0.0)),
                ..image_request(base.clone())
            },
        ),
        (
            "goal",
            proto::PlanRequest {
                goal: Some(latent_obs(&[4, 4, 4], f32::INFINITY)),
                ..image_request(base.clone())
            },
        ),
    ];
    for (field, req) in cases {
        for unary in [false, true] {
            let status = if unary {
                client.plan_once(req.clone()).await.unwrap_err()
            } else {
                collect_plan(&mut client, req.clone()).await.unwrap_err()
            };
            assert_eq!(status.code(), Code::InvalidArgument, "{field}: {status:?}");
            assert!(
                status.message().contains(field),
                "message must name {field}: {}",
                status.message()
            );
        }
    }
    // Limits are stated in the message.
    let s = client
        .plan_once(with(&|o| o.factors = Some(17)))
        .await
        .unwrap_err();
    assert!(s.message().contains("1..=16"), "{}", s.message());
    // Still serving; the request_id limit counts characters, as the proto says, not bytes.
    let id = "é".repeat(128);
    let r = client
        .plan_once(proto::PlanRequest {
            request_id: id.clone(),
            ..image_request(base.clone())
        })
        .await
        .unwrap()
        .into_inner();
    assert_eq!(r.actions.len(), 6);
    assert_eq!(r.request_id, id);
    srv.stop().await.unwrap();
}
