"""Closed-loop control of the demo cell: open loop vs replanning with cold and warm replans.

Per episode (9 tasks x ``--episodes``; IND/OOD as ``world.in_distribution``) and per disturbance
setting (none, and the disturbances below), three controllers run in the simulator:

* ``open loop``: one cold plan from the start observation, executed blind;
* ``closed loop, cold replans``: replans with ``warm_start_level = 1`` (every denoising step);
* ``closed loop, warm replans``: replans with the server's default warm start (``--level`` if given).

The controller side is a loop at the control rate (10 Hz, virtual ticks; ``Controller``): it keeps
the active plan's action queue, triggers a replan every ``--every`` executed actions, when the
observed end-effector is more than ``--deviation`` m from the planned pose or when the plan has run
out, and sends the current observation (a render of the current state), ``current_pose``, the
previous plan, ``executed_actions`` (actions of the active plan executed so far) and
``frozen_actions`` F = the ticks the replan will take by the latency measured on earlier replans
(not the first, cold, plan; ``--default-latency`` before any) times ``--latency-margin`` (1.25, as
``cvp_client::Executor``'s ``latency_margin``), at least 1, at most the actions left and the
new plan's actions - 1 (``--max-frozen``: a lower cap, for an A/B). The inference delay is simulated with the measured latency (or a modeled
one that repeats on every run, ``--step-latency``): while a replan is outstanding, ceil(latency x 10 Hz) ticks pass executing the active plan's next actions; the
arriving plan is merged at j = the ticks since the observation (an overrun if j > F), unless its
hand-over (its first new action, after the last frozen one, or after the last command when it
overran) steps more than ``--max-handover`` m: then it is refused, the active plan runs on and a
replan starts at once (``cvp_client::Executor``'s ``max_handover_step_m``). When the active plan
runs out before a successor arrives, the controller holds the last pose and plans cold; a replan
the server refuses leaves the active plan running, and a cold plan it refuses (FAILED_PRECONDITION
from the safety gate, e.g. through one of the demo profile's keep-out walls) is planned again from
the next sample while the robot holds (the episode's first plan: at rest, up to
``FIRST_PLAN_ATTEMPTS`` times). Cold plans after the first may ask for ``--cold-candidates``
samples at once and take the first in seed order that the gate lets out, and may run
``--cold-steps`` sampling steps (``cvp_client::Executor``'s ``cold_candidates`` and
``cold_sampling_steps``).

Disturbances that the open-loop plan cannot see (the same random draws for every controller):
Gaussian actuation noise on every executed target (``--noise`` m per axis, xy), and after
``--push-tick`` executed actions a push of ``--push-min``..``--push-max`` m in a random direction
of the cube (when it is not held) or of the gripper (with the cube it holds), kept off the walls
and the table rim; and after ``--pull-tick`` actions a pull back of the gripper holding the cube to
behind the left wall (its plan's next targets then lie through the wall). A closed-loop controller
whose robot is more than ``--reanchor`` m from its last command holds it there and plans cold (as
``cvp_client::Executor``'s ``reanchor_m``). Needs a running cvp-server on the demo bundle (``scripts/demo-eval.sh
closed_loop_eval``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
from typing import Any, Callable

import numpy as np

from . import world

CLIP_FRAMES = 8  # bundles/demo: clip_frames
STEP_LIMIT_M = 0.10  # bundles/demo [safety] max_translation_step_m
DEFAULT_WARM_START_LEVEL = 0.3  # the server's, when a replan sets none (cvp_proto::DEFAULT_WARM_START_LEVEL)
# Commands hold still while they stay within STALL_RADIUS_M of the first of them, and their
# gripper within STALL_GRIP of its (a plan hovering in place jitters by a few cm; one in motion
# moves 4.5-8.5 cm a tick, and a grasp or a release moves the gripper by 1).
STALL_RADIUS_M = 0.04
STALL_GRIP = 0.5
COLD_SEED_STRIDE = 7919  # seed step between the samples of a cold plan the safety gate refused
GRIP_M = 0.05  # medoid(): a unit of gripper difference counts as this many metres


# ----------------------------------------------------------------------------------------------
# Controller (pure: a planner callable drives it; tests use a fake one)
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class Plan:
    actions: np.ndarray  # [K, 8] absolute targets
    latency: float  # seconds the planner took (wall clock of the call)
    steps: int = 0  # denoising steps it ran
    ref: Any = None  # what the planner needs to replan from it (the PlanResult)


@dataclasses.dataclass
class Disturbance:
    noise: np.ndarray | None = None  # [ticks, 2] added to every executed target's xy
    push_tick: int | None = None  # after this many executed actions ...
    push: np.ndarray | None = None  # [tries, 2] candidate displacements, the first that stays clear
    # "push": `push` displaces the cube or the held gripper; "pull": the held gripper (with the
    # cube) is pulled back behind the left wall, to the first clear point of `push` (absolute)
    kind: str = "push"


def delay_ticks(latency: float, rate_hz: float = world.CONTROL_RATE_HZ) -> int:
    """Control ticks that pass while a plan of this latency is computed (at least 1)."""
    return max(1, int(math.ceil(latency * rate_hz - 1e-9)))


LATENCY_MARGIN = 1.25  # cvp_client::ExecutorOptions::latency_margin's default


def frozen_count(latencies: list[float], default_latency: float, remaining: int,
                 rate_hz: float = world.CONTROL_RATE_HZ, cap: int | None = None, window: int = 5,
                 margin: float = LATENCY_MARGIN) -> int:
    """F: the ticks the next replan is expected to take (`margin` times the largest of the last
    `window` measured replan latencies, `default_latency` before any), at least 1 while actions
    remain, at most `remaining` (and `cap`, when given)."""
    est = margin * max(latencies[-window:]) if latencies else default_latency
    return max(0, min(delay_ticks(est, rate_hz), remaining if cap is None else min(cap, remaining)))


def _clear_cube(p: np.ndarray) -> bool:
    b = world.BORDER - world.CUBE_HALF
    if abs(p[0]) > b or abs(p[1]) > b:
        return False
    return all(world._dist_point_rect(p, w) >= world.CUBE_HALF for w in world.WALLS)


def apply_push(s: world.State, candidates: np.ndarray) -> tuple[world.State, float]:
    """Displaces the cube (not held) or the gripper with what it holds by the first candidate that
    keeps it off the walls and the rim; returns the new state and the distance pushed (0: none fit)."""
    for d in candidates:
        s2 = s.copy()
        if s.held:
            s2.ee = s.ee + d
            s2.cube = s.cube + d
            ok = not world.collides(s2.ee)
        else:
            s2.cube = s.cube + d
            ok = _clear_cube(s2.cube)
        if ok:
            return s2, float(np.hypot(*d))
    return s, 0.0


@dataclasses.dataclass
class HoldGeometry:
    """What a displaced hold keeps clear of: the safety profile's keep-out boxes and workspace."""
    keep_out: list  # [(min xyz, max xyz)]
    clearance: float  # keep_out_clearance_m
    workspace: tuple  # (min xyz, max xyz)
    max_step: float  # max_translation_step_m

    @classmethod
    def from_profile(cls, p: dict) -> "HoldGeometry":
        """From a profile's table (a bundle.toml's [safety], or a resolved profile)."""
        boxes = [(np.asarray(z["min"], np.float64), np.asarray(z["max"], np.float64)) for z in p.get("keep_out", [])]
        ws = (np.asarray(p["workspace"]["min"], np.float64), np.asarray(p["workspace"]["max"], np.float64))
        return cls(boxes, float(p.get("keep_out_clearance_m", 0.0)), ws, float(p["max_translation_step_m"]))


