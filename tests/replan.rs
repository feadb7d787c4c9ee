//! Replanning (closed loop): a warm start from the previous plan runs fewer steps, keeps the
//! frozen prefix bit for bit, needs no server state (another replica replans the same), and bad
//! replan requests name their field.

use cvp_integration_tests::*;
use tonic::Code;

fn replan(
    previous: &proto::PlanResult,
    executed: u32,
    frozen: u32,
    level: Option<f32>,
) -> proto::PlanRequest {
    proto::PlanRequest {
        // The current observation: the scene moved on (another image than the first start).
        start: Some(image_obs(png_image(48, 14, 12))),
        replan: Some(proto::ReplanContext {
            previous: Some(proto::PreviousPlan {
                plan_id: previous.plan_id.clone(),
                latent_plan: previous.latent_plan.clone(),
                actions: previous.actions.clone(),
            }),
            executed_actions: executed,
            frozen_actions: frozen,
            warm_start_level: level,
        }),
        ..image_request(options(2, 20, 5))
    }
}

#[tokio::test]
async fn a_warm_replan_runs_fewer_steps_keeps_its_frozen_prefix_and_needs_no_server_state() {
    let bundle = random_bundle("cosmos");
    let a = TestServer::start(&bundle, &[]).await;
    let b = TestServer::start(&bundle, &[]).await;
    let (mut ca, mut cb) = (a.client().await, b.client().await);
    let cold = ca
        .plan_once(image_request(options(2, 20, 4)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(cold.denoising_steps, 20);
    assert_eq!(cold.frozen_actions, 0);
    assert_eq!(cold.plan_id.len(), 32);

    let warm = ca
        .plan_once(replan(&cold, 2, 2, None))
        .await
        .unwrap()
        .into_inner();
    // t* = 0.3 (N - 1): 6 of the 20 steps are at or below it.
    assert_eq!(warm.denoising_steps, 6, "default warm start level 0.3");
    assert_eq!(warm.frozen_actions, 2);
    assert_eq!(warm.actions.len(), cold.actions.len());
    assert_eq!(
        action_bits(&warm.actions[..2]),
        action_bits(&cold.actions[2..4]),
        "the frozen prefix, bit for bit"
    );
    // Its latent frames 1..=2 are the previous plan's frames 3..=4, exactly.
    let frame = 4 * 4 * 4; // the random bundle's latent frame [4, 4, 4]
    let (w, c) = (
        &warm.latent_plan.as_ref().unwrap().data,
        &cold.latent_plan.as_ref().unwrap().data,
    );
    assert_eq!(w.len(), c.len());
    assert_eq!(w[frame..3 * frame], c[3 * frame..5 * frame]);
    assert_ne!(warm.plan_id, cold.plan_id);

    // A second replica replans the same plan to the same bits (no session state).
    let failover = cb
        .plan_once(replan(&cold, 2, 2, None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(failover.plan_id, warm.plan_id);
    // And the replan of the replan (the chain goes on, warm again).
    let next = cb
        .plan_once(replan(&warm, 3, 1, Some(0.5)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(next.denoising_steps, 10);
    assert_eq!(
        action_bits(&next.actions[..1]),
        action_bits(&warm.actions[3..4])
    );
    // Level 1: every step, from the highest noise level.
    let full = ca
        .plan_once(replan(&cold, 1, 0, Some(1.0)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(full.denoising_steps, 20);
    // A frozen prefix longer than a clip (clip_frames - 1 = 3 here) reaches into the second
    // factor, bit for bit too: actions and latent frames.
    let long = ca
        .plan_once(replan(&cold, 1, 4, None))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(long.frozen_actions, 4);
    assert_eq!(
        action_bits(&long.actions[..4]),
        action_bits(&cold.actions[1..5])
    );
    let l = &long.latent_plan.as_ref().unwrap().data;
    assert_eq!(l[frame..5 * frame], c[2 * frame..6 * frame]);

    // Bad replans name the field.
    let mut tampered = cold.clone();
    tampered.actions[0].values[0] += 0.01;
    let mut short = cold.clone();
    short.latent_plan.as_mut().unwrap().shape[0] -= 1;
    let cases = [
        ("replan.previous.plan_id", replan(&tampered, 1, 0, None)),
        ("replan.previous.plan_id", replan(&short, 1, 0, None)),
        ("replan.executed_actions", replan(&cold, 99, 0, None)),
        ("replan.frozen_actions", replan(&cold, 1, 9, None)),
        (
            "replan.frozen_actions",
            replan(&cold, cold.actions.len() as u32 - 1, 2, None),
        ),
        ("replan.warm_start_level", replan(&cold, 1, 0, Some(0.0))),
        (
            "replan.warm_start_level",
            replan(&cold, 1, 0, Some(f32::NAN)),
        ),
        (
            "replan.previous",
            proto::PlanRequest {
                replan: Some(proto::ReplanContext::default()),
                ..replan(&cold, 1, 0, None)
            },
        ),
    ];
    // Clock nonsense: a negative round trip, an observation a minute old or in the future.
    let now = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as i64;
    let clocked = |round_trip_ns, age_ns: i64| proto::PlanRequest {
        clock: Some(proto::ControllerClock {
            offset_ns: now - 1_000_000_000_000,
            round_trip_ns,
            observation_time_ns: 1_000_000_000_000 - age_ns,
        }),
        ..replan(&cold, 1, 0, None)
    };
    let cases = cases.into_iter().chain([
        ("clock.round_trip_ns", clocked(-5, 0)),
        (
            "clock.observation_time_ns",
            clocked(1_000_000, 120_000_000_000),
        ),
        (
            "clock.observation_time_ns",
            clocked(1_000_000, -30_000_000_000),
        ),
    ]);
    for (field, request) in cases {
        let s = ca.plan_once(request).await.unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument, "{field}: {}", s.message());
        assert!(s.message().contains(field), "{field}: {}", s.message());
    }
    // A plan from another bundle is refused too (its id includes the bundle).
    let other = TestServer::start(&random_bundle("none"), &[]).await;
    let s = other
        .client()
        .await
        .plan_once(replan(&cold, 1, 0, None))
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    // Still serving.
    ca.plan_once(image_request(options(1, 2, 1))).await.unwrap();
    for s in [a, b, other] {
        s.stop().await.unwrap();
    }
}

#[tokio::test]
async fn a_forged_previous_plan_is_checked_at_the_edge_and_its_frozen_prefix_gated() {
    // A cell profile that clips (the random bundle's default only annotates).
    let profile = std::env::temp_dir().join(format!("cvp-replan-clip-{}.toml", std::process::id()));
    std::fs::write(
        &profile,
        "name = \"cell-clip\"\npolicy = \"clip\"\n\
         workspace = { min = [-0.4, -0.4, 0.0], max = [0.4, 0.4, 0.3] }\n",
    )
    .unwrap();
    let profile = profile.display().to_string();
    let args = [
        "--safety-profile",
        &profile,
        "--default-safety-profile",
        "cell-clip",
    ];
    let server = TestServer::start(&random_bundle("cosmos"), &args).await;
    let mut c = server.client().await;
    let cold = c
        .plan_once(image_request(options(2, 20, 4)))
        .await
        .unwrap()
        .into_inner();
    // Anyone can recompute a plan's id: it is a digest, not a secret.
    let forge = |edit: &dyn Fn(&mut proto::PlanResult)| {
        let mut p = cold.clone();
        edit(&mut p);
        let latent = p.latent_plan.clone().unwrap();
        p.plan_id = cvp_server::convert::plan_id(&p.bundle_hash, &latent, &p.actions);
        p
    };
    assert_eq!(forge(&|_| {}).plan_id, cold.plan_id);
    // A frozen action (the previous plan's action 3, the new plan's 1) far outside the
    // workspace: the plan is refused (it cannot be clipped), not returned with it.
    let far = forge(&|p| p.actions[3].values[0] = 100.0);
    for request in [replan(&far, 2, 2, None), replan(&far, 3, 1, None)] {
        let s = c.plan_once(request).await.unwrap_err();
        assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
        assert!(s.message().contains("workspace"), "{}", s.message());
        assert!(s.message().contains("frozen prefix"), "{}", s.message());
    }
    // Outside the frozen prefix it is only the warm start's prior: accepted.
    c.plan_once(replan(&far, 4, 2, None)).await.unwrap();
    // NaN, a malformed action or a prior longer than the new plan: INVALID_ARGUMENT before
    // anything runs, on either RPC.
    let nan = forge(&|p| p.actions[3].values[0] = f32::NAN);
    let short = forge(&|p| p.actions[5].values.truncate(7));
    let one_factor = proto::PlanRequest {
        options: Some(options(1, 20, 5)),
        ..replan(&cold, 1, 0, None)
    };
    let cases = [
        ("replan.previous.actions", replan(&nan, 2, 2, None)),
        ("replan.previous.actions", replan(&short, 2, 2, None)),
        ("replan.executed_actions", one_factor),
    ];
    for (field, request) in cases {
        for s in [
            c.plan_once(request.clone()).await.unwrap_err(),
            c.plan(request).await.unwrap_err(),
        ] {
            assert_eq!(s.code(), Code::InvalidArgument, "{field}: {}", s.message());
            assert!(s.message().contains(field), "{field}: {}", s.message());
        }
    }
    c.plan_once(replan(&cold, 2, 2, None)).await.unwrap();
    server.stop().await.unwrap();
}

/// A closed-loop session through the client library's executor against two replicas: warm
/// replans (fewer steps), frozen prefixes kept bit for bit, a replica stopped mid-session
/// (replans go on warm on the other), and no action handed out of a plan past its valid_until.
#[tokio::test]
async fn an_executor_session_replans_warm_survives_a_failover_and_never_runs_a_stale_action() {
    use cvp_client::{Command, Executor, ExecutorOptions, HoldReason};
    use std::collections::HashMap;
    use std::sync::Arc;
    use std::time::{Duration, Instant};

    let (a, b, client) = two_replicas(cvp_client::ClientOptions {
        expand_dns: false,
        initial_backoff: Duration::from_millis(20),
        ..Default::default()
    })
    .await;
    // The controller's clock: real time, which the test can move on (`jump`).
    let epoch = Instant::now();
    let jump = Arc::new(std::sync::atomic::AtomicI64::new(1_000_000_000));
    let j = jump.clone();
    let now_ns: Arc<dyn Fn() -> i64 + Send + Sync> = Arc::new(move || {
        epoch.elapsed().as_nanos() as i64 + j.load(std::sync::atomic::Ordering::SeqCst)
    });
    let options = ExecutorOptions {
        request: image_request(options(3, 20, 7)),
        replan_every: 3,
        deviation_m: f64::INFINITY,
        ..Default::default()
    };
    let observe = |tick: u32| image_obs(png_image(48, 8 + tick % 30, 8 + tick % 20));
    let mut ex = Executor::start(client, options, now_ns.clone(), observe(0), vec![])
        .await
        .unwrap();
    assert!(ex.clock().round_trip_ns > 0);
    let plan = ex.plan().unwrap().clone();
    assert_eq!(plan.denoising_steps, 20, "the first plan is cold");
    let schedule = plan.schedule.unwrap();
    assert_eq!(schedule.clock.unwrap().offset_ns, ex.clock().offset_ns);
    assert!(schedule.valid_until_ns > now_ns());

    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    let mut commanded: HashMap<u32, Vec<u32>> = HashMap::new();
    let mut last_plan = plan;
    let mut failover_at = None;
    let mut a = Some(a);
    let mut pose = vec![];
    for tick in 0..40u32 {
        let command = ex.tick(&pose, || observe(tick));
        if let Command::Move {
            index,
            values,
            time_ns,
        } = &command
        {
            let until = ex.plan().unwrap().schedule.as_ref().unwrap().valid_until_ns;
            assert!(
                *time_ns < until,
                "tick {tick}: an action at or after valid_until"
            );
            commanded.insert(*index, bits(values));
            pose = values.clone();
        }
        // A replan merged: its frozen prefix is the previous plan's actions, bit for bit.
        let current = ex.plan().unwrap().clone();
        if current.plan_id != last_plan.plan_id {
            let executed = current.schedule.as_ref().unwrap().first_action_index
                - last_plan.schedule.as_ref().unwrap().first_action_index;
            let f = current.frozen_actions as usize;
            assert!(f >= 1, "tick {tick}: a replan freezes at least one action");
            for k in 0..f {
                assert_eq!(
                    bits(&current.actions[k].values),
                    bits(&last_plan.actions[executed as usize + k].values),
                    "tick {tick}: frozen action {k}"
                );
            }
            last_plan = current;
        }
        if tick == 15 {
            a.take().unwrap().stop().await.unwrap();
            failover_at = Some(ex.stats().warm_replans);
        }
        // The replan's latency passes, ticks go on at 10 Hz.
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let s = ex.stats().clone();
    eprintln!("executor: {s:?}");
    assert!(s.warm_replans >= 6, "{s:?}");
    assert_eq!(s.failed_replans, 0, "{s:?}");
    assert!(
        s.warm_replans > failover_at.unwrap() + 2,
        "warm replans go on on the second replica: {s:?}"
    );
    assert!(
        s.denoising_steps.iter().all(|&n| n == 6),
        "warm replans run 6 of 20 steps: {s:?}"
    );
    // A hand-over per merged replan (the last one may not have reached its first new action).
    assert!(
        s.handover_jumps_m.len() as u64 + 1 >= s.warm_replans - s.stale_plans,
        "{s:?}"
    );
    // Every action the executor handed out for an index is the one the current plan held then;
    // no index ran twice.
    let mut ran: Vec<u32> = commanded.keys().copied().collect();
    ran.sort();
    assert_eq!(
        ran,
        (0..s.moves as u32).collect::<Vec<_>>(),
        "no index skipped"
    );

    // No successor comes any more (the last replica goes): the plan runs out, the executor holds
    // and never hands out an action past valid_until.
    // The replan in flight arrives; then the last replica goes, and no successor can come.
    ex.wait_for_replan().await;
    b.stop().await.unwrap();
    assert!(matches!(
        ex.tick(&pose, || observe(0)),
        Command::Move { .. }
    ));
    let plan = ex.plan().unwrap().clone();
    let until = plan.schedule.as_ref().unwrap().valid_until_ns;
    let at = |t: i64| {
        let now = now_ns();
        jump.fetch_add(t - now, std::sync::atomic::Ordering::SeqCst);
    };
    // 50 ms before valid_until an action of the plan still runs; at valid_until none does.
    at(until - 50_000_000);
    assert!(
        matches!(ex.tick(&pose, || observe(0)), Command::Move { .. }),
        "actions are left before valid_until"
    );
    at(until);
    let command = ex.tick(&pose, || observe(0));
    assert!(
        matches!(
            command,
            Command::Hold {
                reason: HoldReason::Stale,
                ..
            }
        ),
        "at valid_until the plan is stale: {command:?}"
    );
    for _ in 0..3 {
        assert!(matches!(
            ex.tick(&pose, || observe(0)),
            Command::Hold {
                reason: HoldReason::NoPlan,
                ..
            }
        ));
    }
}

/// A robot found far from its last command (pushed, pulled) is held where it is, the replan in
/// flight dropped, and a cold plan from there (with `cold_sampling_steps`) taken when it arrives.
#[tokio::test]
async fn the_executor_holds_a_displaced_robot_and_plans_cold_from_where_it_is() {
    use cvp_client::{Command, Executor, ExecutorOptions, HoldReason};

    let server = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let client =
        cvp_client::Client::new(std::slice::from_ref(&server.url), Default::default()).unwrap();
    let now_ns = controller_clock();
    let options = ExecutorOptions {
        request: image_request(options(2, 20, 7)),
        replan_every: 2,
        deviation_m: f64::INFINITY,
        reanchor_m: 0.10,
        cold_sampling_steps: Some(8),
        ..Default::default()
    };
    let observe = || image_obs(png_image(48, 20, 20));
    let mut ex = Executor::start(client, options, now_ns, observe(), vec![])
        .await
        .unwrap();
    assert_eq!(
        ex.plan().unwrap().denoising_steps,
        20,
        "the first plan: the request's steps"
    );
    // Three moves, the robot following its commands; the third tick starts a replan.
    let pose = follow_moves(&mut ex, 3, observe);
    assert!(ex.replanning());
    // Displaced by half a metre: held where it is, nothing of the old plan runs.
    let mut displaced = pose.clone();
    displaced[0] += 0.5;
    let command = ex.tick(&displaced, observe);
    assert_eq!(
        command,
        Command::Hold {
            values: displaced.clone(),
            reason: HoldReason::Displaced
        }
    );
    assert!(ex.plan().is_none() && ex.replanning());
    let s = ex.stats().clone();
    assert_eq!((s.reanchors, s.abandoned_replans), (1, 1), "{s:?}");
    // The cold plan arrives and runs from the robot's pose on, continuing the session's indices.
    ex.wait_for_replan().await;
    let command = ex.tick(&displaced, observe);
    let Command::Move { index, .. } = command else {
        panic!("expected a move of the new plan: {command:?}");
    };
    assert_eq!(index, 3);
    let plan = ex.plan().unwrap();
    // a cold plan after the first: `cold_sampling_steps`
    assert_eq!((plan.denoising_steps, plan.frozen_actions), (8, 0));
    assert_eq!(ex.stats().cold_plans, 2);
    server.stop().await.unwrap();
}

/// `hold_margin_m`: a robot pushed to beside a keep-out box of the server's profile is held
/// clear of it, at the clearance + the margin, not where it was found.
#[tokio::test]
async fn a_displaced_robot_beside_a_keep_out_box_is_held_clear_of_it() {
    use cvp_client::{Command, Executor, ExecutorOptions, HoldReason};

    let bundle = random_bundle("cosmos");
    let start = |profile: Option<String>| {
        let bundle = bundle.clone();
        async move {
            let Some(path) = profile else {
                return TestServer::start(&bundle, &[]).await;
            };
            let args = [
                "--safety-profile",
                &path,
                "--default-safety-profile",
                "walled",
            ];
            TestServer::start(&bundle, &args).await
        }
    };
    // Where the robot is found: half a metre on from its third command.
    let displaced = |margin: Option<f64>, server: TestServer| async move {
        let client =
            cvp_client::Client::new(std::slice::from_ref(&server.url), Default::default()).unwrap();
        let options = ExecutorOptions {
            request: image_request(options(2, 20, 7)),
            deviation_m: f64::INFINITY,
            hold_margin_m: margin,
            ..Default::default()
        };
        let observe = || image_obs(png_image(48, 20, 20));
        let mut ex = Executor::start(client, options, controller_clock(), observe(), vec![])
            .await
            .unwrap();
        let mut pose = follow_moves(&mut ex, 3, observe);
        pose[0] += 0.5;
        let Command::Hold { values, reason } = ex.tick(&pose, observe) else {
            panic!("a displaced robot is held");
        };
        assert_eq!(reason, HoldReason::Displaced);
        server.stop().await.unwrap();
        (pose, values)
    };
    let (found, held) = displaced(None, start(None).await).await;
    assert_eq!(held, found, "without a margin: held where it was found");

    // A wall 4 cm beyond the robot in x (clearance 3 cm): the hold moves 1 cm away, to 3 + 2 cm.
    let x = found[0] as f64;
    let wall = x + 0.04;
    let dir = std::env::temp_dir().join(format!("cvp-hold-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("walled.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"walled\"\npolicy = \"annotate\"\nkeep_out_clearance_m = 0.03\n\
             workspace = {{ min = [-100.0, -100.0, -100.0], max = [100.0, 100.0, 100.0] }}\n\
             keep_out = [{{ name = \"wall\", min = [{wall}, -100.0, -100.0], max = [200.0, 100.0, 100.0] }}]\n"
        ),
    )
    .unwrap();
    let (found2, held) = displaced(Some(0.02), start(Some(path.display().to_string())).await).await;
    assert_eq!(found2, found, "the same session up to the push");
    assert!(
        (held[0] as f64 - (wall - 0.05)).abs() < 1e-5,
        "held at x {} (wall at {wall})",
        held[0]
    );
    assert_eq!(
        held[1..],
        found[1..],
        "only x moves: the wall is a plane in x"
    );
    std::fs::remove_dir_all(&dir).ok();
}

/// `stall_ticks`: a due replan is a cold plan (no previous plan sent, `cold_sampling_steps`, no
/// frozen prefix) once the commands have held still that long; 0 ticks is always.
#[tokio::test]
async fn a_stalled_session_takes_its_due_replan_cold() {
    use cvp_client::{Executor, ExecutorOptions};

    let server = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let now_ns = controller_clock();
    let observe = || image_obs(png_image(48, 20, 20));
    for (stall_ticks, cold) in [(None, false), (Some(0), true)] {
        let client =
            cvp_client::Client::new(std::slice::from_ref(&server.url), Default::default()).unwrap();
        let options = ExecutorOptions {
            request: image_request(options(2, 20, 7)),
            replan_every: 2,
            deviation_m: f64::INFINITY,
            cold_sampling_steps: Some(8),
            stall_ticks,
            ..Default::default()
        };
        let mut ex = Executor::start(client, options, now_ns.clone(), observe(), vec![])
            .await
            .unwrap();
        let pose = follow_moves(&mut ex, 3, observe);
        assert!(ex.replanning(), "a replan is due after 2 actions");
        ex.wait_for_replan().await;
        ex.tick(&pose, observe);
        let (plan, s) = (ex.plan().unwrap(), ex.stats());
        assert_eq!(s.stalls, cold as u64, "{s:?}");
        assert_eq!(
            (s.warm_replans, s.cold_plans),
            (!cold as u64, 1 + cold as u64),
            "{s:?}"
        );
        if cold {
            assert_eq!((plan.denoising_steps, plan.frozen_actions), (8, 0));
        } else {
            assert!(
                plan.frozen_actions > 0 && plan.denoising_steps < 20,
                "a warm replan"
            );
        }
    }
    server.stop().await.unwrap();
}

/// A replan that arrives after its frozen prefix ran out (an overrun) takes over at once, from
/// the last command: when that step is beyond `max_handover_step_m` the plan is refused, the old
/// one runs on and a new replan starts; with no limit the same replan is merged.
#[tokio::test]
async fn an_overrunning_replan_that_would_jump_is_refused_and_the_old_plan_runs_on() {
    use cvp_client::{Command, Executor, ExecutorOptions};

    let server = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let now_ns = controller_clock();
    let observe = || image_obs(png_image(48, 20, 20));
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    for limit in [1e-6, f64::INFINITY] {
        let client =
            cvp_client::Client::new(std::slice::from_ref(&server.url), Default::default()).unwrap();
        let options = ExecutorOptions {
            request: image_request(options(2, 20, 7)),
            replan_every: 2,
            initial_frozen: 1,
            deviation_m: f64::INFINITY,
            reanchor_m: f64::INFINITY,
            max_handover_step_m: limit,
            ..Default::default()
        };
        let mut ex = Executor::start(client, options, now_ns.clone(), observe(), vec![])
            .await
            .unwrap();
        let first = ex.plan().unwrap().clone();
        // The third tick starts a replan freezing one action (index 2); two more moves run while
        // it is out (a replan takes milliseconds, a tick here microseconds), so it overruns.
        let mut pose = vec![];
        for tick in 0..5u32 {
            match ex.tick(&pose, observe) {
                Command::Move { index, values, .. } => {
                    assert_eq!(index, tick);
                    pose = values;
                }
                other => panic!("expected a move: {other:?}"),
            }
        }
        ex.wait_for_replan().await;
        let Command::Move { index, values, .. } = ex.tick(&pose, observe) else {
            panic!("expected a move");
        };
        assert_eq!(index, 5);
        let s = ex.stats().clone();
        assert_eq!((s.warm_replans, s.overruns), (1, 1), "{s:?}");
        let plan = ex.plan().unwrap().clone();
        if limit.is_finite() {
            assert_eq!(s.refused_handovers, 1, "{s:?}");
            assert_eq!(plan.plan_id, first.plan_id, "the old plan runs on");
            assert_eq!(bits(&values), bits(&first.actions[5].values));
            assert!(s.handover_jumps_m.is_empty(), "{s:?}");
            assert!(ex.replanning(), "a new replan starts at once");
        } else {
            assert_eq!(s.refused_handovers, 0, "{s:?}");
            assert_ne!(plan.plan_id, first.plan_id, "the replan is merged");
            // Its action 3 (index 5: the plan starts at index 2) runs: the hand-over.
            assert_eq!(bits(&values), bits(&plan.actions[3].values));
            assert_eq!(s.handover_jumps_m.len(), 1, "{s:?}");
        }
    }
    server.stop().await.unwrap();
}

/// `cvp-client session` on a recorded observation stream: one command per tick, warm replans.
#[tokio::test]
async fn the_cli_session_runs_the_executor_on_a_recorded_stream() {
    let srv = TestServer::start(&random_bundle("cosmos"), &[]).await;
    let dir = tempfile::tempdir().unwrap();
    let stream = dir.path().join("stream");
    std::fs::create_dir(&stream).unwrap();
    for t in 0..6 {
        std::fs::write(stream.join(format!("{t:04}.png")), png_image(48, 8 + t, 8)).unwrap();
    }
    let goal = dir.path().join("goal.png");
    std::fs::write(&goal, png_image(48, 40, 40)).unwrap();
    let csv = dir.path().join("session.csv");
    let mut cmd = std::process::Command::new(binary("cvp-client"));
    cmd.args([
        "--server",
        &srv.url,
        "session",
        "--ticks",
        "16",
        "--factors",
        "3",
    ])
    .args(["--steps", "20", "--replan-every", "3", "--goal"])
    .arg(&goal)
    .arg("--observations")
    .arg(&stream)
    .arg("--out")
    .arg(&csv);
    let out = tokio::task::spawn_blocking(move || cmd.output().unwrap())
        .await
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["ticks"], 16, "{summary}");
    assert!(summary["warm_replans"].as_u64().unwrap() >= 2, "{summary}");
    assert!(summary["denoising_steps"]
        .as_array()
        .unwrap()
        .iter()
        .all(|n| n == 6));
    let rows = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(rows.lines().count(), 17, "a header and one row per tick");
    assert!(rows.lines().nth(1).unwrap().starts_with("0,"));
    srv.stop().await.unwrap();
}

/// Cold plans with `cold_candidates`: the samples go out together and the first the safety gate
/// lets out is taken. The cell's keep-out box is put where about half of the samples reach.
#[tokio::test]
async fn cold_candidates_take_the_first_sample_the_gate_lets_out() {
    use cvp_client::{Executor, ExecutorOptions};

    let bundle = random_bundle("cosmos");
    let plan = |client: &mut proto::planner_client::PlannerClient<_>, seed: u64, profile: &str| {
        let mut client = client.clone();
        let mut options = options(2, 20, seed);
        options.safety_profile = profile.into();
        async move { client.plan_once(image_request(options)).await }
    };
    // Where the samples go: the largest x of each plan, under the built-in profile.
    let probe = TestServer::start(&bundle, &[]).await;
    let mut client = probe.client().await;
    let x = cvp_safety::ActionLayout::from_names(&model_info(&mut client).await.action_layout)
        .position()
        .expect("x, y, z in the layout")[0];
    let mut reach = vec![];
    for seed in 0..16 {
        let p = plan(&mut client, seed, "").await.unwrap().into_inner();
        reach.push(
            p.actions
                .iter()
                .map(|a| a.values[x])
                .fold(f32::MIN, f32::max),
        );
    }
    probe.stop().await.unwrap();
    reach.sort_by(f32::total_cmp);
    let wall = (reach[7] + reach[8]) / 2.0;

    let dir = std::env::temp_dir().join(format!("cvp-candidates-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("half.toml");
    std::fs::write(
        &path,
        format!(
            "name = \"half\"\npolicy = \"clip\"\n\
             keep_out = [{{ name = \"wall\", min = [{wall}, -100.0, -100.0], max = [100.0, 100.0, 100.0] }}]\n"
        ),
    )
    .unwrap();
    let path = path.display().to_string();
    let server = TestServer::start(
        &bundle,
        &[
            "--safety-profile",
            &path,
            "--default-safety-profile",
            "half",
        ],
    )
    .await;
    let mut client = server.client().await;
    // A seed the gate refuses whose next one it lets out.
    let mut found = None;
    for seed in 0..16 {
        let refused = plan(&mut client, seed, "").await;
        if refused
            .as_ref()
            .is_err_and(|s| s.code() == Code::FailedPrecondition)
        {
            if let Ok(next) = plan(&mut client, seed + 1, "").await {
                found = Some((seed, next.into_inner()));
                break;
            }
        }
    }
    let (seed, next) = found.expect("a refused seed followed by an accepted one");

    let now_ns = controller_clock();
    let start = |candidates: usize| {
        let executor_client =
            cvp_client::Client::new(std::slice::from_ref(&server.url), Default::default()).unwrap();
        let options = ExecutorOptions {
            request: image_request(options(2, 20, seed)),
            cold_candidates: candidates,
            ..Default::default()
        };
        Executor::start(
            executor_client,
            options,
            now_ns.clone(),
            image_obs(png_image(48, 8, 8)),
            vec![],
        )
    };
    // One sample: the session cannot start.
    let Err(status) = start(1).await else {
        panic!("the refused seed started a session");
    };
    assert_eq!(status.code(), Code::FailedPrecondition, "{status:?}");
    // Two: the second sample's plan, bit for bit.
    let ex = start(2).await.unwrap();
    assert_eq!(
        action_bits(&ex.plan().unwrap().actions),
        action_bits(&next.actions)
    );
    assert_eq!(ex.stats().cold_plans, 1);
    server.stop().await.unwrap();
}
