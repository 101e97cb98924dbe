//! The journal's files: records back in order, torn tails cut, segments released.

use super::*;

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Self {
        let p = std::env::temp_dir().join(format!(
            "belfry-journal-{name}-{}-{:?}",
            std::process::id(),
            std::thread::current().id()
        ));
        let _ = std::fs::remove_dir_all(&p);
        Self(p)
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

fn payload(i: u64) -> Vec<u8> {
    // Lengths vary, so a cut at a wrong offset would misread every later record.
    (0..(i % 97 + 1)).map(|b| (b ^ i) as u8).collect()
}

#[test]
fn records_come_back_in_order_across_reopen_and_segments() {
    let dir = Dir::new("order");
    let mut opts = JournalOptions::new(dir.0.clone());
    opts.segment_bytes = 2_000;
    let (mut j, report) = Journal::open(opts.clone(), 1).unwrap();
    assert_eq!(report, OpenReport::default());
    for i in 1..=300 {
        assert_eq!(j.append(i as f64 * 0.5, &payload(i)).unwrap(), i);
        if i % 7 == 0 {
            j.sync().unwrap();
        }
    }
    j.sync().unwrap();
    assert!(j.segment_count() > 3, "{}", j.segment_count());
    drop(j);
    let (j, report) = Journal::open(opts, 1).unwrap();
    assert_eq!(report.records, 300);
    assert_eq!(report.torn_bytes, 0);
    assert_eq!(j.next_seq(), 301);
    let back = j.records_from(120).unwrap();
    assert_eq!(back.len(), 181);
    for (r, i) in back.iter().zip(120..) {
        assert_eq!(r.seq, i);
        assert_eq!(r.now_s.to_bits(), (i as f64 * 0.5).to_bits());
        assert_eq!(r.payload, payload(i));
    }
}

#[test]
fn a_torn_tail_is_cut_and_appending_goes_on_after_the_last_good_record() {
    let dir = Dir::new("torn");
    let opts = JournalOptions::new(dir.0.clone());
    let (mut j, _) = Journal::open(opts.clone(), 1).unwrap();
    for i in 1..=10 {
        j.append(1.0, &payload(i)).unwrap();
    }
    j.sync().unwrap();
    drop(j);
    // A crash in the middle of the 11th record: its header and half its payload.
    let seg = std::fs::read_dir(&dir.0)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let good_len = std::fs::metadata(&seg).unwrap().len();
    let mut torn = Vec::new();
    encode_record(&mut torn, 11, 1.0, &payload(11));
    torn.truncate(torn.len() / 2 + 3);
    let mut f = OpenOptions::new().append(true).open(&seg).unwrap();
    f.write_all(&torn).unwrap();
    drop(f);

    let (mut j, report) = Journal::open(opts.clone(), 1).unwrap();
    assert_eq!(report.records, 10);
    assert_eq!(report.torn_bytes, torn.len() as u64);
    assert_eq!(std::fs::metadata(&seg).unwrap().len(), good_len, "cut back");
    assert_eq!(j.next_seq(), 11);
    j.append(2.0, &payload(11)).unwrap();
    j.sync().unwrap();
    drop(j);
    let (j, report) = Journal::open(opts, 1).unwrap();
    assert_eq!(report.records, 11);
    let all = j.records_from(1).unwrap();
    assert_eq!(all.last().unwrap().payload, payload(11));
}

#[test]
fn a_flipped_bit_is_caught_by_the_crc() {
    let dir = Dir::new("crc");
    let opts = JournalOptions::new(dir.0.clone());
    let (mut j, _) = Journal::open(opts.clone(), 1).unwrap();
    for i in 1..=5 {
        j.append(1.0, &payload(i)).unwrap();
    }
    j.sync().unwrap();
    drop(j);
    let seg = std::fs::read_dir(&dir.0)
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let mut bytes = std::fs::read(&seg).unwrap();
    // Inside the third record's payload.
    let third = (HEADER_BYTES + payload(1).len()) + (HEADER_BYTES + payload(2).len());
    bytes[third + HEADER_BYTES + 1] ^= 0x10;
    std::fs::write(&seg, &bytes).unwrap();
    let (j, report) = Journal::open(opts, 1).unwrap();
    assert_eq!(report.records, 2, "reading stops at the bad record");
    assert_eq!(j.records_from(1).unwrap().len(), 2);
}

#[test]
fn released_segments_are_deleted_and_the_numbering_never_goes_back() {
    let dir = Dir::new("release");
    let mut opts = JournalOptions::new(dir.0.clone());
    opts.segment_bytes = 500;
    let (mut j, _) = Journal::open(opts.clone(), 1).unwrap();
    for i in 1..=100 {
        j.append(1.0, &payload(i)).unwrap();
        j.sync().unwrap();
    }
    let before = j.segment_count();
    j.release_below(60);
    let after = j.segment_count();
    assert!(after < before, "{before} -> {after}");
    // Everything from 60 on is still there; the first kept segment starts at or before it.
    let kept = j.records_from(60).unwrap();
    assert_eq!(kept.first().unwrap().seq, 60);
    assert_eq!(kept.len(), 41);
    j.release_below(u64::MAX);
    assert_eq!(j.segment_count(), 1, "the segment being written stays");
    drop(j);
    // A checkpoint that counts further than the files (the journal was lost) wins.
    let (j, _) = Journal::open(opts, 5_000).unwrap();
    assert_eq!(j.next_seq(), 5_000);
}

/// The committer acknowledges only what is on disk, in order, and its durable bound follows.
#[test]
fn the_committer_releases_acks_after_the_sync() {
    let dir = Dir::new("committer");
    let (j, _) = Journal::open(JournalOptions::new(dir.0.clone()), 1).unwrap();
    let (tx, rx) = mpsc::channel(16);
    let (acks_tx, mut acks_rx) = mpsc::unbounded_channel();
    let (durable_tx, durable_rx) = watch::channel(0);
    let state = Arc::new(JournalState::default());
    let handle = committer(j, rx, acks_tx, durable_tx, Arc::clone(&state));
    let peer: SocketAddr = "127.0.0.1:9".parse().unwrap();
    for i in 1..=20_u8 {
        tx.blocking_send(Append {
            record: (i % 5 != 0).then(|| (1.0, vec![i; 10])),
            // An ack in both forms: the two go out together, in order.
            acks: if i == 7 {
                vec![(vec![i], peer), (vec![i + 100], peer)]
            } else {
                vec![(vec![i], peer)]
            },
            received: Instant::now(),
        })
        .unwrap();
    }
    drop(tx);
    let j = handle.join().unwrap();
    let mut acks = Vec::new();
    while let Ok((a, _)) = acks_rx.try_recv() {
        acks.push(a[0]);
    }
    let want: Vec<u8> = (1..=20)
        .flat_map(|i| if i == 7 { vec![7, 107] } else { vec![i] })
        .collect();
    assert_eq!(acks, want, "every ack, in order");
    assert_eq!(*durable_rx.borrow(), 17, "16 records, 1..=16");
    assert_eq!(state.durable_below.load(Ordering::Relaxed), 17);
    let (reopened, report) = Journal::open(JournalOptions::new(dir.0.clone()), 1).unwrap();
    assert_eq!(report.records, 16);
    assert_eq!(reopened.next_seq(), j.next_seq());
    assert!(state.error().is_none());
}
