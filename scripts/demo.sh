#!/usr/bin/env bash
# The README's run command: builds, starts cvp-server on the shipped demo bundle, plans from the
# shipped example start/goal images with cvp-client, writes out/plan.json, out/actions.csv and
# out/frames/contact_sheet.png, then stops the server.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/build.sh --release
source scripts/env.sh
source scripts/lib.sh
port="${CVP_DEMO_PORT:-50051}"
mkdir -p out
./target/release/cvp-server --listen "127.0.0.1:$port" --metrics-listen "127.0.0.1:${CVP_DEMO_METRICS_PORT:-9400}" &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true' EXIT
wait_serving ./target/release/cvp-client "http://127.0.0.1:$port" $server
./target/release/cvp-client --server "http://127.0.0.1:$port" plan \
  --start examples/start.png --goal examples/goal.png "$@" \
  --out out/plan.json --csv out/actions.csv --frames-dir out/frames
echo "wrote out/plan.json, out/actions.csv, out/frames/contact_sheet.png"
