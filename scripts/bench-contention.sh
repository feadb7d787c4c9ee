#!/usr/bin/env bash
# Under contention: the engine's step path (cvp-bench --compare-busy, in process) on an idle
# machine and with 1 and 2 other processes each spinning on a core (what a shared host, a camera
# driver or a CI neighbour does), for each thread plan: replay-exact and fast execution, --threads
# 2 and 1, and libgomp's OMP_WAIT_POLICY as the binaries set it and as given here. Reports each
# side's plan time and its slow-down over idle (medians of the rounds, 95 % bootstrap intervals
# of the rounds' contended/idle ratios). Writes its section of docs/benchmarks.md (between the contention
# markers; scripts/benchmarks.sh keeps it).
# Workloads: one request of 3, 9 and 12 factors, and 3 requests of 3 factors stepped together.
# Knobs: CVP_BENCH_BUNDLE (bundles/demo), CVP_BENCH_STEPS (10), CVP_BENCH_CONTENTION_ROUNDS (4).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/build.sh --release >/dev/null
source scripts/env.sh
bundle="${CVP_BENCH_BUNDLE:-bundles/demo}"
steps="${CVP_BENCH_STEPS:-10}"
rounds="${CVP_BENCH_CONTENTION_ROUNDS:-4}"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
stat0=$(head -1 /proc/stat)  # the hypervisor's share over the run (steal), for the report
# Each run times its configuration idle and beside 1 and 2 busy processes (cvp-bench spawns and
# kills them) in interleaved rounds of one process, so that each ratio compares the same process
# with itself; two passes over the configurations, so that a drift of the host over the run lands
# on all of them alike. Each run does `rounds / passes` rounds; the table merges them.
passes=$(( rounds < 2 ? 1 : 2 ))
per_run=$(( (rounds + passes - 1) / passes ))
for pass in $(seq 1 "$passes"); do
  for threads in 2 1; do
    for policy in default passive; do
      [ "$threads" = 1 ] && [ "$policy" = passive ] && continue  # one thread: no team to wait
      env_policy=()
      [ "$policy" = passive ] && env_policy=(OMP_WAIT_POLICY=PASSIVE)
      for execution in replay-exact fast; do
        # factors:requests stepped together
        for workload in 3:1 9:1 12:1 3:3; do
          f="${workload%%:*}" b="${workload##*:}"
          echo "contention: pass $pass, --threads $threads, OMP_WAIT_POLICY $policy, $execution, $f factors x $b" >&2
          env "${env_policy[@]}" ./target/release/cvp-bench --bundle "$bundle" --factors "$f" \
            --steps "$steps" --threads "$threads" --batch "$b" --repeats "$per_run" --execution "$execution" \
            --start examples/start.png --goal examples/goal.png --compare-busy \
            > "$work/$execution-t$threads-$policy-f$f-b$b-pass$pass.json"
        done
      done
    done
  done
done
"$CVP_VENV/bin/python" - "$work" "$bundle" "$steps" "$passes" "$stat0" > "$work/section.md" <<'PY'
import datetime, json, sys
from pathlib import Path
sys.path.insert(0, "scripts")
from bench_stats import cpu_model, interval, steal_percent  # noqa: E402
work, bundle, steps, passes = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
steal = steal_percent(sys.argv[5])
cpu = cpu_model()
def rounds_of(ex, t, p, f, b):
    """The rounds of one configuration and workload, merged over the passes."""
    paths = sorted(work.glob(f"{ex}-t{t}-{p}-f{f}-b{b}-pass*.json"))
    if not paths:
        raise FileNotFoundError(f"{ex}-t{t}-{p}-f{f}-b{b}")
    return [r for q in paths for r in json.loads(q.read_text())["rounds"]]
def median(v):
    v = sorted(v); n = len(v)
    return (v[n // 2] + v[(n - 1) // 2]) / 2
rounds = len(rounds_of("replay-exact", 2, "default", 3, 1))
print("<!-- contention:begin -->")
print("## Under contention (`scripts/bench-contention.sh`)\n")
print(f"Produced on {datetime.date.today().isoformat()}, machine: {cpu}, CPU only, 2 cores. In process "
      f"(`cvp-bench --compare-busy`: the engine's step path), bundle `{bundle}`, compositional "
      f"sync+async, {steps} steps, images `examples/{{start,goal}}.png`. \"Busy\" = that many other "
      f"processes each spinning on a core while the plan runs (children of cvp-bench, started 0.5 s before it). "
      f"{rounds} rounds per configuration, in {passes} pass(es); each round times the plan idle, +1 and +2 busy "
      f"in one process (in rotating order), so that a ratio compares a process with itself. Seconds are medians of the "
      f"rounds; the slow-down is the median of the rounds' contended over idle seconds, in brackets its 95 % bootstrap "
      f"interval. With two cores, fair sharing alone costs up to 1.5x beside one busy process and up to 2x beside two "
      f"(for work spread evenly over two threads). "
      + ("" if steal is None else f"The hypervisor took {steal:.1f} % of the machine's CPU time over the run (`steal`, /proc/stat).")
      + "\n")
print("| execution | threads | OMP_WAIT_POLICY | workload | idle (s) | 1 busy (s) | slow-down | 2 busy (s) | slow-down |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
workloads = [(3, 1, "3 factors"), (9, 1, "9 factors"), (12, 1, "12 factors"), (3, 3, "3 requests x 3 factors")]
for ex in ["replay-exact", "fast"]:
    for t, p in [(2, "default"), (2, "passive"), (1, "default")]:
        for f, b, wl in workloads:
            try:
                rs = rounds_of(ex, t, p, f, b)
            except FileNotFoundError:
                continue
            cells = []
            for side in ["busy1", "busy2"]:
                ratios = [r[side] / r["idle"] for r in rs]
                lo, hi = interval(ratios)
                cells += [f"{median([r[side] for r in rs]):.3f}", f"{median(ratios):.2f}x ({lo:.2f}-{hi:.2f})"]
            pol = "as set" if p == "default" else "PASSIVE"
            print(f"| {ex} | {t} | {pol} | {wl} | {median([r['idle'] for r in rs]):.3f} | " + " | ".join(cells) + " |")
print("<!-- contention:end -->")
PY
cat "$work/section.md"
python3 scripts/bench_stats.py write-section contention "$work/section.md"
