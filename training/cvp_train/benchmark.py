"""IND/OOD compositional planning benchmark of the demo robot cell.

For every start-goal pair (i, j) of the cell (IND: i == j, demonstrated; OOD: i != j, never
demonstrated) and every episode, the harness samples randomised start/goal poses, renders the start
and goal images, asks the planner for a plan, executes the returned actions open-loop in the
simulator and judges success (cube released within 5 cm of the goal pose, no collision).

Planners ("backends"):

* ``--server HOST:PORT``: the running ``cvp-server`` over gRPC (Python client generated at run time
  from ``proto/`` with grpc_tools.protoc), ``PlanOnce`` per episode (``--stream`` uses ``Plan``);
* ``--inprocess``: the Python reference sampler (cvp_train.reference) on the same bundle.

Example (writes docs/results.md):

    python -m cvp_train.benchmark --server 127.0.0.1:50051 --bundle ../bundles/demo \
        --seeds 0 1 2 --episodes 10 --out ../docs/results.md --json /tmp/bench.json

Video-quality metrics on the decoded plan frames f_0..f_{L-1} (pixels in [0, 1]; defined in the
spirit of VBench, with simple pixel-space feature extractors instead of learned networks):

* motion smoothness  MS = 1 - mean_{k=1..L-2} mean_px |f_k - (f_{k-1} + f_{k+1}) / 2|
  (VBench: a frame interpolator predicts dropped frames; here the interpolator is the linear blend
  of the neighbours, so MS = 1 for piecewise-static or linearly blending frames);
* background consistency  BC = mean_{k=1..L-1} (c(f_0, f_k) + c(f_{k-1}, f_k)) / 2 with
  c(a, b) = fraction of pixels whose largest channel difference is below 0.1
  (VBench: cosine similarity of CLIP features to the first and the previous frame).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import io
import json
import math
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from . import world

METHOD_SPECS = {
    # name: (method, message_passing)
    "sync_async": ("compositional", "sync_async"),
    "sync": ("compositional", "sync"),
    "async": ("compositional", "async"),
    "diffcollage": ("diffcollage", "sync_async"),
    "unguided": ("unguided", "sync_async"),
}
METHOD_TITLES = {
    "sync_async": "compositional, sync+async (ours)",
    "sync": "compositional, sync only",
    "async": "compositional, async only",
    "diffcollage": "DiffCollage / GSC",
    "unguided": "no guidance (independent DDIM)",
}
REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


# ----------------------------------------------------------------------------------------------
# Metrics
# ----------------------------------------------------------------------------------------------


def motion_smoothness(frames_u8: np.ndarray) -> float:
    f = frames_u8.astype(np.float32) / 255.0
    if len(f) < 3:
        return 1.0
    mid = 0.5 * (f[:-2] + f[2:])
    return float(1.0 - np.abs(f[1:-1] - mid).mean())


def background_consistency(frames_u8: np.ndarray, tol: float = 0.1) -> float:
    f = frames_u8.astype(np.float32) / 255.0
    if len(f) < 2:
        return 1.0

    def c(a, b):
        return float((np.abs(a - b).max(axis=-1) < tol).mean())

    return float(np.mean([(c(f[0], f[k]) + c(f[k - 1], f[k])) / 2 for k in range(1, len(f))]))


def png_bytes(img_u8: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(img_u8).save(buf, format="PNG")
    return buf.getvalue()


# ----------------------------------------------------------------------------------------------
# Backends
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass
class PlanReply:
    actions: np.ndarray  # [K, 8]
    latent_plan: np.ndarray | None  # [L, C, h, w]
    boundary_residual: float
    start_residual: float
    goal_residual: float
    server_seconds: float  # the planner's own total (stats.total_seconds)
    sampling_seconds: float


def generate_stubs(proto_root: str = os.path.join(REPO, "proto"), out_dir: str | None = None) -> str:
    """Generate planner_pb2 / planner_pb2_grpc into out_dir (a temp dir by default); returns it."""
    from grpc_tools import protoc
    import grpc_tools

    out_dir = out_dir or tempfile.mkdtemp(prefix="cvp-pb-")
    inc = os.path.join(os.path.dirname(grpc_tools.__file__), "_proto")
    src = os.path.join(proto_root, "cvp", "planner", "v1", "planner.proto")
    rc = protoc.main(["grpc_tools.protoc", f"-I{proto_root}", f"-I{inc}", f"--python_out={out_dir}", f"--grpc_python_out={out_dir}", src])
    if rc != 0:
        raise RuntimeError(f"protoc failed ({rc}) for {src}")
    for d in ("cvp", "cvp/planner", "cvp/planner/v1"):
        open(os.path.join(out_dir, d, "__init__.py"), "a").close()
    return out_dir


def action_array(result) -> np.ndarray:
    """A PlanResult's actions as an (actions, action_dim) float64 array."""
    return np.asarray([list(a.values) for a in result.actions], np.float64)


