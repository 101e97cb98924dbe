//! Tests of the store against real SQLite files: round trips, paging, retention, query
//! plans, anchors, gateways, the floor plan and the writer's batching, retries and shutdown.

use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use belfry_proto::api::Fate;
use belfry_proto::api::{Anchor, Ranging};
use belfry_proto::api::{Estimate, RangeReport, Status};
use belfry_proto::{AnchorId, Body, Frame, TagId};
use sqlx::Row;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::frames::{FRAMES_AFTER_SQL, FRAMES_FROM_SQL};
use super::positions::{
    POSITION_COLUMN_COUNT, POSITION_COLUMNS, POSITION_ROWS, last_positions_sql, track_sql,
};
use super::retention::{DELETE_FRAMES_SQL, DELETE_POSITIONS_SQL};
use super::*;
use crate::floorplan::Floorplan;

mod bench;
mod layout;
mod legacy;
mod registry;
mod webhooks;

/// A fresh directory under the system temp dir, removed (with the database, its WAL and
/// shared-memory files) when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        static NEXT: AtomicUsize = AtomicUsize::new(0);
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let nanos = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .unwrap()
            .subsec_nanos();
        let dir = std::env::temp_dir().join(format!(
            "belfry-store-{name}-{}-{n}-{nanos}",
            std::process::id()
        ));
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }

    fn db(&self) -> PathBuf {
        self.0.join("belfry.db")
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

const T0: f64 = 1_700_000_000.0;
const FATES: [Fate; 3] = [Fate::Used, Fate::ReplacedNlos, Fate::Gated];
const STATUSES: [Status; 4] = [
    Status::Ok,
    Status::DeadReckoning,
    Status::Degraded,
    Status::Lost,
];

/// Deterministic pseudo-random numbers in [0, 1) (a 64-bit LCG; no dependency needed).
struct Lcg(u64);

impl Lcg {
    fn next(&mut self) -> f64 {
        self.0 = self
            .0
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn estimate(rng: &mut Lcg, tag: &str, t: f64, i: usize) -> Estimate {
    let n_ranges = i % 5;
    Estimate {
        tag: TagId::new(tag).unwrap(),
        t,
        x: rng.next() * 40.0 - 20.0,
        y: rng.next() * 40.0,
        z: rng.next(),
        cov: [
            rng.next(),
            rng.next() * 0.1,
            rng.next() * 0.01,
            rng.next(),
            rng.next() * 0.01,
            rng.next(),
        ],
        velocity: i.is_multiple_of(3).then(|| [rng.next(), -rng.next(), 0.0]),
        status: STATUSES[i % 4],
        scale_factor: i.is_multiple_of(2).then(|| 1.0 + rng.next() * 0.01),
        snapshot: i.is_multiple_of(7),
        ranges: (0..n_ranges)
            .map(|k| RangeReport {
                anchor: AnchorId::new(&format!("A{k}")).unwrap(),
                measured_m: rng.next() * 30.0,
                used_m: rng.next() * 30.0,
                fate: FATES[(i + k) % 3],
                // Both stored forms: four elements, and five with the NLOS probability.
                nlos_probability: (k % 2 == 1).then(|| rng.next()),
            })
            .collect(),
    }
}

/// `n` estimates of tags T0, T1, T2 in turn, 0.1 s apart per tag, in a scrambled order.
pub(super) fn estimates(n: usize, seed: u64) -> Vec<Estimate> {
    let mut rng = Lcg(seed);
    let mut all: Vec<Estimate> = (0..n)
        .map(|i| {
            let tag = format!("T{}", i % 3);
            let t = T0 + (i / 3) as f64 * 0.1 + (i % 3) as f64 * 0.01;
            estimate(&mut rng, &tag, t, i)
        })
        .collect();
    // Scramble so that `ORDER BY t` is what orders the results, not the insert order.
    for i in (1..all.len()).rev() {
        let j = (rng.next() * (i + 1) as f64) as usize;
        all.swap(i, j);
    }
    all
}

fn assert_row_is(row: &PositionRow, e: &Estimate) {
    assert_eq!(row.t, e.t);
    assert_eq!([row.x, row.y, row.z], [e.x, e.y, e.z]);
    assert_eq!(row.cov, e.cov);
    assert_eq!(row.velocity, e.velocity);
    assert_eq!(row.status, serde_json::to_value(e.status).unwrap());
    assert_eq!(row.scale_factor, e.scale_factor);
    assert_eq!(row.snapshot, e.snapshot);
    assert_eq!(row.ranges, serde_json::to_value(&e.ranges).unwrap());
}

fn expected_track<'a>(all: &'a [Estimate], tag: &str, from: f64, to: f64) -> Vec<&'a Estimate> {
    let mut want: Vec<&Estimate> = all
        .iter()
        .filter(|e| e.tag.as_str() == tag && e.t >= from && e.t <= to)
        .collect();
    want.sort_by(|a, b| a.t.total_cmp(&b.t));
    want
}

async fn count(store: &Store, table: &str) -> i64 {
    sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
        .fetch_one(&store.pool)
        .await
        .unwrap()
}

fn anchor(id: &str, x: f64, ranging: Ranging) -> Anchor {
    Anchor {
        id: AnchorId::new(id).unwrap(),
        position: [x, 2.0, 3.0],
        ranging,
        range_variance: Some(0.25),
        range_error_m: None,
        temperature_c: Some(21.5),
        frequency_hz: None,
        twr_formula: None,
        scale_correction: Some(false),
    }
}

fn range_frame(t: f64, tag: &str, anchor: &str) -> Frame {
    Frame {
        t,
        tag: TagId::new(tag).unwrap(),
        gateway: None,
        body: Body::Range {
            anchor: AnchorId::new(anchor).unwrap(),
            distance_m: 3.25,
        },
    }
}

#[test]
fn statements_stay_under_the_parameter_limit() {
    assert_eq!(POSITION_ROWS, 1_000);
    assert_eq!(POSITION_COLUMNS.split(',').count(), POSITION_COLUMN_COUNT);
    assert_eq!(rows_per_statement(100), 327);
}

#[tokio::test]
async fn migrations_create_the_tables_and_a_restart_reopens_the_file() {
    let dir = TempDir::new("migrate");
    let store = Store::open(&dir.db()).await.unwrap();
    let tables: Vec<String> = sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE '\\_%' \
         ESCAPE '\\' ORDER BY name",
    )
    .fetch_all(&store.pool)
    .await
    .unwrap();
    assert_eq!(
        tables,
        [
            "anchors",
            "checkpoint",
            "checkpoint_trackers",
            "events",
            "floorplan",
            "frames",
            "gateways",
            "meta",
            "positions",
            // AUTOINCREMENT's counter (events' ids are never reused: they are the cursor).
            "sqlite_sequence",
            "tag_info",
            "tags",
            "webhook_cursors",
            "zones"
        ]
    );
    let mode: String = sqlx::query_scalar("PRAGMA journal_mode")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert_eq!(mode, "wal");
    store.insert_positions(&estimates(10, 1)).await.unwrap();
    store.close().await;

    // Restart: the migration is recorded as applied, the data is still there.
    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(count(&store, "positions").await, 10);
    // Every embedded migration, each recorded once and as successful (a new migration
    // changes the count, so it is taken from the embedded list rather than written here).
    let applied: Vec<(i64, bool)> =
        sqlx::query_as("SELECT version, success FROM _sqlx_migrations ORDER BY version")
            .fetch_all(&store.pool)
            .await
            .unwrap();
    let embedded: Vec<(i64, bool)> = MIGRATOR.iter().map(|m| (m.version, true)).collect();
    assert_eq!(applied, embedded);
    assert!(applied.iter().any(|&(v, _)| v == 4), "{applied:?}");
    store.close().await;
}

