use proptest::prelude::*;

use super::*;
use crate::geometry as g;

const LAYOUT: [&str; 8] = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"];

fn layout() -> ActionLayout {
    ActionLayout::from_names(&LAYOUT)
}

fn profile(policy: Policy) -> Profile {
    ProfileFile {
        name: Some("test-cell".into()),
        policy: Some(policy),
        ..Default::default()
    }
    .resolve(
        &CellDefaults {
            workspace: Some(Workspace {
                min: [-0.5, -0.5, 0.0],
                max: [0.5, 0.5, 0.3],
            }),
            gripper: Some([0.0, 1.0]),
            control_rate_hz: Some(10.0),
        },
        "test",
    )
    .unwrap()
}

fn action(p: [f64; 3], q: [f64; 4], grip: f64) -> Vec<f32> {
    vec![
        p[0] as f32,
        p[1] as f32,
        p[2] as f32,
        q[0] as f32,
        q[1] as f32,
        q[2] as f32,
        q[3] as f32,
        grip as f32,
    ]
}

/// A smooth trajectory well within the test profile: steps and turns of at most a third of
/// the limits, changing slowly, bouncing off the box's walls.
fn safe_plan(seed: &[(f64, f64, f64, f64)]) -> Vec<Vec<f32>> {
    let mut p = [0.0, 0.0, 0.15];
    let mut q = [0.0, 0.0, 0.0, 1.0];
    let mut v = [0.0; 3];
    let mut w = [0.0; 3];
    seed.iter()
        .map(|&(a, b, c, grip)| {
            // |Δv| <= 0.01 m and |v| <= 0.03 m per step (limits 0.065 and 0.085)
            v = [v[0] + 0.01 * a, v[1] + 0.01 * b, v[2] + 0.005 * c];
            let n = g::norm(v);
            if n > 0.03 {
                v = g::scale(v, 0.03 / n);
            }
            for i in 0..3 {
                let (lo, hi) = ([-0.45, -0.45, 0.05][i], [0.45, 0.45, 0.25][i]);
                if p[i] + v[i] < lo || p[i] + v[i] > hi {
                    v[i] = 0.0;
                }
            }
            p = g::add(p, v);
            w = [w[0] + 0.01 * b, w[1] + 0.01 * c, w[2] + 0.01 * a];
            let n = g::norm(w);
            if n > 0.04 {
                w = g::scale(w, 0.04 / n);
            }
            q = g::rotate(q, w);
            action(p, q, 0.5 + 0.4 * grip)
        })
        .collect()
}

fn unit() -> impl Strategy<Value = f64> {
    -1.0f64..1.0
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(256))]

    #[test]
    fn a_plan_within_the_limits_passes_bit_for_bit(
        seed in prop::collection::vec((unit(), unit(), unit(), unit()), 1..80),
        policy in prop::sample::select(vec![Policy::Reject, Policy::Clip, Policy::Annotate]),
    ) {
        let plan = safe_plan(&seed);
        let mut gated = plan.clone();
        let verdict = gate(&profile(policy), &layout(), None, &mut gated);
        prop_assert_eq!(verdict.outcome, Outcome::Passed, "{}", verdict.summary());
        let bits = |p: &Vec<Vec<f32>>| p.iter().flatten().map(|x| x.to_bits()).collect::<Vec<_>>();
        prop_assert_eq!(bits(&gated), bits(&plan));
    }

    #[test]
    fn any_clipped_plan_meets_every_limit(
        seed in prop::collection::vec((unit(), unit(), unit(), unit()), 2..60),
        faults in prop::collection::vec((0usize..60, 0u8..6, unit(), unit()), 0..8),
        current in prop::option::of((unit(), unit())),
    ) {
        let mut plan = safe_plan(&seed);
        for (k, kind, a, b) in faults {
            let Some(act) = plan.get_mut(k) else { continue };
            match kind {
                0 => { act[0] += (0.4 * a) as f32; act[1] += (0.4 * b) as f32 } // jump
                1 => act[0] = (0.8 * a.signum() + 0.1 * b) as f32,               // outside the box
                2 => for c in &mut act[3..7] { *c *= (1.0 + a.abs()) as f32 },   // non-unit quaternion
                3 => for c in &mut act[3..7] { *c = -*c },                       // sign flip
                4 => { act[3] += (0.5 * a) as f32; act[6] -= (0.3 * b.abs()) as f32 } // twist
                _ => act[7] = (1.0 + a.abs()) as f32,                            // gripper
            }
        }
        let current = current.map(|(a, b)| action([0.3 * a, 0.3 * b, 0.15], [0.0, 0.0, 0.0, 1.0], 0.5));
        let p = profile(Policy::Clip);
        let mut clipped = plan.clone();
        if let Ok(changed) = clip(&p, &layout(), current.as_deref(), &mut clipped) {
            let left = check(&p, &layout(), current.as_deref(), &clipped);
            prop_assert!(left.is_empty(), "after clipping: {:?}", left);
            for k in 0..plan.len() {
                let same = plan[k].iter().zip(&clipped[k]).all(|(a, b)| a.to_bits() == b.to_bits());
                prop_assert_eq!(same, !changed.contains(&k), "action {} marked wrongly", k);
            }
        }
    }
}

