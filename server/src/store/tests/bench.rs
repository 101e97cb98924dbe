//! The store layout benchmark, the layout before migration 0004 beside the layout after it
//! (`#[ignore]`d: run it on purpose, in release mode, one at a time):
//!
//! ```sh
//! cargo test --release -p belfry-server --lib store::tests::bench -- --ignored --nocapture
//! ```
//!
//! Writes the same load into a fresh file per layout and run and prints, per run, rows/s
//! written (all of it, and over the last quarter, when the file is largest), bytes per row
//! on disk (the whole file, `page_count * page_size / rows` after a checkpoint, and the
//! `positions` table alone) and the time to read one tag's track (all of it, and a 10 s
//! window of it); then the median of the runs. The runs of the layouts alternate, so a
//! machine that gets busier or quieter meanwhile affects them alike.
//!
//! The load is `belfry-loadgen`'s: `BELFRY_BENCH_TAGS` tags (default 5,000) at 10 Hz for
//! `BELFRY_BENCH_SECONDS` (60), interleaved, one write transaction per second of load (the
//! writer's default batch is 50,000 rows or 1 s), `BELFRY_BENCH_DIMS`-D estimates (2: at a
//! 1 m tag height, the z terms of the covariance 0; 3: all of them set) with
//! `BELFRY_BENCH_RANGES` UWB ranges each (4). `BELFRY_BENCH_LAYOUTS` picks layouts (default
//! `old,compact`), `BELFRY_BENCH_RUNS` the runs of each (1).
//!
//! Layouts:
//! - `old`: the file as a server before 0004 had it (migrations 0001-0003), written and read
//!   as that server did (`legacy`), on a pool of its connections;
//! - `old+writer`: the same layout through the store's write connection of now (its cache,
//!   checkpoints and statement journals: `writer_options`), which tells the layout's share
//!   of the difference from the connection's;
//! - `compact`: the store as it is, through `Store::insert_positions` and `Store::track`;
//! - `rowid`: the same columns in a rowid table (rows in append order) with a UNIQUE
//!   (tag_num, t) index, through the same Rust path (only the table's definition differs).

use std::time::Instant;

use belfry_proto::api::{Estimate, Fate, RangeReport, Status};
use belfry_proto::{AnchorId, TagId};

use super::legacy::{insert_old, old_database, old_track};
use super::*;

