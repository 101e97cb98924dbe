//! Tests of the spool on real files in a temporary directory: write, reopen, resume from the
//! mark, torn tails and damaged files, eviction when full, release on ack, the lock.

use std::path::{Path, PathBuf};

use belfry_proto::{Body, Frame};
use belfry_testkit::temp_dir;

use super::*;

fn frame(i: u64) -> Frame {
    Frame {
        t: 1_767_225_600.0 + i as f64 / 3.0,
        tag: format!("T{}", i % 7).parse().unwrap(),
        gateway: None,
        body: Body::Range {
            anchor: "A1".parse().unwrap(),
            distance_m: 1.0 + (i % 1000) as f64 / 7.0,
        },
    }
}

fn config(dir: &Path) -> SpoolConfig {
    SpoolConfig::new(dir.to_path_buf(), DEFAULT_MAX_BYTES)
}

/// A small spool: 64 KiB in segments of 4 KiB (about 35 records each).
fn small(dir: &Path) -> SpoolConfig {
    SpoolConfig::new(dir.to_path_buf(), 64 << 10)
}

fn append_commit(s: &mut Spool, range: std::ops::Range<u64>) {
    for i in range {
        s.append(&frame(i));
    }
    s.commit().unwrap();
}

/// Everything the feed gives now.
fn feed_all(s: &mut Spool) -> Vec<(Option<u64>, Frame)> {
    let mut out = Vec::new();
    s.read_feed(usize::MAX, &mut out).unwrap();
    out
}

fn segment_files(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "seg"))
        .collect();
    v.sort();
    v
}

#[test]
fn frames_survive_a_reopen_and_resume_from_the_mark_before_new_ones() {
    let dir = temp_dir("spool-reopen");
    let mut s = Spool::open(config(&dir)).unwrap();
    append_commit(&mut s, 0..100);
    let fed = feed_all(&mut s);
    assert_eq!(fed.len(), 100);
    assert!(
        fed.iter()
            .enumerate()
            .all(|(i, (idx, f))| *idx == Some(i as u64) && *f == frame(i as u64))
    );
    s.release(40).unwrap();
    assert_eq!(s.counters().frames_released, 40);
    assert_eq!(s.counters().frames_held, 60);
    // A crash: no clean stop, the mark not synced (a process crash keeps the page cache).
    drop(s);

    let mut s = Spool::open(config(&dir)).unwrap();
    let c = s.counters();
    assert_eq!(
        (c.frames_recovered, c.frames_held, c.frames_backlog),
        (60, 60, 60)
    );
    append_commit(&mut s, 100..110);
    let fed = feed_all(&mut s);
    let idx: Vec<u64> = fed.iter().map(|(i, _)| i.unwrap()).collect();
    assert_eq!(idx, (40..110).collect::<Vec<_>>(), "old first, in order");
    for (i, f) in &fed {
        assert_eq!(*f, frame(i.unwrap()), "content kept bit for bit");
    }
    s.release(110).unwrap();
    assert!(s.is_empty());
}

#[test]
fn frames_not_committed_are_neither_fed_nor_recovered() {
    let dir = temp_dir("spool-uncommitted");
    let mut s = Spool::open(config(&dir)).unwrap();
    append_commit(&mut s, 0..5);
    for i in 5..9 {
        s.append(&frame(i));
    }
    assert_eq!(
        feed_all(&mut s).len(),
        5,
        "only what is on disk goes to the uplink"
    );
    // Releasing beyond what is committed releases only what is committed.
    s.release(9).unwrap();
    assert_eq!(s.mark(), 5);
    drop(s);
    let s = Spool::open(config(&dir)).unwrap();
    assert_eq!(s.counters().frames_recovered, 0);
    assert_eq!(s.next_index(), 5);
}

