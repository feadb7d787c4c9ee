"""The controller-side loop of the closed-loop evaluation, driven by a fake planner (no server)."""

import numpy as np
import pytest

from cvp_train import closed_loop_eval as cl
from cvp_train import world

START = world.START_NOMINAL[1].copy()
GOAL = world.GOAL_NOMINAL[1].copy()


def targets(base, n, tag):
    """n actions hovering near the start pad (gripper open: no grasp, no success), tagged in z."""
    out = []
    for k in range(n):
        a = world.pose_action(base + np.array([0.002 * k, 0.0]), 1.0)
        a[2] = tag + 0.001 * k
        out.append(a)
    return np.array(out)


class FakePlanner:
    """Plans of `length` actions; a replan copies the previous plan's frozen actions bit for bit."""

    def __init__(self, latencies, length=21):
        self.latencies = list(latencies)
        self.length = length
        self.calls = []

    def __call__(self, state, pose, previous, executed, frozen):
        n = len(self.calls)
        self.calls.append((previous is not None, executed, frozen))
        lat = self.latencies[min(n, len(self.latencies) - 1)]
        if previous is None:
            return cl.Plan(targets(START, self.length, 0.1), lat, 50)
        new = targets(START, self.length, 0.1 + 0.01 * n)
        new[:frozen] = previous.actions[executed:executed + frozen]
        return cl.Plan(new, lat, 15)


def test_delay_and_frozen_count():
    assert cl.delay_ticks(0.3) == 3 and cl.delay_ticks(0.31) == 4 and cl.delay_ticks(0.0) == 1
    assert cl.frozen_count([], 0.5, 20) == 5  # the default before a replan was measured
    assert cl.frozen_count([0.25], 0.5, 20, margin=1.0) == 3
    assert cl.frozen_count([0.25], 0.5, 20) == 4  # 1.25 x 0.25 s, as the client's executor
    assert cl.frozen_count([0.9, 0.2], 0.5, 20) == 12  # the largest recent one: 1.25 x 0.9 s
    assert cl.frozen_count([0.9, 0.2], 0.5, 20, cap=7) == 7  # --max-frozen
    assert cl.frozen_count([0.01], 0.5, 20) == 1
    assert cl.frozen_count([0.4], 0.5, 2) == 2 and cl.frozen_count([0.4], 0.5, 0) == 0  # the actions left


def test_the_first_replans_frozen_prefix_is_predicted_from_the_cold_plan():
    # cold plan: 2.0 s for 50 steps (0.04 s a step); a warm start at 0.3 runs 15 of them:
    # 1.25 x 0.6 s = 0.75 s -> F = 8 (not the 0.5 s default's 5); then the measured 0.25 s -> 4.
    p = FakePlanner([2.0, 0.25, 0.25, 0.25])
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5,
                      tick_limit=12, replan_level=0.3)
    c.run()
    assert p.calls[1] == (True, 4, 8) and p.calls[2][2] == 4


def test_merge_index_and_frozen_prefix():
    # first (cold) plan 2.0 s: not used for F; replans 0.25 s -> 3 ticks (no margin here)
    p = FakePlanner([2.0, 0.25, 0.25, 0.25])
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5,
                      latency_margin=1.0, tick_limit=12)
    lg = c.run()
    # replan 1 after 4 actions: F from the default 0.5 s = 5, merged at j = 3; later F = 3 (measured)
    assert p.calls[0] == (False, 0, 0)
    assert p.calls[1] == (True, 4, 5)
    assert lg.merge_index[0] == 3 and lg.overruns == 0 and lg.frozen[:2] == [5, 3]
    # after the 3 delay ticks, the replan's executed count is j + 1 (3 merged + 1 more after it)
    assert p.calls[2] == (True, 4, 3)
    tr = np.array(c.trace)
    first = targets(START, 21, 0.1)
    # 4 before the replan, 3 frozen during its delay, 2 frozen after the merge at j = 3 (F = 5)
    np.testing.assert_array_equal(tr[:9], first[:9])
    assert abs(tr[9][2] - (0.1 + 0.01 * 1 + 0.001 * 5)) < 1e-12  # then the first new action, new[5]
    assert lg.frozen_mismatch == 0 and lg.hold_ticks == 0
    # hand-over jumps: each new plan's first own action after the (frozen) one before it; the fake's
    # plans restart at the pad, so new[5] (x + 0.010) follows old[8] (x + 0.016): 6 mm
    assert len(lg.jumps) == 2 and all(abs(x - 0.006) < 1e-9 for x in lg.jumps)