class GrpcBackend:
    name = "grpc"

    def __init__(self, address: str, stream: bool = False, timeout_s: float = 600.0):
        import grpc

        stub_dir = generate_stubs()
        if stub_dir not in sys.path:
            sys.path.insert(0, stub_dir)
        from cvp.planner.v1 import planner_pb2, planner_pb2_grpc  # type: ignore

        self.pb = planner_pb2
        self.channel = grpc.insecure_channel(address, options=[("grpc.max_receive_message_length", 64 << 20)])
        grpc.channel_ready_future(self.channel).result(timeout=60)
        self.stub = planner_pb2_grpc.PlannerStub(self.channel)
        self.stream = stream
        self.timeout_s = timeout_s
        self.info = self.stub.GetModelInfo(planner_pb2.GetModelInfoRequest(), timeout=30)

    def describe(self) -> str:
        i = self.info
        return f"cvp-server over gRPC (bundle {i.bundle_name} {i.bundle_hash[:12]}, device {i.device})"

    def plan(self, start_png: bytes, goal_png: bytes, method: str, mp: str, factors: int, steps: int, gr: float, gamma: float, seed: int) -> PlanReply:
        pb = self.pb
        m = {"compositional": pb.METHOD_COMPOSITIONAL, "diffcollage": pb.METHOD_DIFFCOLLAGE, "unguided": pb.METHOD_UNGUIDED}[method]
        p = {"sync_async": pb.MESSAGE_PASSING_SYNC_ASYNC, "sync": pb.MESSAGE_PASSING_SYNC, "async": pb.MESSAGE_PASSING_ASYNC}[mp]
        opts = pb.PlanOptions(method=m, message_passing=p, factors=factors, sampling_steps=steps, guidance_weight=gr, discount=gamma, seed=seed)
        req = pb.PlanRequest(start=pb.Observation(encoded_image=start_png), goal=pb.Observation(encoded_image=goal_png), options=opts)
        if self.stream:
            res = None
            for ev in self.stub.Plan(req, timeout=self.timeout_s):
                if ev.WhichOneof("event") == "result":
                    res = ev.result
            if res is None:
                raise RuntimeError("stream ended without a result")
        else:
            res = self.stub.PlanOnce(req, timeout=self.timeout_s)
        acts = action_array(res)
        lp = None
        if res.latent_plan.shape:
            lp = np.asarray(res.latent_plan.data, np.float32).reshape(list(res.latent_plan.shape))
        st = res.stats
        return PlanReply(acts, lp, st.boundary_residual, st.start_residual, st.goal_residual, st.total_seconds, st.sampling_seconds)