def hold_clear(p: np.ndarray, geo: HoldGeometry, margin: float) -> np.ndarray:
    """The pose to hold instead of `p` (xyz): moved away from every keep-out box to the profile's
    clearance + `margin` and into the workspace shrunk by `margin`, at most one step from `p`
    (cvp_safety::hold_clear)."""
    p = np.asarray(p, np.float64)
    q, need = p.copy(), geo.clearance + margin
    lo, hi = geo.workspace[0] + margin, geo.workspace[1] - margin
    for _ in range(8):
        moved = False
        for bmin, bmax in geo.keep_out:
            near = np.clip(q, bmin, bmax)
            d = float(np.linalg.norm(q - near))
            if 1e-12 < d < need - 1e-9:
                q = near + (q - near) * (need / d)
                moved = True
        q = np.where(lo <= hi, np.clip(q, lo, hi), q)
        if not moved:
            break
    s = float(np.linalg.norm(q - p))
    return p + (q - p) * (geo.max_step / s) if s > geo.max_step else q


def apply_pull_back(s: world.State, points: np.ndarray) -> tuple[world.State, float]:
    """Moves the gripper holding the cube (and the cube) back to the first of `points` that is
    clear, when it has passed the left wall; returns the new state and the distance (0: none)."""
    if not s.held or s.ee[0] <= -world.WALL_X:
        return s, 0.0
    for p in points:
        if not world.collides(p):
            s2 = s.copy()
            s2.ee = np.asarray(p, np.float64)
            s2.cube = s.cube + (s2.ee - s.ee)
            return s2, float(np.hypot(*(s2.ee - s.ee)))
    return s, 0.0


@dataclasses.dataclass
class EpisodeLog:
    success: bool = False
    collided: bool = False
    ticks: int = 0
    first_latency: float = 0.0
    first_steps: int = 0
    replans: int = 0
    steps: list = dataclasses.field(default_factory=list)
    latencies: list = dataclasses.field(default_factory=list)
    frozen: list = dataclasses.field(default_factory=list)
    merge_index: list = dataclasses.field(default_factory=list)
    overruns: int = 0
    hold_ticks: int = 0
    jumps: list = dataclasses.field(default_factory=list)
    reanchors: int = 0  # the robot was farther than `reanchor` from its command: held, planned cold
    reanchor_latencies: list = dataclasses.field(default_factory=list)
    failed: int = 0  # replans the server refused: the active plan ran on (as the client's executor)
    failed_messages: list = dataclasses.field(default_factory=list)
    refused: int = 0  # replans refused on arrival: their hand-over would step beyond `max_handover`
    ran_out: int = 0  # cold plans from a hold after the active plan ran out (not counted as replans)
    stalled: int = 0  # cold plans instead of a due replan: the commands had held still for `stall_ticks`
    refused_cold: int = 0  # cold plans (after the first) the server's safety gate refused (every candidate): held, planned again
    frozen_mismatch: int = 0  # replans whose first F actions differ from the previous plan's
    pushed: float = 0.0
    cube_to_goal: float = 0.0  # at the end (m)
    # [tick, cube to goal (m), cube to gripper (m): the grasp's offset] per release of the cube
    releases: list = dataclasses.field(default_factory=list)
    held: bool = False  # at the end
    wall_s: float = 0.0


class ReplanFailed(Exception):
    """The server refused a replan (e.g. FAILED_PRECONDITION from its safety gate) after `latency` s."""

    def __init__(self, latency: float, message: str):
        super().__init__(message)
        self.latency = latency


class ColdPlanRefused(Exception):
    """The server's safety gate refused a cold plan (FAILED_PRECONDITION: e.g. through a keep-out
    box) after `latency` s; the next call draws another sample (as the client's executor)."""

    def __init__(self, latency: float, message: str):
        super().__init__(message)
        self.latency = latency


FIRST_PLAN_ATTEMPTS = 10  # an episode whose first plan is refused this often fails unplanned


def first_plan(planner: "PlannerFn", state: world.State, pose: np.ndarray) -> "Plan | None":
    """The episode's first (cold) plan, drawn again while the safety gate refuses it (the robot
    waits at rest; its latency is the accepted call's). None when every attempt was refused."""
    for _ in range(FIRST_PLAN_ATTEMPTS):
        try:
            return planner(state.copy(), pose, None, 0, 0)
        except ColdPlanRefused:
            continue
    return None


# planner(state, current_pose, previous: Plan | None, executed, frozen) -> Plan (or ReplanFailed,
# ColdPlanRefused)
PlannerFn = Callable[[world.State, np.ndarray, "Plan | None", int, int], Plan]


