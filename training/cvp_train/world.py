"""The demo robot cell: a top-down tabletop with a parallel gripper, one cube, walls and pads.

Everything here is plain numpy and deterministic.

Geometry (metres, world frame: x right, y up, table = [-0.5, 0.5]^2, camera looks straight down):

* three START pads on the left (x = -0.38) and three GOAL pads on the right (x = +0.38), rows at
  y = +0.25, 0, -0.25;
* two vertical walls at x = -0.16 and x = +0.16 with a single gap around y = 0; between the gaps
  lies the central HUB (a light disc). Every collision-free path from a start pad to a goal pad
  therefore crosses the hub, so a start_i -> hub fragment of one demonstration composes with a
  hub -> goal_j fragment of another;
* a cube (orange) that has to be carried from the start pad to the goal pad;
* the end-effector: two fingers and a cross bar (top-down view of a parallel gripper); the finger
  spacing shows the gripper opening.

Actions use the real 8-dim layout ``[x, y, z, qx, qy, qz, qw, gripper]``: the absolute target
end-effector pose for the NEXT frame (control rate 10 Hz, one action per frame transition) and the
gripper opening in [0, 1] (1 = open). The end-effector is kept at a fixed carry height and a fixed
yaw (the quaternion is normalised; yaw is read from it but the scene never needs rotation).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

# ----------------------------------------------------------------------------------------------
# Scene constants
# ----------------------------------------------------------------------------------------------

IMAGE_SIZE = 64
TABLE = 0.5  # half extent of the visible table
N_CONFIGS = 3
ROWS = (0.25, 0.0, -0.25)
START_X = -0.38
GOAL_X = 0.38
START_NOMINAL = np.array([[START_X, y] for y in ROWS])
GOAL_NOMINAL = np.array([[GOAL_X, y] for y in ROWS])
POSE_RADIUS = 0.04  # per-episode randomisation radius of the cube start / goal poses
PAD_HALF = 0.07
HUB_RADIUS = 0.075
WALL_X = 0.16
WALL_HALF_THICK = 0.015
GAP_HALF = 0.09
GATE_X = 0.23  # x of the demo waypoints in front of each gap
CUBE_HALF = 0.025
EE_Z = 0.05  # carry height (z of every action)
EE_RADIUS = 0.03  # collision radius of the gripper
GRASP_RADIUS = 0.04  # max EE-cube distance for a grasp
MAX_STEP = 0.10  # the controller moves at most this far per frame
SUCCESS_TOL = 0.05  # cube within this distance of the goal pose
CONTROL_RATE_HZ = 10.0

ACTION_LAYOUT = ["x", "y", "z", "qx", "qy", "qz", "qw", "gripper"]
ACTION_MIN = [-0.5, -0.5, 0.0, -1.0, -1.0, -1.0, -1.0, 0.0]
ACTION_MAX = [0.5, 0.5, 0.3, 1.0, 1.0, 1.0, 1.0, 1.0]

COL_TABLE = np.array([205, 200, 190], np.float32)
COL_WALL = np.array([70, 70, 80], np.float32)
COL_BORDER = np.array([110, 105, 100], np.float32)
COL_HUB = np.array([175, 210, 235], np.float32)
COL_START = [np.array(c, np.float32) for c in ([220, 70, 70], [70, 170, 80], [70, 100, 220])]
COL_GOAL = [np.array(c, np.float32) for c in ([230, 200, 40], [200, 70, 200], [40, 190, 200])]
COL_CUBE = np.array([250, 140, 20], np.float32)
COL_FINGER = np.array([25, 25, 30], np.float32)
COL_BAR = np.array([40, 40, 120], np.float32)

# Static obstacles as axis-aligned rectangles (x0, y0, x1, y1).
WALLS = [
    (-WALL_X - WALL_HALF_THICK, GAP_HALF, -WALL_X + WALL_HALF_THICK, TABLE),
    (-WALL_X - WALL_HALF_THICK, -TABLE, -WALL_X + WALL_HALF_THICK, -GAP_HALF),
    (WALL_X - WALL_HALF_THICK, GAP_HALF, WALL_X + WALL_HALF_THICK, TABLE),
    (WALL_X - WALL_HALF_THICK, -TABLE, WALL_X + WALL_HALF_THICK, -GAP_HALF),
]
BORDER = 0.47  # the gripper centre must stay within |x|, |y| <= BORDER - EE_RADIUS... (table rim)


def in_distribution(i: int, j: int) -> bool:
    """Demonstrations exist only for the pairs start_i -> goal_i."""
    return i == j


# ----------------------------------------------------------------------------------------------
# State, rendering
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class State:
    ee: np.ndarray  # [2] end-effector xy
    grip: float  # opening in [0, 1]
    cube: np.ndarray  # [2]
    held: bool
    collided: bool = False

    def copy(self) -> "State":
        return State(self.ee.copy(), float(self.grip), self.cube.copy(), bool(self.held), bool(self.collided))


def _axis_cover(lo: float, hi: float, n: int) -> np.ndarray:
    """Fraction of each of the n pixels (world [-TABLE, TABLE]) covered by [lo, hi] along one axis."""
    edges = np.linspace(-TABLE, TABLE, n + 1)
    a = np.maximum(edges[:-1], lo)
    b = np.minimum(edges[1:], hi)
    return np.clip((b - a) / (edges[1] - edges[0]), 0.0, 1.0)


def rect_coverage(x0: float, y0: float, x1: float, y1: float, n: int = IMAGE_SIZE) -> np.ndarray:
    """Exact anti-aliased coverage [n, n] (row 0 = top = +y) of an axis-aligned rectangle."""
    cx = _axis_cover(x0, x1, n)
    cy = _axis_cover(-y1, -y0, n)  # rows run from +y (top) to -y
    return np.outer(cy, cx).astype(np.float32)


def _paint(img: np.ndarray, cov: np.ndarray, col: np.ndarray) -> None:
    img *= 1.0 - cov[..., None]
    img += cov[..., None] * col


def _disc_coverage(cx: float, cy: float, r: float, n: int = IMAGE_SIZE, ss: int = 8) -> np.ndarray:
    m = n * ss
    c = (np.arange(m) + 0.5) / m * 2 * TABLE - TABLE
    xx, yy = np.meshgrid(c, -c)
    inside = ((xx - cx) ** 2 + (yy - cy) ** 2 <= r * r).astype(np.float32)
    return inside.reshape(n, ss, n, ss).mean(axis=(1, 3))


_BACKGROUND: np.ndarray | None = None


def background() -> np.ndarray:
    """The static scene (float32 [H, W, 3] in 0..255): table, pads, hub, walls, rim."""
    global _BACKGROUND
    if _BACKGROUND is None:
        n = IMAGE_SIZE
        img = np.empty((n, n, 3), np.float32)
        img[:] = COL_TABLE
        # a faint fixed checker texture so the background is not flat
        yy, xx = np.mgrid[0:n, 0:n]
        img += (((yy // 8 + xx // 8) % 2) * 6.0 - 3.0)[..., None]
        for k in range(N_CONFIGS):
            sx, sy = START_NOMINAL[k]
            _paint(img, rect_coverage(sx - PAD_HALF, sy - PAD_HALF, sx + PAD_HALF, sy + PAD_HALF), COL_START[k])
            gx, gy = GOAL_NOMINAL[k]
            _paint(img, rect_coverage(gx - PAD_HALF, gy - PAD_HALF, gx + PAD_HALF, gy + PAD_HALF), COL_GOAL[k])
        _paint(img, _disc_coverage(0.0, 0.0, HUB_RADIUS), COL_HUB)
        for w in WALLS:
            _paint(img, rect_coverage(*w), COL_WALL)
        rim = np.ones((n, n), np.float32) - rect_coverage(-BORDER, -BORDER, BORDER, BORDER)
        _paint(img, rim, COL_BORDER)
        _BACKGROUND = img
    return _BACKGROUND.copy()


def render(state: State) -> np.ndarray:
    """uint8 [H, W, 3] top-down frame of a state."""
    img = background()
    cx, cy = state.cube
    _paint(img, rect_coverage(cx - CUBE_HALF, cy - CUBE_HALF, cx + CUBE_HALF, cy + CUBE_HALF), COL_CUBE)
    ex, ey = state.ee
    off = 0.024 + 0.022 * float(np.clip(state.grip, 0.0, 1.0))  # finger centre offset
    fw, fh = 0.007, 0.03
    for s in (-1.0, 1.0):
        fx = ex + s * off
        _paint(img, rect_coverage(fx - fw, ey - fh, fx + fw, ey + fh), COL_FINGER)
    _paint(img, rect_coverage(ex - off - fw, ey + fh, ex + off + fw, ey + fh + 0.012), COL_BAR)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------------------------
# Simulator
# ----------------------------------------------------------------------------------------------


def _dist_point_rect(p: np.ndarray, r) -> float:
    dx = max(r[0] - p[0], 0.0, p[0] - r[2])
    dy = max(r[1] - p[1], 0.0, p[1] - r[3])
    return math.hypot(dx, dy)


def collides(p: np.ndarray) -> bool:
    if abs(p[0]) > BORDER - EE_RADIUS or abs(p[1]) > BORDER - EE_RADIUS:
        return True
    return any(_dist_point_rect(p, w) < EE_RADIUS for w in WALLS)


def pose_action(ee: np.ndarray, grip: float) -> np.ndarray:
    """The 8-dim action that commands end-effector position ee (xy) and gripper opening grip."""
    return np.array([ee[0], ee[1], EE_Z, 0.0, 0.0, 0.0, 1.0, grip], np.float64)


def step(state: State, action) -> State:
    """Execute one action (absolute target pose for the next frame); deterministic."""
    a = np.asarray(action, np.float64)
    s = state.copy()
    target = a[:2]
    d = target - s.ee
    dn = float(np.hypot(*d))
    if dn > MAX_STEP:
        d = d * (MAX_STEP / dn)
    new = s.ee + d
    # collision check along the segment (the gripper sweeps it)
    nseg = max(2, int(math.ceil(float(np.hypot(*d)) / 0.01)) + 1)
    for k in range(1, nseg):
        if collides(s.ee + d * (k / (nseg - 1))):
            s.collided = True
            break
    # yaw from the quaternion (only validated: the scene is yaw-free)
    s.ee = new
    s.grip = float(np.clip(a[7], 0.0, 1.0))
    if s.held:
        s.cube = s.cube + d
        if s.grip >= 0.5:
            s.held = False
    elif s.grip < 0.5 and float(np.hypot(*(s.cube - s.ee))) <= GRASP_RADIUS:
        s.held = True
    return s


def initial_state(start_pose: np.ndarray, ee=None) -> State:
    """The cube at `start_pose`, the open gripper on it (or at `ee`)."""
    ee = start_pose if ee is None else ee
    return State(np.array(ee, np.float64), 1.0, np.array(start_pose, np.float64), False)


def goal_state(goal_pose: np.ndarray) -> State:
    return State(np.array(goal_pose, np.float64), 1.0, np.array(goal_pose, np.float64), False)


def success(state: State, goal_pose: np.ndarray) -> bool:
    """Cube released within SUCCESS_TOL of the goal pose and no collision on the way."""
    return (not state.collided) and (not state.held) and float(np.hypot(*(state.cube - goal_pose))) <= SUCCESS_TOL


def execute(start_pose: np.ndarray, actions) -> tuple[State, list[State]]:
    s = initial_state(start_pose)
    states = [s]
    for a in actions:
        s = step(s, a)
        states.append(s)
    return s, states


# ----------------------------------------------------------------------------------------------
# Tasks and the scripted expert
# ----------------------------------------------------------------------------------------------


def sample_pose(rng: np.random.Generator, nominal: np.ndarray, radius: float = POSE_RADIUS) -> np.ndarray:
    ang = rng.uniform(0.0, 2 * math.pi)
    rad = radius * math.sqrt(rng.uniform(0.0, 1.0))
    return np.array([nominal[0] + rad * math.cos(ang), nominal[1] + rad * math.sin(ang)])


def sample_task(rng: np.random.Generator, i: int, j: int) -> tuple[np.ndarray, np.ndarray]:
    return sample_pose(rng, START_NOMINAL[i]), sample_pose(rng, GOAL_NOMINAL[j])


@dataclasses.dataclass
class DemoConfig:
    speed_min: float = 0.045  # metres per frame while moving
    speed_max: float = 0.085
    gate_jitter: float = 0.02
    max_dwell: int = 2
    approach_fraction: float = 0.0  # see TrainConfig.approach_fraction
    approach_radius: float = 0.10
    recovery_fraction: float = 0.0  # see TrainConfig.recovery_fraction
    grasp_offset_fraction: float = 0.0  # see TrainConfig.grasp_offset_fraction
    grasp_offset_sigma: float = 0.015


def approach_start(rng: np.random.Generator, cube: np.ndarray, radius: float) -> np.ndarray:
    """A gripper position 3 cm .. `radius` from the cube, clear of walls and the rim, from which a
    straight move to the cube is collision-free."""
    for _ in range(100):
        ang = rng.uniform(0.0, 2 * math.pi)
        rad = rng.uniform(0.03, max(radius, 0.03))
        p = cube + rad * np.array([math.cos(ang), math.sin(ang)])
        if not any(collides(p + (cube - p) * (k / 10)) for k in range(11)):
            return p
    return np.array(cube, np.float64)


def recovery_start(rng: np.random.Generator, closed_at: np.ndarray, gate_jitter: float = 0.02) -> tuple[np.ndarray, list]:
    """Where a gripper is that closed on nothing at `closed_at` (the cube was pushed away before the
    grasp) and went on with its plan: a point of the expert's way `closed_at` -> left gate -> hub
    centre, and the waypoints back (through the left gap when it is past it)."""
    gate = np.array([-GATE_X, rng.uniform(-gate_jitter, gate_jitter)])
    hub = np.array([0.0, rng.uniform(-gate_jitter, gate_jitter)])
    pts = [np.asarray(closed_at, np.float64), gate, hub]
    seg = [float(np.hypot(*(pts[k + 1] - pts[k]))) for k in range(2)]
    d = rng.uniform(0.0, sum(seg))
    if d <= seg[0]:
        return pts[0] + (d / seg[0]) * (gate - pts[0]), []
    return gate + ((d - seg[0]) / seg[1]) * (hub - gate), [gate]


def grasp_offset(rng: np.random.Generator, cfg: "DemoConfig") -> np.ndarray:
    """A gripper-minus-cube offset for a grasp that closes off the cube's centre (where actuation
    noise leaves it), N(0, cfg.grasp_offset_sigma) per axis, within GRASP_RADIUS - 0.5 cm, and such that the expert's
    way shifted by it stays clear of the walls (the gaps are 18 cm wide)."""
    for _ in range(100):
        d = rng.normal(0.0, cfg.grasp_offset_sigma, 2)
        if float(np.hypot(*d)) <= GRASP_RADIUS - 0.005 and abs(d[1]) + cfg.gate_jitter + EE_RADIUS < GAP_HALF - 0.005:
            return d
    return np.zeros(2)


def expert_demo(rng: np.random.Generator, start_pose, goal_pose, cfg: DemoConfig = DemoConfig(), approach_from=None,
                closed: bool = False, via=(), offset=None):
    """Scripted demonstration start -> left gate -> hub -> right gate -> goal with grasp / release;
    with `approach_from`, the open gripper starts there and first moves to the cube (through the
    waypoints `via`); `closed`: it starts closed (and empty) and first opens where it is;
    `offset` (gripper - cube, xy): the open gripper starts (or arrives) that far off the cube's
    centre and grasps it there, carries it so that the cube follows the expert's way, releases it
    on the goal pose and then moves onto it.

    Returns (frames uint8 [F, H, W, 3], actions [F-1, 8], states).
    """
    start_pose = np.asarray(start_pose, np.float64)
    goal_pose = np.asarray(goal_pose, np.float64)
    off = np.zeros(2) if offset is None else np.asarray(offset, np.float64)
    ee0 = start_pose + off if approach_from is None else np.asarray(approach_from, np.float64)
    w1 = np.array([-GATE_X, rng.uniform(-cfg.gate_jitter, cfg.gate_jitter)])
    w2 = np.array([GATE_X, rng.uniform(-cfg.gate_jitter, cfg.gate_jitter)])
    pts = [start_pose, w1, w2, goal_pose]
    seg = [float(np.hypot(*(pts[k + 1] - pts[k]))) for k in range(3)]
    total = sum(seg)
    v = rng.uniform(cfg.speed_min, cfg.speed_max)
    moves = max(1, int(math.ceil(total / v)))

    def along(u: float) -> np.ndarray:
        d = u * total
        for k in range(3):
            if d <= seg[k] or k == 2:
                f = 0.0 if seg[k] == 0 else min(d / seg[k], 1.0)
                return pts[k] + f * (pts[k + 1] - pts[k])
            d -= seg[k]
        return pts[-1]

    targets: list[tuple[np.ndarray, float]] = []
    if closed:
        targets.append((ee0, 1.0))
    here = ee0
    for p in [*(np.asarray(w, np.float64) for w in via), start_pose + off]:
        reach = float(np.hypot(*(p - here)))
        if reach > 0:
            n = max(1, int(math.ceil(reach / v)))
            targets += [(here + (k / n) * (p - here), 1.0) for k in range(1, n + 1)]
        here = p
    for _ in range(int(rng.integers(0, cfg.max_dwell + 1))):
        targets.append((start_pose + off, 1.0))
    targets += [(start_pose + off, 0.5), (start_pose + off, 0.0)]
    for k in range(1, moves + 1):
        targets.append((along(k / moves) + off, 0.0))
    targets += [(goal_pose + off, 0.5), (goal_pose + off, 1.0)]
    if offset is not None:
        targets.append((goal_pose, 1.0))
    for _ in range(int(rng.integers(0, cfg.max_dwell + 1))):
        targets.append((goal_pose, 1.0))

    s = initial_state(start_pose, ee0)
    if closed:
        s.grip = 0.0
    states = [s]
    actions = []
    for p, g in targets:
        a = pose_action(p, g)
        s = step(s, a)
        actions.append(a)
        states.append(s)
    assert success(s, goal_pose), "expert demo failed"
    frames = np.stack([render(st) for st in states])
    return frames, np.stack(actions), states


def state_vector(s: State) -> np.ndarray:
    """Low-dim state used as an auxiliary target while training the tokenizer."""
    return np.array([s.ee[0], s.ee[1], s.grip, s.cube[0], s.cube[1], float(s.held)], np.float32)
