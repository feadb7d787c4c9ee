#!/usr/bin/env bash
# Serving benchmarks, side by side in one run, written to docs/benchmarks.md (and printed):
#  (a) throughput and p50/p99 at concurrency 1, 4, 8, 16 vs sequential (cvp-client bench)
#  (b) sampler time over the model floor (cvp-bench: the same batched calls timed alone), and
#      the denoisers overlapped vs one after the other (cvp-bench --compare-overlap)
#  (c) end-to-end gRPC plan time over the in-process sampler
#  (d) Rust server vs the Python reference sampler (latency at c=1, throughput at c=8)
#  (c) and (d) latency come from interleaved rounds (cvp-bench --grpc): one in-process plan, one
#  gRPC plan with per-step progress, one without, and one Python plan each (the median of the
#  rounds' ratios), so that the machine's drift over a run cancels.
#  (e) server RSS growth over a 1,000-request soak
# Knobs: CVP_BENCH_BUNDLE (bundles/demo), CVP_BENCH_FACTORS (3), CVP_BENCH_STEPS (50),
#        CVP_BENCH_SOAK (1000), CVP_BENCH_THREADS (nproc), CVP_BENCH_ROUNDS (216),
#        CVP_BENCH_BURST_ROUNDS (24),
#        CVP_BENCH_RAW (a folder to keep the raw JSON measurements in).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/build.sh --release >/dev/null
source scripts/env.sh
source scripts/lib.sh
bundle="${CVP_BENCH_BUNDLE:-bundles/demo}"
factors="${CVP_BENCH_FACTORS:-3}"
steps="${CVP_BENCH_STEPS:-50}"
soak="${CVP_BENCH_SOAK:-1000}"
# Each of the 24 orders of the 4 sides 9 times: on the 2-core VM the rounds' ratios spread by
# 25-35 % (middle half), and 216 rounds put the median's 95 % interval within about +-2.5 %.
rounds="${CVP_BENCH_ROUNDS:-216}"
burst_rounds="${CVP_BENCH_BURST_ROUNDS:-24}"
threads="${CVP_BENCH_THREADS:-$(nproc)}"   # libtorch threads, the same for server, cvp-bench and
                                             # Python (default: every core, both libraries' default)
py="$CVP_VENV/bin/python"
work=$(mktemp -d)
start_png="${CVP_BENCH_START:-examples/start.png}"; goal_png="${CVP_BENCH_GOAL:-examples/goal.png}"

grpc=$(free_port); mport=$(free_port)
./target/release/cvp-server --bundle "$bundle" --listen "127.0.0.1:$grpc" --metrics-listen "127.0.0.1:$mport" \
  --max-queue 256 --max-batch-factors 64 --threads "$threads" 2>"$work/server.log" &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; rm -rf "$work"' EXIT
wait_serving ./target/release/cvp-client "http://127.0.0.1:$grpc" $server
client() { ./target/release/cvp-client --server "http://127.0.0.1:$grpc" "$@"; }
bench() { client bench --start "$start_png" --goal "$goal_png" --factors "$factors" --steps "$steps" --seed 1 "$@"; }

bench --concurrency 1 --requests 2 >/dev/null   # warm the server's allocator and caches
echo "(a) concurrency sweep" >&2
for c in 1 4 8 16; do
  n=$(( c < 4 ? 8 : 4 * c ))
  bench --concurrency "$c" --requests "$n" --json "$work/conc_$c.json" >/dev/null
done
echo "(b, c) in-process sampler and model floor" >&2
# 45 plans, each step followed by a floor step: the median of the plans' ratios and its interval.
# The floor is the batched calls of fast execution (replay-exact: scripts/bench-execution.sh).
./target/release/cvp-bench --bundle "$bundle" --factors "$factors" --steps "$steps" --repeats 45 --threads "$threads" --execution fast \
  --start "$start_png" --goal "$goal_png" > "$work/inproc.json"
echo "(b) overlapped vs sequential denoisers" >&2
./target/release/cvp-bench --bundle "$bundle" --factors "$factors" --steps "$steps" --repeats 24 --threads "$threads" \
  --execution fast --start "$start_png" --goal "$goal_png" --compare-overlap > "$work/overlap.json"
echo "(d) Python reference" >&2
"$py" scripts/bench_reference.py --bundle "$bundle" --factors "$factors" --steps "$steps" --repeats 5 --concurrency 8 --threads "$threads" \
  --start "$start_png" --goal "$goal_png" > "$work/python.json"
echo "(c, d) latency at concurrency 1: $rounds interleaved rounds; (d) throughput: $burst_rounds rounds of 8 plans" >&2
./target/release/cvp-bench --bundle "$bundle" --factors "$factors" --steps "$steps" --repeats "$rounds" --threads "$threads" \
  --start "$start_png" --goal "$goal_png" --grpc "http://127.0.0.1:$grpc" --burst 8 --burst-rounds "$burst_rounds" \
  --reference "$py scripts/bench_reference.py --bundle $bundle --factors $factors --steps $steps --threads $threads --start $start_png --goal $goal_png" \
  > "$work/rounds.json"
echo "(e) soak: $soak requests" >&2
rss() { awk '/VmRSS/ {print $2 * 1024}' "/proc/$server/status"; }
client bench --start "$start_png" --goal "$goal_png" --factors 2 --steps 5 --concurrency 8 --requests 100 >/dev/null
rss > "$work/rss_warm"
client bench --start "$start_png" --goal "$goal_png" --factors 2 --steps 5 --concurrency 8 --requests "$soak" --mix-methods --json "$work/soak.json" >/dev/null
rss > "$work/rss_end"
# The sections other scripts write (scripts/bench-execution.sh, bench-contention.sh) are kept.
kept=$(for name in execution contention; do
  sed -n "/<!-- $name:begin -->/,/<!-- $name:end -->/p" docs/benchmarks.md 2>/dev/null; echo; done || true)
"$py" scripts/benchmarks_report.py "$work" "$bundle" "$factors" "$steps" "$soak" "$threads" | tee docs/benchmarks.md
[ -n "${kept//[[:space:]]/}" ] && printf '\n%s\n' "$kept" >> docs/benchmarks.md
# Under contention (its own section; CVP_BENCH_CONTENTION=0 skips it).
if [ "${CVP_BENCH_CONTENTION:-1}" != 0 ]; then
  kill "$server" 2>/dev/null || true; wait "$server" 2>/dev/null || true
  bash scripts/bench-contention.sh
fi
if [ -n "${CVP_BENCH_RAW:-}" ]; then mkdir -p "$CVP_BENCH_RAW"; cp "$work"/* "$CVP_BENCH_RAW"/; fi