def test_overrun_counted_and_merged_at_ticks_elapsed():
    p = FakePlanner([1.0, 0.65])  # 7 ticks, but F from the default 0.2 s = 2
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.2, tick_limit=12)
    lg = c.run()
    assert p.calls[1] == (True, 4, 2)
    assert lg.merge_index[0] == 7 and lg.overruns >= 1
    tr = np.array(c.trace)
    np.testing.assert_array_equal(tr[:11], targets(START, 21, 0.1)[:11])  # the old plan ran on during the overrun
    assert c.tick == 12
    # the hand-over: the new plan's action 7 follows the old plan's action 10 (4 + 7 executed)
    assert abs(lg.jumps[0] - 0.002 * (10 - 7)) < 1e-9


def test_a_plan_that_ran_out_is_followed_by_a_cold_plan_from_a_hold():
    p = FakePlanner([1.0, 0.3], length=3)
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=100, default_latency=0.5, tick_limit=7)
    lg = c.run()
    # 3 actions, then nothing is left to warm-start from: a cold plan (as the client's executor),
    # its 3 delay ticks holding the last pose; it then runs from its first action
    assert p.calls[1] == (False, 0, 0) and lg.ran_out == 1 and lg.replans == 0
    assert lg.hold_ticks == 3 and lg.merge_index == []
    tr = np.array(c.trace)
    for t in (3, 4, 5):
        np.testing.assert_array_equal(tr[t], tr[2])
    np.testing.assert_array_equal(tr[6], targets(START, 3, 0.1)[0])
    assert len(lg.jumps) == 1 and abs(lg.jumps[0] - 0.004) < 1e-9  # new[0] after old[2]


def test_a_replan_slower_than_its_plan_is_spent_on_arrival():
    p = FakePlanner([1.0, 2.5, 0.1], length=21)  # the first replan takes 25 ticks, longer than its 21 actions
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5, tick_limit=40)
    lg = c.run()
    assert lg.merge_index[0] == 25 and lg.overruns >= 1
    # nothing of it is left to run or to warm-start from: the next plan is cold, from a hold
    assert p.calls[2] == (False, 0, 0) and lg.ran_out == 1


def test_a_replan_whose_handover_would_jump_is_refused_and_the_old_plan_runs_on():
    # An overrun (as above: merged at j = 7 > F = 2) hands over from the last command: new[7]
    # after old[10], a 6 mm step.
    for limit in (0.005, 0.01):
        p = FakePlanner([1.0, 0.65, 0.65])
        c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.2,
                          tick_limit=12, max_handover=limit)
        lg = c.run()
        tr = np.array(c.trace)
        if limit < 0.006:
            assert lg.refused == 1 and lg.merge_index == [] and lg.jumps == []
            np.testing.assert_array_equal(tr, targets(START, 21, 0.1)[:12])  # the old plan ran on
            assert p.calls[2] == (True, 11, 9)  # and a replan started at once (F: 1.25 x 0.65 s)
        else:
            assert lg.refused == 0 and lg.merge_index == [7] and abs(lg.jumps[0] - 0.006) < 1e-9
    # In time (merged at j = 3 < F = 5), the hand-over is new[5] after the frozen new[4] (old[8]):
    # also 6 mm, refused under a 5 mm limit.
    p = FakePlanner([2.0, 0.25, 0.25, 0.25])
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5,
                      latency_margin=1.0, tick_limit=12, max_handover=0.005)
    lg = c.run()
    assert lg.refused >= 1 and lg.merge_index == [] and lg.jumps == []
    np.testing.assert_array_equal(np.array(c.trace), targets(START, 21, 0.1)[:12])