class Controller:
    """The controller-side loop of one episode at the control rate (virtual ticks).

    `closed=False` is the open-loop controller: one plan, executed to its end."""

    def __init__(self, planner: PlannerFn, state: world.State, goal_pose: np.ndarray, *, closed: bool,
                 every: int = 4, deviation: float = 0.03, default_latency: float = 0.5,
                 latency_margin: float = LATENCY_MARGIN, tick_limit: int | None = None, disturbance: Disturbance | None = None,
                 rate_hz: float = world.CONTROL_RATE_HZ, reanchor: float | None = None,
                 max_handover: float | None = None, max_frozen: int | None = None,
                 replan_level: float | None = None, stall_ticks: int | None = None,
                 hold_margin: float | None = None, geometry: HoldGeometry | None = None):
        self.planner, self.state, self.goal = planner, state, np.asarray(goal_pose, np.float64)
        self.closed, self.every, self.deviation = closed, every, deviation
        self.default_latency, self.tick_limit, self.rate = default_latency, tick_limit, rate_hz
        self.latency_margin, self.reanchor, self.max_handover = latency_margin, reanchor, max_handover
        self.max_frozen = max_frozen
        # A due replan is a cold plan instead when the commands have held still (within
        # STALL_RADIUS_M, the gripper within STALL_GRIP) for `stall_ticks` ticks (None: never).
        self.stall_ticks = stall_ticks
        # A displaced hold keeps `hold_margin` beyond the profile `geometry`'s keep-out clearance
        # and workspace (None: it holds where the robot is).
        self.hold_margin, self.geometry = hold_margin, geometry
        self.still_ref: np.ndarray | None = None  # the first command of the still ones
        self.still_ticks = 0
        # Before a replan is measured, its latency is predicted from the last cold plan (as the
        # client's executor): seconds per step x the steps a warm start at `replan_level` runs of
        # the first plan's (None: `default_latency`).
        self.replan_level = replan_level
        self.cold_step_s: float | None = None
        self.first_steps = 0
        self.dist = disturbance or Disturbance()
        self.log = EpisodeLog()
        self.tick = 0
        self.plan: Plan | None = None
        self.index = 0  # actions of the active plan executed (or skipped at a merge)
        self.last_target: np.ndarray | None = None  # the last commanded target (noise-free)
        self.since_obs = 0  # executed ticks since the last observation a plan was made from
        self.replan_latencies: list[float] = []
        self.done = False
        self.trace: list[np.ndarray] = []  # the executed targets (noise-free), one per tick
        self.frozen_active = 0  # F of the active plan (its actions 0..F-1 are the previous plan's)
        self.handover_pending = False  # its first non-frozen action has not run yet

    # one executed tick: the active plan's next action, or a hold of the last pose
    def _execute_tick(self) -> None:
        if self.plan is not None and self.index < len(self.plan.actions):
            target = self.plan.actions[self.index]
            if self.handover_pending and self.index >= self.frozen_active and self.last_target is not None:
                # the merged plan's first own (non-frozen) action after the actions before it
                self.log.jumps.append(float(np.hypot(*(target[:2] - self.last_target[:2]))))
                self.handover_pending = False
            self.index += 1
        else:
            target = self.last_target if self.last_target is not None else world.pose_action(self.state.ee, self.state.grip)
            self.log.hold_ticks += 1
        target = np.asarray(target, np.float64)
        ref = self.still_ref
        if ref is not None and float(np.hypot(*(target[:2] - ref[:2]))) < STALL_RADIUS_M and abs(target[7] - ref[7]) < STALL_GRIP:
            self.still_ticks += 1
        else:  # a new place: stillness counts from here
            self.still_ref, self.still_ticks = target, 0
        self.last_target = target
        self.trace.append(self.last_target)
        a = self.last_target.copy()
        if self.dist.noise is not None:
            a[:2] += self.dist.noise[self.tick % len(self.dist.noise)]
        held = self.state.held
        self.state = world.step(self.state, a)
        self.tick += 1
        if held and not self.state.held:
            self.log.releases.append([self.tick, float(np.hypot(*(self.state.cube - self.goal))),
                                      float(np.hypot(*(self.state.cube - self.state.ee)))])
        self.since_obs += 1
        if self.dist.push_tick is not None and self.tick == self.dist.push_tick and self.dist.push is not None:
            displace = apply_pull_back if self.dist.kind == "pull" else apply_push
            self.state, self.log.pushed = displace(self.state, self.dist.push)
        if world.success(self.state, self.goal) or self.state.collided:
            self.done = True
        if self.tick_limit is not None and self.tick >= self.tick_limit:
            self.done = True

    def _off_command(self) -> float:
        return 0.0 if self.last_target is None else float(np.hypot(*(self.state.ee - self.last_target[:2])))

    def _deviates(self) -> bool:
        return self._off_command() > self.deviation

    def _displaced(self) -> bool:
        return self.reanchor is not None and self._off_command() > self.reanchor

    def _run_for(self, latency: float, abandon_if_displaced: bool = True) -> bool:
        """Execute the ticks a call of `latency` s takes (the active plan, or the hold, runs
        meanwhile). False when the episode ended, or the robot was displaced (the call abandoned)."""
        for _ in range(delay_ticks(latency, self.rate)):
            if self.done or (abandon_if_displaced and self._displaced()):
                return False
            self._execute_tick()
        return not self.done

    def _reanchor(self) -> None:
        """The robot is farther from its last command than one step: running the plan's next
        targets would jump. Hold where it is and plan cold from here (as the client's executor)."""
        self.log.reanchors += 1
        hold = world.pose_action(self.state.ee, self.state.grip)
        if self.hold_margin is not None and self.geometry is not None:
            hold[:3] = hold_clear(hold[:3], self.geometry, self.hold_margin)
        self._plan_cold(hold, "reanchor")

    def _stalled(self) -> bool:
        return self.stall_ticks is not None and self.still_ticks >= self.stall_ticks

    def _plan_cold(self, hold: np.ndarray, why: str = "ran_out") -> None:
        """Hold `hold` and plan cold from the current state (after a re-anchor, when the plan
        ran out: as the client's executor, which has nothing left to warm-start from then, or when
        the command stalled, `stall_ticks`)."""
        self.last_target, self.plan, self.index = hold, None, 0
        while True:
            try:
                new = self.planner(self.state.copy(), world.pose_action(self.state.ee, self.state.grip), None, 0, 0)
                break
            except ColdPlanRefused as e:  # refused by the gate: hold over the call, plan again
                self.log.refused_cold += 1
                if not self._run_for(e.latency, abandon_if_displaced=False):
                    return
        self._cold_arrived(new)
        if why == "reanchor":
            self.log.reanchor_latencies.append(new.latency)
        elif why == "stall":
            self.log.stalled += 1
        else:
            self.log.ran_out += 1
        if not self._run_for(new.latency, abandon_if_displaced=False):  # holding meanwhile
            return
        # a cold plan starts where the robot is, when it arrives
        self.plan, self.index, self.since_obs = new, 0, 0
        self.still_ref, self.still_ticks = None, 0  # the hold over the call is not the plan's
        self.frozen_active, self.handover_pending = 0, True

    def _cold_arrived(self, plan: Plan) -> None:
        if plan.steps > 0:
            self.cold_step_s = plan.latency / plan.steps
            self.first_steps = self.first_steps or plan.steps

    def _predicted_replan_s(self) -> float:
        if self.replan_level is None or self.cold_step_s is None:
            return self.default_latency
        # with the margin here: frozen_count applies it to measured latencies only
        return self.latency_margin * self.cold_step_s * max(1.0, round(self.replan_level * self.first_steps))

    def _replan(self) -> None:
        old = self.plan
        k = self.index
        remaining = len(old.actions) - k
        if remaining <= 0:
            self._plan_cold(self.last_target)
            return
        # The server's cap: at most the actions left and fewer than the new plan's (same length).
        f = frozen_count(self.replan_latencies, self._predicted_replan_s(), min(remaining, len(old.actions) - 1), self.rate,
                         cap=self.max_frozen, margin=self.latency_margin)
        pose = world.pose_action(self.state.ee, self.state.grip)
        lg = self.log
        try:
            new = self.planner(self.state.copy(), pose, old, k, f)
        except ReplanFailed as e:  # the active plan runs on over the failed call
            lg.failed += 1
            lg.failed_messages.append(str(e)[:200])
            self.since_obs = 0
            self._run_for(e.latency)
            return
        self.replan_latencies.append(new.latency)
        self.since_obs = 0
        lg.replans += 1
        lg.steps.append(new.steps)
        lg.latencies.append(new.latency)
        lg.frozen.append(f)
        if f and not np.array_equal(np.asarray(new.actions[:f], np.float32), np.asarray(old.actions[k:k + f], np.float32)):
            lg.frozen_mismatch += 1
        # the inference delay: the active plan's next actions (the frozen ones) run meanwhile
        if not self._run_for(new.latency):
            if not self.done:
                self._reanchor()  # displaced: the replan in flight is abandoned
            return
        j = delay_ticks(new.latency, self.rate)
        if j > f:
            lg.overruns += 1
        # The hand-over: the first new action, after the last frozen one or, after an overrun,
        # after the last command. One that would step beyond `max_handover` is refused (as the
        # client's executor's `max_handover_step_m`): the old plan runs on, a replan starts at once.
        h = max(f, j)
        if self.max_handover is not None and h < len(new.actions):
            before = self.last_target if j >= f else new.actions[h - 1]
            if float(np.hypot(*(new.actions[h][:2] - before[:2]))) > self.max_handover:
                lg.refused += 1
                self.since_obs = self.every
                return
        lg.merge_index.append(j)
        # a delay longer than the new plan: it is spent on arrival (the next tick replans)
        self.plan, self.index = new, min(j, len(new.actions))
        self.frozen_active, self.handover_pending = f, True

    def run(self) -> EpisodeLog:
        pose = world.pose_action(self.state.ee, self.state.grip)
        self.plan = first_plan(self.planner, self.state, pose)
        if self.plan is None:  # never a plan the gate let out: the robot never moved
            self.log.cube_to_goal = float(np.hypot(*(self.state.cube - self.goal)))
            return self.log
        self.log.first_latency, self.log.first_steps = self.plan.latency, self.plan.steps
        self._cold_arrived(self.plan)
        self.since_obs = 0
        while not self.done:
            if not self.closed:
                if self.index >= len(self.plan.actions):
                    break
                self._execute_tick()
                continue
            if self._displaced():
                self._reanchor()
                continue
            exhausted = self.index >= len(self.plan.actions)
            if exhausted or self.since_obs >= self.every or (self.since_obs > 0 and self._deviates()):
                if self._stalled():  # the warm replans hold still: sample a plan afresh instead
                    self._plan_cold(self.last_target, "stall")
                else:
                    self._replan()
            else:
                self._execute_tick()
        self.log.success = bool(world.success(self.state, self.goal))
        self.log.collided = bool(self.state.collided)
        self.log.ticks = self.tick
        self.log.cube_to_goal = float(np.hypot(*(self.state.cube - self.goal)))
        self.log.held = bool(self.state.held)
        return self.log


