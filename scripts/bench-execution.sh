#!/usr/bin/env bash
# Replay-exact vs fast execution, side by side in one run (cvp-bench --compare-execution, in
# process, the engine's step path): latency of one plan, time of 8 plans stepped together, and
# each execution's alone-vs-batched relative difference, with MKL's reproducibility mode as the
# binaries set it (strict on Intel) and relaxed (MKL_CBWR=AUTO: what an AMD CPU shows). Writes its
# section of docs/benchmarks.md (between the execution markers; scripts/benchmarks.sh keeps it).
# Knobs: CVP_BENCH_BUNDLE (bundles/demo), CVP_BENCH_FACTORS (3), CVP_BENCH_STEPS (50),
#        CVP_BENCH_THREADS (nproc), CVP_BENCH_EXECUTION_ROUNDS (24).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/build.sh --release >/dev/null
source scripts/env.sh
bundle="${CVP_BENCH_BUNDLE:-bundles/demo}"
factors="${CVP_BENCH_FACTORS:-3}"
steps="${CVP_BENCH_STEPS:-50}"
threads="${CVP_BENCH_THREADS:-$(nproc)}"
rounds="${CVP_BENCH_EXECUTION_ROUNDS:-24}"
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
bench() {
  ./target/release/cvp-bench --bundle "$bundle" --factors "$factors" --steps "$steps" --threads "$threads" \
    --batch 8 --start examples/start.png --goal examples/goal.png --compare-execution "$@"
}
echo "execution modes: $rounds interleaved rounds (MKL as the binaries set it)" >&2
bench --repeats "$rounds" > "$work/default.json"
echo "execution modes: 4 rounds with MKL_CBWR=AUTO" >&2
MKL_CBWR=AUTO bench --repeats 4 > "$work/relaxed.json"
"$CVP_VENV/bin/python" - "$work" "$bundle" "$factors" "$steps" "$threads" > "$work/section.md" <<'PY'
import datetime, json, sys
from pathlib import Path
sys.path.insert(0, "scripts")
from bench_stats import cpu_model, interval as bootstrap_interval  # noqa: E402
work, bundle, factors, steps, threads = Path(sys.argv[1]), *sys.argv[2:]
d, r = (json.loads((work / f).read_text()) for f in ("default.json", "relaxed.json"))
cpu = cpu_model()
rounds = d["rounds"]
lat = [x["replay_exact"] / x["fast"] for x in rounds]
thr = [x["fast_batch"] / x["replay_exact_batch"] for x in rounds]
def iv(v):
    lo, hi = bootstrap_interval(v)
    return f"{lo:.3f}-{hi:.3f}"
print("<!-- execution:begin -->")
print("## Replay-exact vs fast execution (`scripts/bench-execution.sh`)\n")
print(f"Produced on {datetime.date.today().isoformat()}, machine: {cpu}, CPU only. In process "
      f"(`cvp-bench --compare-execution`: the engine's step path without gRPC), bundle `{bundle}`, "
      f"compositional sync+async, {factors} factors, {steps} steps, {threads} libtorch thread(s) "
      f"(fast: one team of {threads} and the denoisers overlapped up to the default "
      f"`--overlap-max-factors`; replay-exact: {threads} lanes of one thread). {len(rounds)} interleaved "
      f"rounds, each running the four sides in the r-th of their orders; medians with 95 % bootstrap intervals.\n")
print("| | replay-exact | fast | replay-exact / fast | target |")
print("| --- | --- | --- | --- | --- |")
print(f"| latency at concurrency 1 (s) | {d['replay_exact_seconds']:.3f} | {d['fast_seconds']:.3f} | "
      f"{d['replay_exact_over_fast_latency']:.3f} ({iv(lat)}) | |")
tp = d["replay_exact_over_fast_throughput"]
print(f"| 8 requests stepped together (s) | {d['replay_exact_batch_seconds']:.3f} | {d['fast_batch_seconds']:.3f} | "
      f"throughput {tp:.3f} ({iv(thr)}) | throughput >= 0.90: {'met' if tp >= 0.9 else '**missed**'} |")
print(f"| start-up check | {'pass' if d['replay_exact_check'] else 'FAIL'} | {'pass' if d['fast_check'] else 'fail'} | | |")
print(f"| alone vs batched, relative difference (MKL as set: `{'AUTO,STRICT'}` unless overridden) | "
      f"{d['replay_exact_alone_vs_batched']:.3g} | {d['fast_alone_vs_batched']:.3g} | | replay-exact: 0 |")
print(f"| alone vs batched, relative difference, `MKL_CBWR=AUTO` | {r['replay_exact_alone_vs_batched']:.3g} | "
      f"{r['fast_alone_vs_batched']:.3g} | | replay-exact: 0 |")
print(f"| start-up check, `MKL_CBWR=AUTO` | {'pass' if r['replay_exact_check'] else 'FAIL'} | "
      f"{'pass' if r['fast_check'] else 'fail'} | | |")
print("\nThroughput ratio = fast batch seconds / replay-exact batch seconds (above 1: replay-exact is faster).")
print("<!-- execution:end -->")
PY
cat "$work/section.md"
python3 scripts/bench_stats.py write-section execution "$work/section.md"