#[test]
fn clipping_almost_always_succeeds_and_keeps_the_trajectory_continuous() {
    // A deterministic sweep of jumps (a 30 cm jump, then back): every plan clips, and no step
    // of the clipped plan is longer than the limit.
    let p = profile(Policy::Clip);
    let mut ok = 0;
    for s in 0..200 {
        let seed: Vec<_> = (0..40)
            .map(|k| {
                let x = ((s * 31 + k * 17) % 97) as f64 / 48.5 - 1.0;
                (x, -x * 0.5, 0.3 * x, x)
            })
            .collect();
        let mut plan = safe_plan(&seed);
        plan[10][0] += 0.3;
        plan[20][1] -= 0.3;
        let mut gated = plan.clone();
        let v = gate(&p, &layout(), None, &mut gated);
        if v.outcome == Outcome::Clipped {
            ok += 1;
            assert!(
                v.clipped.contains(&10)
                    && v.violations
                        .iter()
                        .any(|x| x.kind == ViolationKind::TranslationStep)
            );
            for w in gated.windows(2) {
                let d = g::norm([0, 1, 2].map(|i| (w[1][i] - w[0][i]) as f64));
                assert!(d <= p.max_translation_step_m, "{d}");
            }
        }
    }
    assert_eq!(ok, 200, "every plan with two jumps clips");
}

#[test]
fn nan_is_rejected_whatever_the_policy() {
    for policy in [Policy::Reject, Policy::Clip, Policy::Annotate] {
        let mut plan = safe_plan(&[(0.1, 0.2, 0.3, 0.4); 5]);
        plan[3][1] = f32::NAN;
        let before = plan.clone();
        let v = gate(&profile(policy), &layout(), None, &mut plan);
        assert_eq!(v.outcome, Outcome::Rejected);
        assert_eq!(v.violations[0].kind, ViolationKind::NonFinite);
        assert_eq!(
            (v.violations[0].action, v.violations[0].component.as_str()),
            (3, "y")
        );
        assert_eq!(
            format!("{plan:?}"),
            format!("{before:?}"),
            "a rejected plan is not changed"
        );
    }
}

#[test]
fn each_policy_does_what_it_says() {
    let mut plan = safe_plan(&[(0.1, 0.2, 0.3, 0.4); 6]);
    plan[4][0] = 0.9; // outside the box and a long step
    let mut annotated = plan.clone();
    let v = gate(&profile(Policy::Annotate), &layout(), None, &mut annotated);
    assert_eq!(v.outcome, Outcome::Annotated);
    assert!(v
        .violations
        .iter()
        .any(|x| x.kind == ViolationKind::Workspace && x.action == 4 && x.limit == 0.5));
    assert_eq!(format!("{annotated:?}"), format!("{plan:?}"));
    let mut rejected = plan.clone();
    let v = gate(&profile(Policy::Reject), &layout(), None, &mut rejected);
    assert_eq!(v.outcome, Outcome::Rejected);
    assert!(v.summary().contains("workspace"), "{}", v.summary());
    let mut clipped = plan.clone();
    let v = gate(&profile(Policy::Clip), &layout(), None, &mut clipped);
    assert_eq!(v.outcome, Outcome::Clipped);
    assert!(clipped[4][0] <= 0.5 && v.clipped.contains(&4));
    // the status a rejection becomes carries the verdict
    let status = rejection_status(
        "server",
        &gate(&profile(Policy::Reject), &layout(), None, &mut plan.clone()),
    );
    assert_eq!(status.code(), tonic::Code::FailedPrecondition);
    let back = verdict_of(&status).expect("verdict in the details");
    assert_eq!(back.outcome, cvp_proto::v1::SafetyOutcome::Rejected as i32);
    assert!(!back.violations.is_empty());
}

