//! The gate: `check` lists what a plan breaks, `clip` projects it onto the limits, `gate` applies
//! a profile's policy. Actions are absolute end-effector targets in the bundle's layout; limits
//! between consecutive targets are taken at the profile's control rate (dt = 1 / rate):
//! step d_k = p_k - p_{k-1}, velocity |d_k| / dt, acceleration |d_k - d_{k-1}| / dt²; rotations
//! the same on ω_k = log(q_{k-1}* ⊗ q_k). With a current pose, it is p_{-1} (the first target is
//! one step from it, and at most `max_start_distance_m` away).

use crate::geometry::{self as g, ConvexSet, Quat, V3};
use crate::profile::{Policy, Profile};

/// Where the gate finds position, orientation and gripper in an action; groups the layout
/// lacks are not checked (`unchecked`).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ActionLayout {
    names: Vec<String>,
    position: Option<[usize; 3]>,
    quaternion: Option<[usize; 4]>,
    gripper: Option<usize>,
}

impl ActionLayout {
    /// From the bundle's `action_layout` names: `x y z`, `qx qy qz qw`, `gripper`.
    pub fn from_names<S: AsRef<str>>(names: &[S]) -> Self {
        let names: Vec<String> = names.iter().map(|s| s.as_ref().to_string()).collect();
        let find = |n: &str| names.iter().position(|x| x == n);
        let all = |ns: &[&str]| ns.iter().map(|n| find(n)).collect::<Option<Vec<_>>>();
        Self {
            position: all(&["x", "y", "z"]).map(|v| [v[0], v[1], v[2]]),
            quaternion: all(&["qx", "qy", "qz", "qw"]).map(|v| [v[0], v[1], v[2], v[3]]),
            gripper: find("gripper"),
            names,
        }
    }

    /// Indices of `x`, `y`, `z`, when the layout has all three.
    pub fn position(&self) -> Option<[usize; 3]> {
        self.position
    }

    /// Index of `gripper`, when the layout has it.
    pub fn gripper(&self) -> Option<usize> {
        self.gripper
    }

    /// Indices of `qx`, `qy`, `qz`, `qw`, when the layout has all four.
    pub fn quaternion(&self) -> Option<[usize; 4]> {
        self.quaternion
    }

    pub fn dim(&self) -> usize {
        self.names.len()
    }

    /// The groups of limits this layout cannot be checked against.
    pub fn unchecked(&self) -> Vec<&'static str> {
        let mut out = vec![];
        if self.position.is_none() {
            out.push("position (x, y, z)");
        }
        if self.quaternion.is_none() {
            out.push("orientation (qx, qy, qz, qw)");
        }
        if self.gripper.is_none() {
            out.push("gripper");
        }
        out
    }
}

/// A quaternion of a smaller norm has no orientation to normalise to.
pub const MIN_QUATERNION_NORM: f64 = 1e-6;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum ViolationKind {
    /// NaN or Inf: always a rejection.
    NonFinite,
    /// Not the layout's number of values: always a rejection.
    Malformed,
    Workspace,
    TranslationStep,
    LinearVelocity,
    LinearAcceleration,
    RotationStep,
    AngularVelocity,
    AngularAcceleration,
    GripperRange,
    QuaternionNorm,
    /// q_k · q_{k-1} < 0: the same rotation, but an interpolating controller would swing.
    QuaternionSign,
    StartDistance,
    /// A target, or the move to it, within `keep_out_clearance_m` of a keep-out box (value: the
    /// least distance, negative inside the box; limit: the clearance); never clipped.
    KeepOut,
    /// `clip` found no action within every limit here (e.g. too fast to stop before a wall).
    Unclippable,
}

impl ViolationKind {
    pub const ALL: [ViolationKind; 15] = [
        Self::NonFinite,
        Self::Malformed,
        Self::Workspace,
        Self::TranslationStep,
        Self::LinearVelocity,
        Self::LinearAcceleration,
        Self::RotationStep,
        Self::AngularVelocity,
        Self::AngularAcceleration,
        Self::GripperRange,
        Self::QuaternionNorm,
        Self::QuaternionSign,
        Self::StartDistance,
        Self::KeepOut,
        Self::Unclippable,
    ];

