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
    let bits = |a: &[proto::Action]| -> Vec<u32> {
        a.iter()
            .flat_map(|a| a.values.iter().map(|v| v.to_bits()))
            .collect()
    };
    assert_eq!(
        bits(&warm.actions[..2]),
        bits(&cold.actions[2..4]),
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
    assert_eq!(bits(&next.actions[..1]), bits(&warm.actions[3..4]));
    // Level 1: every step, from the highest noise level.
    let full = ca
        .plan_once(replan(&cold, 1, 0, Some(1.0)))
        .await
        .unwrap()
        .into_inner();
    assert_eq!(full.denoising_steps, 20);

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
