"""The safety gate on the demo cell: how often each method's plans break the demo profile, and the
success of the compositional method with the profile's clip policy beside no gate.

Needs a running ``cvp-server`` on the demo bundle started with ``--safety-profile`` of an
annotate copy of the demo profile (``scripts/demo-eval.sh safety_eval`` does both). Every episode is planned
with the annotate profile (actions as made, their violations) and executed; the compositional
method's episodes are planned again with the demo profile (policy clip, same seed, so the same
plan, clipped) and executed too. The request carries the current end-effector pose (the start pose),
so the first action is gated as a step from it. Writes the ``<!-- safety:begin -->`` section of
docs/results.md (``--out``).
"""

from __future__ import annotations

import argparse
import collections
import concurrent.futures as cf
import os
import platform
import sys
import time

import numpy as np

from . import benchmark, world

REPO = benchmark.REPO


def plan(backend, sp, gp, method, mp, args, seed, profile):
    pb = backend.pb
    m = {"compositional": pb.METHOD_COMPOSITIONAL, "diffcollage": pb.METHOD_DIFFCOLLAGE, "unguided": pb.METHOD_UNGUIDED}[method]
    p = {"sync_async": pb.MESSAGE_PASSING_SYNC_ASYNC, "sync": pb.MESSAGE_PASSING_SYNC, "async": pb.MESSAGE_PASSING_ASYNC}[mp]
    opts = pb.PlanOptions(method=m, message_passing=p, factors=args.factors, sampling_steps=args.steps,
                          guidance_weight=args.guidance_weight, discount=args.discount, seed=seed, safety_profile=profile)
    s_png = benchmark.png_bytes(world.render(world.initial_state(sp)))
    g_png = benchmark.png_bytes(world.render(world.goal_state(gp)))
    current = world.pose_action(sp, 1.0)  # the open gripper above the cube, as the episode starts
    req = pb.PlanRequest(start=pb.Observation(encoded_image=s_png), goal=pb.Observation(encoded_image=g_png),
                         options=opts, current_pose=[float(v) for v in current])
    res = backend.stub.PlanOnce(req, timeout=600)
    acts = benchmark.action_array(res)
    kinds = [pb.ViolationKind.Name(v.kind).removeprefix("VIOLATION_KIND_").lower() for v in res.safety.violations]
    return acts, kinds, pb.SafetyOutcome.Name(res.safety.outcome).removeprefix("SAFETY_OUTCOME_").lower()


def episode(backend, args, name, seed, i, j, e):
    method, mp = benchmark.METHOD_SPECS[name]
    sp, gp, plan_seed = benchmark.episode_setup(seed, i, j, e)
    acts, kinds, _ = plan(backend, sp, gp, method, mp, args, plan_seed, args.annotate_profile)
    fin, _ = world.execute(sp, acts)
    motion = [k for k in kinds if k not in ("quaternion_norm", "quaternion_sign")]
    rec = {"method": name, "ind": world.in_distribution(i, j), "flagged": bool(kinds), "flagged_motion": bool(motion), "kinds": kinds,
           "success": bool(world.success(fin, gp)), "collided": bool(fin.collided)}
    if name in args.clip_methods:
        import grpc

        try:
            clipped, _, outcome = plan(backend, sp, gp, method, mp, args, plan_seed, args.clip_profile)
            fin, _ = world.execute(sp, clipped)
            rec["clip_success"] = bool(world.success(fin, gp))
        except grpc.RpcError as err:  # the gate refused it (e.g. through a keep-out box): a failure
            if err.code() != grpc.StatusCode.FAILED_PRECONDITION:
                raise
            outcome, rec["clip_success"] = "rejected", False
        rec["clip_outcome"] = outcome
    return rec


def pct(xs):
    return f"{100.0 * np.mean(xs):.1f}" if len(xs) else "–"