fn env(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

/// The shape of the load's estimates.
#[derive(Debug, Clone, Copy)]
pub(super) struct Shape {
    /// 2 or 3.
    pub(super) dims: usize,
    /// Ranges per estimate.
    pub(super) ranges: usize,
}

/// One second of load: every tag's 10 estimates of second `s`, interleaved as they arrive.
pub(super) fn second_of_load(
    tags: &[TagId],
    s: usize,
    shape: Shape,
    rng: &mut Lcg,
) -> Vec<Estimate> {
    let mut out = Vec::with_capacity(tags.len() * 10);
    for k in 0..10 {
        for (i, tag) in tags.iter().enumerate() {
            // Each tag's epochs at its own phase: full-precision times, as from a gateway.
            let phase = (i as f64 * 0.618_033_988_749_895).fract() * 0.1;
            let t = T0 + s as f64 + k as f64 * 0.1 + phase;
            let a = t * 0.01 + i as f64;
            let three = shape.dims == 3;
            let mut small = |scale: f64| rng.next() * scale;
            out.push(Estimate {
                tag: tag.clone(),
                t,
                x: 20.0 + 8.0 * a.cos() + small(0.05),
                y: 20.0 + 8.0 * a.sin() + small(0.05),
                z: if three { 1.2 + small(0.3) } else { 1.0 },
                cov: [
                    0.004 + small(1e-4),
                    -0.0003 + small(1e-5),
                    if three { 0.0002 + small(1e-5) } else { 0.0 },
                    0.005 + small(1e-4),
                    if three { -0.0001 + small(1e-5) } else { 0.0 },
                    if three { 0.02 + small(1e-3) } else { 0.0 },
                ],
                velocity: None,
                status: Status::Ok,
                scale_factor: None,
                snapshot: false,
                ranges: (1..=shape.ranges)
                    .map(|j| {
                        let d = 10.0 + rng.next() * 20.0;
                        RangeReport {
                            anchor: AnchorId::new(&format!("A{j}")).unwrap(),
                            measured_m: d,
                            used_m: d,
                            fate: Fate::Used,
                            nlos_probability: None,
                        }
                    })
                    .collect(),
            });
        }
    }
    out
}

/// What one run measured.
#[derive(Debug, Clone)]
struct Run {
    layout: &'static str,
    rows: usize,
    rows_per_s: f64,
    rows_per_s_last_quarter: f64,
    file_bytes_per_row: f64,
    table_bytes_per_row: f64,
    track_ms: f64,
    track_rows: usize,
    window_ms: f64,
}

/// The median of `runs`' values of `f`.
fn median(runs: &[&Run], f: impl Fn(&Run) -> f64) -> f64 {
    let mut v: Vec<f64> = runs.iter().map(|r| f(r)).collect();
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn print_row(label: &str, r: &Run) {
    println!(
        "| {label} | {} | {:.0} | {:.0} | {:.1} | {:.1} | {:.2} ms ({} rows) | {:.3} ms |",
        r.rows,
        r.rows_per_s,
        r.rows_per_s_last_quarter,
        r.file_bytes_per_row,
        r.table_bytes_per_row,
        r.track_ms,
        r.track_rows,
        r.window_ms
    );
}

/// The median of the 21 timings of `read`, in milliseconds, and what the last one returned.
async fn time_reads<F, Fut>(tags: &[TagId], mut read: F) -> (f64, usize)
where
    F: FnMut(String) -> Fut,
    Fut: std::future::Future<Output = usize>,
{
    let mut times = Vec::new();
    let mut n = 0;
    for k in 0..21 {
        let tag = tags[(k * 7_919) % tags.len()].as_str().to_owned();
        let started = Instant::now();
        n = read(tag).await;
        times.push(started.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (times[times.len() / 2], n)
}

async fn run_layout(layout: &'static str, tags: &[TagId], seconds: usize, shape: Shape) -> Run {
    let dir = TempDir::new(&format!("bench-{layout}"));
    // `old`: the pool of then (the same size and settings); `old+writer`: the store's write
    // connection of now; the others: the store itself.
    let (pool, store) = if layout == "old" {
        (old_database(&dir, POOL_CONNECTIONS).await, None)
    } else if layout == "old+writer" {
        old_database(&dir, 1).await.close().await;
        let options = writer_options(&dir.db()).auto_vacuum(sqlx::sqlite::SqliteAutoVacuum::None);
        let pool = sqlx::sqlite::SqlitePoolOptions::new()
            .max_connections(1)
            .connect_with(options)
            .await
            .unwrap();
        (pool, None)
    } else {
        let store = Store::open(&dir.db()).await.unwrap();
        if layout == "rowid" {
            sqlx::query("DROP TABLE positions")
                .execute(&store.writer)
                .await
                .unwrap();
            sqlx::query(
                "CREATE TABLE positions (tag_num INTEGER NOT NULL, t REAL NOT NULL, x REAL, \
                 y REAL, z REAL, cov_xx REAL, cov_xy REAL, cov_xz REAL, cov_yy REAL, \
                 cov_yz REAL, cov_zz REAL, status INTEGER NOT NULL, extra BLOB, \
                 UNIQUE (tag_num, t))",
            )
            .execute(&store.writer)
            .await
            .unwrap();
        }
        (store.pool.clone(), Some(store))
    };
    let mut rng = Lcg(42);
    let mut times = Vec::with_capacity(seconds);
    let mut rows = 0;
    for s in 0..seconds {
        let batch = second_of_load(tags, s, shape, &mut rng);
        let started = Instant::now();
        match &store {
            None => {
                let mut tx = pool.begin_with("BEGIN IMMEDIATE").await.unwrap();
                insert_old(&mut tx, &batch).await.unwrap();
                tx.commit().await.unwrap();
            }
            Some(store) => {
                store.insert_positions(&batch).await.unwrap();
            }
        }
        times.push(started.elapsed().as_secs_f64());
        rows += batch.len();
    }
    let per_batch = rows / seconds;
    let total: f64 = times.iter().sum();
    let quarter = seconds.div_ceil(4);
    let last: f64 = times[seconds - quarter..].iter().sum();
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&pool)
        .await
        .unwrap();
    let scalar = |sql: &'static str| {
        let pool = pool.clone();
        async move {
            sqlx::query_scalar::<_, i64>(sql)
                .fetch_one(&pool)
                .await
                .unwrap()
        }
    };
    let page_size = scalar("PRAGMA page_size").await;
    let file_bytes = scalar("PRAGMA page_count").await * page_size;
    assert_eq!(
        file_bytes as u64,
        std::fs::metadata(dir.db()).unwrap().len()
    );
    let table_bytes = scalar(
        "SELECT sum(pgsize) FROM dbstat WHERE name = 'positions' \
         OR name LIKE 'sqlite_autoindex_positions%'",
    )
    .await;

    // Reads through each layout's own read path.
    let window = |tag: String| {
        let (pool, store) = (pool.clone(), store.clone());
        async move {
            let from = T0 + seconds as f64 / 2.0;
            let (from, to) = (from, from + 10.0);
            match store {
                None => old_track(&pool, &tag, from, to, 1_000, None).await,
                Some(s) => s.track(&tag, from, to, 1_000, None).await,
            }
            .unwrap()
            .rows
            .len()
        }
    };
    let whole = |tag: String| {
        let (pool, store) = (pool.clone(), store.clone());
        async move {
            match store {
                None => old_track(&pool, &tag, 0.0, f64::MAX, 1_000_000, None).await,
                Some(s) => s.track(&tag, 0.0, f64::MAX, 1_000_000, None).await,
            }
            .unwrap()
            .rows
            .len()
        }
    };
    let (track_ms, track_rows) = time_reads(tags, whole).await;
    let (window_ms, window_rows) = time_reads(tags, window).await;
    assert_eq!(track_rows, seconds * 10);
    assert_eq!(window_rows, 100);
    pool.close().await;
    Run {
        layout,
        rows,
        rows_per_s: rows as f64 / total,
        rows_per_s_last_quarter: (quarter * per_batch) as f64 / last,
        file_bytes_per_row: file_bytes as f64 / rows as f64,
        table_bytes_per_row: table_bytes as f64 / rows as f64,
        track_ms,
        track_rows,
        window_ms,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a benchmark: run it in release mode on purpose"]
async fn bench() {
    let n_tags = env("BELFRY_BENCH_TAGS", 5_000);
    let seconds = env("BELFRY_BENCH_SECONDS", 60).max(4);
    let shape = Shape {
        dims: env("BELFRY_BENCH_DIMS", 2),
        ranges: env("BELFRY_BENCH_RANGES", 4),
    };
    let runs = env("BELFRY_BENCH_RUNS", 1).max(1);
    let layouts: Vec<&'static str> = std::env::var("BELFRY_BENCH_LAYOUTS")
        .unwrap_or_else(|_| "old,compact".into())
        .split(',')
        .map(|l| match l {
            "old" => "old",
            "old+writer" => "old+writer",
            "compact" => "compact",
            "rowid" => "rowid",
            other => panic!("unknown layout {other}"),
        })
        .collect();
    let tags: Vec<TagId> = (0..n_tags)
        .map(|i| TagId::new(&format!("T{i:05}")).unwrap())
        .collect();
    println!(
        "{n_tags} tags x 10 Hz x {seconds} s = {} rows, {}-D, {} ranges, {runs} run(s)",
        n_tags * 10 * seconds,
        shape.dims,
        shape.ranges
    );
    println!(
        "| layout | rows | rows/s | rows/s, last quarter | bytes/row, file | bytes/row, table \
         | one tag's track | a 10 s window |"
    );
    println!("|---|---:|---:|---:|---:|---:|---:|---:|");
    let mut all: Vec<Run> = Vec::new();
    for run in 0..runs {
        for &layout in &layouts {
            let r = run_layout(layout, &tags, seconds, shape).await;
            print_row(&format!("{layout} (run {})", run + 1), &r);
            all.push(r);
        }
    }
    if runs > 1 {
        for &layout in &layouts {
            let mine: Vec<&Run> = all.iter().filter(|r| r.layout == layout).collect();
            let m = Run {
                layout,
                rows: mine[0].rows,
                rows_per_s: median(&mine, |r| r.rows_per_s),
                rows_per_s_last_quarter: median(&mine, |r| r.rows_per_s_last_quarter),
                file_bytes_per_row: median(&mine, |r| r.file_bytes_per_row),
                table_bytes_per_row: median(&mine, |r| r.table_bytes_per_row),
                track_ms: median(&mine, |r| r.track_ms),
                track_rows: mine[0].track_rows,
                window_ms: median(&mine, |r| r.window_ms),
            };
            print_row(&format!("**{layout}, median of {runs}**"), &m);
        }
    }
}

/// The one-time upgrade of a file of the old layout: `BELFRY_BENCH_TAGS` x 10 Hz x
/// `BELFRY_BENCH_SECONDS` rows written by the old store, then the first `Store::open` on it
/// (the conversion and the VACUUM), timed, with the file's size before and after.
///
/// ```sh
/// cargo test --release -p belfry-server --lib store::tests::bench::upgrade -- --ignored --nocapture
/// ```
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
#[ignore = "a benchmark: run it in release mode on purpose"]
async fn upgrade() {
    let n_tags = env("BELFRY_BENCH_TAGS", 5_000);
    let seconds = env("BELFRY_BENCH_SECONDS", 60).max(1);
    let shape = Shape {
        dims: env("BELFRY_BENCH_DIMS", 2),
        ranges: env("BELFRY_BENCH_RANGES", 4),
    };
    let tags: Vec<TagId> = (0..n_tags)
        .map(|i| TagId::new(&format!("T{i:05}")).unwrap())
        .collect();
    let dir = TempDir::new("bench-upgrade");
    let pool = old_database(&dir, 1).await;
    let mut rng = Lcg(42);
    for s in 0..seconds {
        let batch = second_of_load(&tags, s, shape, &mut rng);
        let mut tx = pool.begin_with("BEGIN IMMEDIATE").await.unwrap();
        insert_old(&mut tx, &batch).await.unwrap();
        tx.commit().await.unwrap();
    }
    pool.close().await;
    let rows = n_tags * 10 * seconds;
    let before = std::fs::metadata(dir.db()).unwrap().len();
    let started = Instant::now();
    let store = Store::open(&dir.db()).await.unwrap();
    let took = started.elapsed().as_secs_f64();
    store.close().await;
    let after = std::fs::metadata(dir.db()).unwrap().len();
    println!(
        "upgrade of {rows} rows ({:.0} MB): {took:.1} s ({:.0} rows/s), file {:.0} MB after",
        before as f64 / 1e6,
        rows as f64 / took,
        after as f64 / 1e6
    );
}
