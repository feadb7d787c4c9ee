#!/usr/bin/env bash
# Integration test: a real Prometheus scrapes a running cvp-server and answers queries for the
# request counter and the latency histogram.
#
#   scripts/prometheus-it.sh [HOST:PORT]      # cvp-server's metrics address, or $CVP_METRICS_ADDR
#                                             # (default 127.0.0.1:9400); run a few plans first
#   scripts/prometheus-it.sh --self-test      # same checks against a stand-in exporter serving
#                                             # fixed cvp_* metrics (tests this script and the rules)
#
# Starts Prometheus (Debian package `prometheus`; scripts/install-deploy-tools.sh installs it) on
# a free loopback port with a temporary config that scrapes the target every second and loads
# deploy/prometheus/rules, waits (bounded) for a successful scrape, then asserts through the HTTP
# API that cvp_requests_total and cvp_request_duration_seconds_bucket have samples, that the
# counter counted plans, that the metadata types are right and that every rule evaluates. Loopback
# only; Prometheus (and the stand-in) are stopped on exit. Last line: "prometheus-it: N passed, N failed".
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
wait_s="${PROMETHEUS_IT_WAIT_S:-30}"

self_test=0
target="${CVP_METRICS_ADDR:-127.0.0.1:9400}"
for a in "$@"; do
  case "$a" in
    --self-test) self_test=1 ;;
    -h|--help) sed -n '2,17p' "$0"; exit 0 ;;
    *) target="$a" ;;
  esac
done

prom="${PROMETHEUS_BIN:-$(command -v prometheus || true)}"
if [ -z "$prom" ] || [ ! -x "$prom" ]; then
  echo "prometheus-it: no prometheus binary; run scripts/install-deploy-tools.sh (Debian package prometheus)" >&2
  echo "prometheus-it: 0 passed, 1 failed"
  exit 1
fi
py="$(command -v python3)"

tmp="$(mktemp -d -t cvp-prom-it.XXXXXX)"
prom_pid="" fake_pid=""
# shellcheck disable=SC2317  # called through the trap
cleanup() {
  local pid
  for pid in $prom_pid $fake_pid; do
    if kill -0 "$pid" 2>/dev/null; then
      kill -TERM "$pid" 2>/dev/null || true
      for _ in $(seq 1 50); do kill -0 "$pid" 2>/dev/null || break; sleep 0.1; done
      kill -KILL "$pid" 2>/dev/null || true
      wait "$pid" 2>/dev/null || true
    fi
  done
  rm -rf "$tmp"
}
trap cleanup EXIT INT TERM

free_port() {
  "$py" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1]); s.close()'
}

if [ "$self_test" = 1 ]; then
  fport="$(free_port)"
  # A stand-in exporter: a few plans' worth of cvp_* series in the text format.
  "$py" - "$fport" >"$tmp/fake.log" 2>&1 <<'PY' &
import http.server, sys, time
start = time.time()
def body():
    n = 3 + int(time.time() - start)  # the counter grows while Prometheus watches
    lines = [
        "# HELP cvp_requests_total finished plan requests",
        "# TYPE cvp_requests_total counter",
        f'cvp_requests_total{{method="plan",outcome="ok"}} {n}',
        'cvp_requests_total{method="plan",outcome="invalid_argument"} 1',
        "# HELP cvp_request_duration_seconds accept to terminal event",
        "# TYPE cvp_request_duration_seconds histogram",
    ]
    for le, c in (("0.5", 0), ("1", 1), ("5", n), ("+Inf", n)):
        lines.append(f'cvp_request_duration_seconds_bucket{{method="plan",le="{le}"}} {c}')
    lines += [f'cvp_request_duration_seconds_sum{{method="plan"}} {2.5 * n}',
              f'cvp_request_duration_seconds_count{{method="plan"}} {n}',
              "# TYPE cvp_queue_depth gauge", "cvp_queue_depth 0",
              "# TYPE cvp_batch_factors histogram",
              f'cvp_batch_factors_bucket{{le="+Inf"}} {10 * n}', f"cvp_batch_factors_sum {40 * n}",
              f"cvp_batch_factors_count {10 * n}",
              "# TYPE cvp_bundle_info gauge",
              'cvp_bundle_info{name="demo-cell",hash="0123abcd",device="cpu"} 1']
    return ("\n".join(lines) + "\n").encode()
class H(http.server.BaseHTTPRequestHandler):
    def do_GET(self):
        if self.path != "/metrics":
            self.send_error(404); return
        b = body()
        self.send_response(200)
        self.send_header("Content-Type", "text/plain; version=0.0.4")
        self.send_header("Content-Length", str(len(b)))
        self.end_headers(); self.wfile.write(b)
    def log_message(self, *a): pass
http.server.HTTPServer(("127.0.0.1", int(sys.argv[1])), H).serve_forever()
PY
  fake_pid=$!
  target="127.0.0.1:$fport"
fi

host="${target%:*}"
case "$host" in
  127.*|localhost|"[::1]") ;;
  *) echo "prometheus-it: refusing non-loopback target $target" >&2; exit 2 ;;
esac

port="$(free_port)"
cat >"$tmp/prometheus.yml" <<EOF
global:
  scrape_interval: 1s
  scrape_timeout: 1s
  evaluation_interval: 1s
