"""Hostile replan and clock fields from a grpcio client (issues 15 and 18): every nonsense value of
ReplanContext, ControllerClock and current_pose (integer extremes and u32 wrap, non-finite and
out-of-range levels, a tampered previous plan, overflowing shapes and clock arithmetic) is
INVALID_ARGUMENT naming its field, on PlanOnce and on Plan, never INTERNAL or UNKNOWN; the edge
values that are valid plan; and the server goes on serving.
"""

import math
import time

import grpc
import numpy as np
import pytest

from conftest import running_server
from cvp_train import reference as ref

U32_MAX = 2**32 - 1
I64_MAX = 2**63 - 1
I64_MIN = -(2**63)


@pytest.fixture(scope="module")
def server(tiny_bundle):
    with running_server(tiny_bundle, "--threads", "1") as s:
        yield s


def setup(server, tiny_bundle):
    pb = server.pb
    b = ref.Bundle(tiny_bundle)
    n = int(np.prod(b.latent_shape))

    def obs(v):
        return pb.Observation(latent=pb.Tensor(shape=list(b.latent_shape), data=[v] * n))

    def opts(factors=2):
        return pb.PlanOptions(factors=factors, sampling_steps=6, seed=3)

    cold = server.stub.PlanOnce(pb.PlanRequest(start=obs(-0.5), goal=obs(0.5), options=opts()), timeout=120)

    def previous(**edit):
        p = pb.PreviousPlan(plan_id=cold.plan_id, latent_plan=cold.latent_plan, actions=cold.actions)
        for k, v in edit.items():
            if k == "latent_plan":
                p.latent_plan.CopyFrom(v)
            elif k == "actions":
                del p.actions[:]
                p.actions.extend(v)
            else:
                setattr(p, k, v)
        return p

    def replan(executed=1, frozen=0, level=None, factors=2, prev=None, **fields):
        ctx = pb.ReplanContext(previous=prev or previous(), executed_actions=executed, frozen_actions=frozen)
        if level is not None:
            ctx.warm_start_level = level
        return pb.PlanRequest(start=obs(-0.4), goal=obs(0.5), options=opts(factors), replan=ctx, **fields)

    return pb, b, cold, previous, replan


def clock(pb, offset=0, round_trip=1_000_000, age_ns=0):
    # offset = server - controller clock; an observation age_ns old on the server's clock
    return pb.ControllerClock(offset_ns=offset, round_trip_ns=round_trip, observation_time_ns=time.time_ns() - offset - age_ns)