def test_a_replan_the_server_refuses_leaves_the_active_plan_running():
    class Refusing(FakePlanner):
        def __call__(self, state, pose, previous, executed, frozen):
            if previous is not None and len(self.calls) == 1:
                self.calls.append((True, executed, frozen))
                raise cl.ReplanFailed(0.3, "FAILED_PRECONDITION: plan rejected by the server safety gate")
            return super().__call__(state, pose, previous, executed, frozen)

    p = Refusing([1.0, 0.3, 0.3])
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5, tick_limit=12)
    lg = c.run()
    assert lg.failed == 1 and "safety gate" in lg.failed_messages[0]
    # 4 actions, the refused call's 3 ticks on the old plan and one more: the next replan after 4
    assert p.calls[2][:2] == (True, 8)
    np.testing.assert_array_equal(np.array(c.trace)[:8], targets(START, 21, 0.1)[:8])


def test_open_loop_executes_one_plan_blind():
    p = FakePlanner([1.0])
    dist = cl.Disturbance(noise=np.full((100, 2), 0.01))
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=False, disturbance=dist)
    lg = c.run()
    assert len(p.calls) == 1 and lg.replans == 0 and lg.ticks == 21
    assert np.allclose(c.state.ee, targets(START, 21, 0.1)[-1, :2] + 0.01)


def test_push_moves_the_cube_or_the_held_gripper_off_the_walls():
    s = world.initial_state(START)
    s2, d = cl.apply_push(s, np.array([[0.06, 0.0]]))
    assert d == 0.06 and np.allclose(s2.cube, START + [0.06, 0]) and np.allclose(s2.ee, START)
    held = world.step(s, world.pose_action(START, 0.0))
    assert held.held
    # a push into the left wall is refused; the next candidate is taken
    h2, d = cl.apply_push(held, np.array([[0.25, 0.2], [0.0, -0.05]]))
    assert d == 0.05 and np.allclose(h2.ee, held.ee + [0, -0.05]) and np.allclose(h2.cube, held.cube + [0, -0.05])


def test_cover_ratios_compare_each_replan_with_its_own_frozen_prefix():
    recs = [{"latencies": [0.29, 0.41, 0.2], "frozen": [3, 4, 0]}, {"latencies": [0.5], "frozen": [5]}]
    # 0.29 s of 0.3 s, 0.41 s of 0.4 s (late), 0.5 s of 0.5 s; F = 0 has no cover
    np.testing.assert_allclose(cl.cover_ratios(recs), [0.29 / 0.3, 0.41 / 0.4, 1.0])
    rows = cl.summary_rows([dict(r, ind=True, dist="none", ctrl="warm", success=True, collided=False, replans=len(r["frozen"]),
                                 steps=[15] * len(r["frozen"]), jumps=[], overruns=0, merge_index=[], hold_ticks=0,
                                 frozen_mismatch=0, first_latency=1.0, first_steps=50, ticks=20) for r in recs],
                           [("none", "none", None)])
    assert rows[0]["within"] == 2 and rows[0]["ncovered"] == 3


def test_pull_back_moves_the_held_gripper_behind_the_left_wall():
    held = world.State(np.array([-0.10, 0.0]), 0.0, np.array([-0.11, -0.01]), True)
    points = np.array([[-0.16, 0.20], [-0.27, 0.20]])  # the first is inside the wall: skipped
    s, d = cl.apply_pull_back(held, points)
    assert np.allclose(s.ee, [-0.27, 0.20]) and np.allclose(s.cube, [-0.28, 0.19]) and s.held
    assert np.isclose(d, np.hypot(0.17, 0.20))
    # not held, or not past the left wall yet: left alone
    free = world.State(held.ee.copy(), 1.0, held.cube.copy(), False)
    assert cl.apply_pull_back(free, points)[1] == 0.0
    before = world.State(np.array([-0.25, 0.0]), 0.0, np.array([-0.25, 0.0]), True)
    assert cl.apply_pull_back(before, points)[1] == 0.0


