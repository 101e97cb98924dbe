#!/usr/bin/env bash
# The OpenAPI document is the contract: Schemathesis (property-based API testing) against a
# running `belfryd demo`, every check on, every operation but the WebSocket. Any failure
# (a 5xx, an undocumented status, a body or header that differs from the document, input the
# document forbids but the server accepts, or allows but the server refuses) fails the run.
# Usage:
#
#   scripts/schemathesis.sh [EXTRA SCHEMATHESIS OPTIONS...]
#
# Environment: MAX_EXAMPLES (cases per operation and phase, default 200), SEED (default:
# random; the seed of a run is printed, pass it to reproduce a failure), SCHEMATHESIS_VENV
# (default target/schemathesis/venv-VERSION: installed once, then reused), BELFRYD (a built
# belfryd; default: `cargo build` it into the target directory).
#
# The demo is throwaway: a fresh database in a temporary directory, a free port, its own
# random tokens. Mutating operations run against it; the layout cannot be emptied (deleting
# the last anchor is a documented 409).
set -euo pipefail
cd "$(dirname "$0")/.."
# shellcheck source=scripts/lib.sh
source scripts/lib.sh

# Pinned: a newer Schemathesis adds checks and generators, which is welcome, but as a change
# of its own, not as a CI failure out of the blue.
version=4.32.5
venv=${SCHEMATHESIS_VENV:-target/schemathesis/venv-$version}
max_examples=${MAX_EXAMPLES:-200}
target_dir=${CARGO_TARGET_DIR:-target}

if ! "$venv/bin/schemathesis" --version 2>/dev/null | grep -qF "$version"; then
  echo "== installing schemathesis $version into $venv"
  rm -rf "$venv"
  python3 -m venv "$venv"
  "$venv/bin/pip" install -q --disable-pip-version-check "schemathesis==$version"
fi

if [ -z "${BELFRYD:-}" ]; then
  cargo build -p belfry-server --bin belfryd
  BELFRYD=$target_dir/debug/belfryd
fi

dir=$(mktemp -d)
pid=""
stop_demo() {
  stop_pid "$pid" 15
  pid=""
}
trap 'stop_demo; rm -rf "$dir"' EXIT

# Port 0: the demo binds a free port and prints it in its banner.
RUST_LOG=${RUST_LOG:-warn} "$BELFRYD" demo --listen 127.0.0.1:0 --db "$dir/demo.db" \
  > "$dir/banner" 2> "$dir/log" &
pid=$!
for _ in $(seq 300); do
  grep -q '^admin token' "$dir/banner" 2>/dev/null && break
  kill -0 "$pid" 2>/dev/null || { cat "$dir/log" >&2; echo "belfryd demo exited" >&2; exit 1; }
  sleep 0.1
done
addr=$(sed -n 's|^dashboard: http://\([^/]*\)/.*|\1|p' "$dir/banner")
admin=$(sed -n 's|^admin token.*: \(admin-[0-9a-f]*\)$|\1|p' "$dir/banner")
if [ -z "$addr" ] || [ -z "$admin" ]; then
  cat "$dir/banner" "$dir/log" >&2
  echo "no address or admin token in the demo's banner" >&2
  exit 1
fi
echo "== belfryd demo on $addr"

seed_args=()
[ -n "${SEED:-}" ] && seed_args=(--seed "$SEED")
# scripts/schemathesis_hooks.py makes the valid cases obey the rules that relate two values
# (the body's id is the path's, from <= to, ...), which JSON Schema cannot state.
# --checks all: every check, including negative_data_rejection (what the document forbids is
# refused) and positive_data_acceptance (what it allows is accepted). The WebSocket is no
# HTTP request/response operation. No examples database: nothing is carried between runs, a
# run's cases depend on its seed alone. One worker: with more, Hypothesis's lambda
# descriptions (ast.parse in threads) crash CPython 3.11 now and then, and the machine has two
# cores anyway.
set +e
SCHEMATHESIS_HOOKS=scripts/schemathesis_hooks.py "$venv/bin/schemathesis" run "http://$addr/api/v1/openapi.json" \
  --checks all \
  --max-examples "$max_examples" \
  --exclude-path /api/v1/stream \
  --header "Authorization: Bearer $admin" \
  --generation-database none \
  --request-timeout 30 \
  --no-color \
  --workers 1 \
  "${seed_args[@]}" "$@" 2>&1 | tee "$dir/out"
status=${PIPESTATUS[0]}
set -e
if ! kill -0 "$pid" 2>/dev/null; then
  echo "belfryd demo died during the run" >&2
  tail -50 "$dir/log" >&2
  exit 1
fi
if grep -qE 'panicked|ERROR' "$dir/log"; then
  echo "the server logged errors during the run:" >&2
  grep -E 'panicked|ERROR' "$dir/log" | head -20 >&2
  status=1
fi
# A closing line in the form test runners use: how many cases ran, and whether any failed.
cases=$(sed -n 's/^ *\([0-9][0-9]*\) generated.*/\1/p' "$dir/out" | tail -1)
if [ "$status" -eq 0 ]; then
  echo "schemathesis: ${cases:-0} passed, 0 failed"
else
  echo "schemathesis: failed (exit $status), see above"
fi
exit "$status"
