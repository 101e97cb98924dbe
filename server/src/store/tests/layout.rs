//! Tests of the compact `positions` layout (migration 0004): the API serves exactly what it
//! served from the old layout, a file written in the old layout is converted at open (also
//! after a crash part-way), `INSERT OR REPLACE` in the new one, the size of a row on disk and
//! retention giving space back to the file system.

use super::super::positions::{
    LEGACY_TABLE, convert_legacy_positions, convert_legacy_positions_in_batches,
};
use super::super::retention::release_free_pages;
use super::bench::{Shape, second_of_load};
use super::legacy::{insert_old, old_database, old_track};
use super::*;

async fn table_exists(pool: &sqlx::SqlitePool, name: &str) -> bool {
    let n: i64 = sqlx::query_scalar("SELECT count(*) FROM sqlite_master WHERE name = ?1")
        .bind(name)
        .fetch_one(pool)
        .await
        .unwrap();
    n > 0
}

async fn pragma(pool: &sqlx::SqlitePool, name: &str) -> i64 {
    sqlx::query_scalar(&format!("PRAGMA {name}"))
        .fetch_one(pool)
        .await
        .unwrap()
}

/// A NaN-aware, sign-of-zero-aware identity of a number.
fn b(v: f64) -> u64 {
    if v.is_nan() {
        f64::NAN.to_bits()
    } else {
        v.to_bits()
    }
}

/// Every field of a served row as bits (NaN as one NaN: the old layout had no other).
fn row_bits(r: &PositionRow) -> String {
    format!(
        "t={} xyz={:?} cov={:?} v={:?} status={} sf={:?} snap={} ranges={}",
        b(r.t),
        [b(r.x), b(r.y), b(r.z)],
        r.cov.map(b),
        r.velocity.map(|v| v.map(b)),
        r.status,
        r.scale_factor.map(b),
        r.snapshot,
        r.ranges
    )
}

/// What the store keeps of an estimate, written down independently of the code that does
/// it: what the old layout's REAL columns (NaN as NULL, read back as NaN or as "none"; -0.0
/// as the integer 0) and its JSON ranges (every non-finite number `null`) kept. The new
/// layout keeps the same, so the API serves the same.
fn kept(e: &Estimate) -> Estimate {
    let col = |v: f64| if v == 0.0 { 0.0 } else { v };
    let json = |v: f64| if v.is_finite() { v } else { f64::NAN };
    let mut k = e.clone();
    k.x = col(e.x);
    k.y = col(e.y);
    k.z = col(e.z);
    k.cov = e.cov.map(col);
    k.velocity = e
        .velocity
        .filter(|v| !v.iter().any(|c| c.is_nan()))
        .map(|v| v.map(col));
    k.scale_factor = e.scale_factor.filter(|v| !v.is_nan()).map(col);
    for r in &mut k.ranges {
        r.measured_m = json(r.measured_m);
        r.used_m = json(r.used_m);
        r.nlos_probability = r.nlos_probability.filter(|p| p.is_finite());
    }
    k
}

/// The row the API serves for `e`, as `kept` says.
fn expected_row(e: &Estimate) -> PositionRow {
    let k = kept(e);
    PositionRow {
        t: k.t,
        x: k.x,
        y: k.y,
        z: k.z,
        cov: k.cov,
        velocity: k.velocity,
        status: k.status.as_str().to_owned(),
        scale_factor: k.scale_factor,
        snapshot: k.snapshot,
        ranges: serde_json::to_value(&k.ranges).unwrap(),
    }
}

/// Estimates with every odd value where it can be: NaN, ±0, ±inf, huge and tiny numbers,
/// integral values (stored as integers by SQLite), in every field, with and without each
/// optional field, every status and fate, NLOS probabilities finite and not.
fn odd_estimates(tag: &str, t0: f64) -> Vec<Estimate> {
    let odd = [
        f64::NAN,
        -0.0,
        0.0,
        1.0,
        -3.0,
        f64::INFINITY,
        f64::NEG_INFINITY,
        1e-300,
        -2.5e300,
        f64::MIN_POSITIVE,
        4_503_599_627_370_497.0,
        0.1,
    ];
    let mut rng = Lcg(3);
    (0..60)
        .map(|i| {
            let o = |k: usize| odd[(i + k) % odd.len()];
            let mut e = estimate(&mut rng, tag, t0 + i as f64 * 0.125, i);
            e.x = o(0);
            e.y = o(1);
            e.z = o(2);
            e.cov = [o(3), o(4), o(5), o(6), o(7), o(8)];
            if i % 3 == 0 {
                e.velocity = Some([o(9), o(10), o(11)]);
            }
            if i % 2 == 0 {
                e.scale_factor = Some(o(5));
            }
            for (k, r) in e.ranges.iter_mut().enumerate() {
                r.measured_m = o(k);
                r.used_m = if k % 2 == 0 { o(k) } else { o(k + 4) };
                if r.nlos_probability.is_some() {
                    r.nlos_probability = Some(o(k + 7));
                }
            }
            e
        })
        .collect()
}