def displaced_after(c: cl.Controller, tick: int, by) -> cl.Controller:
    """`c`, whose robot is moved `by` after `tick` executed actions (not by the controller)."""
    run_tick = c._execute_tick

    def tick_and_displace():
        run_tick()
        if c.tick == tick:
            c.state.ee = c.state.ee + np.asarray(by)

    c._execute_tick = tick_and_displace
    return c


def test_a_displaced_robot_is_held_and_planned_cold_from_where_it_is():
    class Displace(FakePlanner):
        """Every plan after the first stays where the robot is (past a frozen prefix), as the
        server's plans start from current_pose."""

        def __call__(self, state, pose, previous, executed, frozen):
            plan = super().__call__(state, pose, previous, executed, frozen)
            if len(self.calls) > 1:
                plan.actions[frozen if previous is not None else 0:, :2] = pose[:2]
            return plan

    p = Displace([1.0, 0.25, 0.35, 0.25], length=21)
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5,
                      tick_limit=30, reanchor=0.10)
    lg = displaced_after(c, 5, [0.0, 0.2]).run()
    assert lg.reanchors == 1 and lg.reanchor_latencies == [0.35]
    # the replan in flight at tick 5 was dropped; the re-anchor plan is cold (no previous plan)
    cold = [k for k, call in enumerate(p.calls) if k > 0 and not call[0]]
    assert cold == [2]
    assert lg.hold_ticks >= cl.delay_ticks(0.35)
    # without the rule, the old plan's targets run on
    c2 = cl.Controller(FakePlanner([1.0, 0.25, 0.35, 0.25], length=21), world.initial_state(START), GOAL, closed=True,
                       every=4, default_latency=0.5, tick_limit=30)
    lg2 = displaced_after(c2, 5, [0.0, 0.2]).run()
    assert lg2.reanchors == 0 and lg2.hold_ticks == 0


class RefusingCold(FakePlanner):
    """Refuses (as the server's gate: FAILED_PRECONDITION) the cold plans numbered in `refuse`
    (0: the first call), after `latency` s each."""

    def __init__(self, latencies, refuse, latency=0.3, length=21):
        super().__init__(latencies, length)
        self.refuse, self.refused_latency, self.cold = set(refuse), latency, 0

    def __call__(self, state, pose, previous, executed, frozen):
        if previous is None:
            self.cold += 1
            if self.cold - 1 in self.refuse:
                self.calls.append((False, 0, 0))
                raise cl.ColdPlanRefused(self.refused_latency, "FAILED_PRECONDITION: keep_out (left wall, y > 0)")
        return super().__call__(state, pose, previous, executed, frozen)


def test_a_refused_cold_plan_is_planned_again_while_the_robot_holds():
    # The first plan is drawn again at rest (no ticks pass); a refused cold plan after the plan ran
    # out costs its call's ticks of hold, then the next sample runs.
    p = RefusingCold([1.0, 1.0, 1.0, 0.3, 0.3], refuse={0, 1, 3}, length=3)
    lg = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=100, tick_limit=12).run()
    assert lg.first_latency == 1.0 and lg.refused_cold == 1 and lg.ran_out == 1
    # 3 actions; the ran-out cold plan: refused (3 ticks held), then accepted (3 more held)
    assert lg.hold_ticks == 6 and p.calls[:2] == [(False, 0, 0)] * 2
    # every first plan refused: the episode fails unplanned, the robot never moved
    p = RefusingCold([1.0], refuse=range(cl.FIRST_PLAN_ATTEMPTS))
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, tick_limit=12)
    lg = c.run()
    assert not lg.success and lg.ticks == 0 and c.trace == [] and len(p.calls) == cl.FIRST_PLAN_ATTEMPTS


class _Refused(Exception):
    """A fake grpc.RpcError: the safety gate's FAILED_PRECONDITION."""

    def code(self):
        import grpc

        return grpc.StatusCode.FAILED_PRECONDITION

    def details(self):
        return "keep_out"


