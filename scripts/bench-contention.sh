#!/usr/bin/env bash
# Under contention: the engine's step path (cvp-bench --compare-execution, in process) on an idle
# machine and with 1 and 2 other processes each spinning on a core (what a shared host, a camera
# driver or a CI neighbour does), for each thread plan: replay-exact and fast execution, --threads
# 2 and 1, and libgomp's OMP_WAIT_POLICY as the binaries set it and as given here. Reports each
# side's plan time and its slow-down over idle (medians of the rounds, 95 % bootstrap intervals
# of the contended/idle ratio). Writes its section of docs/benchmarks.md (between the contention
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
burners=()
stop_burners() { for p in "${burners[@]}"; do kill "$p" 2>/dev/null || true; done; burners=(); }
trap 'stop_burners; rm -rf "$work"' EXIT
# Passes interleave the loads: every configuration runs idle, +1 and +2 busy back to back, and
# again in the next pass, so that a drift of the host (a neighbour on the hypervisor) lands on all
# three sides of a ratio alike. Each run does `rounds / passes` rounds; the table merges them.
start_burners() {
  stop_burners
  for _ in $(seq 1 "$1"); do python3 -c 'while True: pass' & burners+=($!); done
  sleep 0.5
}
passes=$(( rounds < 2 ? 1 : 2 ))
per_run=$(( (rounds + passes - 1) / passes ))
for pass in $(seq 1 "$passes"); do
  for threads in 2 1; do
    for policy in default passive; do
      [ "$threads" = 1 ] && [ "$policy" = passive ] && continue  # one thread: no team to wait
      env_policy=()
      [ "$policy" = passive ] && env_policy=(OMP_WAIT_POLICY=PASSIVE)
      # factors:batch -- the batch side of 3:3 is the 3 x 3 workload; 9 and 12 run alone.
      for workload in 3:3 9:1 12:1; do
        f="${workload%%:*}" b="${workload##*:}"
        for load in 0 1 2; do
          start_burners "$load"
          echo "contention: pass $pass, $load busy, --threads $threads, OMP_WAIT_POLICY $policy, $f factors x $b" >&2
          env "${env_policy[@]}" ./target/release/cvp-bench --bundle "$bundle" --factors "$f" \
            --steps "$steps" --threads "$threads" --batch "$b" --repeats "$per_run" \
            --start examples/start.png --goal examples/goal.png --compare-execution \
            > "$work/load$load-t$threads-$policy-f$f-pass$pass.json"
        done
      done
    done
  done
done
stop_burners
"$CVP_VENV/bin/python" - "$work" "$bundle" "$steps" "$passes" > "$work/section.md" <<'PY'
import datetime, json, sys
from pathlib import Path
sys.path.insert(0, "scripts")
from bench_stats import cpu_model, interval  # noqa: E402
work, bundle, steps, passes = Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
cpu = cpu_model()
def run(n, t, p, f):
    """The runs of one configuration and load, their rounds merged over the passes."""
    paths = sorted(work.glob(f"load{n}-t{t}-{p}-f{f}-pass*.json"))
    if not paths:
        raise FileNotFoundError(f"load{n}-t{t}-{p}-f{f}")
    return {"rounds": [r for q in paths for r in json.loads(q.read_text())["rounds"]]}
def median(v):
    v = sorted(v); n = len(v)
    return (v[n // 2] + v[(n - 1) // 2]) / 2
rounds = len(run(0, 2, "default", 3)["rounds"])
print("<!-- contention:begin -->")
print("## Under contention (`scripts/bench-contention.sh`)\n")
print(f"Produced on {datetime.date.today().isoformat()}, machine: {cpu}, CPU only, 2 cores. In process "
      f"(`cvp-bench --compare-execution`: the engine's step path), bundle `{bundle}`, compositional "
      f"sync+async, {steps} steps, images `examples/{{start,goal}}.png`. \"Busy\" = that many other "
      f"processes each spinning on a core for the whole run. {rounds} rounds per configuration and load "
      f"(each round both executions, interleaved), in {passes} pass(es) that each run idle, +1 and +2 busy back "
      f"to back, so that a drift of the host lands on every side of a ratio alike; seconds are medians of the rounds, the slow-down is the contended median "
      f"over the idle one, in brackets a 95 % bootstrap interval of the contended rounds over the idle median. "
      f"With two cores, fair sharing alone costs 1.5x beside one busy process and 2x beside two.\n")
print("| execution | threads | OMP_WAIT_POLICY | workload | idle (s) | 1 busy (s) | slow-down | 2 busy (s) | slow-down |")
print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
workloads = [(3, "", "3 factors"), (9, "", "9 factors"), (12, "", "12 factors"), (3, "_batch", "3 requests x 3 factors")]
for ex, label in [("replay_exact", "replay-exact"), ("fast", "fast")]:
    for t, p in [(2, "default"), (2, "passive"), (1, "default")]:
        for f, side, wl in workloads:
            key = ex + side
            try:
                runs = [run(n, t, p, f) for n in range(3)]
            except FileNotFoundError:
                continue
            base = median([r[key] for r in runs[0]["rounds"]])
            cells = []
            for r in runs[1:]:
                v = [x[key] for x in r["rounds"]]
                lo, hi = interval([x / base for x in v])
                cells += [f"{median(v):.3f}", f"{median(v) / base:.2f}x ({lo:.2f}-{hi:.2f})"]
            pol = "as set" if p == "default" else "PASSIVE"
            print(f"| {label} | {t} | {pol} | {wl} | {base:.3f} | " + " | ".join(cells) + " |")
print("<!-- contention:end -->")
PY
cat "$work/section.md"
python3 scripts/bench_stats.py write-section contention "$work/section.md"
