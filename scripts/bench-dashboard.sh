#!/usr/bin/env bash
# Dashboard benchmark: the page in headless Chromium against a release `belfryd serve` fed
# by `belfry-loadgen` (tests/e2e/dashboard_bench.rs says what is measured). Usage:
#
#   scripts/bench-dashboard.sh
#
# Environment: BELFRY_DASH_LOADS (default "3000x1,500x10": tags x Hz), BELFRY_DASH_REPEAT
# (runs per load, default 3; medians are printed), BELFRY_DASH_SECONDS (measured seconds per
# run, default 20). Reports: target/bench-dashboard/LOAD.json; screenshots:
# target/test-artifacts/dashboard-bench-*.png. Needs chromium and chromium-driver.
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -q -p belfry-server -p belfry-loadgen
BELFRY_BENCH_BIN="${CARGO_TARGET_DIR:-target}/release" \
  cargo test -q -p belfry --test e2e dashboard_bench -- --ignored --nocapture --test-threads 1
