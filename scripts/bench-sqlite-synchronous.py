#!/usr/bin/env python3
"""What SQLite's `synchronous = FULL` costs against `NORMAL` in WAL mode, for batches shaped like
belfryd's store writes (20,000 rows of 5,000 interleaved tags, one transaction each), on this
machine's disk: `python3 scripts/bench-sqlite-synchronous.py` (median of 3 runs of 20 batches
each). Python's sqlite3 module runs the same SQLite engine the server links (its version may
differ slightly). Recorded in docs/performance.md, "synchronous"."""
import sqlite3, time, os, random, statistics, sys
def run(mode, batches=20, rows=20000):
    p='target/syncbench.db'
    for suf in ('','-wal','-shm'):
        try: os.unlink(p+suf)
        except FileNotFoundError: pass
    c=sqlite3.connect(p, isolation_level=None)
    c.execute('PRAGMA journal_mode=WAL'); c.execute(f'PRAGMA synchronous={mode}')
    c.execute('CREATE TABLE positions(tag TEXT, t REAL, x REAL, y REAL, z REAL, cov BLOB, PRIMARY KEY(tag,t)) WITHOUT ROWID')
    ts=[]
    for b in range(batches):
        data=[(f'T{i%5000:04d}', b*10+(i//5000)+(i%5000)*1e-4, random.random(), random.random(), 1.0, os.urandom(48)) for i in range(rows)]
        t0=time.perf_counter()
        c.execute('BEGIN IMMEDIATE'); c.executemany('INSERT INTO positions VALUES (?,?,?,?,?,?)', data); c.execute('COMMIT')
        ts.append(time.perf_counter()-t0)
    c.close()
    return statistics.median(ts)
res={}
for rep in range(3):
    for m in ('NORMAL','FULL'):
        res.setdefault(m,[]).append(run(m))
for m,v in res.items(): print(m, 'median batch (20,000 rows) %.1f ms'%(statistics.median(v)*1e3), ['%.1f'%(x*1e3) for x in v])
for suf in ('', '-wal', '-shm'):
    try:
        os.unlink('target/syncbench.db' + suf)
    except FileNotFoundError:
        pass