def make_disturbance(seed: int, i: int, j: int, e: int, ticks: int, noise: float, push_tick: int,
                     push_min: float, push_max: float, kind: str = "push") -> Disturbance:
    """The same draws for every controller of an episode (common random numbers). A pull back
    goes to a point behind the left wall, away from its gap: x in [-0.32, -0.22], |y| in
    [0.14, 0.30]."""
    rng = np.random.default_rng([seed, i, j, e, 18])
    n = rng.normal(0.0, noise, size=(ticks, 2)) if noise > 0 else None
    if kind == "pull":
        side = rng.choice([-1.0, 1.0], 32)
        pts = np.stack([rng.uniform(-0.32, -0.22, 32), side * rng.uniform(0.14, 0.30, 32)], 1)
        return Disturbance(n, push_tick, pts, "pull")
    ang = rng.uniform(0, 2 * math.pi, 32)
    mag = rng.uniform(push_min, push_max, 32)
    push = np.stack([mag * np.cos(ang), mag * np.sin(ang)], 1) if push_max > 0 else None
    return Disturbance(n, push_tick if push is not None else None, push)


# ----------------------------------------------------------------------------------------------
# The cvp-server planner (grpcio)
# ----------------------------------------------------------------------------------------------


def release_ahead(actions: np.ndarray, start: int, within: int = CLIP_FRAMES) -> bool:
    """Whether the plan opens its gripper (past 0.5, from closed) at one of its actions start ..
    start + within - 1: a release that a replan from action `start` on plans afresh."""
    g = np.asarray(actions)[max(start - 1, 0):start + within, 7]
    return bool(np.any((g[:-1] < 0.5) & (g[1:] >= 0.5)))


def before_release(previous_actions: np.ndarray, start: int, level: float | None, steps: int,
                   release_level: float | None, release_steps: int | None) -> tuple[float | None, int]:
    """A replan's (warm_start_level, sampling steps): `release_level` and `release_steps` (unset:
    `steps`) when the previous plan releases the cube within a clip from action `start` on."""
    if release_level is None or not release_ahead(previous_actions, start):
        return level, steps
    return release_level, release_steps or steps


def medoid(candidates: list[np.ndarray], start: int, grip_m: float = GRIP_M) -> int:
    """The candidate plan closest to the others (minimum Bayes risk): the least sum over the others
    of the mean distance between their actions from `start` on (xyz, and the gripper at `grip_m` m
    a unit). The first in seed order on a tie."""
    def dist(a: np.ndarray, b: np.ndarray) -> float:
        a, b = np.asarray(a)[start:], np.asarray(b)[start:]
        n = min(len(a), len(b))
        if n == 0:
            return 0.0
        d = np.linalg.norm(a[:n, :3] - b[:n, :3], axis=1) + grip_m * np.abs(a[:n, 7] - b[:n, 7])
        return float(d.mean())
    risk = [sum(dist(a, b) for b in candidates) for a in candidates]
    return int(np.argmin(risk))


def release_point(actions: np.ndarray, start: int = 0) -> np.ndarray | None:
    """The xy of the plan's first action from `start` on that opens its gripper (past 0.5, from
    closed), or None."""
    g = np.asarray(actions)[:, 7]
    for t in range(max(start, 1), len(g)):
        if g[t - 1] < 0.5 <= g[t]:
            return np.asarray(actions)[t, :2]
    return None


def modeled_latency(step_s: float, steps: int, jitter: float, seed: int, call: int) -> float:
    """A call's modeled latency: `step_s` × its denoising steps, times a log-normal factor of
    sigma `jitter` drawn from (seed, call), so that a rerun has the same delays on any host."""
    factor = math.exp(jitter * np.random.default_rng([seed, call]).standard_normal()) if jitter > 0 else 1.0
    return step_s * steps * factor


class GrpcPlanner:
    """Plans with PlanOnce: a cold plan for `previous=None`, else a replan of the previous plan
    (warm_start_level `level`; None: the server's default; `release`: (level, sampling steps or
    None) instead when the previous plan releases the cube within a clip after the frozen actions)."""

    def __init__(self, backend, goal_png: bytes, args, seed: int, level: float | None, first: Plan | None = None,
                 candidates: int = 1, cold_steps: int | None = None,
                 release: tuple[float | None, int | None] = (None, None), replan_candidates: int = 1,
                 goal: np.ndarray | None = None):
        self.b, self.goal_png, self.args, self.seed, self.level = backend, goal_png, args, seed, level
        self.release = release
        self.first = first  # the episode's cold plan, planned once and shared by its controllers
        self.candidates = max(1, candidates)  # cold plans after the first: samples asked for at once
        self.cold_steps = cold_steps  # cold plans after the first: sampling steps (None: args.steps)
        self.replans = 0
        self.cold_refused = 0
        # --step-latency: a call's latency is modeled, not measured (a reproducible delay, for A/Bs).
        self.step_latency = getattr(args, "step_latency", None)
        self.latency_jitter = getattr(args, "latency_jitter", 0.0)
        self.calls = 0
        # Replans: samples asked for at once; the medoid of those the server returns is taken.
        self.replan_candidates = max(1, replan_candidates)
        # What each such pick did, for the report only (the goal never enters the pick): per
        # replan, each candidate's release point's distance to `goal` (None: no release), the pick.
        self.goal, self.picks = goal, []

    def __call__(self, state, pose, previous, executed, frozen) -> Plan:
        from . import benchmark
        from .replan_eval import request

        if previous is None and self.first is not None:
            first, self.first = self.first, None  # later cold plans (a re-anchor) are planned
            return first
        # Cold plans: the episode's seed, the next sample after each one the gate refused.
        seed = self.seed + self.cold_refused * COLD_SEED_STRIDE if previous is None else self.seed + 1 + self.replans
        self.replans += previous is not None
        args = self.args
        if previous is not None and getattr(args, "shrink", False):
            # Shrinking horizon: the fewest factors whose plan holds the previous plan's actions
            # left (and one more, so that any frozen prefix is shorter than the plan).
            left = len(previous.actions) - executed
            factors = max(1, min(args.factors, math.ceil((left + 1) / (CLIP_FRAMES - 1))))
            args = argparse.Namespace(**{**vars(args), "factors": factors})
        observation = benchmark.png_bytes(world.render(state))
        later_cold = previous is None  # the first plan was returned above
        k = self.candidates if later_cold else self.replan_candidates
        if later_cold and self.cold_steps:
            args = argparse.Namespace(**{**vars(args), "steps": self.cold_steps})
        level = self.level
        if previous is not None:
            level, steps = before_release(previous.actions, executed + frozen, level, args.steps, *self.release)
            if steps != args.steps:
                args = argparse.Namespace(**{**vars(args), "steps": steps})
        reqs = [request(self.b.pb, observation, self.goal_png, args, seed + c * COLD_SEED_STRIDE, pose,
                        None if previous is None else previous.ref, executed, frozen, level) for c in range(k)]
        import grpc

        t0 = time.perf_counter()
        self.calls += 1
        planned = args.steps if previous is None else max(1, round(
            (level if level is not None else DEFAULT_WARM_START_LEVEL) * args.steps))

        def latency(steps: int = planned) -> float:
            if self.step_latency is None:
                return time.perf_counter() - t0
            return modeled_latency(self.step_latency, steps, self.latency_jitter, self.seed, self.calls)
        # k > 1: the samples go out together (the server batches them) and the first one in seed
        # order that the gate lets out is taken, so the choice does not depend on timing.
        calls = [self.b.stub.PlanOnce.future(req, timeout=600) for req in reqs]
        if previous is not None and k > 1:
            return self._medoid_of(calls, executed + frozen, latency)
        try:
            for c, call in enumerate(calls):
                try:
                    r = call.result()
                except grpc.RpcError as e:
                    message = f"{e.code().name}: {e.details()}"
                    if previous is not None:
                        raise ReplanFailed(latency(), message) from e
                    if e.code() != grpc.StatusCode.FAILED_PRECONDITION:
                        raise
                    self.cold_refused += 1
                    if c + 1 == len(calls):
                        raise ColdPlanRefused(latency(), message) from e
                    continue
                break
        finally:
            for call in calls:
                call.cancel()  # the samples after the one taken
        return Plan(benchmark.action_array(r), latency(int(r.denoising_steps)), int(r.denoising_steps), r)

    def _medoid_of(self, calls, start: int, latency) -> Plan:
        """A replan of several samples: every one is awaited, the medoid of those that arrived
        (`medoid`, over their actions from `start` on) is taken."""
        import grpc

        from . import benchmark

        got, message = [], ""
        for call in calls:
            try:
                got.append(call.result())
            except grpc.RpcError as e:
                message = f"{e.code().name}: {e.details()}"
        if not got:
            raise ReplanFailed(latency(), message)
        acts = [benchmark.action_array(r) for r in got]
        pick = medoid(acts, start)
        if self.goal is not None:
            rel = [release_point(a, start) for a in acts]
            self.picks.append([[None if p is None else float(np.hypot(*(p - self.goal))) for p in rel], pick])
        r = got[pick]
        return Plan(acts[pick], latency(int(r.denoising_steps)), int(r.denoising_steps), r)