#[test]
fn quaternions_are_normalised_and_their_sign_kept_continuous() {
    let mut plan = safe_plan(&[(0.0, 0.0, 0.0, 0.0); 4]);
    for c in &mut plan[2][3..7] {
        *c = -*c;
    }
    for c in &mut plan[3][3..7] {
        *c *= 1.5;
    }
    let v = gate(&profile(Policy::Clip), &layout(), None, &mut plan);
    assert_eq!(v.outcome, Outcome::Clipped, "{}", v.summary());
    let kinds: Vec<_> = v.violations.iter().map(|x| x.kind).collect();
    assert!(
        kinds.contains(&ViolationKind::QuaternionSign)
            && kinds.contains(&ViolationKind::QuaternionNorm)
    );
    let q = |k: usize| [3, 4, 5, 6].map(|i| plan[k][i] as f64);
    assert!(g::quat_dot(q(1), q(2)) > 0.0 && g::quat_dot(q(2), q(3)) > 0.0);
    assert!((g::quat_norm(q(3)) - 1.0).abs() < 1e-6);
}

#[test]
fn the_current_pose_bounds_the_first_action() {
    let plan = vec![action([0.2, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0], 0.5)];
    let current = action([0.0, 0.0, 0.1], [0.0, 0.0, 0.0, 1.0], 0.5);
    let found = check(&profile(Policy::Reject), &layout(), Some(&current), &plan);
    assert!(found
        .iter()
        .any(|v| v.kind == ViolationKind::StartDistance && (v.value - 0.2).abs() < 1e-6));
    let mut clipped = plan.clone();
    clip(
        &profile(Policy::Clip),
        &layout(),
        Some(&current),
        &mut clipped,
    )
    .unwrap();
    assert!((clipped[0][0] as f64) <= 0.05 && clipped[0][0] > 0.049);
    // without it, the first action is only checked against the box
    assert!(check(&profile(Policy::Reject), &layout(), None, &plan).is_empty());
}

#[test]
fn a_replans_frozen_prefix_is_kept_and_the_rest_judged_from_its_end() {
    let mut plan = safe_plan(&[(0.2, 0.1, 0.0, 0.3); 8]);
    plan[4][1] += 0.3; // after the prefix: clipped
    let before = plan.clone();
    // The robot was pushed: the prefix (already running) is not judged from the current pose.
    let far = action([0.4, 0.4, 0.1], [0.0, 0.0, 0.0, 1.0], 0.5);
    let v = gate_after_prefix(&profile(Policy::Clip), &layout(), Some(&far), &mut plan, 3);
    assert_eq!(v.outcome, Outcome::Clipped, "{}", v.summary());
    assert_eq!(format!("{:?}", &plan[..3]), format!("{:?}", &before[..3]));
    assert!(
        v.violations
            .iter()
            .all(|x| x.action >= 3 && x.kind != ViolationKind::StartDistance),
        "{}",
        v.summary()
    );
    assert!(v.clipped.contains(&4));
    assert!(check(&profile(Policy::Reject), &layout(), None, &plan[2..]).is_empty());
}

#[test]
fn the_acceleration_at_a_hand_over_counts_the_frozen_prefixs_last_step() {
    // Frozen: three actions moving +5 cm a step. The first new one turns back by 5 cm: each step
    // is within the 8.5 cm limit, but the change of velocity (10 cm a step) is beyond the
    // acceleration limit (6.5 cm a step). Judged from the prefix's last position alone it would
    // pass, and the next replan, whose frozen prefix holds these actions, would be refused.
    let q = [0.0, 0.0, 0.0, 1.0];
    let xs = [0.0, 0.05, 0.10, 0.05, 0.0, -0.05];
    let plan: Vec<Vec<f32>> = xs.iter().map(|&x| action([x, 0.0, 0.15], q, 0.5)).collect();
    let mut rejected = plan.clone();
    let v = gate_after_prefix(&profile(Policy::Reject), &layout(), None, &mut rejected, 3);
    assert_eq!(v.outcome, Outcome::Rejected, "{}", v.summary());
    assert!(
        v.violations
            .iter()
            .any(|x| x.action == 3 && x.kind == ViolationKind::LinearAcceleration),
        "{}",
        v.summary()
    );
    let mut clipped = plan.clone();
    let v = gate_after_prefix(&profile(Policy::Clip), &layout(), None, &mut clipped, 3);
    assert_eq!(v.outcome, Outcome::Clipped, "{}", v.summary());
    assert_eq!(format!("{:?}", &clipped[..3]), format!("{:?}", &plan[..3]));
    // What it hands out passes as the next frozen prefix, steps into it included.
    assert!(check(&profile(Policy::Reject), &layout(), None, &clipped[1..]).is_empty());
}