def _grpc_planner(refuse, candidates, first=None, cold_steps=None, **options):
    """A GrpcPlanner on a fake stub whose PlanOnce futures refuse the seeds in `refuse`."""
    import grpc
    from types import SimpleNamespace as NS

    class Refused(_Refused, grpc.RpcError):
        pass

    class Call:
        def __init__(self, req):
            self.req, self.cancelled = req, False

        def result(self):
            if self.req.options.seed in refuse:
                raise Refused()
            a = world.pose_action(START, 1.0)
            return NS(actions=[NS(values=list(a))] * 3, denoising_steps=100, seed=self.req.options.seed)

        def cancel(self):
            self.cancelled = True

    calls = []

    def future(req, timeout):
        calls.append(Call(req))
        return calls[-1]

    pb = NS(PlanOptions=lambda **k: NS(**k), Observation=lambda **k: NS(**k), PlanRequest=lambda **k: NS(**k))
    backend = NS(pb=pb, stub=NS(PlanOnce=NS(future=future)))
    args = NS(factors=3, steps=100, shrink=False, **options)
    return cl.GrpcPlanner(backend, b"goal", args, 5, 1.0, first, candidates, cold_steps), calls


def test_cold_candidates_go_out_together_and_the_first_accepted_in_seed_order_is_taken():
    s = cl.COLD_SEED_STRIDE
    state, pose = world.initial_state(START), world.pose_action(START, 1.0)
    planner, calls = _grpc_planner(refuse={5}, candidates=3)
    plan = planner(state, pose, None, 0, 0)
    assert [c.req.options.seed for c in calls] == [5, 5 + s, 5 + 2 * s]
    assert plan.ref.seed == 5 + s and planner.cold_refused == 1 and calls[2].cancelled
    # every candidate refused: one refusal for the controller to hold over; the next draw moves on
    planner, calls = _grpc_planner(refuse={5, 5 + s}, candidates=2)
    try:
        planner(state, pose, None, 0, 0)
        raise AssertionError("expected ColdPlanRefused")
    except cl.ColdPlanRefused:
        pass
    assert planner.cold_refused == 2
    assert planner(state, pose, None, 0, 0).ref.seed == 5 + 2 * s
    # the episode's shared first plan is handed out as it is, with no call
    first = cl.Plan(np.zeros((3, 8)), 1.0, 100)
    planner, calls = _grpc_planner(refuse=set(), candidates=3, first=first)
    assert planner(state, pose, None, 0, 0) is first and calls == []
    # cold plans after the first may run fewer steps
    planner, calls = _grpc_planner(refuse=set(), candidates=1, cold_steps=30)
    planner(state, pose, None, 0, 0)
    assert [c.req.options.sampling_steps for c in calls] == [30]


def test_with_a_step_latency_the_calls_latencies_are_modeled_from_their_steps():
    state, pose = world.initial_state(START), world.pose_action(START, 1.0)
    planner, _ = _grpc_planner(refuse={5}, candidates=1, step_latency=0.02)
    try:
        planner(state, pose, None, 0, 0)
        raise AssertionError("expected ColdPlanRefused")
    except cl.ColdPlanRefused as e:
        assert e.latency == 0.02 * 100  # the steps asked for
    assert planner(state, pose, None, 0, 0).latency == 0.02 * 100  # the plan's denoising_steps
    planner, _ = _grpc_planner(refuse=set(), candidates=1)
    assert planner(state, pose, None, 0, 0).latency < 1.0  # unset: the wall clock


def test_the_default_warm_start_level_is_the_servers():
    # The controller predicts its first replan from the level the server uses when none is set.
    import pathlib
    import re

    lib = pathlib.Path(__file__).resolve().parents[2] / "proto" / "src" / "lib.rs"
    m = re.search(r"pub const DEFAULT_WARM_START_LEVEL: f32 = ([0-9.]+);", lib.read_text())
    assert m and float(m.group(1)) == cl.DEFAULT_WARM_START_LEVEL