class ReferenceBackend:
    name = "reference"

    def __init__(self, bundle_dir: str):
        from . import reference

        self.ref = reference
        self.bundle = reference.Bundle(bundle_dir)

    def describe(self) -> str:
        return "Python reference sampler in-process (cvp_train.reference, same TorchScript files)"

    def plan(self, start_png, goal_png, method, mp, factors, steps, gr, gamma, seed) -> PlanReply:
        import torch

        t0 = time.perf_counter()
        b = self.bundle
        lat = b.encode_images(np.stack([b.load_image(start_png), b.load_image(goal_png)]))
        out = self.ref.sample(b, lat[0], lat[1], self.ref.Options(method, mp, factors, steps, gr, gamma, seed))
        acts = b.actions(out.plan)
        dt = time.perf_counter() - t0
        return PlanReply(acts, out.plan.numpy(), out.boundary_residual, out.start_residual, out.goal_residual, dt, out.sampling_seconds)


# ----------------------------------------------------------------------------------------------
# The benchmark
# ----------------------------------------------------------------------------------------------


def episode_setup(seed: int, i: int, j: int, e: int):
    rng = np.random.default_rng([seed, i, j, e])
    sp, gp = world.sample_task(rng, i, j)
    plan_seed = (seed * 1_000_003 + (i * world.N_CONFIGS + j) * 10_007 + e) & ((1 << 63) - 1)
    return sp, gp, plan_seed


def run_episode(backend, decoder, key, args, spec):
    name, seed, i, j, e = key
    method, mp = spec
    sp, gp, plan_seed = episode_setup(seed, i, j, e)
    s_png = png_bytes(world.render(world.initial_state(sp)))
    g_png = png_bytes(world.render(world.goal_state(gp)))
    t0 = time.perf_counter()
    rep = backend.plan(s_png, g_png, method, mp, args.factors, args.steps, args.guidance_weight, args.discount, plan_seed)
    wall = time.perf_counter() - t0
    fin, states = world.execute(sp, rep.actions)
    ok = world.success(fin, gp)
    rec = {
        "method": name, "seed": seed, "start": i, "goal": j, "episode": e, "ind": world.in_distribution(i, j),
        "success": bool(ok), "collided": bool(fin.collided), "held_at_end": bool(fin.held),
        "cube_err_m": float(np.hypot(*(fin.cube - gp))), "boundary_residual": float(rep.boundary_residual),
        "start_residual": float(rep.start_residual), "goal_residual": float(rep.goal_residual),
        "plan_seconds": float(wall), "server_seconds": float(rep.server_seconds), "sampling_seconds": float(rep.sampling_seconds),
    }
    if decoder is not None and rep.latent_plan is not None:
        frames = decoder(rep.latent_plan)
        rec["motion_smoothness"] = motion_smoothness(frames)
        rec["background_consistency"] = background_consistency(frames)
    return rec


def make_decoder(bundle_dir: str | None):
    if not bundle_dir:
        return None
    import torch

    from .reference import Bundle

    b = Bundle(bundle_dir)
    lock = __import__("threading").Lock()

    def dec(lp):
        with lock, torch.no_grad():
            return b.decode_latents(torch.from_numpy(lp))

    return dec


def mean_std(xs):
    xs = np.asarray(xs, np.float64)
    if len(xs) == 0:
        return float("nan"), float("nan")
    return float(xs.mean()), float(xs.std(ddof=0))


def summarise(records, methods, seeds):
    rows = {}
    for m in methods:
        rs = [r for r in records if r["method"] == m]
        row = {}
        for split, ind in (("ind", True), ("ood", False)):
            per_seed = []
            for s in seeds:
                sub = [r["success"] for r in rs if r["seed"] == s and r["ind"] == ind]
                if sub:
                    per_seed.append(100.0 * np.mean(sub))
            row[split] = mean_std(per_seed)
        for k in ("boundary_residual", "plan_seconds", "server_seconds", "motion_smoothness", "background_consistency", "cube_err_m"):
            vals = [r[k] for r in rs if k in r]
            row[k] = mean_std(vals)
        row["collision_rate"] = float(np.mean([r["collided"] for r in rs])) if rs else float("nan")
        row["n"] = len(rs)
        mat = np.zeros((world.N_CONFIGS, world.N_CONFIGS))
        for i in range(world.N_CONFIGS):
            for j in range(world.N_CONFIGS):
                sub = [r["success"] for r in rs if r["start"] == i and r["goal"] == j]
                mat[i, j] = 100.0 * np.mean(sub) if sub else float("nan")
        row["matrix"] = mat.tolist()
        rows[m] = row
    return rows