/// The whole track of every tag in `all`, through `read`.
async fn every_track<F, Fut>(all: &[Estimate], read: F) -> Vec<(String, TrackPage)>
where
    F: Fn(String) -> Fut,
    Fut: std::future::Future<Output = TrackPage>,
{
    let mut tags: Vec<String> = all.iter().map(|e| e.tag.to_string()).collect();
    tags.sort();
    tags.dedup();
    let mut out = Vec::new();
    for tag in tags {
        let page = read(tag.clone()).await;
        out.push((tag, page));
    }
    out
}

/// Asserts that `tracks` hold exactly `all`, field by field as `kept` says, in `t` order.
fn assert_tracks_hold(tracks: &[(String, TrackPage)], all: &[Estimate]) {
    let mut n = 0;
    for (tag, page) in tracks {
        let want = expected_track(all, tag, f64::NEG_INFINITY, f64::INFINITY);
        assert_eq!(page.rows.len(), want.len(), "{tag}");
        for (row, e) in page.rows.iter().zip(&want) {
            assert_eq!(
                row_bits(row),
                row_bits(&expected_row(e)),
                "{tag} at t = {}",
                e.t
            );
        }
        n += page.rows.len();
    }
    assert_eq!(n, all.len());
}

/// The API's JSON of tracks: what must not change.
fn json(tracks: &[(String, TrackPage)]) -> Vec<String> {
    tracks
        .iter()
        .map(|(tag, p)| format!("{tag}: {}", serde_json::to_string(p).unwrap()))
        .collect()
}

/// The same estimates, written and read by the old layout and by the new one, give the same
/// JSON, byte for byte, and the same rows, bit for bit: NaN, -0.0, infinities and absent
/// fields included. Also pages: the same `next_after_t` and the same rows per page.
#[tokio::test]
async fn the_api_serves_the_same_from_both_layouts() {
    let mut all = estimates(600, 13);
    all.extend(odd_estimates("ODD", T0 - 100.0));
    let old_dir = TempDir::new("same-old");
    let old = old_database(&old_dir, 1).await;
    let mut tx = old.begin().await.unwrap();
    insert_old(&mut tx, &all).await.unwrap();
    tx.commit().await.unwrap();
    let new_dir = TempDir::new("same-new");
    let store = Store::open(&new_dir.db()).await.unwrap();
    store.insert_positions(&all).await.unwrap();

    let old_tracks = every_track(&all, |tag| {
        let old = old.clone();
        async move {
            old_track(&old, &tag, f64::NEG_INFINITY, f64::INFINITY, 10_000, None)
                .await
                .unwrap()
        }
    })
    .await;
    let new_tracks = every_track(&all, |tag| {
        let store = store.clone();
        async move {
            store
                .track(&tag, f64::NEG_INFINITY, f64::INFINITY, 10_000, None)
                .await
                .unwrap()
        }
    })
    .await;
    assert_eq!(json(&new_tracks), json(&old_tracks));
    assert_tracks_hold(&old_tracks, &all);
    assert_tracks_hold(&new_tracks, &all);

    // Paging: page by page, the same pages.
    let (mut a_old, mut a_new) = (None, None);
    loop {
        let p_old = old_track(&old, "T1", T0 + 3.0, T0 + 15.0, 7, a_old)
            .await
            .unwrap();
        let p_new = store
            .track("T1", T0 + 3.0, T0 + 15.0, 7, a_new)
            .await
            .unwrap();
        assert_eq!(
            serde_json::to_string(&p_new).unwrap(),
            serde_json::to_string(&p_old).unwrap()
        );
        if p_old.next_after_t.is_none() {
            break;
        }
        (a_old, a_new) = (p_old.next_after_t, p_new.next_after_t);
    }
    old.close().await;
    store.close().await;
}

