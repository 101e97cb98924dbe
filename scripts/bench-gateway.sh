#!/usr/bin/env bash
# Gateway uplink throughput: `belfry-gateway replay --fast --end-now` of a simulated warehouse
# recording into a release `belfryd serve` on loopback (real authenticated UDP, acks, the
# server tracking and storing everything). Usage: scripts/bench-gateway.sh [SECONDS] [RUNS]
# Prints, per run and as medians: wall time from the gateway's start to its exit (everything
# acknowledged), frames/s, the gateway's CPU time and peak RSS, and the server's counters.
set -euo pipefail
cd "$(dirname "$0")/.."
duration=${1:-600}
runs=${2:-3}
dir=$(mktemp -d)
trap 'kill "${server_pid:-}" 2>/dev/null || true; rm -rf "$dir"' EXIT
cargo build --release -q -p belfry-server -p belfry-gateway
gw=target/release/belfry-gateway
srv=target/release/belfryd
$gw simulate --scenario scenarios/warehouse.toml --out "$dir/frames.jsonl" --truth "$dir/truth.csv" \
  --duration "$duration" --seed 1 2>/dev/null
frames=$(wc -l < "$dir/frames.jsonl")
cat "$dir/frames.jsonl" > /dev/null   # warm the page cache
key=$(grep -m1 key_hex scenarios/warehouse.toml | cut -d'"' -f2)
walls=(); cpus=(); rss=()
for i in $(seq "$runs"); do
  rm -f "$dir"/bench.db*
  BELFRY_LOG=warn $srv serve --config scenarios/warehouse.toml --http-listen 127.0.0.1:0 \
    --udp-listen 127.0.0.1:0 --db "$dir/bench.db" > "$dir/serve.out" &
  server_pid=$!
  for _ in $(seq 100); do grep -q listening "$dir/serve.out" && break; sleep 0.1; done
  udp=$(grep -o 'udp=[^ ]*' "$dir/serve.out" | cut -d= -f2)
  http=$(grep -o 'http=[^ ]*' "$dir/serve.out" | cut -d= -f2)
  BELFRY_LOG=warn /usr/bin/time -o "$dir/time" -f "%e %U %S %M" $gw replay --input "$dir/frames.jsonl" \
    --fast --end-now --server "$udp" --gateway-id G1 --key-hex "$key" --status-interval-s 0 \
    > "$dir/gw.out"
  read -r wall user sys maxrss < "$dir/time"
  acked=$(grep -o '"frames_acked":[0-9]*' "$dir/gw.out" | cut -d: -f2)
  resent=$(grep -o '"datagrams_resent":[0-9]*' "$dir/gw.out" | cut -d: -f2)
  sleep 2   # let the server's writer catch up before reading its counters
  server_frames=$(curl -s "http://$http/metrics" | grep '^belfry_frames_received_total' | awk '{s+=$2} END {print s}')
  kill -TERM $server_pid; wait $server_pid || true
  cpu=$(echo "$user + $sys" | bc)
  echo "run $i: $frames frames, acked $acked, resent datagrams $resent, server received $server_frames; wall $wall s, gateway CPU $cpu s, peak RSS $((maxrss / 1024)) MiB"
  walls+=("$wall"); cpus+=("$cpu"); rss+=("$maxrss")
done
median() { printf '%s\n' "$@" | sort -n | sed -n "$(( ($# + 1) / 2 ))p"; }
w=$(median "${walls[@]}"); c=$(median "${cpus[@]}"); m=$(median "${rss[@]}")
echo "median wall $w s -> $(echo "$frames / $w" | bc) frames/s end to end; gateway CPU $c s -> $(echo "$frames / $c" | bc) frames per CPU-second; peak RSS $((m / 1024)) MiB"