#[test]
fn a_torn_tail_is_cut_at_every_length_and_never_panics() {
    let dir = temp_dir("spool-torn");
    let mut s = Spool::open(config(&dir)).unwrap();
    append_commit(&mut s, 0..3);
    drop(s);
    let seg = segment_files(&dir).pop().unwrap();
    let whole = fs::read(&seg).unwrap();
    // Where each record ends (records differ in length).
    let mut ends = vec![HEADER_LEN];
    for i in 0..3 {
        let mut r = Vec::new();
        let len = format::encode_record(&frame(i), &mut r);
        ends.push(ends[i as usize] + len);
    }
    assert_eq!(ends[3], whole.len());
    // The file cut at every length (a write cut short by a power cut), and with a byte of
    // the last record flipped (a torn sector): (bytes, records intact).
    let mut cases: Vec<(Vec<u8>, usize)> = (0..whole.len())
        .map(|n| {
            (
                whole[..n].to_vec(),
                ends.iter().filter(|&&e| e <= n).count().saturating_sub(1),
            )
        })
        .collect();
    for at in ends[2]..whole.len() {
        let mut b = whole.clone();
        b[at] ^= 0x55;
        cases.push((b, 2));
    }
    for (bytes, intact) in cases {
        let case = temp_dir("spool-torn-case");
        fs::write(case.join(seg.file_name().unwrap()), &bytes).unwrap();
        let mut s = Spool::open(config(&case)).unwrap();
        let fed = feed_all(&mut s);
        assert_eq!(fed.len(), intact, "{} bytes", bytes.len());
        for (i, f) in &fed {
            assert_eq!(*f, frame(i.unwrap()));
        }
        let c = s.counters();
        // Cut back to the last intact record; a file without one is deleted.
        let cut = if bytes.len() < HEADER_LEN {
            bytes.len()
        } else {
            bytes.len() - ends[intact]
        };
        assert_eq!(c.bytes_cut, cut as u64, "{} bytes", bytes.len());
        assert_eq!(c.files_corrupt, 0);
        // Appending goes on right after the intact records.
        assert_eq!(s.next_index(), intact as u64);
        append_commit(&mut s, intact as u64..intact as u64 + 1);
        drop(s);
        let mut s = Spool::open(config(&case)).unwrap();
        assert_eq!(feed_all(&mut s).len(), intact + 1);
        assert_eq!(s.counters().bytes_cut, 0, "cut once, for good");
    }
}

#[test]
fn a_damaged_segment_is_counted_and_logged_and_the_rest_is_read() {
    let dir = temp_dir("spool-corrupt");
    let mut s = Spool::open(small(&dir)).unwrap();
    let mut n = 0;
    while segment_files(&dir).len() < 4 {
        append_commit(&mut s, n..n + 5);
        n += 5;
    }
    drop(s);
    let files = segment_files(&dir);
    let first_of = |p: &Path| -> u64 { p.file_stem().unwrap().to_str().unwrap().parse().unwrap() };
    // Segment 0: a bad header (moved aside). Segment 1: a damaged record in the middle.
    let mut b = fs::read(&files[0]).unwrap();
    b[0] = b'X';
    fs::write(&files[0], &b).unwrap();
    let mut b = fs::read(&files[1]).unwrap();
    let mid = b.len() / 2;
    b[mid] ^= 0xff;
    fs::write(&files[1], &b).unwrap();
    // The mark: unreadable too.
    fs::write(dir.join("mark"), [0xab_u8; 48]).unwrap();

    let mut s = Spool::open(small(&dir)).unwrap();
    assert_eq!(s.counters().files_corrupt, 2, "{:?}", s.counters());
    assert!(
        dir.join(format!(
            "{}.corrupt",
            files[0].file_name().unwrap().to_str().unwrap()
        ))
        .exists()
    );
    let fed = feed_all(&mut s);
    let c = s.counters();
    let (s1, s2) = (first_of(&files[1]), first_of(&files[2]));
    assert!(c.frames_corrupt > 0 && c.frames_corrupt < s2 - s1, "{c:?}");
    // Every frame read is intact and in order; the two later segments are whole.
    let idx: Vec<u64> = fed.iter().map(|(i, _)| i.unwrap()).collect();
    assert!(idx.windows(2).all(|w| w[0] < w[1]));
    assert!(fed.iter().all(|(i, f)| *f == frame(i.unwrap())));
    assert_eq!(idx.first(), Some(&s1));
    assert!((s2..n).all(|i| idx.contains(&i)));
    assert_eq!(fed.len() as u64 + c.frames_corrupt, n - s1);
}

#[test]
fn a_full_spool_evicts_the_oldest_counts_them_and_stays_bounded() {
    let dir = temp_dir("spool-full");
    let cfg = small(&dir);
    let mut s = Spool::open(cfg.clone()).unwrap();
    // The server is down: nothing is released. 64 KiB hold about 550 records.
    let mut n = 0;
    for _ in 0..200 {
        append_commit(&mut s, n..n + 10);
        n += 10;
        let c = s.counters();
        assert!(
            c.bytes_on_disk <= cfg.max_bytes + cfg.segment_bytes,
            "{c:?}"
        );
    }
    let c = s.counters();
    assert!(c.frames_evicted > 1000, "{c:?}");
    assert_eq!(c.frames_held + c.frames_evicted, n);
    assert_eq!(c.frames_spooled, n);
    assert!(c.segments_evicted > 0);
    let on_disk: u64 = segment_files(&dir)
        .iter()
        .map(|p| fs::metadata(p).unwrap().len())
        .sum();
    assert_eq!(on_disk, c.bytes_on_disk);
    assert!(on_disk <= cfg.max_bytes, "{on_disk}");
    // What is left is the newest frames, from the first one not evicted, in order.
    let fed = feed_all(&mut s);
    let idx: Vec<u64> = fed.iter().map(|(i, _)| i.unwrap()).collect();
    assert_eq!(idx, (c.frames_evicted..n).collect::<Vec<_>>());
    // The eviction moved the mark: a restart resends exactly what is left.
    drop(s);
    let s = Spool::open(cfg).unwrap();
    assert_eq!(s.counters().frames_recovered, n - c.frames_evicted);
}

