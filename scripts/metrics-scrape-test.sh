#!/usr/bin/env bash
# Starts cvp-server (random-weight test bundle) on loopback, runs a few plans with cvp-client,
# then lets a real Prometheus scrape it and queries its HTTP API (scripts/prometheus-it.sh).
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
source scripts/env.sh
source scripts/lib.sh
bundle=target/test-bundles/cosmos-sh-$(sha256sum scripts/make-random-bundle.py | cut -c1-12)
[ -f "$bundle/bundle.toml" ] || "$CVP_VENV/bin/python" scripts/make-random-bundle.py "$bundle" >/dev/null
grpc=$(free_port); mport=$(free_port)
./target/debug/cvp-server --bundle "$bundle" --listen "127.0.0.1:$grpc" --metrics-listen "127.0.0.1:$mport" --threads 1 2>/dev/null &
server=$!
trap 'kill -TERM $server 2>/dev/null; wait $server 2>/dev/null || true' EXIT
wait_serving ./target/debug/cvp-client "http://127.0.0.1:$grpc" $server
tmp=$(mktemp -d)
"$CVP_VENV/bin/python" - "$tmp" <<'PY'
import sys
from PIL import Image
for name, xy in (("start", (6, 6)), ("goal", (24, 24))):
    im = Image.new("RGB", (32, 32), (40, 90, 140)); im.paste((220, 30, 30), xy + (xy[0] + 5, xy[1] + 5))
    im.save(f"{sys.argv[1]}/{name}.png")
PY
./target/debug/cvp-client --server "http://127.0.0.1:$grpc" bench --start "$tmp/start.png" --goal "$tmp/goal.png" \
  --steps 5 --factors 2 --concurrency 2 --requests 6 --mix-methods >/dev/null
bash scripts/prometheus-it.sh "127.0.0.1:$mport"