/// A file of the old layout with `all` in it (and rows another program could have written:
/// a status this server does not write, ranges that do not parse), closed.
async fn old_file(dir: &TempDir, all: &[Estimate]) {
    let pool = old_database(dir, 1).await;
    for chunk in all.chunks(10_000) {
        let mut tx = pool.begin().await.unwrap();
        insert_old(&mut tx, chunk).await.unwrap();
        tx.commit().await.unwrap();
    }
    pool.close().await;
}

/// A database written by the old layout opens with every row converted: every field of
/// every estimate as written (as `kept` says), the same JSON as the old layout served, the
/// same latest positions and tags, the old table gone and the file in incremental
/// auto-vacuum. More rows than one conversion batch, so the batching runs.
#[tokio::test]
async fn old_layout_rows_are_converted_at_open() {
    let dir = TempDir::new("convert");
    let mut all = estimates(45_000, 31);
    all.extend(odd_estimates("ODD", T0 - 100.0));
    all.extend(odd_estimates(
        "A-long.tag:id-of-forty-characters-000001",
        T0,
    ));
    old_file(&dir, &all).await;
    // What the old layout served, read before the conversion.
    let old = old_database(&dir, 1).await;
    let before = every_track(&all, |tag| {
        let old = old.clone();
        async move {
            old_track(&old, &tag, f64::NEG_INFINITY, f64::INFINITY, 100_000, None)
                .await
                .unwrap()
        }
    })
    .await;
    // Rows another program could have written: an unknown status, ranges that do not parse.
    let mut rng = Lcg(5);
    let odd = estimate(&mut rng, "X1", T0 - 5.0, 3);
    let bad_ranges = estimate(&mut rng, "X1", T0 - 4.0, 4);
    let mut tx = old.begin().await.unwrap();
    insert_old(&mut tx, &[odd.clone(), bad_ranges.clone()])
        .await
        .unwrap();
    tx.commit().await.unwrap();
    sqlx::query("UPDATE positions SET status = 'running' WHERE tag = 'X1' AND t = ?1")
        .bind(T0 - 5.0)
        .execute(&old)
        .await
        .unwrap();
    sqlx::query("UPDATE positions SET ranges = '[[\"A1\",' WHERE tag = 'X1' AND t = ?1")
        .bind(T0 - 4.0)
        .execute(&old)
        .await
        .unwrap();
    assert_eq!(pragma(&old, "auto_vacuum").await, 0, "the old file: none");
    old.close().await;

    let store = Store::open(&dir.db()).await.unwrap();
    assert!(!table_exists(&store.pool, LEGACY_TABLE).await);
    assert_eq!(count(&store, "positions").await as usize, all.len() + 2);
    assert_eq!(pragma(&store.pool, "auto_vacuum").await, 2, "incremental");
    let after = every_track(&all, |tag| {
        let store = store.clone();
        async move {
            store
                .track(&tag, f64::NEG_INFINITY, f64::INFINITY, 100_000, None)
                .await
                .unwrap()
        }
    })
    .await;
    assert_tracks_hold(&after, &all);
    assert_eq!(json(&after), json(&before));

    let x1 = store.track("X1", 0.0, f64::MAX, 10, None).await.unwrap();
    assert_eq!(x1.rows[0].status, "running", "served as it was");
    assert_eq!(row_bits(&x1.rows[0]), {
        let mut want = expected_row(&odd);
        want.status = "running".into();
        row_bits(&want)
    });
    let mut without = bad_ranges.clone();
    without.ranges.clear();
    assert_eq!(row_bits(&x1.rows[1]), row_bits(&expected_row(&without)));

    // The latest positions: each tag's newest estimate (X1's is the one without ranges).
    let last = store.last_positions().await.unwrap();
    let mut tags: Vec<&str> = all.iter().map(|e| e.tag.as_str()).collect();
    tags.push("X1");
    tags.sort_unstable();
    tags.dedup();
    assert_eq!(last.len(), tags.len());
    for (got, tag) in last.iter().zip(&tags) {
        let newest = if *tag == "X1" {
            &without
        } else {
            *expected_track(&all, tag, f64::NEG_INFINITY, f64::INFINITY)
                .last()
                .unwrap()
        };
        assert_eq!(got.tag.as_str(), *tag);
        assert_eq!(
            serde_json::to_string(got).unwrap(),
            serde_json::to_string(&kept(newest)).unwrap()
        );
    }
    assert_eq!(store.tags().await.unwrap().len(), tags.len());
    store.close().await;

    // A second start has nothing left to convert.
    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(convert_legacy_positions(&store.pool).await.unwrap(), 0);
    assert_eq!(count(&store, "positions").await as usize, all.len() + 2);
    store.close().await;
}