#[tokio::test]
async fn the_floor_plan_is_replaced_deleted_and_survives_a_restart() {
    let dir = TempDir::new("floorplan");
    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(store.floorplan().await.unwrap(), None);
    let svg = bytes::Bytes::from_static(b"<svg xmlns='http://www.w3.org/2000/svg'/>");
    let png = bytes::Bytes::from_static(b"\x89PNG\r\n\x1a\n\0\x01\x02\xff");
    let first = Floorplan::check(svg, None, [0.0, 0.0, 9.0, 9.0], 10.0).unwrap();
    store.put_floorplan(&first).await.unwrap();
    let second = Floorplan::check(png, Some("image/png"), [-1.0, -2.0, 10.0, 8.5], 20.0).unwrap();
    store.put_floorplan(&second).await.unwrap();
    assert_eq!(count(&store, "floorplan").await, 1);
    store.close().await;

    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(store.floorplan().await.unwrap(), Some(second));
    assert!(store.delete_floorplan().await.unwrap());
    assert!(!store.delete_floorplan().await.unwrap());
    assert_eq!(store.floorplan().await.unwrap(), None);
    store.close().await;
}

#[tokio::test]
async fn open_names_the_file_it_cannot_open() {
    let dir = TempDir::new("open-error");
    let path = dir.0.join("missing-dir").join("belfry.db");
    let err = Store::open(&path).await.unwrap_err();
    assert!(matches!(err, StoreError::Open { .. }), "{err:?}");
    assert!(
        err.to_string().contains(&path.display().to_string()),
        "{err}"
    );
}

