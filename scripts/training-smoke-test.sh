#!/usr/bin/env bash
# Training smoke test: a few steps of each model on tiny data (training/build_bundle.sh --smoke),
# export to the bundle format, load it in the real cvp-server and plan once with cvp-client.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
source scripts/env.sh
source scripts/lib.sh
out="$root/target/smoke-bundle"
rm -rf "$out"
t0=$(date +%s)
(cd training && bash build_bundle.sh --smoke --out "$out" >/dev/null)
echo "smoke bundle trained and exported in $(( $(date +%s) - t0 )) s: $out"
port=$(free_port)
./target/debug/cvp-server --bundle "$out" --listen "127.0.0.1:$port" --metrics-listen off --threads 1 2>/dev/null &
server=$!
tmp=$(mktemp -d)
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true; rm -rf "$tmp"' EXIT
wait_serving ./target/debug/cvp-client "http://127.0.0.1:$port" $server
# The smoke bundle carries the demo cell's profile (clip) but is barely trained: annotate only.
./target/debug/cvp-client --server "http://127.0.0.1:$port" plan --start examples/start.png --goal examples/goal.png \
  --server-safety-profile builtin-panda-half --factors 2 --steps 5 --out "$tmp/plan.json" --frames-dir "$tmp/frames"
"$CVP_VENV/bin/python" - "$tmp/plan.json" <<'PY'
import json, sys
plan = json.load(open(sys.argv[1]))
assert len(plan["actions"]) > 0 and all(len(a["values"]) == 8 for a in plan["actions"]), plan
print(f"training smoke: 1 passed, 0 failed ({len(plan['actions'])} actions from the smoke bundle)")
PY