def test_wilson_interval_matches_the_closed_form_and_stays_in_zero_one():
    lo, hi = cl.wilson(9, 10)
    assert abs(lo - 0.5958) < 1e-3 and abs(hi - 0.9821) < 1e-3
    assert cl.wilson(0, 15)[0] == 0.0 and cl.wilson(15, 15)[1] == 1.0
    assert cl.wilson(0, 15)[1] > 0.0 and cl.wilson(15, 15)[0] < 1.0  # never a zero-width interval
    assert all(np.isnan(cl.wilson(0, 0)))


def test_paired_difference_is_over_the_same_episodes():
    same = [True, False, True, True]
    assert cl.paired_difference(same, same) == (0.0, 0.0, 0.0)
    assert cl.paired_difference([True] * 5, [False] * 5) == (1.0, 1.0, 1.0)
    a, b = [True] * 8 + [False] * 2, [True] * 9 + [False]
    m, lo, hi = cl.paired_difference(a, b)
    assert abs(m + 0.1) < 1e-12 and lo <= m <= hi and lo < 0.0 and hi == 0.0


def test_interval_lines_pair_warm_and_cold_by_task_and_episode():
    recs = []
    for e in range(4):
        for ctrl, ok in (("cold", True), ("warm", e != 0)):
            recs.append(dict(dist="none", ctrl=ctrl, task=[1, 1, e], ind=True, success=ok))
    lines = cl.interval_lines(recs, [("none", "none", None, "push")])
    warm = [ln for ln in lines if "warm replans" in ln][0]
    assert "| 75.0 (" in warm and ", 4 |" in warm and "-25.0 (" in warm
    assert [ln for ln in lines if "cold replans" in ln][0].count("100.0 (") == 1


def test_interval_lines_pool_the_same_task_and_episode_of_two_seeds():
    # --intervals A.json B.json of two draws: episode e of seed 0 and of seed 1 are two episodes
    recs = [dict(dist="none", ctrl=ctrl, seed=seed, task=[1, 1, 0], ind=True, success=ctrl == "cold" or seed == 0)
            for seed in (0, 1) for ctrl in ("cold", "warm")]
    lines = cl.interval_lines(recs, [("none", "none", None, "push")])
    warm = [ln for ln in lines if "warm replans" in ln][0]
    assert "| 50.0 (" in warm and ", 2 |" in warm and "-50.0 (" in warm


def test_a_due_replan_is_cold_once_the_command_has_held_still_for_stall_ticks():
    # FakePlanner's plans hover (2 mm a tick, the gripper open): still from the second tick on.
    p = FakePlanner([0.05], length=21)
    c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.05, tick_limit=13,
                      stall_ticks=6)
    lg = c.run()
    # ticks 1-4: a warm replan is due with 3 still ticks; ticks 5-8: 7 still ticks, so the
    # replan due at tick 8 is a cold plan from a hold; its hold does not count towards the next
    assert [prev for prev, *_ in p.calls[:3]] == [False, True, False]
    assert lg.stalled == 1 and lg.ran_out == 0 and lg.replans == 1
    assert c.still_ticks < 6


def test_a_moving_command_never_stalls():
    class Moving(FakePlanner):
        def __call__(self, state, pose, previous, executed, frozen):
            plan = super().__call__(state, pose, previous, executed, frozen)
            plan.actions[frozen:, 0] = START[0] + 0.03 * np.arange(frozen, len(plan.actions))
            return plan

    p = Moving([0.05], length=21)
    lg = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.05, tick_limit=16,
                       stall_ticks=2).run()
    assert lg.stalled == 0 and all(prev for prev, *_ in p.calls[1:])


