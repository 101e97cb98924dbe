#!/usr/bin/env python3
"""Hostile connections against a running `belfryd demo` (issue 13's target): N slowloris
connections (a request line and one header, then nothing) held open at once, and what they
cost: the server's resident memory before and with them, and the latency of `GET /healthz`
from a well-behaved client while they are open. Loopback only, bounded in time and count.

Usage: scripts/bench-hostile.py [N] [BELFRYD]   (N default 900, below the default
server.max_http_connections of 1,000, at most 900: from nine addresses, 100 each, the default
server.max_http_connections_per_client; BELFRYD default target/release/belfryd)
"""

import os
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request


def rss_kb(pid):
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    return 0


def healthz_ms(addr, n=30):
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        try:
            with urllib.request.urlopen(f"http://{addr}/healthz", timeout=5) as r:
                r.read()
            out.append((time.perf_counter() - t0) * 1000)
        except Exception:  # refused or timed out: counted as missing
            pass
        time.sleep(0.05)
    return out


def main():
    n = int(sys.argv[1]) if len(sys.argv) > 1 else 900
    assert 1 <= n <= 900, "N: 1 to 900 (nine source addresses of 100 connections each)"
    belfryd = sys.argv[2] if len(sys.argv) > 2 else "target/release/belfryd"
    tmp = tempfile.mkdtemp()
    proc = subprocess.Popen(
        [belfryd, "demo", "--listen", "127.0.0.1:0", "--db", f"{tmp}/demo.db"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    try:
        addr = None
        deadline = time.time() + 60
        while addr is None and time.time() < deadline:
            line = proc.stdout.readline()
            m = re.search(r"http://([0-9.]+:[0-9]+)/", line)
            if m:
                addr = m.group(1)
        assert addr, "no address in the demo's banner"
        time.sleep(3)  # the demo's tags start moving
        base_rss = rss_kb(proc.pid)
        base = healthz_ms(addr)
        host, port = addr.split(":")
        socks = []
        for i in range(n):
            # From 127.0.0.2-127.0.0.10: one address has at most
            # server.max_http_connections_per_client (100) open; /healthz comes from 127.0.0.1.
            source = (f"127.0.0.{2 + i // 100}", 0)
            s = socket.create_connection((host, int(port)), timeout=5, source_address=source)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # never finished
            socks.append(s)
        time.sleep(1)
        held_rss = rss_kb(proc.pid)
        under = healthz_ms(addr)
        for s in socks:
            s.close()
        print(f"slowloris connections held: {n}")
        print(f"server RSS: {base_rss / 1024:.1f} MB before, {held_rss / 1024:.1f} MB with them"
              f" (+{(held_rss - base_rss) / 1024:.1f} MB)")
        for name, xs in (("before", base), ("with them", under)):
            if xs:
                print(f"GET /healthz {name}: {len(xs)} of 30 answered, median "
                      f"{statistics.median(xs):.2f} ms, max {max(xs):.2f} ms")
            else:
                print(f"GET /healthz {name}: none answered")
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()


if __name__ == "__main__":
    main()