#[tokio::test]
async fn track_returns_one_tag_in_range_in_t_order() {
    let dir = TempDir::new("track");
    let store = Store::open(&dir.db()).await.unwrap();
    let all = estimates(5_000, 7);
    assert_eq!(store.insert_positions(&all).await.unwrap(), 5_000);
    assert_eq!(count(&store, "positions").await, 5_000);

    // Bounds that are exactly the times of T1's 200th and 1,000th estimates: both
    // bounds are inclusive.
    let t1 = expected_track(&all, "T1", f64::NEG_INFINITY, f64::INFINITY);
    let (from, to) = (t1[200].t, t1[1_000].t);
    let want = expected_track(&all, "T1", from, to);
    assert_eq!(want.len(), 801);
    let page = store.track("T1", from, to, 10_000, None).await.unwrap();
    assert_eq!(page.rows.len(), want.len());
    assert_eq!(page.next_after_t, None);
    for (row, e) in page.rows.iter().zip(&want) {
        assert_row_is(row, e);
    }
    assert_eq!(page.rows[0].t, from);
    assert_eq!(page.rows.last().unwrap().t, to);

    let none = store.track("nobody", from, to, 100, None).await.unwrap();
    assert!(none.rows.is_empty());
    store.close().await;
}

#[tokio::test]
async fn paging_covers_every_row_exactly_once() {
    let dir = TempDir::new("paging");
    let store = Store::open(&dir.db()).await.unwrap();
    let all = estimates(5_000, 11);
    store.insert_positions(&all).await.unwrap();
    let want = expected_track(&all, "T2", f64::NEG_INFINITY, f64::INFINITY);
    assert_eq!(want.len(), 1_666);

    let mut got: Vec<PositionRow> = Vec::new();
    let mut after = None;
    let mut pages = 0;
    loop {
        let page = store
            .track("T2", f64::NEG_INFINITY, f64::INFINITY, 700, after)
            .await
            .unwrap();
        pages += 1;
        assert!(page.rows.len() <= 700);
        got.extend(page.rows);
        match page.next_after_t {
            Some(t) => after = Some(t),
            None => break,
        }
    }
    assert_eq!(pages, 3);
    assert_eq!(got.len(), want.len());
    assert!(
        got.windows(2).all(|w| w[0].t < w[1].t),
        "no duplicates, in order"
    );
    for (row, e) in got.iter().zip(&want) {
        assert_row_is(row, e);
    }

    // A cursor below `from` does not widen the range.
    let page = store
        .track("T2", T0 + 50.0, T0 + 51.0, 100, Some(T0))
        .await
        .unwrap();
    assert_eq!(page.rows.len(), 10);
    assert!(page.rows[0].t >= T0 + 50.0);
    store.close().await;
}