def test_failures_are_told_apart_by_how_the_episode_ended():
    base = dict(success=False, collided=False, held=False, releases=[])
    assert cl.failure({**base, "success": True}) is None
    assert cl.failure({**base, "collided": True, "held": True}) == "collision"
    assert cl.failure({**base, "held": True, "releases": [[5, 0.2]]}) == "held at the end"
    assert cl.failure(base) == "never released"
    assert cl.failure({**base, "releases": [[20, 0.3], [40, 0.07]]}) == "last release 5–10 cm from the goal"
    assert cl.failure({**base, "releases": [[20, 0.34]]}) == "last release > 10 cm"
    recs = [dict(base, dist="none", ctrl="warm", success=True, releases=[[20, 0.06], [40, 0.02]]),
            dict(base, dist="none", ctrl="warm", releases=[[20, 0.06]])]
    row = cl.failure_lines(recs, [("none", "none", None, "push")])[-1]
    assert row == "| none | closed loop, warm replans | 1 | 0 | 1 | 0 | 0 | 0 | 1 of 2 | — / — |"  # records before the offset
    recs = [dict(base, dist="none", ctrl="warm", success=True, releases=[[20, 0.02, 0.01]]),
            dict(base, dist="none", ctrl="warm", releases=[[20, 0.06, 0.03], [40, 0.02, 0.0]])]
    row = cl.failure_lines(recs, [("none", "none", None, "push")])[-1]
    assert row == "| none | closed loop, warm replans | 1 | 0 | 1 | 0 | 0 | 0 | 0 of 1 | 2.0 / 2.8 |"


def test_a_release_records_how_far_off_the_gripper_held_the_cube():
    """releases: [tick, cube to goal, cube to gripper] (the grasp's offset, kept while it is held)."""
    s = world.initial_state(START)
    s.held, s.grip, s.cube = True, 0.0, s.cube + np.array([0.02, 0.0])
    open_at_goal = cl.Plan(np.stack([world.pose_action(GOAL - np.array([0.02, 0.0]), 1.0)] * 3), 0.0, 0, None)
    c = cl.Controller(lambda *_: open_at_goal, s, GOAL, closed=False)
    c.plan = open_at_goal
    c._execute_tick()
    (tick, to_goal, offset), = c.log.releases
    assert tick == 1 and offset == pytest.approx(0.02) and to_goal == pytest.approx(np.hypot(*(c.state.cube - GOAL)))


def demo_geometry() -> cl.HoldGeometry:
    import pathlib
    import tomllib

    bundle = pathlib.Path(__file__).resolve().parents[2] / "bundles" / "demo" / "bundle.toml"
    return cl.HoldGeometry.from_profile(tomllib.loads(bundle.read_text())["safety"])


def test_hold_clear_moves_a_pose_beside_a_wall_out_to_the_clearance_and_margin():
    geo = demo_geometry()  # the walls' clearance 3.5 cm, workspace ±0.44, step 10 cm
    # 4.5 cm from the left wall's face (x = -0.175), beside its y > 0 part: straight away from it
    q = cl.hold_clear(np.array([-0.22, 0.2, 0.05]), geo, 0.025)
    np.testing.assert_allclose(q, [-0.175 - 0.06, 0.2, 0.05], atol=1e-12)
    # beside the wall's end (y = 0.09) in the gap: away from its nearest point
    q = cl.hold_clear(np.array([-0.16, 0.05, 0.05]), geo, 0.025)
    assert abs(np.linalg.norm(q - [-0.16, 0.09, 0.05]) - 0.06) < 1e-9 and q[0] == -0.16
    # clear of everything: held exactly where it is
    p = np.array([-0.38, 0.0, 0.05])
    assert np.array_equal(cl.hold_clear(p, geo, 0.025), p)
    # near the rim: inside the workspace by the margin
    assert abs(cl.hold_clear(np.array([0.43, -0.3, 0.05]), geo, 0.025)[0] - 0.415) < 1e-12
    # never more than one step
    p = np.array([-0.22, 0.2, 0.05])
    assert abs(np.linalg.norm(cl.hold_clear(p, geo, 1.0) - p) - geo.max_step) < 1e-9


