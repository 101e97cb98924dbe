# Shell helpers the scripts share; `source scripts/lib.sh` (bash).

# stop_pid PID SECONDS: SIGTERM, then up to SECONDS for the process to exit, then SIGKILL;
# reaps it when it is a child of this shell. A clean stop is what the servers' shutdown
# (everything queued written) needs; the SIGKILL bounds a script that must not hang.
stop_pid() {
  local p=$1 secs=$2
  [ -n "$p" ] || return 0
  kill -TERM "$p" 2>/dev/null || true
  for _ in $(seq $((secs * 10))); do
    kill -0 "$p" 2>/dev/null || break
    sleep 0.1
  done
  kill -KILL "$p" 2>/dev/null || true
  wait "$p" 2>/dev/null || true
}