#[test]
fn released_segments_are_deleted_and_disk_use_stays_small() {
    let dir = temp_dir("spool-release");
    let cfg = small(&dir);
    let mut s = Spool::open(cfg.clone()).unwrap();
    let mut n = 0;
    for _ in 0..300 {
        append_commit(&mut s, n..n + 10);
        n += 10;
        let fed = feed_all(&mut s);
        // The server acknowledges all but the newest few.
        let acked = fed.last().unwrap().0.unwrap() - 3;
        s.release(acked).unwrap();
        assert!(segment_files(&dir).len() <= 2, "{:?}", s.counters());
    }
    let c = s.counters();
    assert_eq!((c.frames_evicted, c.frames_held), (0, 4));
    assert_eq!(c.frames_released, n - 4);
    assert!(c.bytes_on_disk <= 2 * cfg.segment_bytes + 2048);
    // All released: after a restart nothing is resent, and new frames are not taken for
    // released ones (the next index continues past the mark even with no segment left).
    s.release(n).unwrap();
    s.sync_mark().unwrap();
    drop(s);
    let mut s = Spool::open(cfg.clone()).unwrap();
    assert_eq!(s.counters().frames_recovered, 0);
    assert_eq!(s.next_index(), n);
    append_commit(&mut s, n..n + 1);
    drop(s);
    let mut s = Spool::open(cfg).unwrap();
    assert_eq!(s.counters().frames_recovered, 1);
    assert_eq!(feed_all(&mut s)[0].0, Some(n));
}

#[test]
fn a_torn_mark_falls_back_to_the_older_slot_and_loses_nothing() {
    let dir = temp_dir("spool-mark");
    let mut s = Spool::open(config(&dir)).unwrap();
    append_commit(&mut s, 0..50);
    s.release(10).unwrap();
    s.release(30).unwrap();
    drop(s);
    // Tear the newer slot (generation 2 lives in slot 0).
    let mut m = fs::read(dir.join("mark")).unwrap();
    m[3] ^= 1;
    fs::write(dir.join("mark"), &m).unwrap();
    let mut s = Spool::open(config(&dir)).unwrap();
    assert_eq!(
        s.mark(),
        10,
        "the older mark: frames 10..30 are sent again, none lost"
    );
    assert_eq!(feed_all(&mut s).len(), 40);
}

#[test]
fn one_process_at_a_time() {
    let dir = temp_dir("spool-lock");
    let s = Spool::open(config(&dir)).unwrap();
    let e = Spool::open(config(&dir)).unwrap_err();
    assert!(matches!(e, SpoolError::Locked { .. }), "{e}");
    drop(s);
    Spool::open(config(&dir)).unwrap();
}

#[test]
fn a_job_releases_appends_commits_and_feeds_what_fits() {
    let dir = temp_dir("spool-job");
    let mut s = Spool::open(config(&dir)).unwrap();
    let now = Instant::now();
    let done = s.run_job(Job {
        append: (0..20).map(frame).collect(),
        release_to: 0,
        feed_max: 8,
        sync_mark: false,
        now: Some(now),
    });
    assert_eq!(done.feed.len(), 8);
    assert_eq!(done.counters.frames_spooled, 20);
    assert_eq!(done.counters.frames_backlog, 12);
    assert_eq!(done.counters.commits, 1);
    let done = s.run_job(Job {
        release_to: 8,
        feed_max: 100,
        sync_mark: true,
        now: Some(now),
        ..Job::default()
    });
    let idx: Vec<u64> = done.feed.iter().map(|(i, _)| i.unwrap()).collect();
    assert_eq!(idx, (8..20).collect::<Vec<_>>());
    assert_eq!(done.counters.commits, 1, "nothing appended, no sync");
    assert_eq!(
        (done.counters.frames_released, done.counters.frames_held),
        (8, 12)
    );
}
