//! The action safety gate end to end: a real server on a bundle whose inverse dynamics emits
//! faults on demand (`adversarial_bundle`), one profile per policy, and the thin client's own
//! gate against the same server.

use std::time::Duration;

use cvp_integration_tests::*;
use futures::StreamExt;
use proto::plan_event::Event;
use tonic::Code;

/// Fault `k` of the adversarial bundle (0: none) on the last action of a one-factor plan
/// (DiffCollage: its last frame is the goal latent, inpainted).
fn request(fault: u32, profile: &str) -> proto::PlanRequest {
    let mut goal = vec![0.0f32; 8];
    goal[7] = 100.0 * fault as f32;
    let latent = |data: Vec<f32>| proto::Observation {
        kind: Some(proto::observation::Kind::Latent(proto::Tensor {
            shape: vec![8, 1, 1],
            data,
        })),
    };
    proto::PlanRequest {
        start: Some(latent(vec![0.0; 8])),
        goal: Some(latent(goal)),
        options: Some(proto::PlanOptions {
            method: proto::Method::Diffcollage as i32,
            safety_profile: profile.into(),
            ..options(1, 4, 7)
        }),
        request_id: String::new(),
        current_pose: vec![],
        replan: None,
        clock: None,
    }
}

/// The same request, planned without guidance (its own label in the process-wide metrics that
/// `every_policy_does_what_it_says_and_the_server_keeps_serving` counts).
fn unguided(mut r: proto::PlanRequest) -> proto::PlanRequest {
    r.options.as_mut().expect("options").method = proto::Method::Unguided as i32;
    r
}

const SAFE_POSE: [f32; 8] = [0.0, 0.0, 0.15, 0.0, 0.0, 0.0, 1.0, 0.5];

fn write_profiles(dir: &std::path::Path) -> Vec<String> {
    ["reject", "clip", "annotate"]
        .iter()
        .map(|policy| {
            let path = dir.join(format!("{policy}.toml"));
            std::fs::write(
                &path,
                format!(
                    "name = \"cell-{policy}\"\npolicy = \"{policy}\"\n\
                     workspace = {{ min = [-0.4, -0.4, 0.0], max = [0.4, 0.4, 0.3] }}\n"
                ),
            )
            .unwrap();
            path.display().to_string()
        })
        .collect()
}

