"""Formats scripts/benchmarks.sh measurements as docs/benchmarks.md (stdout)."""
import datetime
import json
import platform
import random
import statistics
import subprocess
import sys
from pathlib import Path

from bench_stats import interval

work, bundle, factors, steps, soak, threads = Path(sys.argv[1]), *sys.argv[2:7]
load = lambda name: json.loads((work / name).read_text())
conc = {c: load(f"conc_{c}.json") for c in (1, 4, 8, 16)}
inproc, python, soak_r = load("inproc.json"), load("python.json"), load("soak.json")
overlap = load("overlap.json")
rss_warm, rss_end = (int((work / f).read_text()) for f in ("rss_warm", "rss_end"))
cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
cores = subprocess.run(["nproc"], capture_output=True, text=True).stdout.strip()
mem = next(l.split()[1] for l in open("/proc/meminfo") if l.startswith("MemTotal"))
seq = conc[1]["throughput_plans_per_s"]

def verdict(ok):
    return "met" if ok else "**missed**"

out = []
p = out.append
p("# Serving benchmarks\n")
p(f"Produced by `scripts/benchmarks.sh` on {datetime.date.today().isoformat()}, machine: {cpu}, "
  f"{cores} cores, {int(mem) // 1024 // 1024} GiB RAM, CPU only (device `cpu`). Bundle `{bundle}`; "
  f"request: compositional sync+async, {factors} factors, {steps} DDIM steps, seed 1, start/goal "
  f"`examples/{{start,goal}}.png`; {threads} libtorch thread(s) in the server, `cvp-bench` and the Python "
  f"reference alike (`CVP_BENCH_THREADS`); the server and `cvp-bench` overlap the two denoisers' "
  f"forwards in steps of at most {inproc['overlap_max_factors']} factors (`--overlap-max-factors`, "
  f"the default), the reference runs them one after the other. All rows were measured in the same run, side by side; the "
  f"machine is shared and noisy, so read ratios, not absolute seconds.\n")
p("## (a) Concurrency sweep (`cvp-client bench`, gRPC, release build)\n")
p("| concurrency | requests | ok | throughput (plans/s) | vs sequential | p50 (s) | p90 (s) | p99 (s) |")
p("| --- | --- | --- | --- | --- | --- | --- | --- |")
for c, r in conc.items():
    l = r["latency_seconds"]
    p(f"| {c} | {r['requests']} | {r['ok']} | {r['throughput_plans_per_s']:.3f} | "
      f"{r['throughput_plans_per_s'] / seq:.2f}x | {l['p50']:.3f} | {l['p90']:.3f} | {l['p99']:.3f} |")
p("\nConcurrency 1 is the sequential baseline (one plan at a time). In-process, "
  f"{inproc['batch']} requests stepped as one batch take {inproc['batched_plans_seconds']:.3f} s vs "
  f"{inproc['in_process_plan_seconds'] * inproc['batch']:.3f} s one after another ({inproc['batched_speedup']:.2f}x).\n")


def round_ratios(rows, a, b):
    """The rounds' ratios of side a over side b."""
    return [r[a] / r[b] for r in rows]


def judged(value, lo, hi, target, at_most=True, digits=3, unit=""):
    """Table cells `ratio | interval | target | verdict` for a ratio with its 95 % interval: the
    verdict says 'within the noise' when the interval holds the target."""
    ok, sure = (value <= target, hi <= target or lo > target) if at_most else \
        (value >= target, lo >= target or hi < target)
    mark = verdict(ok) + ("" if sure else ", within the noise")
    bound = f"<= {target}" if at_most else f">= {target}{unit}"
    return f"{value:.{digits}f}{unit} | {lo:.{digits}f}-{hi:.{digits}f}{unit} | {bound} | {mark}"