def test_hostile_replan_and_clock_fields_are_invalid_argument_naming_the_field(server, tiny_bundle):
    pb, b, cold, previous, replan = setup(server, tiny_bundle)
    actions = len(cold.actions)
    shifted = pb.Tensor(shape=cold.latent_plan.shape, data=[v + 0.25 for v in cold.latent_plan.data])
    huge = pb.Tensor(shape=[2**31, 2**31, 2**31, 2**31], data=cold.latent_plan.data)
    long_latent = pb.Tensor(shape=[2000] + list(cold.latent_plan.shape[1:]),
                            data=list(cold.latent_plan.data) * math.ceil(2000 / cold.latent_plan.shape[0]))
    del long_latent.data[2000 * int(np.prod(cold.latent_plan.shape[1:])):]
    one_action_short = list(cold.actions)[:-1]
    dim = len(cold.actions[0].values)
    cases = [
        # executed / frozen counts: past the plan, integer extremes, a sum that wraps in u32
        ("replan.executed_actions", replan(executed=actions + 1)),
        ("replan.executed_actions", replan(executed=U32_MAX)),
        ("replan.frozen_actions", replan(executed=1, frozen=U32_MAX)),
        ("replan.frozen_actions", replan(executed=1, frozen=actions)),
        (("replan.executed_actions", "replan.frozen_actions"), replan(executed=2**31, frozen=2**31)),
        (("replan.executed_actions", "replan.frozen_actions"), replan(executed=U32_MAX, frozen=1)),
        # a previous plan whose frames from k on do not fit a one-factor plan
        ("replan.executed_actions", replan(executed=1, factors=1)),
        # the warm start level: (0, 1] and finite
        *[("replan.warm_start_level", replan(level=v)) for v in
          (float("nan"), float("inf"), float("-inf"), 0.0, -0.0, -0.1, 1.0000001, 2.0, 1e30)],
        # a previous plan that is not the plan its id names, or not a plan at all
        ("replan.previous", replan(prev=previous(plan_id=""))),
        ("replan.previous", replan(prev=previous(plan_id="x" + cold.plan_id[1:]))),
        ("replan.previous", replan(prev=previous(plan_id="\x00\n" * 64))),
        ("replan.previous", replan(prev=previous(latent_plan=shifted))),
        ("replan.previous", replan(prev=previous(latent_plan=huge))),
        ("replan.previous", replan(prev=previous(latent_plan=long_latent))),
        ("replan.previous", replan(prev=previous(latent_plan=pb.Tensor()))),
        ("replan.previous", replan(prev=previous(actions=one_action_short))),
        ("replan.previous", replan(prev=previous(actions=[]))),
        ("replan.previous", replan(prev=pb.PreviousPlan())),
        # the pose now: action_dim finite values, a quaternion with an orientation
        ("current_pose", replan(current_pose=[float("nan")] * dim)),
        ("current_pose", replan(current_pose=[0.0] * (dim - 1))),
        ("current_pose", replan(current_pose=[0.0] * (dim + 1))),
        ("current_pose", replan(current_pose=[float("inf")] + [0.0] * (dim - 1))),
        # the controller's clock: round trip 0 .. 60 s, a recent observation, no overflow
        ("clock.round_trip_ns", replan(clock=clock(pb, round_trip=-1))),
        ("clock.round_trip_ns", replan(clock=clock(pb, round_trip=61_000_000_000))),
        ("clock.round_trip_ns", replan(clock=clock(pb, round_trip=I64_MAX))),
        ("clock.round_trip_ns", replan(clock=clock(pb, round_trip=I64_MIN))),
        ("clock.observation_time_ns", replan(clock=clock(pb, age_ns=120_000_000_000))),
        ("clock.observation_time_ns", replan(clock=clock(pb, age_ns=-30_000_000_000))),
        (("clock.offset_ns", "clock.observation_time_ns"),
         replan(clock=pb.ControllerClock(offset_ns=I64_MAX, round_trip_ns=1000, observation_time_ns=I64_MAX))),
        (("clock.offset_ns", "clock.observation_time_ns"),
         replan(clock=pb.ControllerClock(offset_ns=I64_MIN, round_trip_ns=1000, observation_time_ns=I64_MIN))),
        (("clock.offset_ns", "clock.observation_time_ns"),
         replan(clock=pb.ControllerClock(offset_ns=I64_MAX, round_trip_ns=0, observation_time_ns=I64_MIN))),
    ]
    for field, request in cases:
        fields = field if isinstance(field, tuple) else (field,)
        for rpc in ("PlanOnce", "Plan"):
            with pytest.raises(grpc.RpcError) as e:
                if rpc == "PlanOnce":
                    server.stub.PlanOnce(request, timeout=60)
                else:
                    list(server.stub.Plan(request, timeout=60))
            code, message = e.value.code(), e.value.details()
            assert code == grpc.StatusCode.INVALID_ARGUMENT, (fields, rpc, code, message)
            assert any(f in message for f in fields), (fields, rpc, message)
    # The server goes on: a cold plan and a warm replan of the same previous plan.
    server.stub.PlanOnce(pb.PlanRequest(start=cold_start(pb, b), goal=cold_start(pb, b), options=pb.PlanOptions(factors=2, sampling_steps=3, seed=1)), timeout=60)
    warm = server.stub.PlanOnce(replan(executed=1, frozen=2), timeout=60)
    assert warm.frozen_actions == 2
    assert [list(a.values) for a in warm.actions[:2]] == [list(a.values) for a in cold.actions[1:3]]


def cold_start(pb, b):
    n = int(np.prod(b.latent_shape))
    return pb.Observation(latent=pb.Tensor(shape=list(b.latent_shape), data=[0.1] * n))


def test_edge_values_that_are_valid_plan(server, tiny_bundle):
    pb, b, cold, previous, replan = setup(server, tiny_bundle)
    actions = len(cold.actions)
    # the smallest warm start level runs a single step; 1 runs all of them (a cold plan's count)
    tiny = server.stub.PlanOnce(replan(level=1e-30), timeout=60)
    assert tiny.denoising_steps == 1
    full = server.stub.PlanOnce(replan(level=1.0), timeout=60)
    assert full.denoising_steps == 6
    # every action but the last executed: the rest of the plan is the prior; the most frozen
    last = server.stub.PlanOnce(replan(executed=actions - 1, frozen=1), timeout=60)
    assert last.actions[0].index == actions - 1 and last.frozen_actions == 1
    # a longer new plan than the previous one (16 factors from 2)
    longer = server.stub.PlanOnce(replan(executed=1, factors=16), timeout=120)
    assert len(longer.actions) == 16 * (b.clip_frames - 1)
    # a clock whose offset is years (the controller's clock need not be the server's)
    years = 10 * 365 * 86400 * 10**9
    offset = server.stub.PlanOnce(replan(clock=clock(pb, offset=years)), timeout=60)
    assert offset.schedule.valid_until_ns > offset.schedule.first_action_ns > 0
    # a previous plan's action times are not part of it (recomputed): NaN is ignored
    timeless = [pb.Action(time_s=float("nan"), values=a.values, index=a.index) for a in cold.actions]
    again = server.stub.PlanOnce(replan(executed=1, frozen=2, prev=previous(actions=timeless)), timeout=60)
    assert [list(a.values) for a in again.actions[:2]] == [list(a.values) for a in cold.actions[1:3]]
    assert all(math.isfinite(a.time_s) for a in again.actions)
