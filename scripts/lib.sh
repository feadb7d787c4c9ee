# Shared by the scripts that start a cvp-server (source me after scripts/env.sh).

# A free loopback TCP port.
free_port() {
  "$CVP_VENV/bin/python" -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])'
}

# wait_serving CLIENT_BIN URL PID: until gRPC health is SERVING; fails if the server exits first.
wait_serving() {
  local client=$1 url=$2 pid=$3
  for _ in $(seq 1 600); do
    "$client" --server "$url" health >/dev/null 2>&1 && return 0
    kill -0 "$pid" 2>/dev/null || { echo "cvp-server exited during start-up" >&2; return 1; }
    sleep 0.2
  done
  echo "cvp-server not SERVING after 120 s" >&2
  return 1
}