#[tokio::test]
async fn duplicate_tag_and_t_replaces_and_tags_keep_the_latest() {
    let dir = TempDir::new("replace");
    let store = Store::open(&dir.db()).await.unwrap();
    let mut rng = Lcg(3);
    let first = estimate(&mut rng, "R1", T0 + 10.0, 1);
    let mut replay = estimate(&mut rng, "R1", T0 + 10.0, 2);
    replay.x = 99.0;
    store.insert_positions(&[first]).await.unwrap();
    store.insert_positions(&[replay.clone()]).await.unwrap();
    assert_eq!(count(&store, "positions").await, 1);
    let page = store.track("R1", T0, T0 + 20.0, 10, None).await.unwrap();
    assert_row_is(&page.rows[0], &replay);

    // Within one batch the later of two equal keys wins.
    let a = estimate(&mut rng, "R1", T0 + 11.0, 3);
    let b = estimate(&mut rng, "R1", T0 + 11.0, 4);
    store.insert_positions(&[a, b.clone()]).await.unwrap();
    let page = store
        .track("R1", T0 + 11.0, T0 + 11.0, 10, None)
        .await
        .unwrap();
    assert_eq!(page.rows.len(), 1);
    assert_row_is(&page.rows[0], &b);

    // Replaying an older period moves first_seen back but not the last position.
    let old = estimate(&mut rng, "R1", T0 + 1.0, 5);
    store.insert_positions(&[old]).await.unwrap();
    let tags = store.tags().await.unwrap();
    assert_eq!(tags.len(), 1);
    assert_eq!(tags[0].id, "R1");
    assert_eq!(tags[0].first_seen_t, T0 + 1.0);
    assert_eq!(tags[0].last_seen_t, T0 + 11.0);
    assert_eq!([tags[0].x, tags[0].y, tags[0].z], [b.x, b.y, b.z]);
    assert_eq!(tags[0].status, b.status.as_str());

    let last = store.last_positions().await.unwrap();
    assert_eq!(last, vec![b]);
    store.close().await;
}

#[tokio::test]
async fn last_positions_gives_each_tags_newest_estimate() {
    let dir = TempDir::new("last");
    let store = Store::open(&dir.db()).await.unwrap();
    let all = estimates(3_000, 5);
    // Two batches: the tags upsert merges them.
    store.insert_positions(&all[..1_234]).await.unwrap();
    store.insert_positions(&all[1_234..]).await.unwrap();
    let last = store.last_positions().await.unwrap();
    let mut want: Vec<Estimate> = ["T0", "T1", "T2"]
        .iter()
        .map(|tag| {
            (*expected_track(&all, tag, f64::NEG_INFINITY, f64::INFINITY)
                .last()
                .unwrap())
            .clone()
        })
        .collect();
    want.sort_by(|a, b| a.tag.cmp(&b.tag));
    assert_eq!(last, want);
    let tags = store.tags().await.unwrap();
    assert_eq!(tags.len(), 3);
    assert_eq!(tags[0].first_seen_t, T0);
    store.close().await;
}

#[tokio::test]
async fn frames_round_trip_in_key_order_with_paging() {
    let dir = TempDir::new("frames");
    let store = Store::open(&dir.db()).await.unwrap();
    let mut frames = Vec::new();
    for i in 0..2_500 {
        let t = T0 + (i / 4) as f64 * 0.1;
        frames.push(range_frame(
            t,
            &format!("M{}", i % 2),
            &format!("U{}", i % 4),
        ));
    }
    frames.push(Frame {
        t: T0 + 0.05,
        tag: TagId::new("M0").unwrap(),
        gateway: Some(belfry_proto::GatewayId::new("G1").unwrap()),
        body: Body::Odom(belfry_proto::Odometry::Velocity {
            speed_mps: 0.25,
            heading_rad: 1.5,
        }),
    });
    assert_eq!(store.insert_frames(&frames).await.unwrap(), 2_501);
    // A duplicate frame replaces the stored one.
    assert_eq!(store.insert_frames(&frames[..10]).await.unwrap(), 10);
    assert_eq!(count(&store, "frames").await, 2_501);

    let mut got = Vec::new();
    let mut after: Option<FrameCursor> = None;
    loop {
        let page = store
            .frames(T0, T0 + 1_000.0, 1_000, after.as_ref())
            .await
            .unwrap();
        got.extend(page.frames);
        match page.next {
            Some(c) => after = Some(c),
            None => break,
        }
    }
    let key = |f: &Frame| {
        (
            f.t,
            f.tag.to_string(),
            f.type_name(),
            f.anchor().map(ToString::to_string).unwrap_or_default(),
        )
    };
    let mut want = frames.clone();
    want.sort_by(|a, b| key(a).partial_cmp(&key(b)).unwrap());
    assert_eq!(got, want);
    store.close().await;
}