/// A server on the adversarial bundle whose default profile only annotates, and a scratch dir.
async fn annotating_server(tag: &str) -> (std::path::PathBuf, TestServer) {
    metrics_port(); // the exporter binds its port before any server here binds 127.0.0.1:0
    let dir = std::env::temp_dir().join(format!("cvp-safety-{tag}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let files = write_profiles(&dir);
    let args = [
        "--safety-profile",
        &files[2],
        "--default-safety-profile",
        "cell-annotate",
    ];
    (
        dir.clone(),
        TestServer::start(&adversarial_bundle(), &args).await,
    )
}

fn kinds(v: &proto::SafetyVerdict) -> Vec<proto::ViolationKind> {
    v.violations
        .iter()
        .map(|x| proto::ViolationKind::try_from(x.kind).unwrap())
        .collect()
}

#[tokio::test]
async fn every_policy_does_what_it_says_and_the_server_keeps_serving() {
    let dir = std::env::temp_dir().join(format!("cvp-safety-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let files = write_profiles(&dir);
    let metrics = format!("127.0.0.1:{}", metrics_port());
    let mut args = vec!["--metrics-listen", metrics.as_str()];
    for f in &files {
        args.extend(["--safety-profile", f.as_str()]);
    }
    args.extend(["--default-safety-profile", "cell-clip"]);
    let srv = TestServer::start(&adversarial_bundle(), &args).await;
    let mut client = srv.client().await;

    let info = model_info(&mut client).await;
    let names: Vec<&str> = info
        .safety_profiles
        .iter()
        .map(|p| p.name.as_str())
        .collect();
    assert_eq!(
        names,
        [
            "cell-reject",
            "cell-clip",
            "cell-annotate",
            "builtin-panda-half"
        ]
    );
    assert_eq!(info.default_safety_profile, "cell-clip");
    assert!(info.safety_profiles[0]
        .resolved_toml
        .contains("max_linear_velocity_m_s = 0.85"));

    // A safe plan passes every policy bit for bit.
    let mut safe = vec![];
    for profile in ["cell-reject", "cell-clip", "cell-annotate", ""] {
        let r = client
            .plan_once(request(0, profile))
            .await
            .unwrap()
            .into_inner();
        let v = r.safety.clone().unwrap();
        assert_eq!(v.outcome, proto::SafetyOutcome::Passed as i32, "{v:?}");
        assert!(r.actions.iter().all(|a| !a.clipped));
        safe.push(action_bits(&r.actions));
    }
    assert!(safe.windows(2).all(|w| w[0] == w[1]));
    assert_eq!(safe.len(), 4);

    // NaN: rejected whatever the policy, the verdict in the status details.
    for profile in ["cell-reject", "cell-clip", "cell-annotate"] {
        let s = client.plan_once(request(1, profile)).await.unwrap_err();
        assert_eq!(
            s.code(),
            Code::FailedPrecondition,
            "{profile}: {}",
            s.message()
        );
        assert!(s.message().contains("non_finite"), "{}", s.message());
        let v = cvp_safety::verdict_of(&s).expect("verdict in the details");
        assert_eq!(kinds(&v), [proto::ViolationKind::NonFinite]);
        assert_eq!(v.outcome, proto::SafetyOutcome::Rejected as i32);
    }

    // A 30 cm jump, a target outside the box, a non-unit quaternion, a sign flip.
    let faults = [
        (2, proto::ViolationKind::TranslationStep),
        (3, proto::ViolationKind::Workspace),
        (4, proto::ViolationKind::QuaternionNorm),
        (5, proto::ViolationKind::QuaternionSign),
    ];
    for (fault, kind) in faults {
        let s = client
            .plan_once(request(fault, "cell-reject"))
            .await
            .unwrap_err();
        assert_eq!(s.code(), Code::FailedPrecondition);
        assert!(kinds(&cvp_safety::verdict_of(&s).unwrap()).contains(&kind));

        let annotated = client
            .plan_once(request(fault, "cell-annotate"))
            .await
            .unwrap()
            .into_inner();
        let v = annotated.safety.clone().unwrap();
        assert_eq!(v.outcome, proto::SafetyOutcome::Annotated as i32);
        assert!(kinds(&v).contains(&kind), "{fault}: {v:?}");
        assert!(annotated.actions.iter().all(|a| !a.clipped));

        let clipped = client
            .plan_once(request(fault, "cell-clip"))
            .await
            .unwrap()
            .into_inner();
        let v = clipped.safety.clone().unwrap();
        assert_eq!(
            v.outcome,
            proto::SafetyOutcome::Clipped as i32,
            "{fault}: {v:?}"
        );
        let last = clipped.actions.len() - 1;
        assert_eq!(v.clipped_actions, [last as u32]);
        assert!(clipped.actions[last].clipped);
        // Only the faulty action changed, and it now meets the limits.
        assert_eq!(
            action_bits(&clipped.actions)[..last * 8],
            action_bits(&annotated.actions)[..last * 8]
        );
        let a = &clipped.actions[last].values;
        let before = &clipped.actions[last - 1].values;
        let step = ((a[0] - before[0]).powi(2) + (a[1] - before[1]).powi(2)).sqrt();
        assert!(step <= 0.085 && a[0].abs() <= 0.4, "{a:?}");
        let norm = a[3..7].iter().map(|q| q * q).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5 && a[6] > 0.0, "{a:?}");
    }

    // The current pose bounds the first action.
    let mut far = request(0, "cell-annotate");
    far.current_pose = vec![0.2, 0.0, 0.15, 0.0, 0.0, 0.0, 1.0, 0.5];
    let r = client.plan_once(far).await.unwrap().into_inner();
    let v = r.safety.unwrap();
    assert!(
        kinds(&v).contains(&proto::ViolationKind::StartDistance),
        "{v:?}"
    );
    assert_eq!(v.violations[0].action_index, 0);

    // Bad requests name the field.
    let s = client
        .plan_once(request(0, "no-such-cell"))
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::InvalidArgument);
    assert!(
        s.message().contains("options.safety_profile") && s.message().contains("cell-clip"),
        "{}",
        s.message()
    );
    let no_orientation = vec![0.0, 0.0, 0.15, 0.0, 0.0, 0.0, 0.0, 0.5];
    for pose in [vec![0.0; 3], vec![f32::NAN; 8], no_orientation] {
        let mut bad = request(0, "");
        bad.current_pose = pose;
        let s = client.plan_once(bad).await.unwrap_err();
        assert_eq!(s.code(), Code::InvalidArgument);
        assert!(s.message().contains("current_pose"), "{}", s.message());
    }

    // The streaming call ends with the same status.
    let mut stream = client
        .plan(request(2, "cell-reject"))
        .await
        .unwrap()
        .into_inner();
    let mut last = None;
    while let Some(e) = stream.next().await {
        match e {
            Ok(proto::PlanEvent {
                event: Some(Event::Result(_)),
            }) => panic!("a rejected plan has no result"),
            Ok(_) => {}
            Err(s) => last = Some(s),
        }
    }
    assert_eq!(last.unwrap().code(), Code::FailedPrecondition);

    // Still serving, with the default profile.
    let mut ok = request(0, "");
    ok.current_pose = SAFE_POSE.to_vec();
    let r = client.plan_once(ok).await.unwrap().into_inner();
    assert_eq!(r.safety.unwrap().profile, "cell-clip");

    // Metrics: plans by outcome, violations by kind.
    let text = scrape(metrics_port()).await;
    let value = |prefix: &str| -> f64 {
        text.lines()
            .filter(|l| l.starts_with(prefix))
            .map(|l| l.rsplit(' ').next().unwrap().parse::<f64>().unwrap())
            .sum()
    };
    assert_eq!(
        value("cvp_safety_violations_total{kind=\"non_finite\",profile=\"cell-annotate\",policy=\"annotate\"}"),
        1.0
    );
    assert_eq!(
        value("cvp_safety_plans_total{profile=\"cell-reject\",policy=\"reject\",outcome=\"rejected\"}"),
        6.0,
        "{text}"
    );
    assert_eq!(
        value("cvp_safety_plans_total{profile=\"cell-clip\",policy=\"clip\",outcome=\"clipped\"}"),
        4.0
    );
    assert_eq!(
        value("cvp_requests_total{method=\"diffcollage\",outcome=\"failed_precondition\"}"),
        8.0
    );
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn a_plan_into_a_keep_out_box_is_rejected_under_clip_and_listed_under_annotate() {
    metrics_port();
    let dir = std::env::temp_dir().join(format!("cvp-safety-keep-out-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    // A box over the whole cell (every target in it), and one far outside it (none near).
    let profiles = [
        (
            "walled-clip",
            "clip",
            "[-1.0, -1.0, -1.0]",
            "[1.0, 1.0, 1.0]",
        ),
        (
            "walled-annotate",
            "annotate",
            "[-1.0, -1.0, -1.0]",
            "[1.0, 1.0, 1.0]",
        ),
        ("far-box-clip", "clip", "[5.0, 5.0, 0.0]", "[6.0, 6.0, 0.3]"),
    ];
    let mut args = vec![];
    for (name, policy, min, max) in profiles {
        let path = dir.join(format!("{name}.toml"));
        std::fs::write(
            &path,
            format!(
                "name = \"{name}\"\npolicy = \"{policy}\"\nkeep_out_clearance_m = 0.01\n\
                 keep_out = [{{ name = \"fixture\", min = {min}, max = {max} }}]\n"
            ),
        )
        .unwrap();
        args.extend(["--safety-profile".to_string(), path.display().to_string()]);
    }
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    let srv = TestServer::start(&adversarial_bundle(), &args).await;
    let mut client = srv.client().await;
    let info = model_info(&mut client).await;
    let walled = info
        .safety_profiles
        .iter()
        .find(|p| p.name == "walled-clip");
    let toml = &walled.expect("offered").resolved_toml;
    assert!(
        toml.contains("keep_out_clearance_m = 0.01") && toml.contains("fixture"),
        "{toml}"
    );

    let s = client
        .plan_once(unguided(request(0, "walled-clip")))
        .await
        .unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition, "{}", s.message());
    assert!(
        s.message().contains("keep_out (fixture)"),
        "{}",
        s.message()
    );
    let v = cvp_safety::verdict_of(&s).expect("verdict in the details");
    let found = kinds(&v);
    assert!(found.contains(&proto::ViolationKind::KeepOut), "{v:?}");
    assert!(found.contains(&proto::ViolationKind::Unclippable), "{v:?}");

    let annotated = client
        .plan_once(unguided(request(0, "walled-annotate")))
        .await
        .unwrap()
        .into_inner();
    let v = annotated.safety.clone().unwrap();
    assert_eq!(v.outcome, proto::SafetyOutcome::Annotated as i32);
    assert!(
        kinds(&v)
            .iter()
            .all(|k| *k == proto::ViolationKind::KeepOut),
        "{v:?}"
    );
    // the first target is in it (a move deeper in would be listed too; one out of it is not)
    assert_eq!(v.violations[0].action_index, 0, "{v:?}");
    assert!(v.violations[0].value < 0.0, "inside: {v:?}");

    // Far from the box the same plan passes bit for bit.
    let clear = client
        .plan_once(unguided(request(0, "far-box-clip")))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(
        clear.safety.as_ref().unwrap().outcome,
        proto::SafetyOutcome::Passed as i32
    );
    assert_eq!(action_bits(&clear.actions), action_bits(&annotated.actions));
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn the_thin_client_gates_plans_itself() {
    // The server lets everything through (annotate); the client's own profile rejects.
    let (dir, srv) = annotating_server("client").await;
    let local = dir.join("local.toml");
    std::fs::write(
        &local,
        "name = \"controller\"\npolicy = \"reject\"\ngripper = [0.0, 1.0]\n\
         workspace = { min = [-0.4, -0.4, 0.0], max = [0.4, 0.4, 0.3] }\n",
    )
    .unwrap();
    let client = cvp_client::Client::new(
        std::slice::from_ref(&srv.url),
        cvp_client::ClientOptions {
            deadline: Duration::from_secs(60),
            ..Default::default()
        },
    )
    .unwrap();
    let profile = client.local_profile(&local).await.unwrap();
    assert_eq!(
        profile.control_rate_hz, 10.0,
        "the server's rate when the file gives none"
    );
    let client = client.with_safety(profile);
    let r = client.plan(request(0, ""), |_| {}).await.unwrap();
    assert_eq!(r.actions.len(), 3);
    let s = client.plan(request(2, ""), |_| {}).await.unwrap_err();
    assert_eq!(s.code(), Code::FailedPrecondition);
    assert!(
        s.message().contains("client safety gate"),
        "{}",
        s.message()
    );
    let v = cvp_safety::verdict_of(&s).unwrap();
    assert_eq!(v.profile, "controller");
    assert!(kinds(&v).contains(&proto::ViolationKind::TranslationStep));
    srv.stop().await.unwrap();
}

#[tokio::test]
async fn cvp_client_plan_with_a_safety_profile_refuses_to_write_unsafe_actions() {
    let (dir, srv) = annotating_server("cli").await;
    let latent = |name: &str, last: f32| {
        let path = dir.join(name);
        let mut data = vec![0.0f32; 8];
        data[7] = last;
        std::fs::write(
            &path,
            format!("{{\"shape\": [8, 1, 1], \"data\": {data:?}}}"),
        )
        .unwrap();
        path
    };
    let (start, safe_goal, jump_goal) = (
        latent("s.json", 0.0),
        latent("g0.json", 0.0),
        latent("g2.json", 200.0),
    );
    let local = dir.join("cell.toml");
    std::fs::write(
        &local,
        "name = \"controller\"\ngripper = [0.0, 1.0]\n\
         workspace = { min = [-0.4, -0.4, 0.0], max = [0.4, 0.4, 0.3] }\n",
    )
    .unwrap();
    // The server runs on this test's runtime: the client process is waited for off it.
    let run = |goal: &std::path::Path, out: &std::path::Path| {
        let mut cmd = std::process::Command::new(binary("cvp-client"));
        cmd.args([
            "--server",
            &srv.url,
            "plan",
            "--method",
            "diffcollage",
            "--factors",
            "1",
            "--steps",
            "4",
        ])
        .arg("--start")
        .arg(&start)
        .arg("--goal")
        .arg(goal)
        .arg("--out")
        .arg(out)
        .arg("--safety-profile")
        .arg(&local);
        async move {
            tokio::task::spawn_blocking(move || cmd.output().unwrap())
                .await
                .unwrap()
        }
    };
    let ok = run(&safe_goal, &dir.join("safe.json")).await;
    assert!(
        ok.status.success(),
        "{}",
        String::from_utf8_lossy(&ok.stderr)
    );
    assert!(dir.join("safe.json").is_file());
    let out = dir.join("unsafe.json");
    let refused = run(&jump_goal, &out).await;
    let stderr = String::from_utf8_lossy(&refused.stderr);
    assert_eq!(refused.status.code(), Some(3), "{stderr}");
    assert!(
        stderr.contains("client safety gate") && stderr.contains("TRANSLATION_STEP"),
        "{stderr}"
    );
    assert!(!out.exists(), "no actions written");
    srv.stop().await.unwrap();
}