def server_geometry(backend) -> HoldGeometry:
    """The keep-out boxes and workspace of the server's default safety profile (its resolved TOML)."""
    import tomllib

    info = backend.info
    text = next(p.resolved_toml for p in info.safety_profiles if p.name == info.default_safety_profile)
    return HoldGeometry.from_profile(tomllib.loads(text))


CONTROLLERS = (("open", "open loop"), ("cold", "closed loop, cold replans"), ("warm", "closed loop, warm replans"))


def settings(args) -> list[tuple[str, str, int | None, str]]:
    """(key, title, tick, kind): no disturbance, then noise + a push after each of `--push-tick`
    and noise + a pull back after each of `--pull-tick`."""
    return ([("none", "none", None, "push")] + [(f"push{t}", f"noise + push after {t} actions", t, "push") for t in args.push_tick]
            + [(f"pull{t}", f"noise + pull back after {t} actions", t, "pull") for t in getattr(args, "pull_tick", [])])


def refused(*_):
    """The planner of an episode whose first plan the gate refused every time."""
    raise ColdPlanRefused(0.0, "every first plan refused")


def episode(backend, args, i, j, e) -> list[dict]:
    from . import benchmark

    sp, gp, seed = benchmark.episode_setup(args.seed, i, j, e)
    g_png = benchmark.png_bytes(world.render(world.goal_state(gp)))
    first = first_plan(GrpcPlanner(backend, g_png, args, seed, None), world.initial_state(sp), world.pose_action(sp, 1.0))
    limit = args.tick_factor * (len(first.actions) if first is not None else args.factors * (CLIP_FRAMES - 1))
    out = []
    for dname, _, tick, kind in settings(args):
        dist = None
        if tick is not None:
            dist = make_disturbance(args.seed, i, j, e, limit + 1, args.noise, tick, args.push_min, args.push_max, kind)
        for cname, _ in CONTROLLERS:
            if cname not in args.controllers:
                continue
            level = {"open": None, "cold": 1.0, "warm": args.level}[cname]
            planner = (GrpcPlanner(backend, g_png, args, seed, level, first, args.cold_candidates, args.cold_steps,
                                   (args.release_level, args.release_steps) if cname == "warm" else (None, None),
                                   getattr(args, "replan_candidates", 1) if cname == "warm" else 1, gp)
                       if first is not None else refused)
            c = Controller(planner, world.initial_state(sp), gp, closed=cname != "open", every=args.every,
                           deviation=args.deviation, default_latency=args.default_latency,
                           latency_margin=args.latency_margin, tick_limit=limit,
                           disturbance=dist, reanchor=args.reanchor, max_handover=args.max_handover,
                           max_frozen=args.max_frozen,
                           replan_level=(level if level is not None else DEFAULT_WARM_START_LEVEL) if args.predict_first_replan else None,
                           stall_ticks=args.stall_ticks, hold_margin=args.hold_margin, geometry=args.geometry)
            t0 = time.perf_counter()
            lg = c.run()
            lg.wall_s = time.perf_counter() - t0
            out.append({"ind": world.in_distribution(i, j), "seed": args.seed, "task": [i, j, e], "dist": dname, "ctrl": cname,
                        **dataclasses.asdict(lg), "picks": getattr(planner, "picks", [])})
    return out


def _pct(xs, q):
    return float(np.percentile(xs, q)) if len(xs) else float("nan")


def cover_ratios(recs: list[dict]) -> list[float]:
    """Each replan's latency over the time its own frozen prefix covers (F / 10 Hz; replans with
    F = 0, when no action was left to freeze, have none): <= 1 when it arrived in time."""
    return [lat * world.CONTROL_RATE_HZ / f for r in recs for lat, f in zip(r["latencies"], r["frozen"]) if f > 0]


