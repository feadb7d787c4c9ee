//! Small 3-D vector and unit-quaternion helpers (quaternions `[x, y, z, w]`, Hamilton product),
//! and Dykstra's projection onto an intersection of convex sets.

pub type V3 = [f64; 3];
pub type Quat = [f64; 4];

pub fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

pub fn add(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}

pub fn scale(a: V3, s: f64) -> V3 {
    [a[0] * s, a[1] * s, a[2] * s]
}

pub fn norm(a: V3) -> f64 {
    (a[0] * a[0] + a[1] * a[1] + a[2] * a[2]).sqrt()
}

pub fn quat_norm(q: Quat) -> f64 {
    q.iter().map(|c| c * c).sum::<f64>().sqrt()
}

pub fn quat_dot(a: Quat, b: Quat) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

pub fn normalized(q: Quat) -> Quat {
    let n = quat_norm(q);
    q.map(|c| c / n)
}

fn conj(q: Quat) -> Quat {
    [-q[0], -q[1], -q[2], q[3]]
}

pub fn mul(a: Quat, b: Quat) -> Quat {
    let [ax, ay, az, aw] = a;
    let [bx, by, bz, bw] = b;
    [
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ]
}

/// The rotation from unit `from` to unit `to` as a rotation vector in `from`'s frame (axis ×
/// angle, angle in [0, π]): log(from* ⊗ to), the shorter way whatever the quaternions' signs.
pub fn rotation_between(from: Quat, to: Quat) -> V3 {
    let mut r = mul(conj(from), to);
    if r[3] < 0.0 {
        r = r.map(|c| -c);
    }
    let v = [r[0], r[1], r[2]];
    let s = norm(v);
    if s < 1e-12 {
        return scale(v, 2.0);
    }
    scale(v, 2.0 * s.atan2(r[3]) / s)
}

/// `from` ⊗ exp(ω): `from` turned by the rotation vector `omega` (its own frame).
pub fn rotate(from: Quat, omega: V3) -> Quat {
    let angle = norm(omega);
    let delta = if angle < 1e-12 {
        [omega[0] / 2.0, omega[1] / 2.0, omega[2] / 2.0, 1.0]
    } else {
        let s = (angle / 2.0).sin() / angle;
        [
            omega[0] * s,
            omega[1] * s,
            omega[2] * s,
            (angle / 2.0).cos(),
        ]
    };
    normalized(mul(from, delta))
}

/// The signed distance from `x` to the box `[min, max]`: outside, the distance to it; inside,
/// minus the distance to its nearest face. Convex in `x`, as for any convex set.
pub fn box_distance(x: V3, min: V3, max: V3) -> f64 {
    let outside = [0, 1, 2].map(|i| (min[i] - x[i]).max(0.0).max(x[i] - max[i]));
    if outside.iter().any(|&d| d > 0.0) {
        return norm(outside);
    }
    -(0..3)
        .map(|i| (x[i] - min[i]).min(max[i] - x[i]))
        .fold(f64::INFINITY, f64::min)
}

/// The least signed distance from the segment `a`–`b` to the box `[min, max]`. It is convex in
/// the segment's parameter, so a ternary search finds it.
pub fn segment_box_distance(a: V3, b: V3, min: V3, max: V3) -> f64 {
    let at = |t: f64| box_distance(add(a, scale(sub(b, a), t)), min, max);
    let (mut lo, mut hi) = (0.0, 1.0);
    for _ in 0..60 {
        let (m1, m2) = (lo + (hi - lo) / 3.0, hi - (hi - lo) / 3.0);
        if at(m1) <= at(m2) {
            hi = m2;
        } else {
            lo = m1;
        }
    }
    at((lo + hi) / 2.0).min(at(0.0)).min(at(1.0))
}

/// A closed convex set of R³ the gate projects onto.
#[derive(Debug, Clone, Copy)]
pub enum ConvexSet {
    Ball { centre: V3, radius: f64 },
    Box { min: V3, max: V3 },
}

impl ConvexSet {
    pub fn project(&self, x: V3) -> V3 {
        match *self {
            ConvexSet::Ball { centre, radius } => {
                let d = sub(x, centre);
                let n = norm(d);
                if n <= radius {
                    x
                } else {
                    add(centre, scale(d, radius / n))
                }
            }
            ConvexSet::Box { min, max } => {
                [0, 1, 2].map(|i| x[i].clamp(min[i], max[i].max(min[i])))
            }
        }
    }