/// Counts the rows of both tables on a plain connection (no conversion).
async fn rows_in_both(dir: &TempDir) -> (i64, i64) {
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(connect_options(&dir.db()))
        .await
        .unwrap();
    let new: i64 = sqlx::query_scalar("SELECT count(*) FROM positions")
        .fetch_one(&pool)
        .await
        .unwrap();
    let old: i64 = if table_exists(&pool, LEGACY_TABLE).await {
        sqlx::query_scalar("SELECT count(*) FROM positions_0001")
            .fetch_one(&pool)
            .await
            .unwrap()
    } else {
        0
    };
    pool.close().await;
    (new, old)
}

/// A conversion that dies part-way resumes at the next start and ends with every row
/// converted once: stopped between batches (as a crash after a commit leaves it), and failed
/// inside a batch (a statement fails after some of the batch's rows were inserted: the
/// transaction rolls back, no row is in both tables or in neither). A row already in the
/// new table when the conversion reaches its key (re-estimated meanwhile) is kept, not
/// overwritten by its older self.
#[tokio::test]
async fn an_interrupted_conversion_resumes() {
    let dir = TempDir::new("convert-resume");
    let mut all = estimates(6_000, 37);
    all.extend(odd_estimates("ODD", T0));
    old_file(&dir, &all).await;
    let n = all.len() as i64;

    // Migrations only, then two batches of 1,000 rows, then "the crash".
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(connect_options(&dir.db()))
        .await
        .unwrap();
    MIGRATOR.run(&pool).await.unwrap();
    assert!(table_exists(&pool, LEGACY_TABLE).await);
    let moved = convert_legacy_positions_in_batches(&pool, 1_000, 2)
        .await
        .unwrap();
    assert_eq!(moved, 2_000);
    // A re-estimate of a row not yet converted, written by the new layout meanwhile.
    let mut sorted: Vec<&Estimate> = all.iter().collect();
    sorted.sort_by(|a, b| a.tag.cmp(&b.tag).then(a.t.total_cmp(&b.t)));
    let mut newer = sorted[4_000].clone();
    newer.y = -77.0;
    let mut tx = pool.begin().await.unwrap();
    insert_positions_in(&mut tx, &[newer.clone()])
        .await
        .unwrap();
    tx.commit().await.unwrap();
    // A failure inside the next batch: its 700th insert of T2 fails, and so the batch.
    sqlx::query(
        "CREATE TRIGGER fail_t2 BEFORE INSERT ON positions \
         WHEN NEW.tag_num = (SELECT num FROM tags WHERE id = 'T2') \
         AND (SELECT count(*) FROM positions WHERE tag_num = NEW.tag_num) >= 700 \
         BEGIN SELECT RAISE(ABORT, 'disk on fire'); END",
    )
    .execute(&pool)
    .await
    .unwrap();
    pool.close().await;
    let err = Store::open(&dir.db()).await.unwrap_err();
    assert!(err.to_string().contains("disk on fire"), "{err}");
    // The failed batch (all that was left) rolled back whole: the rows of the two batches
    // and the re-estimate here, every other row still there.
    assert_eq!(rows_in_both(&dir).await, (2_001, n - 2_000));

    // The next start, with the disk repaired, finishes it.
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(1)
        .connect_with(connect_options(&dir.db()))
        .await
        .unwrap();
    sqlx::query("DROP TRIGGER fail_t2")
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let store = Store::open(&dir.db()).await.unwrap();
    assert!(!table_exists(&store.pool, LEGACY_TABLE).await);
    assert_eq!(count(&store, "positions").await, n);
    let after = every_track(&all, |tag| {
        let store = store.clone();
        async move {
            store
                .track(&tag, f64::NEG_INFINITY, f64::INFINITY, 100_000, None)
                .await
                .unwrap()
        }
    })
    .await;
    let mut want = all.clone();
    for e in &mut want {
        if e.tag == newer.tag && e.t == newer.t {
            e.y = newer.y;
        }
    }
    assert_tracks_hold(&after, &want);
    store.close().await;
}