def summary_rows(recs: list[dict], sets) -> list[dict]:
    rows = []
    for dname, dtitle, *_ in sets:
        for cname, ctitle in CONTROLLERS:
            rs = [r for r in recs if r["dist"] == dname and r["ctrl"] == cname]
            if not rs:
                continue
            ind = [r["success"] for r in rs if r["ind"]]
            ood = [r["success"] for r in rs if not r["ind"]]
            lat = [x for r in rs for x in r["latencies"]]
            steps = [x for r in rs for x in r["steps"]]
            frozen = [x for r in rs for x in r["frozen"]]
            jumps = [x for r in rs for x in r["jumps"]]
            covered = cover_ratios(rs)
            rows.append(dict(
                dist=dname, dist_title=dtitle, ctrl=cname, ctrl_title=ctitle, episodes=len(rs),
                ind=100 * float(np.mean(ind)) if ind else float("nan"), ood=100 * float(np.mean(ood)) if ood else float("nan"),
                collided=sum(r["collided"] for r in rs), replans=float(np.mean([r["replans"] for r in rs])),
                steps=float(np.mean(steps)) if steps else float("nan"), lat50=_pct(lat, 50), lat95=_pct(lat, 95),
                frozen_mean=float(np.mean(frozen)) / world.CONTROL_RATE_HZ if frozen else float("nan"),
                frozen_min=min(frozen) / world.CONTROL_RATE_HZ if frozen else float("nan"),
                cover95=_pct(covered, 95), within=sum(x <= 1.0 for x in covered), ncovered=len(covered),
                overruns=sum(r["overruns"] for r in rs), nreplans=len(lat), merges=sum(len(r["merge_index"]) for r in rs),
                refused=sum(r.get("refused", 0) for r in rs), failed=sum(r.get("failed", 0) for r in rs), ran_out=float(np.mean([r.get("ran_out", 0) for r in rs])),
                refused_cold=float(np.mean([r.get("refused_cold", 0) for r in rs])),
                stalled=float(np.mean([r.get("stalled", 0) for r in rs])),
                hold=float(np.mean([r["hold_ticks"] for r in rs])),
                reanchors=float(np.mean([r.get("reanchors", 0) for r in rs])), jump_max=100 * max(jumps) if jumps else float("nan"),
                jump_mean=100 * float(np.mean(jumps)) if jumps else float("nan"),
                over_limit=sum(x > STEP_LIMIT_M for x in jumps),
                mismatch=sum(r["frozen_mismatch"] for r in rs),
                first_lat50=_pct([r["first_latency"] for r in rs], 50), first_lat95=_pct([r["first_latency"] for r in rs], 95),
                first_steps=float(np.mean([r["first_steps"] for r in rs])),
                ticks=float(np.mean([r["ticks"] for r in rs]))))
    return rows


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 % for z = 1.96) of a success rate k / n, as fractions."""
    if n == 0:
        return float("nan"), float("nan")
    p = k / n
    mid = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return max(0.0, mid - half), min(1.0, mid + half)


def paired_difference(a: list[bool], b: list[bool], rounds: int = 10000, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over paired episodes (the same draws) and its 95 % bootstrap interval
    (episodes resampled with replacement, seeded), as fractions."""
    d = np.asarray(a, np.float64) - np.asarray(b, np.float64)
    if len(d) == 0:
        return float("nan"), float("nan"), float("nan")
    idx = np.random.default_rng(seed).integers(0, len(d), size=(rounds, len(d)))
    means = d[idx].mean(1)
    return float(d.mean()), float(np.percentile(means, 2.5)), float(np.percentile(means, 97.5))


def paired_success(recs: list[dict], dname: str, ctrl: str, ind: bool) -> dict:
    """{(seed, start, goal, episode): success} of one row's IND or OOD episodes (records saved
    before they carried their seed pair as seed None)."""
    return {(r.get("seed"), *r["task"]): bool(r["success"]) for r in recs
            if r["dist"] == dname and r["ctrl"] == ctrl and bool(r["ind"]) == ind}


def interval_lines(recs: list[dict], sets) -> list[str]:
    """Success with 95 % Wilson intervals per row, and warm - cold over the episodes both ran
    (paired: the same draws), with a 95 % bootstrap interval."""
    def cell(xs: dict) -> str:
        k, n = sum(xs.values()), len(xs)
        if n == 0:
            return "—"
        lo, hi = wilson(k, n)
        return f"{100 * k / n:.1f} ({100 * lo:.0f}–{100 * hi:.0f}), {n}"

    def diff(dname: str, ind: bool) -> str:
        w, c = paired_success(recs, dname, "warm", ind), paired_success(recs, dname, "cold", ind)
        keys = sorted(set(w) & set(c))
        if not keys:
            return "—"
        m, lo, hi = paired_difference([w[k] for k in keys], [c[k] for k in keys])
        return f"{100 * m:+.1f} ({100 * lo:+.1f} to {100 * hi:+.1f})"

    lines = ["| disturbances | controller | success IND % (95 % interval), episodes | success OOD % (95 % interval), episodes | "
             "warm − cold IND, points (95 % interval) | warm − cold OOD |", "| --- | --- | --- | --- | --- | --- |"]
    for dname, dtitle, *_ in sets:
        for cname, ctitle in CONTROLLERS:
            ind, ood = paired_success(recs, dname, cname, True), paired_success(recs, dname, cname, False)
            if not ind and not ood:
                continue
            d = (diff(dname, True), diff(dname, False)) if cname == "warm" else ("", "")
            lines.append(f"| {dtitle} | {ctitle} | {cell(ind)} | {cell(ood)} | {d[0]} | {d[1]} |")
    return lines


FAILURES = ("collision", "last release 5–10 cm from the goal", "last release > 10 cm", "never released", "held at the end")


def failure(r: dict) -> str | None:
    """Why an episode failed, by how it ended (None: it succeeded)."""
    if r["success"]:
        return None
    if r["collided"]:
        return FAILURES[0]
    if r["held"]:
        return FAILURES[4]
    if not r["releases"]:
        return FAILURES[3]
    return FAILURES[1] if r["releases"][-1][1] <= 2 * world.SUCCESS_TOL else FAILURES[2]


def failure_lines(recs: list[dict], sets) -> list[str]:
    """Each row's failures by how the episode ended, and how many of the episodes that
    once let the cube go farther than the tolerance from the goal still succeeded."""
    lines = ["| disturbances | controller | failures | " + " | ".join(FAILURES) + " | episodes with a release > 5 cm: succeeded | "
             "cube to gripper at the first release p50 / p90 (cm) |",
             "| --- | --- | --- | " + " | ".join("---" for _ in FAILURES) + " | --- | --- |"]
    for dname, dtitle, *_ in sets:
        for cname, ctitle in CONTROLLERS:
            rs = [r for r in recs if r["dist"] == dname and r["ctrl"] == cname]
            if not rs:
                continue
            why = [failure(r) for r in rs]
            missed = [r for r in rs if any(d > world.SUCCESS_TOL for _, d, *_ in r["releases"])]
            offsets = [100 * r["releases"][0][2] for r in rs if r["releases"] and len(r["releases"][0]) > 2]
            lines.append(f"| {dtitle} | {ctitle} | {sum(w is not None for w in why)} | "
                         + " | ".join(str(why.count(f)) for f in FAILURES)
                         + f" | {sum(r['success'] for r in missed)} of {len(missed)} | "
                         + f"{fmt(_pct(offsets, 50), '{:.1f}')} / {fmt(_pct(offsets, 90), '{:.1f}')} |")
    return lines


def fmt(v, spec="{:.2f}"):
    return "—" if v is None or (isinstance(v, float) and math.isnan(v)) else spec.format(v)