def section(records, args, elapsed, cmd):
    lines = ["<!-- safety:begin -->", "## Safety gate (demo profile)", "",
             "Produced by `scripts/demo-eval.sh safety_eval` (`training/cvp_train/safety_eval.py`); command:", "",
             "```", cmd, "```", "",
             f"- {time.strftime('%Y-%m-%d')}, {benchmark_cpu()}, {os.cpu_count()} CPUs; "
             f"wall time {elapsed / 60:.1f} min",
             f"- seeds {args.seeds} × {args.episodes} episodes × 9 tasks per method; factors {args.factors}, "
             f"steps {args.steps}, g_r {args.guidance_weight}, γ {args.discount}; the request carries the start pose as "
             "`current_pose`",
             "- flagged: the plan as made breaks at least one limit of the demo profile (`demo-cell`, "
             "docs/operations.md); success without the gate executes the plan as made; with `clip` the "
             "server's clipped plan (a rejected plan counts as a failure); motion: a limit other than the "
             "quaternion's norm and sign (which clip fixes by normalising, without moving the arm)", "",
             "| method | plans | flagged % | flagged IND / OOD % | flagged, motion % | flagged among failures % | flagged among successes % | top violation kinds (plans) | success, no gate IND / OOD % | success, clip IND / OOD % |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in args.methods:
        rs = [r for r in records if r["method"] == name]
        ind = [r for r in rs if r["ind"]]
        ood = [r for r in rs if not r["ind"]]
        kinds = collections.Counter(k for r in rs for k in set(r["kinds"]))
        top = ", ".join(f"{k} ({v})" for k, v in kinds.most_common(3)) or "–"
        fails = [r["flagged"] for r in rs if not r["success"]]
        oks = [r["flagged"] for r in rs if r["success"]]
        clip = "–"
        if name in args.clip_methods:
            clip = f"{pct([r['clip_success'] for r in ind])} / {pct([r['clip_success'] for r in ood])}"
        lines.append(f"| {benchmark.METHOD_TITLES[name]} | {len(rs)} | {pct([r['flagged'] for r in rs])} | "
                     f"{pct([r['flagged'] for r in ind])} / {pct([r['flagged'] for r in ood])} | "
                     f"{pct([r['flagged_motion'] for r in rs])} | {pct(fails)} | {pct(oks)} | {top} | "
                     f"{pct([r['success'] for r in ind])} / {pct([r['success'] for r in ood])} | {clip} |")
    clip_outcomes = collections.Counter(r["clip_outcome"] for r in records if "clip_outcome" in r)
    lines += ["", f"Outcomes of the clip requests: {dict(clip_outcomes)}.", "<!-- safety:end -->"]
    return "\n".join(lines)


def benchmark_cpu():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--server", required=True)
    ap.add_argument("--methods", nargs="+", default=list(benchmark.METHOD_SPECS), choices=list(benchmark.METHOD_SPECS))
    ap.add_argument("--clip-methods", nargs="+", default=["sync_async"], choices=list(benchmark.METHOD_SPECS))
    ap.add_argument("--annotate-profile", default="demo-cell-annotate")
    ap.add_argument("--clip-profile", default="demo-cell")
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--guidance-weight", type=float, default=0.6)
    ap.add_argument("--discount", type=float, default=0.6)
    ap.add_argument("--concurrency", type=int, default=4)
    ap.add_argument("--out", help="docs/results.md: its safety section is replaced")
    a = ap.parse_args(argv)
    backend = benchmark.GrpcBackend(a.server)
    jobs = [(n, s, i, j, e) for n in a.methods for s in a.seeds for i in range(world.N_CONFIGS)
            for j in range(world.N_CONFIGS) for e in range(a.episodes)]
    t0 = time.perf_counter()
    records = []
    with cf.ThreadPoolExecutor(a.concurrency) as pool:
        for k, rec in enumerate(pool.map(lambda job: episode(backend, a, *job), jobs)):
            records.append(rec)
            if (k + 1) % 20 == 0:
                print(f"{k + 1}/{len(jobs)} episodes ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    cmd = "python -m cvp_train.safety_eval " + " ".join(argv if argv is not None else sys.argv[1:])
    text = section(records, a, time.perf_counter() - t0, cmd)
    print(text)
    if a.out:
        write_results_section("safety", text, a.out)
    return 0


def write_results_section(name: str, text: str, out: str) -> None:
    """Replaces the `<!-- NAME:begin -->` section of `out` (scripts/bench_stats.py)."""
    sys.path.insert(0, os.path.join(REPO, "scripts"))
    from bench_stats import write_section

    write_section(name, text, doc=__import__("pathlib").Path(out))


if __name__ == "__main__":
    sys.exit(main())