#[tokio::test]
async fn retention_deletes_exactly_the_old_rows() {
    let dir = TempDir::new("retention");
    let store = Store::open(&dir.db()).await.unwrap();
    let all = estimates(3_000, 13);
    store.insert_positions(&all).await.unwrap();
    let frames: Vec<Frame> = (0..500)
        .map(|i| range_frame(T0 + f64::from(i) * 0.2, "M1", "U1"))
        .collect();
    store.insert_frames(&frames).await.unwrap();

    let cut = T0 + 33.3;
    let old_positions = all.iter().filter(|e| e.t < cut).count();
    let old_frames = frames.iter().filter(|f| f.t < cut).count();
    assert!(old_positions > 0 && old_frames > 0);
    // A small batch size, so the batching loops run many times.
    let deleted = store.delete_older_than(cut, 37).await.unwrap();
    assert_eq!(deleted as usize, old_positions + old_frames);
    assert_eq!(
        count(&store, "positions").await as usize,
        all.len() - old_positions
    );
    assert_eq!(
        count(&store, "frames").await as usize,
        frames.len() - old_frames
    );
    let min_t: f64 = sqlx::query_scalar("SELECT min(t) FROM positions")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert!(min_t >= cut);
    // Nothing more is older; the bookkeeping stays.
    assert_eq!(store.delete_older_than(cut, 37).await.unwrap(), 0);
    assert_eq!(store.tags().await.unwrap().len(), 3);
    store.close().await;
}

/// Every query that runs against a large table is a search of a primary key, never a
/// scan: with millions of rows a scan is what turns 9 ms into seconds.
#[tokio::test]
async fn large_table_queries_search_the_primary_keys() {
    let dir = TempDir::new("plan");
    let store = Store::open(&dir.db()).await.unwrap();
    let queries = [
        track_sql(">"),
        track_sql(">="),
        last_positions_sql(),
        FRAMES_AFTER_SQL.to_owned(),
        FRAMES_FROM_SQL.to_owned(),
        DELETE_POSITIONS_SQL.to_owned(),
        DELETE_FRAMES_SQL.to_owned(),
    ];
    for sql in queries {
        let plan: Vec<String> = sqlx::query(&format!("EXPLAIN QUERY PLAN {sql}"))
            .fetch_all(&store.pool)
            .await
            .unwrap()
            .iter()
            .map(|r| r.get::<String, _>(3))
            .collect();
        // `tags` is small (one row per tag) and walking it is the point.
        assert!(
            plan.iter()
                .all(|step| !step.starts_with("SCAN") || step.starts_with("SCAN tags")),
            "{sql}: {plan:?}"
        );
    }
    store.close().await;
}

#[tokio::test]
async fn anchors_round_trip_through_put_load_delete() {
    let dir = TempDir::new("anchors");
    let store = Store::open(&dir.db()).await.unwrap();
    let a1 = anchor("A1", 1.0, Ranging::Css);
    let mut a2 = anchor("A2", 5.0, Ranging::Ultrasonic);
    assert!(store.put_anchor(&a2, T0).await.unwrap(), "created");
    assert!(store.put_anchor(&a1, T0).await.unwrap(), "created");
    a2.position = [6.0, 7.0, 8.0];
    assert!(!store.put_anchor(&a2, T0 + 1.0).await.unwrap(), "replaced");
    assert_eq!(
        store.load_anchors().await.unwrap(),
        vec![a1.clone(), a2.clone()]
    );
    let (x, ranging): (f64, String) =
        sqlx::query_as("SELECT x, ranging FROM anchors WHERE id = 'A2'")
            .fetch_one(&store.pool)
            .await
            .unwrap();
    assert_eq!((x, ranging.as_str()), (6.0, "ultrasonic"));

    assert!(store.delete_anchor("A1").await.unwrap());
    assert!(!store.delete_anchor("A1").await.unwrap());
    assert_eq!(store.load_anchors().await.unwrap(), vec![a2.clone()]);

    let a3 = anchor("A3", 9.0, Ranging::Uwb);
    store
        .replace_anchors(&[a1.clone(), a3.clone()], T0 + 2.0)
        .await
        .unwrap();
    assert_eq!(store.load_anchors().await.unwrap(), vec![a1, a3]);
    store.close().await;
}