def section(rows, args, elapsed, cmd, recs: list[dict] | None = None) -> str:
    from .safety_eval import benchmark_cpu

    n = rows[0]["episodes"] if rows else 0
    lv = f"the server's default ({DEFAULT_WARM_START_LEVEL})" if args.level is None else f"{args.level}"
    lines = ["<!-- closed-loop:begin -->", "## Closed loop: open loop vs replanning (cold and warm replans) under disturbances", "",
             "Produced by `scripts/demo-eval.sh closed_loop_eval` (`training/cvp_train/closed_loop_eval.py`); command:", "",
             "```", cmd, "```", "",
             f"- {time.strftime('%Y-%m-%d')}, {benchmark_cpu()}, {os.cpu_count()} CPUs, one request at a time; wall time {elapsed / 60:.1f} min",
             f"- {n} episodes per row (9 tasks × {args.episodes}); plans of {args.factors} factors × {args.steps} sampling steps "
             f"({args.factors * (CLIP_FRAMES - 1)} actions); the demo cell's safety profile (clip) gates every plan; "
             f"warm replans: warm_start_level {lv}"
             + ("" if getattr(args, "release_level", None) is None else
                f" ({args.release_level}"
                + ("" if not getattr(args, "release_steps", None) else f" of {args.release_steps} sampling steps")
                + f" when the previous plan releases the cube within {CLIP_FRAMES} actions after the frozen ones)")
             + "; cold replans: warm_start_level 1",
             f"- controller at 10 Hz (virtual ticks): a replan every {args.every} executed actions, when the end-effector is more than "
             f"{100 * args.deviation:.0f} cm from the planned pose, or when the plan has run out; F frozen actions = the ticks that "
             f"{args.latency_margin} × the largest of the last 5 measured replan latencies covers (as the client's executor; not the "
             + (f"cold first plan; before any, the last cold plan's seconds per denoising step × the steps of a warm start of the "
                "first plan, × the margin), " if args.predict_first_replan else f"cold first plan; {args.default_latency} s before any), ")
             + (f"1..{args.max_frozen}" if args.max_frozen else "at least 1") + " and at most the actions left"
             " (and the new plan's - 1); the delay of each replan is its " + ("measured" if getattr(args, "step_latency", None) is None else "modeled")
             + " latency (ceil(latency × 10 Hz) ticks execute "
             "the active plan meanwhile), and its plan is merged at j = those ticks (an overrun when j > F); episodes end at success, "
             f"collision or {args.tick_factor}× the plan's length"
             + ("" if args.reanchor is None else
                f"; re-anchor: when the end-effector is more than {100 * args.reanchor:.0f} cm (the demo profile's step limit) from "
                "the last command, the controller drops its plan (and any replan in flight), holds where it is and plans cold from "
                "there (cvp_client::Executor's `reanchor_m`); those cold plans are not counted as replans")
             + ("" if getattr(args, "max_handover", None) is None else
                f"; a replan whose hand-over (its first new action, after the last frozen one or, when it overran, after the last "
                f"command) would step more than {100 * args.max_handover:.0f} cm is refused: the active plan runs on and a replan starts "
                "at once (cvp_client::Executor's `max_handover_step_m`); when the active plan has run out, the controller holds and "
                "plans cold (ran out), as the executor does")
             + "; the server's gate checks every plan against the demo profile's keep-out boxes (the walls, 3.5 cm clearance): "
             "a cold plan it refuses is planned again from the next sample while the robot holds (as the executor does), the "
             f"episode's first plan up to {FIRST_PLAN_ATTEMPTS} times (the robot at rest), a refused replan leaves the active plan running"
             + ("" if getattr(args, "cold_candidates", 1) <= 1 else
                f"; cold plans after the first ask for {args.cold_candidates} samples at once (the server batches them) and take the "
                "first in seed order that the gate lets out (cvp_client::Executor's `cold_candidates`); a refusal is all of them refused")
             + ("" if not getattr(args, "cold_steps", None) else
                f"; cold plans after the first run {args.cold_steps} sampling steps")
             + (", replans with the fewest factors that hold the previous plan's actions left" if getattr(args, "shrink", False) else "")
             + ("" if not getattr(args, "stall_ticks", None) else
                f"; stall: a due replan is a cold plan instead (as after a re-anchor) when the commands have held still (within "
                f"{100 * STALL_RADIUS_M:.0f} cm of the first of them, the gripper within {STALL_GRIP}) for {args.stall_ticks} ticks")
             + ("" if getattr(args, "hold_margin", None) is None else
                f"; a re-anchor's hold keeps {100 * args.hold_margin:.1f} cm beyond the profile's keep-out clearance and workspace "
                "(the observed pose moved away from the walls and the rim, at most one step: cvp_client::Executor's `hold_margin_m`)"),
             f"- disturbances (the same draws for every controller): actuation noise N(0, {100 * args.noise:.0f} cm) on x and y "
             "of every executed target"
             + ("" if not args.push_tick else
                f", and after {' or '.join(map(str, args.push_tick))} executed actions (one setting each) a push of "
                f"{100 * args.push_min:.0f}–{100 * args.push_max:.0f} cm in a random direction of the cube (not held) or of the "
                "gripper with the cube it holds, kept off the walls and the rim")
             + ("" if not getattr(args, "pull_tick", []) else
                f"; pull back: after {' or '.join(map(str, args.pull_tick))} executed actions, the gripper holding the cube, when it "
                "has passed the left wall, is moved with the cube to a random clear point behind that wall, away from its gap "
                "(x in [-0.32, -0.22] m, |y| in [0.14, 0.30] m), so that its plan's next targets lie through the wall"),
             ("- latency: wall clock of PlanOnce" if getattr(args, "step_latency", None) is None else
              f"- latency: modeled, not measured (--step-latency): {args.step_latency} s × the plan's denoising steps"
              + (f" × exp({args.latency_jitter} N(0, 1)), drawn from the episode's seed and the call's number" if args.latency_jitter else ""))
             + "; frozen cover: F / 10 Hz (mean, min); latency / own cover: each replan's latency over "
             "its own F / 10 Hz, p95 over the replans (and how many arrived within it: ratio <= 1); jump: xy distance between consecutive executed "
             "targets at a hand-over (the old plan's last executed action to the new plan's first non-frozen one); the demo profile's "
             f"step limit is {100 * STEP_LIMIT_M:.0f} cm; a replan whose delay outlasts the episode is not merged", "",
             "| disturbances | controller | success IND / OOD % | collisions | replans / episode | denoising steps / replan | "
             "replan latency p50 / p95 (s) | frozen cover mean / min (s) | latency / own cover p95 (within) | "
             "overruns / merged replans (refused, failed) | hold ticks / episode | re-anchors / ran out / "
             + ("stalled / " if getattr(args, "stall_ticks", None) else "") + "gate-refused cold plans per episode | "
             "hand-over jump mean / max (cm) (jumps > 10 cm) | "
             "frozen prefix bit-identical |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    def stall(r):
        return f"{r['stalled']:.2f} / " if getattr(args, "stall_ticks", None) else ""

    for r in rows:
        closed = r["ctrl"] != "open"
        lines.append(
            f"| {r['dist_title']} | {r['ctrl_title']} | {fmt(r['ind'], '{:.1f}')} / {fmt(r['ood'], '{:.1f}')} | {r['collided']}/{r['episodes']} | "
            + (f"{r['replans']:.1f} | {fmt(r['steps'], '{:.0f}')} | {fmt(r['lat50'])} / {fmt(r['lat95'])} | "
               f"{fmt(r['frozen_mean'])} / {fmt(r['frozen_min'])} | {fmt(r['cover95'])} ({r['within']}/{r['ncovered']}) | "
               f"{r['overruns']}/{r['merges']} ({r['refused']}, {r['failed']}) | {r['hold']:.1f} | {r['reanchors']:.2f} / {r['ran_out']:.2f} / {stall(r)}{r['refused_cold']:.2f} | "
               f"{fmt(r['jump_mean'])} / {fmt(r['jump_max'])} ({r['over_limit']}) | {r['nreplans'] - r['mismatch']}/{r['nreplans']} |"
               if closed else "0 | — | — | — | — | — | — | — | — | — |"))
    if rows:
        r0 = rows[0]
        lines += ["", f"The cold first plan (every controller starts from it; open loop executes only it): {r0['first_steps']:.0f} "
                  f"denoising steps, latency p50 / p95 {r0['first_lat50']:.2f} / {r0['first_lat95']:.2f} s."]
    if recs is not None:
        lines += ["", "Success with its sampling error: 95 % Wilson intervals, and warm − cold replans over the same episodes "
                  "(paired: the same draws), with a 95 % bootstrap interval over episodes:", "", *interval_lines(recs, settings(args)),
                  "", "How the episodes failed (by how each ended; the tolerance is "
                  f"{100 * world.SUCCESS_TOL:.0f} cm):", "", *failure_lines(recs, settings(args))]
    lines.append("<!-- closed-loop:end -->")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", help="the cvp-server to plan with (host:port)")
    ap.add_argument("--intervals", nargs="+", metavar="JSON",
                    help="no run: print the success intervals and failures of saved --json records (several files: merged)")
    ap.add_argument("--episodes", type=int, default=2, help="per task (9 tasks)")
    ap.add_argument("--tasks", type=int, nargs="*", help="only these task indices 0..8 (i*3+j), for a quick look")
    ap.add_argument("--controllers", nargs="+", choices=[c for c, _ in CONTROLLERS], default=[c for c, _ in CONTROLLERS],
                    help="only these controllers, for a quick look or an A/B of one")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100,
                    help="sampling steps of every plan (cold and the replans' range; docs/results.md: 50 steps place the "
                         "cube less well)")
    ap.add_argument("--level", type=float, default=None, help=f"warm_start_level of warm replans (unset: the server's default, {DEFAULT_WARM_START_LEVEL})")
    ap.add_argument("--every", type=int, default=4, help="replan every K executed actions")
    ap.add_argument("--shrink", action="store_true",
                    help="replans with the fewest factors (at most --factors) that hold the previous plan's actions left")
    ap.add_argument("--deviation", type=float, default=0.03, help="replan when the end-effector is this far (m) from the planned pose")
    ap.add_argument("--default-latency", type=float, default=0.5,
                    help="replan latency (s) assumed before one is measured (with --no-predict-first-replan)")
    ap.add_argument("--no-predict-first-replan", dest="predict_first_replan", action="store_false",
                    help="size the first replan's frozen prefix from --default-latency, not from the cold plan's "
                         "seconds per step (the behaviour before 2026-12-23)")
    ap.add_argument("--latency-margin", type=float, default=LATENCY_MARGIN,
                    help="the frozen prefix covers this many times the largest recent replan latency")
    ap.add_argument("--max-frozen", type=int, default=None,
                    help="closed loop: freeze at most this many actions (default: the actions left and the new plan's - 1; "
                         "7 = clip_frames - 1, the cap before 2026-12-23)")
    ap.add_argument("--stall-ticks", type=int, default=None,
                    help="a due replan is a cold plan instead when the commands have held still (within "
                         f"{100 * STALL_RADIUS_M:.0f} cm of the first of them, the gripper within {STALL_GRIP}) for this many ticks "
                         "(unset: never)")
    ap.add_argument("--release-level", type=float, default=None,
                    help="warm replans: the warm_start_level of a replan whose previous plan releases the cube within a clip "
                         "after the frozen actions (unset: the level of every warm replan; an experiment, not in the executor)")
    ap.add_argument("--release-steps", type=int, default=None,
                    help="with --release-level: the sampling steps of such a replan (unset: --steps), so that "
                         "level × steps denoising steps run")
    ap.add_argument("--step-latency", type=float, default=None,
                    help="model every call's latency as this many seconds a denoising step (× a --latency-jitter "
                         "factor) instead of measuring it: the same delays on every run and host, for A/B comparisons "
                         "(unset: the measured wall clock)")
    ap.add_argument("--latency-jitter", type=float, default=0.0,
                    help="with --step-latency: sigma of the log-normal factor on each modeled latency, drawn from the "
                         "episode's seed and the call's number")
    ap.add_argument("--replan-candidates", type=int, default=1,
                    help="warm replans: ask for this many samples at once (the server batches them) and take their "
                         "medoid, the one whose actions after the frozen ones lie closest to the others' (an experiment, "
                         "not in the executor)")
    ap.add_argument("--hold-margin", type=float, default=None,
                    help="closed loop: a displaced hold (re-anchor) keeps this much (m) beyond the server's default safety "
                         "profile's keep-out clearance and workspace, moving at most one step (unset: it holds where the robot is)")
    ap.add_argument("--tick-factor", type=int, default=3, help="episode tick limit: this many times the plan's actions")
    ap.add_argument("--noise", type=float, default=0.01, help="actuation noise sigma (m) on x and y of every executed target")
    ap.add_argument("--push-tick", type=int, nargs="*", default=[8],
                    help="the push comes after this many executed actions (several: one disturbed setting each)")
    ap.add_argument("--pull-tick", type=int, nargs="*", default=[],
                    help="also a setting per tick: the gripper holding the cube pulled back behind the left wall after it")
    ap.add_argument("--reanchor", type=float, default=STEP_LIMIT_M,
                    help="closed loop: when the robot is farther than this (m) from its last command, hold and plan cold "
                         "(default: the demo profile's step limit; negative: never)")
    ap.add_argument("--max-handover", type=float, default=STEP_LIMIT_M,
                    help="closed loop: refuse a replan whose hand-over would step farther than this (m) "
                         "(default: the demo profile's step limit; negative: never)")
    ap.add_argument("--cold-candidates", type=int, default=1,
                    help="cold plans after the first (re-anchor, ran out): ask for this many samples at once and take "
                         "the first in seed order that the safety gate lets out")
    ap.add_argument("--cold-steps", type=int, default=None,
                    help="cold plans after the first (re-anchor, ran out): this many sampling steps (unset: --steps)")
    ap.add_argument("--push-min", type=float, default=0.05)
    ap.add_argument("--push-max", type=float, default=0.08)
    ap.add_argument("--json", help="write the per-episode records here")
    ap.add_argument("--out", help="docs/results.md: its closed-loop section is replaced")
    a = ap.parse_args(argv)
    if a.intervals:
        import json

        recs = [r for f in a.intervals for r in json.load(open(f))]
        print("\n".join(interval_lines(recs, settings(a)) + [""] + failure_lines(recs, settings(a))))
        return 0
    if not a.server:
        ap.error("--server is required (or --intervals)")
    if a.reanchor < 0:
        a.reanchor = None
    if a.max_handover < 0:
        a.max_handover = None
    from . import benchmark
    from .safety_eval import write_results_section

    backend = benchmark.GrpcBackend(a.server)
    a.geometry = server_geometry(backend) if a.hold_margin is not None else None
    t0 = time.perf_counter()
    recs = []
    tasks = [(i, j) for i in range(3) for j in range(3) if not a.tasks or i * 3 + j in a.tasks]
    done = 0
    try:  # rounds of every task, so that an interrupted run (Ctrl-C) reports the complete rounds
        for e in range(a.episodes):
            rnd = []
            for i, j in tasks:
                eps = episode(backend, a, i, j, e)
                rnd += eps
                print(f"ep {e} task {i}->{j}: " + ", ".join(f"{r['dist']}/{r['ctrl']}={'ok' if r['success'] else 'FAIL'}"
                                                          f"({r['replans']}r,{r['overruns']}o)" for r in eps)
                      + f" [{(time.perf_counter() - t0) / 60:.1f} min]", flush=True)
            recs += rnd
            done += 1
    except KeyboardInterrupt:
        print(f"interrupted: reporting the {done} complete rounds", flush=True)
    a.episodes = done
    elapsed = time.perf_counter() - t0
    cmd = "python -m cvp_train.closed_loop_eval " + " ".join(argv if argv is not None else sys.argv[1:])
    text = section(summary_rows(recs, settings(a)), a, elapsed, cmd, recs)
    print(text)
    if a.json:
        import json

        json.dump(recs, open(a.json, "w"), indent=1, default=float)
    if a.out:
        write_results_section("closed-loop", text, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