def test_a_displaced_robot_beside_a_wall_holds_clear_of_it():
    def held_after_push(margin):
        p = FakePlanner([1.0, 0.25, 0.45, 0.25], length=21)
        c = cl.Controller(p, world.initial_state(START), GOAL, closed=True, every=4, default_latency=0.5,
                          tick_limit=12, reanchor=0.10, hold_margin=margin, geometry=demo_geometry())
        # pushed after 5 actions to 4.5 cm from the left wall's face (x -0.22, y 0.2)
        displaced_after(c, 5, [-0.22 - (START[0] + 0.008), 0.2 - START[1]])  # from its 5th target
        c.run()
        return np.array(c.trace[5])  # the command after the push: the hold
    np.testing.assert_allclose(held_after_push(0.025)[:2], [-0.235, 0.2], atol=1e-12)
    # without a margin the hold is where the robot was found
    found = held_after_push(None)
    np.testing.assert_allclose(found[:2], [-0.22, 0.2], atol=1e-12)


def _grasp_at_2_release_at_11() -> np.ndarray:
    """14 actions whose gripper (index 7; 1 open) closes at action 2 and opens at 11."""
    acts = np.zeros((14, 8))
    acts[:, 7] = [1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1]
    return acts


def test_release_ahead_sees_the_gripper_open_within_a_clip_after_the_frozen_actions():
    acts = _grasp_at_2_release_at_11()
    assert cl.release_ahead(acts, 4) and cl.release_ahead(acts, 11)  # 11 - 4 < a clip; the release itself
    assert not cl.release_ahead(acts, 3)  # 3 + 8 = 11: one action too far
    assert not cl.release_ahead(acts, 12)  # already released
    assert not cl.release_ahead(acts, 0, within=2)  # the grasp (closing) is no release


def test_a_replan_before_a_release_takes_the_release_level_and_steps():
    acts = _grasp_at_2_release_at_11()
    assert cl.before_release(acts, 4, 0.3, 100, 1.0, 30) == (1.0, 30)
    assert cl.before_release(acts, 4, 0.3, 100, 0.6, None) == (0.6, 100)  # steps unset: --steps
    assert cl.before_release(acts, 12, 0.3, 100, 1.0, 30) == (0.3, 100)  # released already
    assert cl.before_release(acts, 4, None, 100, None, 30) == (None, 100)  # no release level: unchanged


def test_a_modeled_latency_is_steps_times_the_step_time_and_repeats():
    assert cl.modeled_latency(0.017, 30, 0.0, 5, 1) == 0.017 * 30
    a = [cl.modeled_latency(0.017, 30, 0.2, 5, c) for c in range(1, 200)]
    assert a == [cl.modeled_latency(0.017, 30, 0.2, 5, c) for c in range(1, 200)]  # a rerun has the same delays
    assert len(set(a)) == len(a) and all(x > 0 for x in a)
    assert 0.017 * 30 * 0.9 < float(np.median(a)) < 0.017 * 30 * 1.1  # the median factor is 1
    assert a != [cl.modeled_latency(0.017, 30, 0.2, 6, c) for c in range(1, 200)]  # another episode, other draws


def test_the_medoid_is_the_candidate_closest_to_the_others_after_the_frozen_actions():
    base = _grasp_at_2_release_at_11()
    near, far = base.copy(), base.copy()
    near[4:, 0] += 0.01
    far[4:, 0] += 0.2  # an outlier
    assert cl.medoid([far, base, near], 4) in (1, 2) and cl.medoid([far, near, base], 4) != 0
    assert cl.medoid([base, near, base], 4) == 0  # a tie: the first in seed order
    assert cl.medoid([far, base, near], 14) == 0  # nothing after the frozen actions: all alike
    late = base.copy()
    late[10:12, 7] = 1.0  # the same path, opened one action early
    assert cl.medoid([late, base, base], 0) == 1


def test_a_release_point_is_where_the_gripper_first_opens_from_closed():
    acts = _grasp_at_2_release_at_11()
    acts[:, :2] = np.arange(14)[:, None] * [0.01, 0.02]
    assert np.allclose(cl.release_point(acts), [0.11, 0.22])
    assert np.allclose(cl.release_point(acts, 11), [0.11, 0.22])  # the release itself
    assert cl.release_point(acts, 12) is None and cl.release_point(acts[:11]) is None