#[tokio::test]
async fn anchors_are_seeded_once_then_the_database_wins() {
    let dir = TempDir::new("seed");
    let file = vec![anchor("A1", 1.0, Ranging::Css)];
    let store = Store::open(&dir.db()).await.unwrap();
    assert!(store.seed_anchors(&file, T0).await.unwrap());
    assert!(store.delete_anchor("A1").await.unwrap());
    store.close().await;

    // Restart: an API deletion of every anchor is not undone by the facility file.
    let store = Store::open(&dir.db()).await.unwrap();
    assert!(!store.seed_anchors(&file, T0 + 1.0).await.unwrap());
    assert!(store.load_anchors().await.unwrap().is_empty());
    store.close().await;
}

#[tokio::test]
async fn gateways_accumulate_counts() {
    let dir = TempDir::new("gateways");
    let store = Store::open(&dir.db()).await.unwrap();
    store.touch_gateway("G1", T0, 10, 40, 1, 7).await.unwrap();
    store
        .touch_gateway("G1", T0 + 5.0, 5, 20, 0, u64::MAX)
        .await
        .unwrap();
    // A late report adds counts but moves neither the time nor the session back.
    store
        .touch_gateway("G1", T0 + 1.0, 1, 1, 1, 3)
        .await
        .unwrap();
    store.touch_gateway("G0", T0, 0, 0, 0, 0).await.unwrap();
    let g = store.gateways().await.unwrap();
    assert_eq!(g.len(), 2);
    assert_eq!(g[0].id, "G0");
    assert_eq!(
        g[1],
        GatewayRow {
            id: "G1".into(),
            last_seen_t: T0 + 5.0,
            datagrams: 16,
            frames: 61,
            lost: 2,
            session: u64::MAX,
        }
    );
    store.close().await;
}

fn items(all: &[Estimate], frames: &[Frame]) -> Vec<WriteItem> {
    let mut items: Vec<WriteItem> = all
        .iter()
        .map(|e| WriteItem::Position(Arc::new(e.clone())))
        .collect();
    items.extend(frames.iter().cloned().map(WriteItem::Frame));
    items
}

fn fast_retries(max_attempts: u32) -> WriterConfig {
    WriterConfig {
        max_batch: 1_000,
        max_delay: Duration::from_millis(20),
        max_attempts,
        retry_backoff: Duration::from_millis(5),
        max_backoff: Duration::from_millis(20),
        checkpoints: None,
    }
}