#[test]
fn a_frozen_prefix_that_breaks_a_limit_is_never_changed_and_rejects_the_plan() {
    // A client's "previous plan" whose frozen actions leave the box and jump (its id can be
    // recomputed by anyone): judged like any action, but it cannot be clipped.
    let mut plan = safe_plan(&[(0.2, 0.1, 0.0, 0.3); 8]);
    plan[1][0] = 3.0;
    let before = plan.clone();
    for (policy, outcome) in [
        (Policy::Clip, Outcome::Rejected),
        (Policy::Reject, Outcome::Rejected),
        (Policy::Annotate, Outcome::Annotated),
    ] {
        let mut p = plan.clone();
        let v = gate_after_prefix(&profile(policy), &layout(), None, &mut p, 3);
        assert_eq!(v.outcome, outcome, "{policy:?}: {}", v.summary());
        assert_eq!(format!("{:?}", &p[..3]), format!("{:?}", &before[..3]));
        let kinds: Vec<_> = v
            .violations
            .iter()
            .filter(|x| x.action == 1)
            .map(|x| x.kind)
            .collect();
        assert!(kinds.contains(&ViolationKind::Workspace), "{}", v.summary());
        assert!(
            kinds.contains(&ViolationKind::TranslationStep),
            "{}",
            v.summary()
        );
        assert_eq!(
            kinds.contains(&ViolationKind::Unclippable),
            policy == Policy::Clip,
            "{}",
            v.summary()
        );
    }
    // NaN or a malformed frozen action rejects whatever the policy.
    for bad in [vec![f32::NAN; 8], vec![0.0; 7]] {
        let mut p = plan.clone();
        p[1] = bad;
        let v = gate_after_prefix(&profile(Policy::Annotate), &layout(), None, &mut p, 3);
        assert_eq!(v.outcome, Outcome::Rejected, "{}", v.summary());
    }
}

#[test]
fn a_layout_without_a_group_leaves_it_unchecked() {
    let l = ActionLayout::from_names(&["x", "y", "z", "gripper"]);
    assert_eq!(l.unchecked(), vec!["orientation (qx, qy, qz, qw)"]);
    let plan = vec![vec![0.0, 0.0, 0.1, 0.5], vec![0.0, 0.0, 0.1, 2.0]];
    let found = check(&profile(Policy::Reject), &l, None, &plan);
    assert_eq!(found.len(), 1);
    assert_eq!(found[0].kind, ViolationKind::GripperRange);
    let short = vec![vec![0.0, 0.0]];
    assert_eq!(
        check(&profile(Policy::Reject), &l, None, &short)[0].kind,
        ViolationKind::Malformed
    );
}

/// The test profile with one wall (x in [-0.175, -0.145], y >= 0.09, as the demo cell's left
/// wall above its gap) and the demo's 3 cm clearance.
fn walled(policy: Policy) -> Profile {
    Profile {
        keep_out_clearance_m: 0.03,
        keep_out: vec![crate::KeepOut {
            name: Some("left wall".into()),
            min: [-0.175, 0.09, 0.0],
            max: [-0.145, 0.5, 0.3],
        }],
        ..profile(policy)
    }
}

/// A straight line of `n` targets from `a` to `b` (xy; z 0.05), open gripper.
fn line(a: [f64; 2], b: [f64; 2], n: usize) -> Vec<Vec<f32>> {
    (0..n)
        .map(|k| {
            let t = k as f64 / (n - 1) as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]), 0.05];
            action(p, [0.0, 0.0, 0.0, 1.0], 1.0)
        })
        .collect()
}

