"""Warm vs cold replans on the demo cell (docs/results.md, "Replanning"; one replan per episode: the
closed loop with disturbances is cvp_train.closed_loop_eval).

Per episode: a cold plan P0 from the start; `--executed` of its actions run in the simulator; the
scene is then observed and replanned from that observation with P0 as the previous plan and its
next `--frozen` actions frozen, once warm (`warm_start_level` `--level`) and once cold (level 1:
every step). Each spliced trajectory (P0's executed actions, then the replan's) runs to the end.
Reports denoising steps, replan latency p50/p95, the hand-over jump (last frozen action to the
first new one, xy) and the success of the spliced trajectories. Needs a running cvp-server on the
demo bundle (``scripts/demo-eval.sh replan_eval``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

from . import benchmark, world
from .safety_eval import benchmark_cpu, write_results_section


def request(pb, s_png, g_png, args, seed, current, previous=None, executed=0, frozen=0, level=None):
    """A plan request from a start and a goal PNG; with `previous` (a PlanResult) a replan of it
    (`level` None: the server's default warm start). Also used by cvp_train.closed_loop_eval."""
    opts = pb.PlanOptions(factors=args.factors, sampling_steps=args.steps, seed=seed)
    req = pb.PlanRequest(start=pb.Observation(encoded_image=s_png), goal=pb.Observation(encoded_image=g_png),
                         options=opts, current_pose=[float(v) for v in current])
    if previous is not None:
        req.replan.previous.plan_id = previous.plan_id
        req.replan.previous.latent_plan.CopyFrom(previous.latent_plan)
        req.replan.previous.actions.extend(previous.actions)
        req.replan.executed_actions = executed
        req.replan.frozen_actions = frozen
        if level is not None:
            req.replan.warm_start_level = level
    return req


def episode(backend, args, i, j, e):
    pb, stub = backend.pb, backend.stub
    sp, gp, seed = benchmark.episode_setup(args.seed, i, j, e)
    g_png = benchmark.png_bytes(world.render(world.goal_state(gp)))
    s = world.initial_state(sp)
    p0 = stub.PlanOnce(request(pb, benchmark.png_bytes(world.render(s)), g_png, args, seed, world.pose_action(sp, 1.0)), timeout=600)
    a0 = benchmark.action_array(p0)
    for a in a0[: args.executed]:
        s = world.step(s, a)
    obs = benchmark.png_bytes(world.render(s))
    current = world.pose_action(s.ee, s.grip)
    out = {"ind": world.in_distribution(i, j)}
    for name, level in (("warm", args.level), ("cold", 1.0)):
        t0 = time.perf_counter()
        r = stub.PlanOnce(request(pb, obs, g_png, args, seed + 1, current, p0, args.executed, args.frozen, level), timeout=600)
        latency = time.perf_counter() - t0
        acts = benchmark.action_array(r)
        f = args.frozen
        jump = float(np.hypot(*(acts[f, :2] - acts[f - 1, :2]))) if f > 0 else float(np.hypot(*(acts[0, :2] - s.ee)))
        fin, _ = world.execute(sp, np.concatenate([a0[: args.executed], acts]))
        out[name] = {"steps": r.denoising_steps, "latency": latency, "jump": jump, "success": bool(world.success(fin, gp)),
                     "frozen_ok": bool(np.array_equal(acts[:f].astype(np.float32), a0[args.executed:args.executed + f].astype(np.float32)))}
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", required=True)
    ap.add_argument("--episodes", type=int, default=2, help="per task (9 tasks)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--executed", type=int, default=6)
    ap.add_argument("--frozen", type=int, default=3)
    ap.add_argument("--level", type=float, default=0.3)
    ap.add_argument("--out", help="docs/results.md: its replan section is replaced")
    a = ap.parse_args(argv)
    backend = benchmark.GrpcBackend(a.server)
    t0 = time.perf_counter()
    recs = [episode(backend, a, i, j, e) for i in range(3) for j in range(3) for e in range(a.episodes)]
    cmd = "python -m cvp_train.replan_eval " + " ".join(argv if argv is not None else sys.argv[1:])
    lines = ["<!-- replan:begin -->", "## Replanning: warm vs cold (one replan per episode)", "",
             "Produced by `scripts/demo-eval.sh replan_eval` (`training/cvp_train/replan_eval.py`); command:", "", "```", cmd, "```", "",
             f"- {time.strftime('%Y-%m-%d')}, {benchmark_cpu()}, {os.cpu_count()} CPUs, replans one at a time; wall time {(time.perf_counter() - t0) / 60:.1f} min",
             f"- {len(recs)} episodes (9 tasks × {a.episodes}); a cold plan of {a.factors} factors × {a.steps} steps, {a.executed} of its actions "
             f"executed, then a replan from the observation with the next {a.frozen} actions frozen; no disturbance (the closed loop "
             "with disturbances: the section below)",
             "- success: the spliced trajectory (executed actions, then the replan's) reaches the goal; jump: xy distance from the last "
             "frozen action to the first new one", "",
             "| replan | denoising steps | latency p50 / p95 (s) | hand-over jump mean / max (cm) | frozen prefix bit-identical | success IND / OOD % |",
             "| --- | --- | --- | --- | --- | --- |"]
    for name in ("warm", "cold"):
        rs = [r[name] for r in recs]
        lat = np.array([r["latency"] for r in rs])
        jumps = np.array([r["jump"] for r in rs]) * 100
        ind = [r[name]["success"] for r in recs if r["ind"]]
        ood = [r[name]["success"] for r in recs if not r["ind"]]
        title = f"warm (level {a.level})" if name == "warm" else "cold (level 1)"
        lines.append(f"| {title} | {np.mean([r['steps'] for r in rs]):.0f} | {np.percentile(lat, 50):.2f} / {np.percentile(lat, 95):.2f} | "
                     f"{jumps.mean():.2f} / {jumps.max():.2f} | {sum(r['frozen_ok'] for r in rs)}/{len(rs)} | "
                     f"{100 * np.mean(ind):.1f} / {100 * np.mean(ood):.1f} |")
    lines.append("<!-- replan:end -->")
    text = "\n".join(lines)
    print(text)
    if a.out:
        write_results_section("replan", text, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