over_floor = inproc["sampler_over_floor"]
p("## (b) Sampler over the model floor\n")
per_step = inproc["sampler_steps_seconds"] / int(steps)
outside = inproc["sampler_outside_model_seconds_per_step"]
in_run = per_step / (per_step - outside)
per_plan = inproc.get("sampler_over_floor_per_plan")
floor_cells = (judged(over_floor, *interval(per_plan), 1.05) if per_plan else
               f"{over_floor:.3f} | n/a | <= 1.05 | {verdict(over_floor <= 1.05)}")
p("| measurement | sampler | model calls | ratio | 95 % interval | target | |")
p("| --- | --- | --- | --- | --- | --- | --- |")
p(f"| floor timed alone, step by step: {steps} steps (s) | {inproc['sampler_steps_seconds']:.4f} | {inproc['model_floor_seconds']:.4f} | {floor_cells} |")
p(f"| inside the same runs: per step (ms) | {per_step * 1e3:.3f} | {(per_step - outside) * 1e3:.3f} | {in_run:.3f} | | <= 1.05 | {verdict(in_run <= 1.05)} |")
p("\nFloor: the same batched EMA forward with autograd, online forward (overlapped as in the sampler) and backward, "
  f"on a `[{factors},T,C,h,w]` batch, with nothing else, and its graph freed as the sampler frees it (`cvp-bench`). "
  f"Each of the sampler's steps is followed by one floor step, so that each is timed milliseconds from the step it is "
  f"compared with; per plan, the sampler's {steps} steps over the {steps} floor steps, and the ratio is the median of "
  f"{inproc['repeats']} plans' ratios (its 95 % interval a bootstrap over the plans), the seconds medians. The second row splits the sampler's own steps: the model calls as timed inside the "
  "sampler (the timed backward is the model's vector-Jacobian product), "
  f"and everything else ({outside * 1e6:.0f} µs per step: batching, the losses and their "
  "closed-form gradient, DDIM means, noise, DSG and the per-step checks). It has no run-to-run "
  "noise between the two numbers.\n")
