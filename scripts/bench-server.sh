#!/usr/bin/env bash
# Server benchmark: `belfryd serve` under `belfry-loadgen` over loopback, every position
# stored and 10 WebSocket subscribers. Usage:
#
#   scripts/bench-server.sh [DURATION_S]        (whole seconds, default 20)
#
# Environment: RUNS (above), REPEAT (runs of each measured load, default 3; medians are printed),
# GATEWAYS (default 4), SUBSCRIBERS (default 10), PERF=0 to skip the profile,
# OUT (directory for the JSON reports and the profile, default target/bench-server),
# BELFRYD (the server binary, default target/release/belfryd: to compare builds),
# NLOS (the facility's tracking.nlos.method: etoa (default), none or hypotheses),
# ZONES (a grid of about this many zones in the facility, default 0: the zone engines' cost),
# EVENTS=1 (the subscribers also take every event and time it: `event_latency_ms`).
#
# Runs, each against a freshly started server with a fresh database (RUNS selects them,
# default "full half memory profile"):
#   full     5,000 tags x 10 Hz x 4 anchors = 200,000 frames/s (50,000 positions/s)
#   half     2,500 tags x 10 Hz x 4 anchors = 100,000 frames/s (latency target)
#   memory   10,000 tags x 1 Hz x 4 anchors =  40,000 frames/s (resident memory target)
#   profile  one more full-load run with `perf record` of the server (its figures are not
#            used: the profiler itself costs CPU)
#   overload 2,500 tags for DURATION_S plus OVERLOAD_TAGS (default 7,500) more for the first
#            OVERLOAD_S (default 30) seconds: 400,000 frames/s, then 100,000; the uplinks keep
#            what is not acknowledged, the run checks that everything ends up stored
#   ramp     full-load runs at RAMP_TAGS (default "5000 6000 7000 8000 9000 10000") tags
#            x 10 Hz until one is not loss-free: the highest loss-free rate
# CPU time (utime + stime from /proc/PID/stat) and resident memory (VmRSS sampled every
# 200 ms, VmHWM) are read by loadgen itself (--server-pid), so they cover exactly the load.
# Everything is bounded: loadgen stops after DURATION_S plus at most 5 s of resends and 15 s of
# settling; every server is stopped with SIGTERM (SIGKILL after 30 s).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/lib.sh
source scripts/lib.sh
duration=${1:-20}
[[ "$duration" =~ ^[0-9]+$ ]] && [ "$duration" -ge 4 ] && [ "$duration" -le 600 ] \
  || { echo "DURATION_S must be whole seconds, 4 to 600" >&2; exit 2; }
repeat=${REPEAT:-3}
gateways=${GATEWAYS:-4}
subscribers=${SUBSCRIBERS:-10}
out=${OUT:-target/bench-server}
mkdir -p "$out"
dir=$(mktemp -d)
pid=""

stop_server() {
  stop_pid "$pid" 30
  pid=""
}
trap 'stop_server; rm -rf "$dir"' EXIT

cargo build --release -q -p belfry-server -p belfry-loadgen
bin=${BELFRYD:-target/release/belfryd}
loadgen=target/release/belfry-loadgen
"$loadgen" --write-facility "$dir/facility.toml" --anchors 4 --gateways "$gateways" \
  --nlos-method "${NLOS:-etoa}" --zones "${ZONES:-0}" --db "$dir/unused.db" > /dev/null
events=()
[ "${EVENTS:-0}" = 0 ] || events=(--events)

# Starts a server with a fresh database; sets pid, http and udp.
start_server() {
  rm -rf "$dir"/run.db*
  "$bin" serve --config "$dir/facility.toml" --db "$dir/run.db" > "$dir/serve.out" 2> "$dir/serve.err" &
  pid=$!
  for _ in $(seq 200); do
    grep -q '^listening:' "$dir/serve.out" 2>/dev/null && break
    kill -0 "$pid" 2>/dev/null || { cat "$dir/serve.err" >&2; echo "server did not start" >&2; exit 1; }
    sleep 0.1
  done
  read -r http udp < <(sed -nE 's/^listening: http=(\S+) udp=(\S+)$/\1 \2/p' "$dir/serve.out")
  [ -n "${udp:-}" ] || { echo "no listening line" >&2; exit 1; }
}

# run NAME TAGS RATE_HZ [LOADGEN FLAGS...]: one load against a fresh server, report in
# $out/NAME.json.
run() {
  local name=$1 tags=$2 rate=$3
  shift 3
  start_server
  "$loadgen" --server "$udp" --http "$http" --server-pid "$pid" --tags "$tags" \
    --rate-hz "$rate" --anchors 4 --duration "$duration" --gateways "$gateways" \
    --subscribers "$subscribers" "${events[@]}" "$@" > "$out/$name.json" 2> "$dir/loadgen.err" || {
      cat "$dir/loadgen.err" >&2; stop_server; return 1; }
  echo "$name: $(tail -n 1 "$dir/loadgen.err"); server rss now $(ps -o rss= -p "$pid" | tr -d ' ') kB" >&2
  stop_server
}

median() { printf '%s\n' "$@" | sort -g | awk '{a[NR]=$1} END {print a[int((NR+1)/2)]}'; }
# field NAME_PREFIX JQ_EXPR: the values of one field over the repeated runs.
field() { for f in "$out/$1"-*.json; do jq -r "$2" "$f"; done; }