    /// The metric label (snake_case).
    pub fn label(self) -> &'static str {
        match self {
            Self::NonFinite => "non_finite",
            Self::Malformed => "malformed",
            Self::Workspace => "workspace",
            Self::TranslationStep => "translation_step",
            Self::LinearVelocity => "linear_velocity",
            Self::LinearAcceleration => "linear_acceleration",
            Self::RotationStep => "rotation_step",
            Self::AngularVelocity => "angular_velocity",
            Self::AngularAcceleration => "angular_acceleration",
            Self::GripperRange => "gripper_range",
            Self::QuaternionNorm => "quaternion_norm",
            Self::QuaternionSign => "quaternion_sign",
            Self::StartDistance => "start_distance",
            Self::KeepOut => "keep_out",
            Self::Unclippable => "unclippable",
        }
    }

    pub fn unit(self) -> &'static str {
        match self {
            Self::Workspace | Self::TranslationStep | Self::StartDistance | Self::KeepOut => "m",
            Self::LinearVelocity => "m/s",
            Self::LinearAcceleration => "m/s²",
            Self::RotationStep => "rad",
            Self::AngularVelocity => "rad/s",
            Self::AngularAcceleration => "rad/s²",
            _ => "",
        }
    }

    fn always_rejected(self) -> bool {
        matches!(self, Self::NonFinite | Self::Malformed)
    }
}

/// One broken limit: action `action` (0-based), the value found and the limit it breaks.
#[derive(Debug, Clone, PartialEq)]
pub struct Violation {
    pub action: usize,
    pub kind: ViolationKind,
    /// The action component (`x`, `gripper`, `qw`...) or group (`position`, `quaternion`).
    pub component: String,
    pub value: f64,
    pub limit: f64,
}

impl std::fmt::Display for Violation {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let u = self.kind.unit();
        write!(
            f,
            "action {} {} ({}): {:.4}{u} beyond limit {:.4}{u}",
            self.action,
            self.kind.label(),
            self.component,
            self.value,
            self.limit
        )
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Passed,
    Annotated,
    Clipped,
    Rejected,
}