def _fmt(ms, digits=0, pct=False):
    m, s = ms
    if math.isnan(m):
        return "n/a"
    return f"{m:.{digits}f} ± {s:.{digits}f}"


def bundle_section(bundle_dir: str) -> list[str]:
    import tomllib

    from .export import bundle_hash

    try:
        with open(os.path.join(bundle_dir, "bundle.toml"), "rb") as f:
            m = tomllib.load(f)
    except OSError:
        return []
    size = sum(os.path.getsize(os.path.join(r, f)) for r, _, fs in os.walk(bundle_dir) for f in fs)
    tr = m.get("training", {})
    cfg = tr.get("config", {})
    met = tr.get("metrics", {})
    out = ["## Bundle\n"]
    out.append(f"- `{os.path.relpath(bundle_dir, REPO)}`: {m.get('name')} v{m.get('version')}, bundle_hash `{bundle_hash(bundle_dir)}`, {size / 1e6:.1f} MB")
    out.append(f"- latent {m['denoiser']['latent_shape']} per 64×64 frame, clip T = {m['denoiser']['clip_frames']}, "
               f"N = {m['denoiser']['schedule']['train_steps']} cosine; DiT width {cfg.get('dit_width')} × {cfg.get('dit_depth')} blocks, "
               f"{cfg.get('dit_steps')} steps of batch {cfg.get('dit_batch')}; {cfg.get('demos_per_pair')} demos per IND pair (data seed {tr.get('data_seed')})")
    if met:
        out.append(f"- training metrics: tokenizer recon MSE {met.get('tokenizer_recon_mse', float('nan')):.5f} "
                   f"(foreground {met.get('tokenizer_recon_fg_mse', float('nan')):.4f}), DiT final loss {met.get('dit_final_loss', float('nan')):.4f}, "
                   f"IDM position error on demo latents {100 * met.get('idm_xy_err_mean_m', float('nan')):.2f} cm mean / "
                   f"{100 * met.get('idm_xy_err_p99_m', float('nan')):.2f} cm p99")
    out.append("")
    return out