/// `INSERT OR REPLACE` in the compact layout: a re-estimate replaces the stored row whole,
/// its `extra` included (ranges and flags to none and back), within a batch and across
/// batches, and the tag keeps one row per `t`.
#[tokio::test]
async fn a_second_estimate_at_the_same_t_replaces_the_first_whole() {
    let dir = TempDir::new("replace-compact");
    let store = Store::open(&dir.db()).await.unwrap();
    let mut rng = Lcg(9);
    let rich = estimate(&mut rng, "R1", T0, 0); // velocity, scale factor, snapshot
    let mut bare = estimate(&mut rng, "R1", T0, 1);
    bare.velocity = None;
    bare.scale_factor = None;
    bare.snapshot = false;
    bare.ranges.clear();
    assert!(rich.velocity.is_some() && rich.snapshot && rich.scale_factor.is_some());
    store
        .insert_positions(std::slice::from_ref(&rich))
        .await
        .unwrap();
    store
        .insert_positions(std::slice::from_ref(&bare))
        .await
        .unwrap();
    let extra: Option<Vec<u8>> = sqlx::query_scalar("SELECT extra FROM positions")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    assert_eq!(extra, None, "nothing left of the first row's extra");
    let page = store.track("R1", T0, T0, 10, None).await.unwrap();
    assert_eq!(page.rows.len(), 1);
    assert_row_is(&page.rows[0], &bare);
    // And back, several times in one batch: the last one wins.
    let mut with_ranges = estimate(&mut rng, "R1", T0, 4);
    with_ranges.ranges[0].nlos_probability = Some(0.5);
    store
        .insert_positions(&[rich.clone(), bare.clone(), with_ranges.clone()])
        .await
        .unwrap();
    let page = store.track("R1", T0, T0, 10, None).await.unwrap();
    assert_eq!(page.rows.len(), 1);
    assert_row_is(&page.rows[0], &with_ranges);
    assert_eq!(count(&store, "positions").await, 1);
    store.close().await;
}

/// Tag numbers: one per tag, kept across batches and restarts, in arrival order for new
/// tags; an unknown tag has an empty track; the `tag_positions` view reads like the old
/// table (id and status name) and is a search of both keys.
#[tokio::test]
async fn tags_are_numbered_once_and_the_view_names_them() {
    let dir = TempDir::new("tag-nums");
    let store = Store::open(&dir.db()).await.unwrap();
    let mut rng = Lcg(2);
    let b1 = [
        estimate(&mut rng, "Zed", T0, 0),
        estimate(&mut rng, "Alpha", T0, 1),
    ];
    store.insert_positions(&b1).await.unwrap();
    store.close().await;
    let store = Store::open(&dir.db()).await.unwrap();
    let b2 = [
        estimate(&mut rng, "Alpha", T0 + 1.0, 2),
        estimate(&mut rng, "Mid", T0, 3),
    ];
    store.insert_positions(&b2).await.unwrap();
    let nums: Vec<(i64, String)> = sqlx::query_as("SELECT num, id FROM tags ORDER BY num")
        .fetch_all(&store.pool)
        .await
        .unwrap();
    let ids: Vec<&str> = nums.iter().map(|(_, id)| id.as_str()).collect();
    assert_eq!(ids, ["Zed", "Alpha", "Mid"]);
    assert!(
        store
            .track("Nobody", 0.0, f64::MAX, 10, None)
            .await
            .unwrap()
            .rows
            .is_empty()
    );
    let alpha: Vec<(String, f64, String)> =
        sqlx::query_as("SELECT tag, t, status FROM tag_positions WHERE tag = 'Alpha' ORDER BY t")
            .fetch_all(&store.pool)
            .await
            .unwrap();
    assert_eq!(
        alpha,
        [
            ("Alpha".to_owned(), T0, "dead_reckoning".to_owned()),
            ("Alpha".to_owned(), T0 + 1.0, "degraded".to_owned())
        ]
    );
    let plan: Vec<String> = sqlx::query(
        "EXPLAIN QUERY PLAN SELECT * FROM tag_positions WHERE tag = 'Alpha' AND t > 1 ORDER BY t",
    )
    .fetch_all(&store.pool)
    .await
    .unwrap()
    .iter()
    .map(|r| r.get::<String, _>(3))
    .collect();
    assert!(plan.iter().all(|s| s.starts_with("SEARCH")), "{plan:?}");
    store.close().await;
}

