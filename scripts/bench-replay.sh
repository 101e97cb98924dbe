#!/usr/bin/env bash
# Replay throughput: frames per second of `belfryd replay` from a JSONL file, output included,
# on one core (the tool is single-threaded). Usage: scripts/bench-replay.sh [SCENARIO] [SECONDS]
# Prints the median of 5 runs of wall time and of CPU time (user + sys).
set -euo pipefail
cd "$(dirname "$0")/.."
scenario=${1:-scenarios/warehouse.toml}
duration=${2:-600}
dir=$(mktemp -d)
trap 'rm -rf "$dir"' EXIT
cargo build --release -q -p belfry-server
bin=target/release/belfryd
$bin simulate --scenario "$scenario" --out "$dir/frames.jsonl" --truth "$dir/truth.csv" --duration "$duration" 2>/dev/null
frames=$(wc -l < "$dir/frames.jsonl")
bytes=$(stat -c %s "$dir/frames.jsonl")
cat "$dir/frames.jsonl" > /dev/null   # warm the page cache
walls=(); cpus=()
for _ in 1 2 3 4 5; do
  /usr/bin/time -o "$dir/time" -f "%e %U %S" taskset -c 0 $bin replay --config "$scenario" --input "$dir/frames.jsonl" > "$dir/out.jsonl" 2>/dev/null
  read -r wall user sys < "$dir/time"
  walls+=("$wall"); cpus+=("$(echo "$user + $sys" | bc)")
done
median() { printf '%s\n' "$@" | sort -n | sed -n 3p; }
w=$(median "${walls[@]}"); c=$(median "${cpus[@]}")
estimates=$(wc -l < "$dir/out.jsonl")
echo "scenario $scenario, $frames frames ($bytes bytes), $estimates estimates written"
echo "median wall $w s -> $(echo "$frames / $w" | bc) frames/s; median CPU $c s -> $(echo "$frames / $c" | bc) frames/s"