runs=${RUNS:-full half memory profile}
has() { [[ " $runs " == *" $1 "* ]]; }
rm -f "$out"/*.json
for i in $(seq "$repeat"); do
  if has full; then run "full-$i" 5000 10; fi
  if has half; then run "half-$i" 2500 10; fi
done
if has memory; then run "memory-1" 10000 1; fi
if has overload; then
  overload_s=${OVERLOAD_S:-30}
  [ "$overload_s" -lt "$duration" ] || { echo "OVERLOAD_S must be below DURATION_S" >&2; exit 2; }
  run "overload-1" 2500 10 --burst-tags "${OVERLOAD_TAGS:-7500}" --burst-s "$overload_s" \
    --drain-s 300 --settle-s 120
fi
if has ramp; then
  for tags in ${RAMP_TAGS:-5000 6000 7000 8000 9000 10000}; do
    run "ramp-$tags" "$tags" 10
    [ "$(jq -r .loss_free "$out/ramp-$tags.json")" = true ] || break
  done
fi

if has profile && [ "${PERF:-1}" != 0 ]; then
  start_server
  "$loadgen" --server "$udp" --http "$http" --server-pid "$pid" --tags 5000 --rate-hz 10 \
    --anchors 4 --duration "$duration" --gateways "$gateways" --subscribers "$subscribers" \
    > "$out/profile.json" 2> /dev/null &
  lg=$!
  sleep 3
  # DWARF call chains (release builds keep line tables, not frame pointers) at a low rate.
  perf record -q -F 199 --call-graph dwarf,16384 -p "$pid" -o "$out/perf.data" \
    -- sleep "$(( duration > 12 ? 8 : duration / 2 ))" 2> /dev/null || echo "perf record failed" >&2
  wait "$lg" || true
  stop_server
fi

summary() {
  local n=$1
  echo "== $n ($(jq -r '.load | "\(.tags) tags x \(.rate_hz) Hz x \(.anchors) anchors, \(.subscribers) subscribers, \(.gateways) gateways, \(.duration_s) s"' "$out/$n-1.json"))"
  echo "   runs: $(ls "$out/$n"-*.json | wc -l), loss-free: $(field "$n" .loss_free | tr '\n' ' ')"
  echo "   frames sent/s            $(median $(field "$n" .sender.frames_per_s))"
  echo "   frames received (server) $(median $(field "$n" .server.frames_received)) of $(median $(field "$n" .sender.frames_sent)) sent"
  echo "   estimates / stored rows  $(median $(field "$n" .server.estimates)) / $(median $(field "$n" .server.store_rows_written)) of $(median $(field "$n" .expected_estimates)) epochs"
  echo "   store dropped            $(median $(field "$n" .server.store_dropped))"
  echo "   ws dropped (all subs)    $(median $(field "$n" .server.ws_dropped))"
  echo "   latency p50/p99/max ms   $(median $(field "$n" .latency_ms.p50)) / $(median $(field "$n" .latency_ms.p99)) / $(median $(field "$n" .latency_ms.max))"
  if [ "${EVENTS:-0}" != 0 ]; then
    echo "   events (sub 1)           $(median $(field "$n" '.subscribers[0].events'))"
    echo "   event latency p50/p99 ms $(median $(field "$n" .event_latency_ms.p50)) / $(median $(field "$n" .event_latency_ms.p99))"
  fi
  echo "   ack p50/p99/max ms       $(median $(field "$n" .sender.ack_latency_ms.p50)) / $(median $(field "$n" .sender.ack_latency_ms.p99)) / $(median $(field "$n" .sender.ack_latency_ms.max))"
  echo "   backpressure s           $(median $(field "$n" '.server.backpressure_s // 0'))"
  echo "   server cores (load)      $(median $(field "$n" .server_process.load_cores))"
  echo "   server CPU ms / 1000 pos $(median $(field "$n" .server_process.cpu_ms_per_1000_positions))"
  echo "   server RSS max / HWM MB  $(median $(field "$n" .server_process.rss_max_mb)) / $(median $(field "$n" .server_process.rss_hwm_mb))"
  echo "   loadgen CPU s            $(median $(field "$n" .loadgen_cpu_s))"
  echo "   problems (run 1)         $(jq -c '.problems' "$out/$n-1.json")"
}
for n in full half memory overload; do
  if ls "$out/$n"-*.json > /dev/null 2>&1; then summary "$n"; fi
done
if ls "$out"/ramp-*.json > /dev/null 2>&1; then
  echo "== ramp (tags x 10 Hz x 4 anchors; one run each)"
  for f in $(ls "$out"/ramp-*.json | sort -t- -k2 -g); do
    jq -r '"   \(.load.frames_per_s) frames/s: loss-free \(.loss_free), sent \(.sender.frames_per_s | round)/s, ack p99 \(.sender.ack_latency_ms.p99 | . * 10 | round / 10) ms, latency p99 \(.latency_ms.p99 | . * 10 | round / 10) ms, \(.problems | length) problems"' "$f"
  done
fi

if [ -f "$out/perf.data" ]; then
  echo "== profile of the server at full load (self time)"
  perf report -i "$out/perf.data" --no-children --stdio -g none --percent-limit 0.7 2>/dev/null \
    | grep -v '^#' | grep -v '^$' | head -40
  echo "== the same samples by the task they ran in (first match in the call chain)"
  perf script -i "$out/perf.data" 2>/dev/null | awk '
    BEGIN { RS = ""; n = split("http::stream::serve tungstenite ingest:: pipeline::Worker store:: sqlx sqlite3 hyper axum", pat, " ");
            split("websocket websocket ingest pipeline store store store http http", cat, " ") }
    { total++; c = "other";
      for (i = 1; i <= n; i++) if (index($0, pat[i])) { c = cat[i]; break }
      count[c]++ }
    END { for (c in count) printf "   %5.1f%%  %s\n", 100 * count[c] / total, c }' | sort -rn
fi
echo "reports: $out/*.json"