#[test]
fn a_move_through_a_keep_out_box_is_never_clipped() {
    // From behind the wall straight through it: each target 5 cm apart, within every other limit.
    let through = line([-0.3, 0.2], [0.0, 0.2], 7);
    for (policy, outcome) in [
        (Policy::Clip, Outcome::Rejected),
        (Policy::Reject, Outcome::Rejected),
        (Policy::Annotate, Outcome::Annotated),
    ] {
        let mut p = through.clone();
        let v = gate(&walled(policy), &layout(), None, &mut p);
        assert_eq!(v.outcome, outcome, "{policy:?}: {}", v.summary());
        let first = v
            .violations
            .iter()
            .find(|x| x.kind == ViolationKind::KeepOut);
        let first = first.unwrap_or_else(|| panic!("{}", v.summary()));
        // action 2 (x = -0.2) is the first within the margin: 2.5 cm from the wall
        assert_eq!((first.action, first.component.as_str()), (2, "left wall"));
        assert!(
            (first.value - 0.025).abs() < 1e-6 && first.limit == 0.03,
            "{first:?}"
        );
        assert_eq!(format!("{p:?}"), format!("{through:?}"), "never changed");
    }
    // Through the gap below it (y = 0.05: 4 cm from the wall's end), it passes bit for bit.
    let gap = line([-0.3, 0.05], [0.0, 0.05], 7);
    let mut p = gap.clone();
    let v = gate(&walled(Policy::Clip), &layout(), None, &mut p);
    assert_eq!(v.outcome, Outcome::Passed, "{}", v.summary());
    // A jump the clip would shorten, into the margin: the clipped target is judged again.
    let mut jump = line([-0.3, 0.2], [-0.3, 0.2], 3);
    jump[2][0] = -0.1;
    let v = gate(&walled(Policy::Clip), &layout(), None, &mut jump);
    assert_eq!(v.outcome, Outcome::Rejected, "{}", v.summary());
}

#[test]
fn a_robot_inside_a_margin_may_leave_it_but_not_go_deeper() {
    // The current pose 2 cm from the wall (inside the 3 cm margin), e.g. after a push.
    let current = action([-0.195, 0.2, 0.05], [0.0, 0.0, 0.0, 1.0], 1.0);
    // Away from the wall it passes; a first step closer to it (1 cm from it) is a violation.
    for (first_x, expected) in [(-0.22, vec![]), (-0.185, vec![(0, ViolationKind::KeepOut)])] {
        let mut plan = line([first_x, 0.2], [-0.3, 0.2], 4);
        let v = gate(
            &walled(Policy::Reject),
            &layout(),
            Some(&current),
            &mut plan,
        );
        let kinds: Vec<_> = v.violations.iter().map(|x| (x.action, x.kind)).collect();
        assert_eq!(kinds, expected, "{}", v.summary());
    }
    // A frozen prefix into the wall rejects the replan, whatever comes after it.
    let mut replan = line([-0.3, 0.2], [-0.19, 0.2], 3);
    replan.extend(line([-0.19, 0.05], [0.0, 0.05], 4));
    let v = gate_after_prefix(&walled(Policy::Clip), &layout(), None, &mut replan, 3);
    assert_eq!(v.outcome, Outcome::Rejected, "{}", v.summary());
    assert!(v
        .violations
        .iter()
        .any(|x| x.kind == ViolationKind::KeepOut && x.action == 2));
}

#[test]
fn a_hold_beside_a_wall_moves_out_to_the_clearance_and_margin() {
    let p = walled(Policy::Clip); // clearance 3 cm, workspace ±0.5
                                  // 4.5 cm right of the wall's face (x = -0.145): pushed straight away to 3 + 2.5 cm.
    let q = hold_clear(&p, [-0.10, 0.2, 0.05], 0.025);
    assert!(
        (q[0] - (-0.145 + 0.055)).abs() < 1e-12 && q[1] == 0.2 && q[2] == 0.05,
        "{q:?}"
    );
    // Beside the wall's end (y = 0.09): away from its nearest point, to the same distance.
    let q = hold_clear(&p, [-0.16, 0.05, 0.05], 0.025);
    let near = [-0.16, 0.09, 0.05];
    assert!(
        (g::norm(g::sub(q, near)) - 0.055).abs() < 1e-9 && q[0] == -0.16,
        "{q:?}"
    );
    // Clear of the wall and well inside the workspace: held exactly where it is.
    let at = [0.1, -0.2, 0.05];
    assert_eq!(hold_clear(&p, at, 0.025), at);
    // Near the workspace's edge: inside it by the margin.
    let q = hold_clear(&p, [0.49, -0.2, 0.05], 0.025);
    assert!((q[0] - 0.475).abs() < 1e-12, "{q:?}");
    // Never farther than one step, however deep the margin.
    let q = hold_clear(&p, [-0.10, 0.2, 0.05], 0.5);
    assert!(
        (g::norm(g::sub(q, [-0.10, 0.2, 0.05])) - p.max_translation_step_m).abs() < 1e-9,
        "{q:?}"
    );
    // Margin 0 beyond a point already at the clearance: unchanged.
    let at = [-0.145 + 0.03, 0.2, 0.05];
    assert_eq!(hold_clear(&p, at, 0.0), at);
}