/// Bytes per row of `positions` alone (its pages in `dbstat`) and of the whole file after a
/// checkpoint (`page_count * page_size`), for the load of `bench` at `tags` x `seconds`.
async fn bytes_per_row(tags: usize, seconds: usize, shape: Shape) -> (f64, f64) {
    let dir = TempDir::new("row-size");
    let store = Store::open(&dir.db()).await.unwrap();
    let tags: Vec<TagId> = (0..tags)
        .map(|i| TagId::new(&format!("T{i:05}")).unwrap())
        .collect();
    let mut rng = Lcg(1);
    let mut rows = 0;
    for s in 0..seconds {
        let batch = second_of_load(&tags, s, shape, &mut rng);
        rows += store.insert_positions(&batch).await.unwrap();
    }
    sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
        .execute(&store.pool)
        .await
        .unwrap();
    let table: i64 = sqlx::query_scalar("SELECT sum(pgsize) FROM dbstat WHERE name = 'positions'")
        .fetch_one(&store.pool)
        .await
        .unwrap();
    let file = pragma(&store.pool, "page_count").await * pragma(&store.pool, "page_size").await;
    store.close().await;
    (table as f64 / rows as f64, file as f64 / rows as f64)
}

/// A 2-D row with its covariance takes at most 80 bytes on disk, B-tree included, once the
/// tags' tracks are longer than a few pages each (the layout's target; the figures at 3 M
/// rows and with ranges are `bench`'s). SQLite's page layout is deterministic, so this is
/// an exact figure, not a timing.
#[tokio::test]
async fn a_2d_row_with_its_covariance_takes_at_most_80_bytes() {
    let (table, file) = bytes_per_row(100, 150, Shape { dims: 2, ranges: 0 }).await;
    assert!(table <= 80.0, "{table:.1} bytes per row in positions");
    assert!(file <= 80.0, "{file:.1} bytes per row in the file");
}

/// Retention gives the pages it frees back to the file system: after deleting most rows the
/// file has no free pages left, and after a checkpoint it is a fraction of its size.
#[tokio::test]
async fn retention_shrinks_the_file() {
    let dir = TempDir::new("retention-shrink");
    let store = Store::open(&dir.db()).await.unwrap();
    assert_eq!(pragma(&store.pool, "auto_vacuum").await, 2, "incremental");
    let all = estimates(60_000, 41);
    store.insert_positions(&all).await.unwrap();
    let checkpoint = || async {
        sqlx::query("PRAGMA wal_checkpoint(TRUNCATE)")
            .execute(&store.pool)
            .await
            .unwrap();
        let pages = pragma(&store.pool, "page_count").await;
        let bytes = std::fs::metadata(dir.db()).unwrap().len();
        assert_eq!(bytes as i64, pages * pragma(&store.pool, "page_size").await);
        pages
    };
    let full = checkpoint().await;
    // Keep the newest tenth.
    let cut = T0 + 1_800.0;
    let deleted = store.delete_older_than(cut, 5_000).await.unwrap();
    assert_eq!(deleted as usize, all.iter().filter(|e| e.t < cut).count());
    assert_eq!(pragma(&store.pool, "freelist_count").await, 0);
    let after = checkpoint().await;
    assert!(
        after * 5 < full,
        "{full} pages before, {after} after retention"
    );
    // Nothing left to release.
    assert_eq!(release_free_pages(&store.pool).await.unwrap(), 0);
    store.close().await;

    // The same in a file without incremental auto-vacuum (the mode before 0004): the pages
    // stay in the file as free pages.
    let dir = TempDir::new("retention-none");
    let pool = old_database(&dir, 1).await;
    pool.close().await;
    // Migrate to the new layout but leave the mode as it is (no `Store::open`).
    let options = connect_options(&dir.db()).auto_vacuum(sqlx::sqlite::SqliteAutoVacuum::None);
    let pool = sqlx::sqlite::SqlitePoolOptions::new()
        .max_connections(2)
        .connect_with(options)
        .await
        .unwrap();
    MIGRATOR.run(&pool).await.unwrap();
    convert_legacy_positions(&pool).await.unwrap();
    let store = Store {
        pool: pool.clone(),
        writer: pool.clone(),
        path: Arc::new(dir.db()),
        health: Arc::new(StoreHealth::default()),
        identity: None,
        last_wal_checkpoint: Arc::new(std::sync::Mutex::new(std::time::Instant::now())),
    };
    store.insert_positions(&all).await.unwrap();
    store.delete_older_than(cut, 5_000).await.unwrap();
    assert!(
        pragma(&pool, "freelist_count").await * 2 > full,
        "kept for reuse"
    );
    pool.close().await;
}