    fn contains(&self, x: V3, slack: f64) -> bool {
        match *self {
            ConvexSet::Ball { centre, radius } => norm(sub(x, centre)) <= radius + slack,
            ConvexSet::Box { min, max } => {
                (0..3).all(|i| x[i] >= min[i] - slack && x[i] <= max[i] + slack)
            }
        }
    }
}

/// The point of the intersection of `sets` nearest to `x` (Dykstra's alternating projections;
/// the result lies exactly in the last set). `None` when the iterations end outside the others
/// by more than `slack` (an empty or nearly empty intersection).
pub fn project_onto_intersection(x: V3, sets: &[ConvexSet], slack: f64) -> Option<V3> {
    if sets.iter().all(|s| s.contains(x, 0.0)) {
        return Some(x);
    }
    let mut y = x;
    let mut increments = vec![[0.0; 3]; sets.len()];
    for _ in 0..2000 {
        let before = y;
        for (set, inc) in sets.iter().zip(increments.iter_mut()) {
            let z = add(y, *inc);
            y = set.project(z);
            *inc = sub(z, y);
        }
        if norm(sub(y, before)) < 1e-15 {
            break;
        }
    }
    sets.iter().all(|s| s.contains(y, slack)).then_some(y)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_segment_passing_a_box_is_as_close_as_its_nearest_point() {
        let (min, max) = ([-0.175, 0.09, 0.0], [-0.145, 0.5, 0.3]);
        // inside: minus the depth to the nearest face
        assert!((box_distance([-0.16, 0.2, 0.05], min, max) + 0.015).abs() < 1e-12);
        assert!((box_distance([-0.25, 0.2, 0.05], min, max) - 0.075).abs() < 1e-12);
        // from behind the wall straight through it, both ends clear of it
        let through = segment_box_distance([-0.25, 0.2, 0.05], [-0.05, 0.2, 0.05], min, max);
        assert!((through + 0.015).abs() < 1e-6, "{through}");
        // through the gap below it: nearest at the wall's lower corner, 0.03 m below
        let gap = segment_box_distance([-0.25, 0.06, 0.05], [-0.05, 0.06, 0.05], min, max);
        assert!((gap - 0.03).abs() < 1e-6, "{gap}");
        // along a line: the nearest end
        let away = segment_box_distance([-0.3, 0.2, 0.05], [-0.4, 0.2, 0.05], min, max);
        assert!((away - 0.125).abs() < 1e-9, "{away}");
    }

    #[test]
    fn rotation_between_and_rotate_are_inverse() {
        let a = normalized([0.1, -0.2, 0.3, 0.9]);
        let b = normalized([-0.3, 0.1, 0.2, 0.8]);
        let w = rotation_between(a, b);
        let c = rotate(a, w);
        assert!(quat_dot(b, c).abs() > 1.0 - 1e-12, "{b:?} vs {c:?}");
        // sign-blind: -b is the same rotation
        assert_eq!(w, rotation_between(a, b.map(|x| -x)));
    }

    #[test]
    fn projection_onto_two_balls_and_a_box_lands_in_all_of_them() {
        let sets = [
            ConvexSet::Ball {
                centre: [0.0; 3],
                radius: 0.1,
            },
            ConvexSet::Ball {
                centre: [0.05, 0.0, 0.0],
                radius: 0.08,
            },
            ConvexSet::Box {
                min: [-0.2, -0.03, -1.0],
                max: [0.2, 0.03, 1.0],
            },
        ];
        let p = project_onto_intersection([0.5, 0.5, 0.0], &sets, 1e-9).unwrap();
        assert!(sets.iter().all(|s| s.contains(p, 1e-9)), "{p:?}");
        // a point already inside is returned as it is
        assert_eq!(
            project_onto_intersection([0.01, 0.0, 0.0], &sets, 0.0),
            Some([0.01, 0.0, 0.0])
        );
        // disjoint sets: none
        let disjoint = [
            ConvexSet::Ball {
                centre: [0.0; 3],
                radius: 0.1,
            },
            ConvexSet::Ball {
                centre: [1.0, 0.0, 0.0],
                radius: 0.1,
            },
        ];
        assert_eq!(
            project_onto_intersection([0.5, 0.0, 0.0], &disjoint, 1e-6),
            None
        );
    }
}