rule_files:
  - $root/deploy/prometheus/rules/*.yml
scrape_configs:
  - job_name: cvp-server
    metrics_path: /metrics
    static_configs:
      - targets: ["$target"]
EOF

"$prom" --config.file="$tmp/prometheus.yml" --storage.tsdb.path="$tmp/data" \
  --web.listen-address="127.0.0.1:$port" --log.level=warn >"$tmp/prometheus.log" 2>&1 &
prom_pid=$!
echo "prometheus-it: Prometheus $("$prom" --version 2>&1 | head -1 | awk '{print $3}') pid $prom_pid on 127.0.0.1:$port scraping $target"

set +e
"$py" - "127.0.0.1:$port" "$wait_s" "$prom_pid" <<'PY'
import json, os, sys, time, urllib.parse, urllib.request
base, wait_s, pid = f"http://{sys.argv[1]}", float(sys.argv[2]), int(sys.argv[3])
passed = failed = 0
def result(ok, name, detail=""):
    global passed, failed
    if ok: passed += 1
    else: failed += 1
    print(f"{'ok  ' if ok else 'FAIL'}  {name}" + (f"  ({detail})" if detail else ""))
def get(path, **params):
    url = base + path + ("?" + urllib.parse.urlencode(params) if params else "")
    with urllib.request.urlopen(url, timeout=5) as r:
        return json.load(r) if path.startswith("/api") else r.read().decode()
def alive():
    try: os.kill(pid, 0); return True
    except OSError: return False
def wait_for(fn, what):
    deadline = time.monotonic() + wait_s
    last = None
    while time.monotonic() < deadline:
        if not alive():
            return False, "prometheus exited"
        try:
            v = fn()
            if v: return True, v
        except Exception as e:  # not up yet
            last = e
        time.sleep(0.5)
    return False, f"not within {wait_s:.0f} s ({last})"
def query(q):
    r = get("/api/v1/query", query=q)
    return r["data"]["result"] if r.get("status") == "success" else []

ok, d = wait_for(lambda: "Ready" in get("/-/ready"), "ready")
result(ok, "prometheus ready", "" if ok else d)
if ok:
    ok, d = wait_for(lambda: query('up{job="cvp-server"} == 1'), "scrape")
    if not ok:
        try:
            t = get("/api/v1/targets")["data"]["activeTargets"]
            d = f"{d}; targets: " + "; ".join(f"{x['scrapeUrl']} {x['health']} {x.get('lastError','')}" for x in t)
        except Exception:
            pass
    result(ok, "target scraped (up == 1)", "" if ok else d)
    if not ok:
        print(f"prometheus-it: {passed} passed, {failed} failed")
        sys.exit(1)
    # Two scrapes, so rate() and the recording rules have something to work on.
    time.sleep(2.5)
    for metric in ("cvp_requests_total", "cvp_request_duration_seconds_bucket"):
        ok, res = wait_for(lambda: query(metric), metric)
        result(ok, f"query {metric} returns series", f"{len(res)} series" if ok else res)
    res = query("sum(cvp_requests_total)")
    total = float(res[0]["value"][1]) if res else 0.0
    result(total > 0, "cvp_requests_total counted plans", f"{total:g}")
    res = query('sum(cvp_request_duration_seconds_bucket{le="+Inf"})')
    inf = float(res[0]["value"][1]) if res else 0.0
    result(inf > 0, "latency histogram has observations", f"+Inf bucket {inf:g}")
    res = query("histogram_quantile(0.95, sum by (le) (cvp_request_duration_seconds_bucket))")
    p95 = res[0]["value"][1] if res else "none"
    result(bool(res) and p95 not in ("NaN",), "p95 latency computable from the buckets", f"{p95} s")
    meta = get("/api/v1/metadata")["data"]
    types = {m: (meta.get(m) or [{}])[0].get("type") for m in ("cvp_requests_total", "cvp_request_duration_seconds")}
    # The counter's metadata is reported under its family name (with or without _total).
    ctype = types["cvp_requests_total"] or (meta.get("cvp_requests") or [{}])[0].get("type")
    result(ctype == "counter" and types["cvp_request_duration_seconds"] == "histogram",
           "metric types: counter and histogram", f"{ctype}, {types['cvp_request_duration_seconds']}")
    def all_evaluated():
        gs = get("/api/v1/rules")["data"]["groups"]
        done = gs and all(not r.get("lastEvaluation", "0001").startswith("0001") for g in gs for r in g["rules"])
        return gs if done else None
    ok, groups = wait_for(all_evaluated, "rules evaluated")
    groups = groups if isinstance(groups, list) else []
    bad = [f"{r.get('name')}: {r.get('lastError')}" for g in groups for r in g["rules"]
           if r.get("health") != "ok" or r.get("lastError")]
    nrules = sum(len(g["rules"]) for g in groups)
    result(ok and nrules > 0 and not bad, "deploy/prometheus/rules evaluate without errors",
           (f"{nrules} rules" if not bad else "; ".join(bad)) if ok else "rules never evaluated")
print(f"prometheus-it: {passed} passed, {failed} failed")
sys.exit(1 if failed else 0)
PY
rc=$?
set -e
if [ "$rc" != 0 ]; then
  echo "--- prometheus log (last 20 lines) ---" >&2
  tail -n 20 "$tmp/prometheus.log" >&2 || true
fi
exit "$rc"
