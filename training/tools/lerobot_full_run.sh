#!/usr/bin/env bash
# The full LeRobot run (outside CI; docs/results.md, "Trained from a LeRobot dataset"):
#   demo-world demonstrations (200 per IND pair, data seed 1234: the demo bundle's data) written as a
#   LeRobot v3.0 dataset -> bundle trained by `cvp_train.lerobot_train --preset demo` (the demo
#   bundle's config and steps) -> IND/OOD benchmark (sync+async, 3 seeds x 10 episodes x 9 tasks,
#   100 sampling steps) of that bundle and of the built-in bundles/demo on the same server build.
# Usage: training/tools/lerobot_full_run.sh WORKDIR [VCODEC PIX_FMT CRF]   (default h264 yuv444p 0)
#        SKIP_BUILTIN=1 ...: benchmark only the LeRobot-trained bundle. Steps already done in WORKDIR
#        (dataset, bundle, benchmark records) are kept, so a stopped run continues.
# Runs at nice 10 with one torch thread; ~35-45 min on the 2-core VM.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
work="${1:?WORKDIR}"; vcodec="${2:-h264}"; pixfmt="${3:-yuv444p}"; crf="${4:-0}"
cd "$root"
source scripts/env.sh
source scripts/lib.sh
mkdir -p "$work"
py="$CVP_VENV/bin/python"
stamp() { echo "[$(date -u +%H:%M:%S)] $*"; }
t_all=$(date +%s)
if [ ! -f "$work/dataset/meta/info.json" ]; then
  stamp "write-demo ($vcodec $pixfmt crf $crf)"
  t=$(date +%s)
  (cd training && nice -n 10 "$py" -m cvp_train.lerobot write-demo --out "$work/dataset" --demos-per-pair 200 --seed 1234 \
     --vcodec "$vcodec" --pix-fmt "$pixfmt" --crf "$crf") > "$work/write.json"
  stamp "dataset written in $(( $(date +%s) - t )) s"
fi
if [ ! -f "$work/bundle/bundle.toml" ]; then
  stamp "train (preset demo)"
  t=$(date +%s)
  resume=(); [ -f "$work/bundle.ckpt/run.json" ] && resume=(--resume)
  (cd training && nice -n 10 "$py" -m cvp_train.lerobot_train train --dataset "$work/dataset" --camera observation.images.top \
     --pose-mapping mappings/demo-cell.toml --out "$work/bundle" --name demo-cell-lerobot --preset demo --threads 1 \
     --progress off "${resume[@]}") > "$work/train.json"
  stamp "trained and exported in $(( $(date +%s) - t )) s"
fi
# A server build with the action safety gate (docs/operations.md) would clip or reject plans, and
# differently for the two bundles (bundles/demo has a [safety] table): benchmark both under one
# annotate-only profile, i.e. the plans exactly as made, as the earlier results in docs/results.md.
safety=()
if ./target/debug/cvp-server --help | grep -q -- --default-safety-profile; then
  printf 'name = "bench-annotate"\npolicy = "annotate"\n' > "$work/annotate.toml"
  safety=(--safety-profile "$work/annotate.toml" --default-safety-profile bench-annotate)
fi
server=
trap '[ -n "$server" ] && kill -TERM $server 2>/dev/null || true' EXIT
bench() {  # bench NAME BUNDLE
  local name=$1 bundle=$2 port
  port=$(free_port)
  nice -n 10 ./target/debug/cvp-server --bundle "$bundle" --listen "127.0.0.1:$port" --metrics-listen off --threads 1 "${safety[@]}" 2>"$work/server-$name.log" &
  server=$!
  wait_serving ./target/debug/cvp-client "http://127.0.0.1:$port" $server
  stamp "benchmark $name"
  local t=$(date +%s)
  (cd training && nice -n 10 "$py" -m cvp_train.benchmark --server "127.0.0.1:$port" --bundle "$bundle" --methods sync_async \
     --seeds 0 1 2 --episodes 10 --concurrency 1 --steps 100 --factors 3 --no-video-metrics \
     --records "$work/records-$name.jsonl" --json "$work/bench-$name.json") > "$work/bench-$name.txt" 2>"$work/bench-$name.err"
  kill -TERM $server; wait $server || true
  server=
  stamp "benchmark $name done in $(( $(date +%s) - t )) s: $(cat "$work/bench-$name.txt")"
}
bench lerobot "$work/bundle"
[ -n "${SKIP_BUILTIN:-}" ] || bench builtin "$root/bundles/demo"
stamp "all done in $(( $(date +%s) - t_all )) s"