quartiles = lambda v: (sorted(v)[len(v) // 4], sorted(v)[(3 * len(v)) // 4])


def spread(rows, a, b, digits=3):
    """The middle half of the rounds' ratios of side a over side b."""
    lo, hi = quartiles(round_ratios(rows, a, b))
    return f"{lo:.{digits}f}-{hi:.{digits}f}"


o_rounds = overlap["rounds"]
o_spread = lambda a, b: spread(o_rounds, a, b)
p("## Overlapped denoisers vs one after the other (in-process, same run)\n")
o_fastest = lambda a, b: min(r[a] for r in o_rounds) / min(r[b] for r in o_rounds)
p("| workload | overlapped (s) | one after the other (s) | ratio | middle half of the rounds | fastest of each side |")
p("| --- | --- | --- | --- | --- | --- |")
p(f"| one request ({factors} factors) | {overlap['overlapped_seconds']:.4f} | {overlap['sequential_seconds']:.4f} | "
  f"{overlap['overlapped_over_sequential']:.3f} | {o_spread('overlapped', 'sequential')} | "
  f"{o_fastest('overlapped', 'sequential'):.3f} |")
p(f"| {overlap['batch']} requests stepped together ({overlap['batch'] * int(factors)} factors) | "
  f"{overlap['overlapped_batch_seconds']:.4f} | {overlap['sequential_batch_seconds']:.4f} | "
  f"{overlap['overlapped_over_sequential_batch']:.3f} | {o_spread('overlapped_batch', 'sequential_batch')} | "
  f"{o_fastest('overlapped_batch', 'sequential_batch'):.3f} |")
p(f"\nOverlapped: the online denoiser's forward runs on a thread of its own while the EMA forward runs "
  f"on the engine's, each with {max(1, int(threads) // 2)} libtorch thread(s), and the rest of the step "
  f"on the engine's with as many; one after the other: both forwards and the rest on the engine's "
  f"thread with {threads}; the tokenizer and inverse dynamics always with {threads}. The server "
  f"overlaps steps of at most {inproc['overlap_max_factors']} factors (the first row); larger "
  "batches (the second row: no steady gain) run one after the other. The same process switches between the two "
  "(`cvp-bench --compare-overlap`), in "
  f"{len(o_rounds)} interleaved rounds of the four plans, 50 ms apart, each after a 2-step "
  "warm-up of the new thread teams; each ratio is the median of the rounds' ratios, and the last "
  "column the fastest plan of one side over the fastest of the other (the least disturbed runs).\n")
rounds = load("rounds.json")
ratio_c, ratio_c_quiet = rounds["grpc_over_in_process"], rounds["grpc_no_progress_over_in_process"]
lat_ratio, lat_ratio_quiet = rounds["grpc_over_python"], rounds["grpc_no_progress_over_python"]
grpc1, quiet1 = rounds["grpc_plan_seconds"], rounds["grpc_no_progress_plan_seconds"]
inproc1, python1 = rounds["in_process_plan_seconds"], rounds["python_plan_seconds"]
n_rounds = len(rounds["rounds"])
r_spread = lambda a, b: spread(rounds["rounds"], a, b)
p("## (c) End-to-end gRPC over the in-process sampler\n")
r_interval = lambda a, b: interval(round_ratios(rounds["rounds"], a, b))
r_judged = lambda a, b, value, target: judged(value, *r_interval(a, b), target)
p("| request | gRPC plan, c=1 (s) | in-process plan (s) | middle half of the rounds | ratio | 95 % interval | target | |")
p("| --- | --- | --- | --- | --- | --- | --- | --- |")
p(f"| default: a `Progress` after every step | {grpc1:.4f} | {inproc1:.4f} | {r_spread('grpc', 'in_process')} | {r_judged('grpc', 'in_process', ratio_c, 1.02)} |")
p(f"| `progress_every = 0`: the result only | {quiet1:.4f} | {inproc1:.4f} | {r_spread('grpc_no_progress', 'in_process')} | {r_judged('grpc_no_progress', 'in_process', ratio_c_quiet, 1.02)} |")
progress_cost = rounds["grpc_over_grpc_no_progress"]
p(f"\nThe cost of per-step progress events, per round (gRPC with them over gRPC without): "
  f"{progress_cost:.3f}, 95 % interval {'%.3f-%.3f' % r_interval('grpc', 'grpc_no_progress')}, middle half of the rounds "
  f"{r_spread('grpc', 'grpc_no_progress')}.")
orders = (f"each of the 24 orders of the four sides {n_rounds // 24}x, so that each side follows "
          "each other equally often" if n_rounds % 24 == 0 else "the sides in rotating orders")
p("\nBoth sides run the same request: PNG decode/resize and tokenizer encode of the two images, the "
  "steps and inverse dynamics; gRPC adds validation, admission, the engine loop, the stream of "
  "events and the result, and the client (a tonic client in `cvp-bench`, on the same cores, reading "
  f"every event). {n_rounds} interleaved rounds (`cvp-bench --grpc`), each one in-process plan, one "
  f"gRPC plan of each request and one Python plan, 50 ms apart, {orders}; each ratio is the median "
  "of the rounds' ratios, each time the median of its side, and the quartiles of the rounds' ratios show the spread. "
  "The 95 %% interval is a percentile bootstrap of that median over the rounds (4,000 resamples): how far "
  "the ratio could move in another run on this machine. A verdict whose interval holds the target "
  "is within the noise of one run, either way. The "
  "machine's own noise in this run: the middle half of the in-process plans took "
  "%.3f-%.3f s, %.0f %% apart.\n" % (*quartiles([r["in_process"] for r in rounds["rounds"]]),
  100 * (lambda q: q[1] / q[0] - 1)(quartiles([r["in_process"] for r in rounds["rounds"]]))))
thr_ratio = conc[8]["throughput_plans_per_s"] / python["throughput_plans_per_s"]
bursts = rounds["bursts"]
burst_ratio = bursts["grpc_throughput_over_python"]
burst_spread = spread(bursts["rounds"], "python", "grpc", 2)
p("## (d) Rust server vs the Python reference sampler (same bundle, same request)\n")
p("| metric | Rust server | Python reference | ratio | 95 % interval | target | |")
p("| --- | --- | --- | --- | --- | --- | --- |")
p(f"| latency at concurrency 1 (s), rounds as in (c), progress after every step | {grpc1:.4f} | {python1:.4f} | {r_judged('grpc', 'python', lat_ratio, 0.8)} |")
p(f"| latency at concurrency 1 (s), rounds as in (c), `progress_every = 0` | {quiet1:.4f} | {python1:.4f} | {r_judged('grpc_no_progress', 'python', lat_ratio_quiet, 0.8)} |")
p(f"| throughput at concurrency 8 (plans/s), interleaved rounds: {bursts['plans']} gRPC plans at once vs {bursts['plans']} Python plans back to back | "
  f"{bursts['plans'] / bursts['grpc_seconds']:.3f} | {bursts['plans'] / bursts['python_seconds']:.3f} | "
  f"{judged(burst_ratio, *interval(round_ratios(bursts['rounds'], 'python', 'grpc')), 3, at_most=False, digits=2, unit='x')} |")
p(f"| guide, runs minutes apart: (a) at concurrency 8 / the Python throughput run | {conc[8]['throughput_plans_per_s']:.3f} | {python['throughput_plans_per_s']:.3f} | {thr_ratio:.2f}x | | | |")
bound = inproc["model_floor_seconds"] / python["latency_p50_seconds"]
p(f"| guide, back-to-back runs: model floor alone / Python latency | {inproc['model_floor_seconds']:.4f} | {python['latency_p50_seconds']:.4f} | {bound:.3f} | | | |")
p(f"\nThe reference is plain PyTorch eager (`training/cvp_train/reference.py`, {python['threads']} threads) "
  "with no server around it and no batching: for throughput, 8 requests run back to back. The "
  f"throughput row comes from {len(bursts['rounds'])} rounds after the latency rounds, each 8 gRPC plans "
  "sent at once on one connection (the default request, every event read; the engine batches them) "
  "and 8 Python plans, in alternating order; the ratio is the median of the rounds' ratios, middle "
  f"half of the rounds {burst_spread}. Each of its "
  "plans loads and encodes the same two PNGs, runs the same TorchScript modules and the inverse "
  "dynamics. Both sides spend most of a plan in those modules; the guide row is the model calls "
  "alone (no sampler, serving or image work) over the Python plan, both timed back to back (the "
  "floor in (b), the reference with its throughput run), where the latency rows come from the "
  "interleaved rounds, whose plans start after another process ran and take longer; it shows "
  "how far below the Python plan the model calls alone would be, not a limit on the rounds' "
  "ratio.\n")
inv = inproc["batch_invariance_relative_difference"]
p("## Batch invariance (in-process, same run)\n")
p("| plan alone vs the same request in a batch of "
  f"{inproc['batch']} (relative difference of the merged latent plan) | target | |")
p("| --- | --- | --- |")
p(f"| {inv:.3g} | <= 1e-4 | {verdict(inv <= 1e-4)} |")
p("\n`cvp-bench` plans seed 1 alone, then steps it beside 7 other seeds; MKL runs in strict "
  "reproducibility mode (docs/sampler.md, \"Batch invariance on the device\").\n")
growth = (rss_end - rss_warm) / rss_warm
p(f"## (e) Memory over a {soak}-request soak\n")
p("| RSS after 100 warm-up requests (MiB) | RSS after the soak (MiB) | growth | target | errors |")
p("| --- | --- | --- | --- | --- |")
p(f"| {rss_warm / 2**20:.1f} | {rss_end / 2**20:.1f} | {growth * 100:+.2f} % | <= 5 % | {soak_r['errors'] or 0} |")
p(f"\nSoak: {soak} plans (2 factors, 5 steps, concurrency 8, methods cycling compositional / DiffCollage / unguided) after 100 warm-up plans; "
  "RSS from /proc of the server process.\n")
print("\n".join(out))