def write_markdown(path, rows, args, backend_desc, cmd, elapsed, env):
    lines = []
    lines.append("# Benchmark results: the demo robot cell\n")
    lines.append("Produced by `training/cvp_train/benchmark.py` (see `training/README.md`). Command:\n")
    lines.append("```\n" + cmd + "\n```\n")
    lines.append(f"- planner: {backend_desc}")
    lines.append(f"- {env}")
    lines.append(f"- options: factors = {args.factors} (T from the bundle), sampling steps = {args.steps}, guidance weight g_r = {args.guidance_weight}, discount γ = {args.discount}")
    lines.append(f"- {len(args.seeds)} seeds × {args.episodes} episodes per task × 9 tasks (3 IND, 6 OOD) per method; success = cube released within {world.SUCCESS_TOL * 100:.0f} cm of the goal pose with no collision; poses randomised within {world.POSE_RADIUS * 100:.0f} cm")
    lines.append(f"- success: mean ± std over seeds of the per-seed success rate (%); other columns: mean ± std over all episodes")
    total_req = sum(r["n"] * r["plan_seconds"][0] for r in rows.values() if not math.isnan(r["plan_seconds"][0]))
    lines.append(f"- request time summed over all episodes: {total_req / 60:.1f} min (wall time of this invocation, "
                 f"which skips episodes already in --records: {elapsed / 60:.1f} min)\n")
    lines.append("| method | IND success % | OOD success % | boundary residual | plan time (s) | motion smoothness | background consistency | collisions |")
    lines.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for m, r in rows.items():
        lines.append(
            f"| {METHOD_TITLES.get(m, m)} | {_fmt(r['ind'], 1)} | {_fmt(r['ood'], 1)} | {_fmt(r['boundary_residual'], 4)} | "
            f"{_fmt(r['plan_seconds'], 2)} | {_fmt(r['motion_smoothness'], 4)} | {_fmt(r['background_consistency'], 4)} | {100 * r['collision_rate']:.0f} % |"
        )
    lines.append("")
    lines.append("Per-task success (%) — rows: start pad, columns: goal pad (diagonal = IND):\n")
    for m, r in rows.items():
        lines.append(f"**{METHOD_TITLES.get(m, m)}**\n")
        lines.append("| start \\ goal | goal 0 | goal 1 | goal 2 |")
        lines.append("| --- | --- | --- | --- |")
        for i, row in enumerate(r["matrix"]):
            lines.append(f"| start {i} | " + " | ".join(f"{v:.0f}" for v in row) + " |")
        lines.append("")
    lines += bundle_section(args.bundle)
    lines.append("## Definitions\n")
    lines.append("- **Task**: start pad i (left, cube on it, gripper open above it) -> goal pad j (right). The cell has "
                 "walls with one gap each side of a central hub, so every feasible path crosses the hub. "
                 "Demonstrations exist only for i = j (IND); the 6 pairs i != j (OOD) can only be solved by stitching "
                 "the start_i -> hub part of one demonstration to the hub -> goal_j part of another.")
    lines.append("- **Success**: the returned actions are executed open-loop (absolute end-effector targets, one per frame, "
                 "at most 10 cm per frame); the cube must be grasped, carried and released within "
                 f"{world.SUCCESS_TOL * 100:.0f} cm of the goal pose without any collision of the gripper with a wall or the rim.")
    lines.append("- **Boundary residual**: the planner's `stats.boundary_residual`: RMS of `B_i x_i - A_{i+1} x_{i+1}` over the "
                 "inner boundaries of the final factors (docs/sampler.md). DiffCollage keeps one merged chain that agrees "
                 "with itself by construction; for it the value is the disagreement of the last step's per-factor Tweedie "
                 "estimates before they are averaged.")
    lines.append("- **Plan time**: client wall time of one request (encode + sampling + inverse dynamics, plus gRPC), with "
                 "the requests of the run in flight concurrently as stated above.")
    lines.append("- **Motion smoothness** (VBench-style): decoded plan frames f_0..f_{L-1} with pixels in [0,1]; "
                 "MS = 1 - mean_k mean_px |f_k - (f_{k-1} + f_{k+1})/2| over interior frames (VBench predicts dropped "
                 "frames with a learned interpolator; here the interpolator is the linear blend of the neighbours).")
    lines.append("- **Background consistency** (VBench-style): BC = mean_{k>=1} (c(f_0, f_k) + c(f_{k-1}, f_k))/2 where "
                 "c(a, b) is the fraction of pixels whose largest channel difference is below 0.1 (VBench: CLIP-feature "
                 "cosine similarity to the first and the previous frame).")
    lines.append("")
    if args.notes:
        with open(args.notes) as f:
            lines.append(f.read())
    with open(path, "w") as f:
        f.write("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--server", help="HOST:PORT of a running cvp-server")
    g.add_argument("--inprocess", action="store_true", help="use the Python reference sampler in-process")
    ap.add_argument("--bundle", default=os.path.join(REPO, "bundles", "demo"), help="bundle dir (in-process planner; decoder for the video metrics)")
    ap.add_argument("--methods", nargs="+", default=list(METHOD_SPECS), choices=list(METHOD_SPECS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=10, help="episodes per task and seed")
    ap.add_argument("--factors", type=int, default=3)
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--guidance-weight", type=float, default=0.6)
    ap.add_argument("--discount", type=float, default=0.6)
    ap.add_argument("--concurrency", type=int, default=4, help="requests in flight (gRPC backend)")
    ap.add_argument("--stream", action="store_true", help="use the streaming Plan RPC instead of PlanOnce")
    ap.add_argument("--threads", type=int, default=1, help="torch threads for this process")
    ap.add_argument("--no-video-metrics", action="store_true")
    ap.add_argument("--out", help="write the markdown table here (e.g. ../docs/results.md)")
    ap.add_argument("--json", help="write all episode records here")
    ap.add_argument("--notes", help="markdown file appended to --out")
    ap.add_argument("--records", help="append each finished episode to this JSONL file and skip episodes already in it (resume)")
    ap.add_argument("--retries", type=int, default=3, help="retries of a failed request (e.g. server restarted)")
    a = ap.parse_args(argv)

    import torch

    torch.set_num_threads(a.threads)
    backend = GrpcBackend(a.server, a.stream) if a.server else ReferenceBackend(a.bundle)
    decoder = None if a.no_video_metrics else make_decoder(a.bundle)
    keys = []
    for m in a.methods:
        for s in a.seeds:
            for i in range(world.N_CONFIGS):
                for j in range(world.N_CONFIGS):
                    for e in range(a.episodes):
                        keys.append((m, s, i, j, e))
    t0 = time.time()
    records = []
    workers = a.concurrency if a.server else 1
    rec_f = None
    if a.records:
        cfg_key = {"factors": a.factors, "steps": a.steps, "guidance_weight": a.guidance_weight, "discount": a.discount}
        have = {}
        if os.path.exists(a.records):
            with open(a.records) as f:
                for line in f:
                    if line.strip():
                        r = json.loads(line)
                        if all(r.get(k) == v for k, v in cfg_key.items()):
                            have[(r["method"], r["seed"], r["start"], r["goal"], r["episode"])] = r
        records = [have[k] for k in keys if k in have]
        keys = [k for k in keys if k not in have]
        print(f"resuming: {len(records)} episodes already in {a.records}, {len(keys)} to run", file=sys.stderr)
        rec_f = open(a.records, "a")

    def job(k):
        for attempt in range(a.retries + 1):
            try:
                return run_episode(backend, decoder, k, a, METHOD_SPECS[k[0]])
            except Exception as e:  # noqa: BLE001 - report and retry (server restarts, timeouts)
                if attempt == a.retries:
                    raise
                print(f"episode {k} failed ({type(e).__name__}: {str(e)[:200]}); retrying", file=sys.stderr, flush=True)
                time.sleep(5.0 * (attempt + 1))

    done = 0
    with cf.ThreadPoolExecutor(max_workers=workers) as ex:
        for rec in ex.map(job, keys):
            rec.update({"factors": a.factors, "steps": a.steps, "guidance_weight": a.guidance_weight, "discount": a.discount})
            records.append(rec)
            if rec_f:
                rec_f.write(json.dumps(rec) + "\n")
                rec_f.flush()
            done += 1
            if done % 50 == 0 or done == len(keys):
                print(f"[{time.time() - t0:7.1f}s] {done}/{len(keys)} episodes", file=sys.stderr, flush=True)
    elapsed = time.time() - t0
    if rec_f:
        rec_f.close()
    rows = summarise(records, a.methods, a.seeds)
    for m, r in rows.items():
        print(f"{m:12s} IND {_fmt(r['ind'], 1):>14s}  OOD {_fmt(r['ood'], 1):>14s}  boundary {_fmt(r['boundary_residual'], 4)}  time {_fmt(r['plan_seconds'], 2)}s")
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": vars(a), "rows": rows, "records": records}, f)
    if a.out:
        cmd = "cd training && ../.venv/bin/python -m cvp_train.benchmark " + " ".join(argv if argv is not None else sys.argv[1:])
        env = f"client machine: {platform.machine()} {os.cpu_count()} CPUs, Python {platform.python_version()}, torch {torch.__version__}"
        write_markdown(a.out, rows, a, backend.describe(), cmd, elapsed, env)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