impl Outcome {
    pub fn label(self) -> &'static str {
        match self {
            Outcome::Passed => "passed",
            Outcome::Annotated => "annotated",
            Outcome::Clipped => "clipped",
            Outcome::Rejected => "rejected",
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub struct Verdict {
    pub profile: String,
    pub policy: Policy,
    pub outcome: Outcome,
    /// What the plan as made broke (before any clipping).
    pub violations: Vec<Violation>,
    /// Indices of the actions `clip` changed.
    pub clipped: Vec<usize>,
}

impl Verdict {
    /// "profile 'x' (policy reject): 2 violations: action 3 ...; action 4 ..." (the first 8).
    pub fn summary(&self) -> String {
        let shown: Vec<String> = self
            .violations
            .iter()
            .take(8)
            .map(|v| v.to_string())
            .collect();
        let more = self.violations.len().saturating_sub(shown.len());
        format!(
            "safety profile '{}' (policy {}): {} violation{}: {}{}",
            self.profile,
            self.policy.label(),
            self.violations.len(),
            if self.violations.len() == 1 { "" } else { "s" },
            shown.join("; "),
            if more > 0 {
                format!("; and {more} more")
            } else {
                String::new()
            }
        )
    }
}

/// The last target, as the next one is judged against.
#[derive(Debug, Clone, Copy, Default)]
struct Previous {
    position: Option<V3>,
    step: Option<V3>,
    /// Normalised, with the action's own sign.
    quaternion: Option<Quat>,
    omega: Option<V3>,
}

impl Previous {
    fn of_current(layout: &ActionLayout, current: Option<&[f32]>) -> Self {
        let Some(c) =
            current.filter(|c| c.len() == layout.dim() && c.iter().all(|x| x.is_finite()))
        else {
            return Self::default();
        };
        Self {
            position: layout.position.map(|i| i.map(|i| c[i] as f64)),
            quaternion: layout
                .quaternion
                .map(|i| i.map(|i| c[i] as f64))
                .filter(|q| g::quat_norm(*q) > MIN_QUATERNION_NORM)
                .map(g::normalized),
            ..Self::default()
        }
    }
}

/// What one action breaks, given the previous target; and the state it leaves.
fn check_action(
    p: &Profile,
    layout: &ActionLayout,
    k: usize,
    action: &[f32],
    prev: &Previous,
    first_from_current: bool,
    out: &mut Vec<Violation>,
) -> Previous {
    let push = |out: &mut Vec<Violation>, kind, component: &str, value: f64, limit: f64| {
        out.push(Violation {
            action: k,
            kind,
            component: component.into(),
            value,
            limit,
        })
    };
    if action.len() != layout.dim() {
        push(
            out,
            ViolationKind::Malformed,
            "action",
            action.len() as f64,
            layout.dim() as f64,
        );
        return Previous::default();
    }
    if let Some(i) = action.iter().position(|x| !x.is_finite()) {
        push(
            out,
            ViolationKind::NonFinite,
            &layout.names[i],
            action[i] as f64,
            0.0,
        );
        return Previous::default();
    }
    let dt = p.dt();
    let mut next = Previous::default();
    if let Some(idx) = layout.position {
        let pos = idx.map(|i| action[i] as f64);
        for (axis, &i) in idx.iter().enumerate() {
            let (lo, hi) = (p.workspace.min[axis], p.workspace.max[axis]);
            if pos[axis] < lo {
                push(
                    out,
                    ViolationKind::Workspace,
                    &layout.names[i],
                    pos[axis],
                    lo,
                );
            } else if pos[axis] > hi {
                push(
                    out,
                    ViolationKind::Workspace,
                    &layout.names[i],
                    pos[axis],
                    hi,
                );
            }
        }
        check_keep_out(p, prev.position, pos, |zone, value| {
            push(
                out,
                ViolationKind::KeepOut,
                zone,
                value,
                p.keep_out_clearance_m,
            )
        });
        if let Some(before) = prev.position {
            let d = g::sub(pos, before);
            use ViolationKind as K;
            let limits = [
                (K::TranslationStep, p.max_translation_step_m),
                (K::LinearVelocity, p.max_linear_velocity_m_s),
                (K::LinearAcceleration, p.max_linear_acceleration_m_s2),
            ];
            check_motion(out, k, "position", d, prev.step, dt, limits);
            if first_from_current && g::norm(d) > p.max_start_distance_m {
                push(
                    out,
                    K::StartDistance,
                    "position",
                    g::norm(d),
                    p.max_start_distance_m,
                );
            }
            next.step = Some(d);
        }
        next.position = Some(pos);
    }
    if let Some(idx) = layout.quaternion {
        let q = idx.map(|i| action[i] as f64);
        let n = g::quat_norm(q);
        if (n - 1.0).abs() > p.quaternion_norm_tolerance {
            push(
                out,
                ViolationKind::QuaternionNorm,
                "quaternion",
                n,
                p.quaternion_norm_tolerance,
            );
        }
        if n > MIN_QUATERNION_NORM {
            let qn = g::normalized(q);
            if let Some(before) = prev.quaternion {
                if g::quat_dot(qn, before) < 0.0 {
                    push(
                        out,
                        ViolationKind::QuaternionSign,
                        "quaternion",
                        g::quat_dot(qn, before),
                        0.0,
                    );
                }
                let w = g::rotation_between(before, qn);
                use ViolationKind as K;
                let limits = [
                    (K::RotationStep, p.max_rotation_step_rad),
                    (K::AngularVelocity, p.max_angular_velocity_rad_s),
                    (K::AngularAcceleration, p.max_angular_acceleration_rad_s2),
                ];
                check_motion(out, k, "quaternion", w, prev.omega, dt, limits);
                next.omega = Some(w);
            }
            next.quaternion = Some(qn);
        }
    }
    if let Some(i) = layout.gripper {
        let v = action[i] as f64;
        if v < p.gripper[0] {
            push(out, ViolationKind::GripperRange, "gripper", v, p.gripper[0]);
        } else if v > p.gripper[1] {
            push(out, ViolationKind::GripperRange, "gripper", v, p.gripper[1]);
        }
    }
    next
}

/// The keep-out boxes that the move from `from` (unknown: the target alone) to `to` comes
/// within the clearance of: `found(zone, least signed distance)`. A move that starts inside a
/// box's margin (or the box) may leave it or slide along it but not go deeper, so a robot that
/// ended up there can get out.
fn check_keep_out(p: &Profile, from: Option<V3>, to: V3, mut found: impl FnMut(&str, f64)) {
    for zone in &p.keep_out {
        let (start, least) = match from {
            Some(a) => (
                g::box_distance(a, zone.min, zone.max),
                g::segment_box_distance(a, to, zone.min, zone.max),
            ),
            None => (f64::INFINITY, g::box_distance(to, zone.min, zone.max)),
        };
        if least < start - 1e-9 && least < p.keep_out_clearance_m {
            found(zone.name.as_deref().unwrap_or("keep_out"), least);
        }
    }
}

/// The step, velocity and acceleration limits of one motion `d` (a translation, or a rotation
/// vector) after the previous one, `before`.
fn check_motion(
    out: &mut Vec<Violation>,
    action: usize,
    component: &str,
    d: V3,
    before: Option<V3>,
    dt: f64,
    [step, velocity, acceleration]: [(ViolationKind, f64); 3],
) {
    let n = g::norm(d);
    let mut found = vec![(step, n), (velocity, n / dt)];
    if let Some(b) = before {
        found.push((acceleration, g::norm(g::sub(d, b)) / (dt * dt)));
    }
    for ((kind, limit), value) in found {
        if value > limit {
            out.push(Violation {
                action,
                kind,
                component: component.into(),
                value,
                limit,
            });
        }
    }
}

/// Every limit `actions` break under `profile`, in action order.
pub fn check(
    profile: &Profile,
    layout: &ActionLayout,
    current: Option<&[f32]>,
    actions: &[Vec<f32>],
) -> Vec<Violation> {
    check_from(
        profile,
        layout,
        Previous::of_current(layout, current),
        true,
        actions,
    )
    .0
}

/// `check` after `prev`; `start_limit`: whether the first action is bounded by the start
/// distance (from a current pose; not at a replan's hand-over). Also returns the state after the
/// last action (its position, step, orientation and angular velocity).
fn check_from(
    profile: &Profile,
    layout: &ActionLayout,
    mut prev: Previous,
    start_limit: bool,
    actions: &[Vec<f32>],
) -> (Vec<Violation>, Previous) {
    let mut out = vec![];
    let from_current = start_limit && prev.position.is_some();
    for (k, a) in actions.iter().enumerate() {
        prev = check_action(
            profile,
            layout,
            k,
            a,
            &prev,
            k == 0 && from_current,
            &mut out,
        );
    }
    (out, prev)
}

/// Clipping aims this much inside every limit, so that rounding to f32 stays within it.
fn tighten(limit: f64) -> f64 {
    limit * (1.0 - 1e-5) - 1e-6
}

/// A step's limits as convex sets (tightened): |d| <= `radius` (step and velocity), and, after a
/// previous step, |d - previous| <= `accel_radius` (acceleration).
fn step_sets(radius: f64, accel_radius: f64, previous: Option<[f64; 3]>) -> Vec<ConvexSet> {
    let mut sets = vec![ConvexSet::Ball {
        centre: [0.0; 3],
        radius: tighten(radius),
    }];
    if let Some(centre) = previous {
        sets.push(ConvexSet::Ball {
            centre,
            radius: tighten(accel_radius),
        });
    }
    sets
}

/// `v` as the nearest f32 within `[lo, hi]` (both as f64).
fn f32_within(v: f64, lo: f64, hi: f64) -> f32 {
    let mut x = v.clamp(lo, hi) as f32;
    if (x as f64) > hi {
        x = f32::from_bits(if x > 0.0 {
            x.to_bits() - 1
        } else {
            x.to_bits() + 1
        });
    }
    if (x as f64) < lo {
        x = f32::from_bits(if x > 0.0 {
            x.to_bits() + 1
        } else {
            x.to_bits() - 1
        });
    }
    x
}

/// `actions` projected onto the limits, from the first to the last: an action that breaks none
/// (given the already clipped ones before it) is kept bit for bit; otherwise only the groups at
/// fault are moved, to the nearest target within every limit (position: the step ball, the
/// acceleration ball around the last step and the workspace; rotation likewise; gripper
/// clamped; quaternion normalised and its sign made continuous). Returns the indices changed,
/// or the first action where no target meets every limit.
pub fn clip(
    profile: &Profile,
    layout: &ActionLayout,
    current: Option<&[f32]>,
    actions: &mut [Vec<f32>],
) -> Result<Vec<usize>, usize> {
    clip_from(
        profile,
        layout,
        Previous::of_current(layout, current),
        true,
        actions,
    )
}

fn clip_from(
    profile: &Profile,
    layout: &ActionLayout,
    mut prev: Previous,
    start_limit: bool,
    actions: &mut [Vec<f32>],
) -> Result<Vec<usize>, usize> {
    let p = profile;
    let dt = p.dt();
    let from_current = start_limit && prev.position.is_some();
    let mut changed = vec![];
    for (k, a) in actions.iter_mut().enumerate() {
        let first = k == 0 && from_current;
        let mut found = vec![];
        let next = check_action(p, layout, k, a, &prev, first, &mut found);
        if found.is_empty() {
            prev = next;
            continue;
        }
        // A keep-out box is not clipped around: the way past it is the planner's to find.
        if found
            .iter()
            .any(|v| v.kind.always_rejected() || v.kind == ViolationKind::KeepOut)
        {
            return Err(k);
        }
        let has = |kinds: &[ViolationKind]| found.iter().any(|v| kinds.contains(&v.kind));
        use ViolationKind as K;
        if let (Some(idx), true) = (
            layout.position,
            has(&[
                K::Workspace,
                K::TranslationStep,
                K::LinearVelocity,
                K::LinearAcceleration,
                K::StartDistance,
            ]),
        ) {
            let (lo, hi) = (p.workspace.min, p.workspace.max);
            let pos = idx.map(|i| a[i] as f64);
            let target = match prev.position {
                None => pos,
                Some(before) => {
                    let mut radius = p.max_translation_step_m.min(p.max_linear_velocity_m_s * dt);
                    if first {
                        radius = radius.min(p.max_start_distance_m);
                    }
                    let accel = p.max_linear_acceleration_m_s2 * dt * dt;
                    let mut sets = step_sets(radius, accel, prev.step);
                    sets.push(ConvexSet::Box {
                        min: g::sub(lo, before),
                        max: g::sub(hi, before),
                    });
                    let d =
                        g::project_onto_intersection(g::sub(pos, before), &sets, 1e-9).ok_or(k)?;
                    g::add(before, d)
                }
            };
            for (axis, &i) in idx.iter().enumerate() {
                a[i] = f32_within(target[axis], lo[axis], hi[axis]);
            }
        }
        if let Some(idx) = layout.quaternion {
            if has(&[
                K::QuaternionNorm,
                K::QuaternionSign,
                K::RotationStep,
                K::AngularVelocity,
                K::AngularAcceleration,
            ]) {
                let q = idx.map(|i| a[i] as f64);
                let mut qn = if g::quat_norm(q) > MIN_QUATERNION_NORM {
                    g::normalized(q)
                } else {
                    prev.quaternion.ok_or(k)?
                };
                if let Some(before) = prev.quaternion {
                    if has(&[K::RotationStep, K::AngularVelocity, K::AngularAcceleration]) {
                        let radius = p
                            .max_rotation_step_rad
                            .min(p.max_angular_velocity_rad_s * dt);
                        let accel = p.max_angular_acceleration_rad_s2 * dt * dt;
                        let sets = step_sets(radius, accel, prev.omega);
                        let w = g::project_onto_intersection(
                            g::rotation_between(before, qn),
                            &sets,
                            1e-9,
                        )
                        .ok_or(k)?;
                        qn = g::rotate(before, w);
                    }
                    if g::quat_dot(qn, before) < 0.0 {
                        qn = qn.map(|c| -c);
                    }
                }
                for (c, &i) in idx.iter().enumerate() {
                    a[i] = qn[c] as f32;
                }
            }
        }
        if let (Some(i), true) = (layout.gripper, has(&[K::GripperRange])) {
            a[i] = f32_within(a[i] as f64, p.gripper[0], p.gripper[1]);
        }
        let mut left = vec![];
        prev = check_action(p, layout, k, a, &prev, first, &mut left);
        if !left.is_empty() {
            return Err(k);
        }
        changed.push(k);
    }
    Ok(changed)
}

/// The position to hold instead of `at`, a pose the robot was pushed to: moved away from every
/// keep-out box to the clearance + `margin`, into the workspace shrunk by `margin`, and at most
/// one step (`max_translation_step_m`) from `at`. A hold lasts many ticks, and beside a wall
/// the cell's tracking error meets it on one of them; the margin is for that error.
pub fn hold_clear(profile: &Profile, at: V3, margin: f64) -> V3 {
    let need = profile.keep_out_clearance_m + margin;
    let (lo, hi) = (
        profile.workspace.min.map(|v| v + margin),
        profile.workspace.max.map(|v| v - margin),
    );
    let mut q = at;
    for _ in 0..8 {
        let mut moved = false;
        for zone in &profile.keep_out {
            let near = ConvexSet::Box {
                min: zone.min,
                max: zone.max,
            }
            .project(q);
            let d = g::norm(g::sub(q, near));
            // Inside a box (d = 0) there is no way out to tell; the planner's plan leaves it.
            if d > 1e-12 && d < need - 1e-9 {
                q = g::add(near, g::scale(g::sub(q, near), need / d));
                moved = true;
            }
        }
        q = [0, 1, 2].map(|i| {
            if lo[i] <= hi[i] {
                q[i].clamp(lo[i], hi[i])
            } else {
                q[i]
            }
        });
        if !moved {
            break;
        }
    }
    let step = g::norm(g::sub(q, at));
    if step > profile.max_translation_step_m {
        q = g::add(
            at,
            g::scale(g::sub(q, at), profile.max_translation_step_m / step),
        );
    }
    q
}

/// Applies `profile`'s policy to `actions` (changed in place only when clipped).
pub fn gate(
    profile: &Profile,
    layout: &ActionLayout,
    current: Option<&[f32]>,
    actions: &mut Vec<Vec<f32>>,
) -> Verdict {
    gate_from(
        profile,
        layout,
        Previous::of_current(layout, current),
        true,
        actions,
    )
}

/// `gate` on a replan whose first `prefix` actions are the previous plan's, kept bit for bit.
/// They come from the client (a previous plan's id is a digest, not a secret), so they are
/// judged too, on their own: every limit and the steps between them, but not from `current`
/// (they are already running on the controller) and never changed; a violation there rejects
/// the plan, unless the policy is annotate. The rest is judged from the prefix's last action and
/// step (a hand-over, no start distance). Indices are the whole plan's. Without a prefix, `gate` from
/// `current`.
pub fn gate_after_prefix(
    profile: &Profile,
    layout: &ActionLayout,
    current: Option<&[f32]>,
    actions: &mut Vec<Vec<f32>>,
    prefix: usize,
) -> Verdict {
    if prefix == 0 || prefix >= actions.len() {
        return gate(profile, layout, current, actions);
    }
    // The rest goes on from the prefix's last action and its last step (the acceleration limits
    // span the hand-over: a step judged here lies inside the next replan's frozen prefix).
    let (frozen, hand_over) = check_from(
        profile,
        layout,
        Previous::default(),
        false,
        &actions[..prefix],
    );
    let mut rest = actions.split_off(prefix);
    let mut verdict = gate_from(profile, layout, hand_over, false, &mut rest);
    actions.extend(rest);
    verdict
        .violations
        .iter_mut()
        .for_each(|v| v.action += prefix);
    verdict.clipped.iter_mut().for_each(|k| *k += prefix);
    let Some(first) = frozen.first().map(|v| v.action) else {
        return verdict;
    };
    let always = frozen.iter().any(|v| v.kind.always_rejected());
    let mut violations = frozen;
    if profile.policy == Policy::Annotate && !always {
        if verdict.outcome == Outcome::Passed {
            verdict.outcome = Outcome::Annotated;
        }
    } else {
        if profile.policy == Policy::Clip && !always {
            violations.push(Violation {
                action: first,
                kind: ViolationKind::Unclippable,
                component: "frozen prefix".into(),
                value: 0.0,
                limit: 0.0,
            });
        }
        verdict.outcome = Outcome::Rejected;
        verdict.clipped.clear();
    }
    violations.append(&mut verdict.violations);
    verdict.violations = violations;
    verdict
}

fn gate_from(
    profile: &Profile,
    layout: &ActionLayout,
    prev: Previous,
    start_limit: bool,
    actions: &mut Vec<Vec<f32>>,
) -> Verdict {
    let mut verdict = Verdict {
        profile: profile.name.clone(),
        policy: profile.policy,
        outcome: Outcome::Passed,
        violations: check_from(profile, layout, prev, start_limit, actions).0,
        clipped: vec![],
    };
    if verdict.violations.is_empty() {
        return verdict;
    }
    verdict.outcome = if verdict.violations.iter().any(|v| v.kind.always_rejected()) {
        Outcome::Rejected
    } else {
        match profile.policy {
            Policy::Reject => Outcome::Rejected,
            Policy::Annotate => Outcome::Annotated,
            Policy::Clip => {
                let mut clipped = actions.clone();
                match clip_from(profile, layout, prev, start_limit, &mut clipped) {
                    Ok(changed) => {
                        *actions = clipped;
                        verdict.clipped = changed;
                        Outcome::Clipped
                    }
                    Err(k) => {
                        verdict.violations.push(Violation {
                            action: k,
                            kind: ViolationKind::Unclippable,
                            component: "action".into(),
                            value: 0.0,
                            limit: 0.0,
                        });
                        Outcome::Rejected
                    }
                }
            }
        }
    };
    verdict
}