async fn wait_for(what: &str, cond: impl Fn() -> bool) {
    for _ in 0..2_000 {
        if cond() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    panic!("timed out waiting for {what}");
}

#[tokio::test]
async fn writer_writes_everything_queued_on_shutdown() {
    let dir = TempDir::new("writer");
    let store = Store::open(&dir.db()).await.unwrap();
    let all = estimates(4_321, 17);
    let frames: Vec<Frame> = (0..777)
        .map(|i| range_frame(T0 + f64::from(i) * 0.01, "M1", "U1"))
        .collect();
    let (tx, rx) = mpsc::channel(10_000);
    for item in items(&all, &frames) {
        tx.try_send(item).unwrap();
    }
    let cancel = CancellationToken::new();
    // A long delay: without the shutdown drain nothing would be written yet.
    let writer = spawn_writer(
        store.clone(),
        rx,
        cancel.clone(),
        1_500,
        Duration::from_secs(60),
    );
    cancel.cancel();
    let stats = writer.await.unwrap();
    assert_eq!(stats.positions, 4_321);
    assert_eq!(stats.frames, 777);
    assert_eq!(stats.dropped_rows, 0);
    assert!(stats.batches >= 4, "{stats:?}");
    assert_eq!(count(&store, "positions").await, 4_321);
    assert_eq!(count(&store, "frames").await, 777);
    assert!(store.health().is_healthy());
    // The channel is closed: late items are the sender's to count.
    assert!(tx.try_send(WriteItem::Frame(frames[0].clone())).is_err());
    store.close().await;
}

#[tokio::test]
async fn writer_batches_by_delay_while_running() {
    let dir = TempDir::new("writer-delay");
    let store = Store::open(&dir.db()).await.unwrap();
    let (tx, rx) = mpsc::channel(100);
    let cancel = CancellationToken::new();
    let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(3));
    for item in items(&estimates(30, 2), &[]) {
        tx.send(item).await.unwrap();
    }
    let mut seen = 0;
    for _ in 0..2_000 {
        seen = count(&store, "positions").await;
        if seen == 30 {
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    assert_eq!(seen, 30, "written before shutdown");
    // Dropping every sender also stops the writer.
    drop(tx);
    let stats = writer.await.unwrap();
    assert_eq!(stats.positions, 30);
    store.close().await;
}

/// Failure is simulated by dropping the `positions` table: tests run as root, for whom a
/// read-only file or directory does not stop writes, and an `EXCLUSIVE` lock held by a
/// second connection only fails a write after the 5 s busy timeout per attempt. A missing
/// table fails every attempt at once with a real SQLite error, and recreating it lets the
/// retry succeed.
async fn break_positions(store: &Store) -> String {
    let schema: String =
        sqlx::query_scalar("SELECT sql FROM sqlite_master WHERE name = 'positions'")
            .fetch_one(&store.pool)
            .await
            .unwrap();
    sqlx::query("DROP TABLE positions")
        .execute(&store.pool)
        .await
        .unwrap();
    schema
}

#[tokio::test]
async fn writer_retries_reports_unhealthy_and_recovers() {
    let dir = TempDir::new("writer-retry");
    let store = Store::open(&dir.db()).await.unwrap();
    let schema = break_positions(&store).await;
    let health = store.health();
    let (tx, rx) = mpsc::channel(10_000);
    let cancel = CancellationToken::new();
    let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(10_000));
    let all = estimates(2_500, 23);
    for item in items(&all, &[]) {
        tx.try_send(item).unwrap();
    }
    wait_for("unhealthy", || health.report().consecutive_failures >= 3).await;
    assert!(!health.is_healthy());
    let report = health.report();
    assert!(
        report
            .last_error
            .as_deref()
            .unwrap()
            .contains("no such table"),
        "{report:?}"
    );

    sqlx::query(&schema).execute(&store.pool).await.unwrap();
    wait_for("healthy again", || health.is_healthy()).await;
    cancel.cancel();
    let stats = writer.await.unwrap();
    assert!(stats.failed_attempts >= 3, "{stats:?}");
    assert_eq!(stats.dropped_rows, 0);
    assert_eq!(stats.positions, 2_500);
    assert_eq!(count(&store, "positions").await, 2_500);
    assert!(
        store.health().report().last_error.is_some(),
        "kept after recovery"
    );
    store.close().await;
}

#[tokio::test]
async fn writer_gives_up_after_bounded_attempts_and_counts_the_rows() {
    let dir = TempDir::new("writer-give-up");
    let store = Store::open(&dir.db()).await.unwrap();
    break_positions(&store).await;
    let (tx, rx) = mpsc::channel(10_000);
    let cancel = CancellationToken::new();
    let writer = spawn_writer_with(store.clone(), rx, cancel.clone(), fast_retries(3));
    let frames: Vec<Frame> = (0..10)
        .map(|i| range_frame(T0 + f64::from(i), "M1", "U1"))
        .collect();
    for item in items(&estimates(2_500, 29), &frames) {
        tx.try_send(item).unwrap();
    }
    cancel.cancel();
    let stats = writer.await.unwrap();
    assert_eq!(stats.positions, 0);
    assert_eq!(stats.dropped_rows, 2_510);
    // The first batch got all 3 attempts; once one was given up while draining, each
    // later batch got one.
    assert_eq!(stats.failed_attempts, 3 + 2, "{stats:?}");
    let report = store.health().report();
    assert!(!report.healthy);
    assert_eq!(report.dropped_rows, 2_510);
    assert_eq!(
        count(&store, "frames").await,
        0,
        "one transaction per batch"
    );
    store.close().await;
}

/// Events are stored once per (t, kind, tag, zone): a batch derived again (the journal
/// re-processed after a crash) adds nothing; the filters and the id cursor select exactly
/// the rows an independent filter of the inserted list gives; a checkpoint's zone states
/// come back by shard (and a shard without one as None).
#[tokio::test]
async fn events_are_stored_once_and_checkpoint_zone_states_round_trip() {
    use belfry_proto::ZoneId;
    use belfry_proto::api::{Event, EventKind};
    let dir = TempDir::new("events");
    let store = Store::open(&dir.db()).await.unwrap();
    let kinds = [EventKind::Enter, EventKind::Dwell, EventKind::Exit];
    let mut all = Vec::new();
    for i in 0..30u32 {
        let tag = TagId::new(&format!("T{}", i % 3)).unwrap();
        let kind = kinds[(i / 3) as usize % 3];
        let mut e = Event::tag(100.0 + f64::from(i), kind, tag, [1.0, 2.0, 0.0]);
        e.zone = Some(ZoneId::new(if i % 2 == 0 { "a" } else { "b" }).unwrap());
        all.push(Arc::new(e));
    }
    let none: &[Estimate] = &[];
    let w = store.write_batch(none, &[], &all, None).await.unwrap();
    assert_eq!(w.events, 30);
    let again = store
        .write_batch(none, &[], &all[10..], None)
        .await
        .unwrap();
    assert_eq!(again.events, 0, "a re-derived batch adds nothing");
    assert_eq!(count(&store, "events").await, 30);

    let page_all = |tag: Option<&str>, zone: Option<&str>, kinds: Vec<EventKind>| {
        let store = store.clone();
        let (tag, zone) = (tag.map(str::to_owned), zone.map(str::to_owned));
        async move {
            let mut got = Vec::new();
            let mut after = None;
            loop {
                let page = store
                    .events(&EventFilter {
                        from: 105.0,
                        to: 124.0,
                        tag: tag.clone(),
                        zone: zone.clone(),
                        kinds: kinds.clone(),
                        after,
                        limit: 4,
                    })
                    .await
                    .unwrap();
                assert!(page.events.len() <= 4);
                got.extend(page.events);
                match page.next {
                    Some(n) => after = Some(n),
                    None => return got,
                }
            }
        }
    };
    let want = |f: &dyn Fn(&Event) -> bool| -> Vec<Event> {
        all.iter()
            .map(|e| (**e).clone())
            .filter(|e| e.t >= 105.0 && e.t <= 124.0 && f(e))
            .collect()
    };
    assert_eq!(page_all(None, None, vec![]).await, want(&|_| true));
    assert_eq!(
        page_all(Some("T1"), Some("b"), vec![]).await,
        want(&|e| e.tag.as_ref().unwrap().as_str() == "T1"
            && e.zone.as_ref().unwrap().as_str() == "b")
    );
    assert_eq!(
        page_all(None, None, vec![EventKind::Exit, EventKind::Enter]).await,
        want(&|e| e.kind != EventKind::Dwell)
    );

    let c = Checkpoint {
        number: 3,
        journal_seq: 17,
        t: 123.5,
        ingest: "{}".into(),
        trackers: vec!["{\"a\":1}".into(), "{\"b\":2}".into()],
        zones: vec![Some("{\"tags\":{}}".into()), None],
    };
    store.write_batch(none, &[], &[], Some(&c)).await.unwrap();
    assert_eq!(store.load_checkpoint().await.unwrap(), Some(c));
}
