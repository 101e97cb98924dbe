//! The frame journal: every accepted datagram on disk before it is acknowledged.
//!
//! An ack to a gateway is a promise that its frames survive anything short of losing the
//! disk. The journal keeps that promise cheaply: ingest appends each accepted datagram (its
//! authenticated bytes as received, and the receive time) to an append-only log, and the
//! ack leaves only once the record is on disk (`fdatasync`). Positions are derived data: after
//! a crash the server restores its last checkpoint (tracker states and receive windows, in the
//! database) and re-runs ingest over the records the checkpoint has not seen, which gives the
//! same frames, the same windows and, the trackers being deterministic, the same positions.
//!
//! **Files.** A directory of segments named by the sequence number of their first record
//! (`00000000000000000001.log`), each a run of records:
//! `[len u32][crc32 u32][seq u64][now_s f64][payload; len]`, little-endian, the CRC over
//! everything after it. A segment is closed at [`JournalOptions::segment_bytes`]; a segment
//! whose records are all older than the last stored checkpoint is deleted
//! ([`Journal::release_below`]), so the journal holds about one checkpoint interval of
//! traffic.
//!
//! **Crashes.** A record torn by a crash (short, or its CRC wrong) can only be at the end of
//! the last segment, because records are written in order and synced before anything after
//! them is acknowledged: [`Journal::open`] cuts it off there. A bad record anywhere else is
//! corruption: it and the rest of its segment are skipped, counted and logged, and reading
//! goes on with the next segment.
//!
//! **Group commit.** [`committer`] is the one thread that writes: it takes every append that
//! is waiting, writes them, syncs once and then releases their acks, so the sync cost is
//! shared by everything that arrived while the previous sync ran (no timer: at low load an
//! ack waits for one sync, at high load a sync covers many datagrams). When a write or a sync
//! fails (disk full, I/O error) nothing after it is acknowledged: the file is cut back to
//! what was synced and the same records are written again, with backoff, until the disk
//! takes them; ingest meanwhile waits on the full channel and the gateways hold their data.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufReader, Read, Seek, SeekFrom, Write};
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

use tokio::sync::{mpsc, watch};

use crate::metrics::{
    ACK_LATENCY_SECONDS, JOURNAL_BYTES_WRITTEN_TOTAL, JOURNAL_ERRORS_TOTAL, JOURNAL_SYNCS_TOTAL,
};

#[cfg(test)]
mod tests;

/// Bytes before a record's payload: len, crc, seq, now.
const HEADER_BYTES: usize = 4 + 4 + 8 + 8;

/// Largest payload a record may carry: a datagram is at most 1,400 bytes, so anything
/// larger is a corrupt length, not a record.
pub const MAX_PAYLOAD_BYTES: usize = 64 * 1024;

/// What went wrong with the journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalError {
    /// A file operation failed.
    #[error("journal {}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// Why.
        #[source]
        source: std::io::Error,
    },
    /// A payload larger than [`MAX_PAYLOAD_BYTES`].
    #[error("journal record of {0} bytes is larger than {MAX_PAYLOAD_BYTES}")]
    TooLarge(usize),
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> JournalError + '_ {
    move |source| JournalError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Journal settings.
#[derive(Debug, Clone)]
pub struct JournalOptions {
    /// The directory of the segments (created if missing).
    pub dir: PathBuf,
    /// A segment is closed once it is this large.
    pub segment_bytes: u64,
}

impl JournalOptions {
    /// 64 MiB segments in `dir`: at the rated 200,000 frames/s (about 5 MB/s of datagrams)
    /// one segment per ~13 s, so with a 10 s checkpoint about two segments are kept.
    #[must_use]
    pub fn new(dir: PathBuf) -> Self {
        Self {
            dir,
            segment_bytes: 64 << 20,
        }
    }
}

/// One record: an accepted datagram as received.
#[derive(Debug, Clone, PartialEq)]
pub struct Record {
    /// Its sequence number (1, 2, ...; gapless across segments).
    pub seq: u64,
    /// When it was received, Unix seconds (ingest's time checks re-run against it).
    pub now_s: f64,
    /// The datagram's bytes.
    pub payload: Vec<u8>,
}

/// What [`Journal::open`] found.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct OpenReport {
    /// Segments found.
    pub segments: usize,
    /// Valid records found.
    pub records: u64,
    /// Bytes cut from the end of the last segment (a record torn by a crash).
    pub torn_bytes: u64,
    /// Records skipped as corrupt in the middle of the journal.
    pub corrupt_segments: u64,
}

/// The journal's files: the owner of the segment directory. Blocking I/O; used by
/// [`committer`] and at start-up.
#[derive(Debug)]
pub struct Journal {
    opts: JournalOptions,
    /// First seq of each segment -> its path.
    segments: BTreeMap<u64, PathBuf>,
    /// The segment being appended to, its path and its length synced so far.
    current: Option<(File, PathBuf)>,
    synced_len: u64,
    written_len: u64,
    /// The seq the next record gets.
    next_seq: u64,
    buf: Vec<u8>,
}

impl Journal {
    /// Opens (creating) the journal in `opts.dir`, checks every record and cuts a torn
    /// tail. New records continue after the last valid one, and never below `min_next_seq`
    /// (the checkpoint's position: a journal lost or replaced must not re-use numbers the
    /// database already counts as processed).
    ///
    /// # Errors
    /// The directory or a segment cannot be read, created or truncated.
    pub fn open(
        opts: JournalOptions,
        min_next_seq: u64,
    ) -> Result<(Self, OpenReport), JournalError> {
        std::fs::create_dir_all(&opts.dir).map_err(io(&opts.dir))?;
        let mut segments = BTreeMap::new();
        for entry in std::fs::read_dir(&opts.dir).map_err(io(&opts.dir))? {
            let entry = entry.map_err(io(&opts.dir))?;
            let name = entry.file_name();
            let Some(first) = name
                .to_str()
                .and_then(|n| n.strip_suffix(".log"))
                .and_then(|n| n.parse::<u64>().ok())
            else {
                continue;
            };
            segments.insert(first, entry.path());
        }
        let mut report = OpenReport {
            segments: segments.len(),
            ..OpenReport::default()
        };
        let mut next_seq = 1;
        let last = segments.keys().next_back().copied();
        for (&first, path) in &segments {
            let scan = scan_segment(path)?;
            report.records += scan.records;
            if let Some(seq) = scan.last_seq {
                next_seq = next_seq.max(seq + 1);
            } else {
                next_seq = next_seq.max(first);
            }
            if scan.good_len < scan.file_len {
                if Some(first) == last {
                    // A torn tail: the crash came mid-write; nothing after it was acked.
                    let f = OpenOptions::new()
                        .write(true)
                        .open(path)
                        .map_err(io(path))?;
                    f.set_len(scan.good_len).map_err(io(path))?;
                    f.sync_all().map_err(io(path))?;
                    report.torn_bytes = scan.file_len - scan.good_len;
                    tracing::warn!(path = %path.display(), bytes = report.torn_bytes,
                        "journal: cut a record torn by a crash");
                } else {
                    report.corrupt_segments += 1;
                    tracing::error!(path = %path.display(), at = scan.good_len,
                        "journal: corrupt record in the middle of the journal; the rest of this segment is skipped");
                }
            }
        }
        let journal = Self {
            opts,
            segments,
            current: None,
            synced_len: 0,
            written_len: 0,
            next_seq: next_seq.max(min_next_seq).max(1),
            buf: Vec::with_capacity(1 << 20),
        };
        Ok((journal, report))
    }

    /// The seq the next appended record gets.
    #[must_use]
    pub fn next_seq(&self) -> u64 {
        self.next_seq
    }

    /// The journal's directory.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.opts.dir
    }

    /// Every valid record with `seq >= from`, in order.
    ///
    /// # Errors
    /// A segment cannot be read.
    pub fn records_from(&self, from: u64) -> Result<Vec<Record>, JournalError> {
        let mut out = Vec::new();
        // The segment holding `from` starts at or before it.
        let start = self
            .segments
            .range(..=from)
            .next_back()
            .map_or(0, |(k, _)| *k);
        for path in self.segments.range(start..).map(|(_, p)| p) {
            read_segment(path, |r| {
                if r.seq >= from {
                    out.push(r);
                }
            })?;
        }
        Ok(out)
    }

    /// Adds a record to the write buffer (on disk at the next [`Journal::sync`]); returns
    /// its seq.
    ///
    /// # Errors
    /// The payload is larger than [`MAX_PAYLOAD_BYTES`].
    pub fn append(&mut self, now_s: f64, payload: &[u8]) -> Result<u64, JournalError> {
        if payload.len() > MAX_PAYLOAD_BYTES {
            return Err(JournalError::TooLarge(payload.len()));
        }
        let seq = self.next_seq;
        self.next_seq += 1;
        encode_record(&mut self.buf, seq, now_s, payload);
        Ok(seq)
    }

    /// Writes the buffer and syncs it to disk. On error the segment is cut back to what was
    /// synced before and the buffer is kept, so the same records can be written again.
    ///
    /// # Errors
    /// A write, a sync or the creation of a new segment failed.
    pub fn sync(&mut self) -> Result<(), JournalError> {
        if self.buf.is_empty() {
            return Ok(());
        }
        let first_seq_in_buf = u64::from_le_bytes(self.buf[8..16].try_into().unwrap_or([0; 8]));
        if self.current.is_none() || self.synced_len >= self.opts.segment_bytes {
            self.start_segment(first_seq_in_buf)?;
        }
        let Some((file, path)) = self.current.as_mut() else {
            return Ok(());
        };
        let result = file.write_all(&self.buf).and_then(|()| file.sync_data());
        match result {
            Ok(()) => {
                self.written_len = self.synced_len + self.buf.len() as u64;
                self.synced_len = self.written_len;
                metrics::counter!(JOURNAL_BYTES_WRITTEN_TOTAL).increment(self.buf.len() as u64);
                metrics::counter!(JOURNAL_SYNCS_TOTAL).increment(1);
                self.buf.clear();
                Ok(())
            }
            Err(source) => {
                let path = path.clone();
                // Cut what a partial write left, so that the retry appends after the last
                // synced record and the file never holds a half record before a good one.
                let _ = file.set_len(self.synced_len);
                let _ = file.seek(SeekFrom::Start(self.synced_len));
                Err(JournalError::Io { path, source })
            }
        }
    }

    fn start_segment(&mut self, first_seq: u64) -> Result<(), JournalError> {
        let path = self.opts.dir.join(format!("{first_seq:020}.log"));
        let file = OpenOptions::new()
            .create(true)
            .append(true)
            .open(&path)
            .map_err(io(&path))?;
        let len = file.metadata().map_err(io(&path))?.len();
        // The directory entry must be durable too, or a crash could lose the whole file.
        File::open(&self.opts.dir)
            .and_then(|d| d.sync_all())
            .map_err(io(&self.opts.dir))?;
        self.segments.insert(first_seq, path.clone());
        self.current = Some((file, path));
        self.synced_len = len;
        self.written_len = len;
        Ok(())
    }

    /// Deletes the segments whose records all have `seq < seq_bound` (a stored checkpoint
    /// covers them). The segment being written is kept.
    pub fn release_below(&mut self, seq_bound: u64) {
        let firsts: Vec<u64> = self.segments.keys().copied().collect();
        for pair in firsts.windows(2) {
            let (first, next_first) = (pair[0], pair[1]);
            // Every record of this segment is below the next one's first.
            if next_first > seq_bound {
                break;
            }
            if let Some(path) = self.segments.remove(&first)
                && let Err(e) = std::fs::remove_file(&path)
            {
                tracing::warn!(path = %path.display(), error = %e, "journal: segment not deleted");
            }
        }
    }

    /// The number of segment files.
    #[must_use]
    pub fn segment_count(&self) -> usize {
        self.segments.len()
    }
}

fn encode_record(buf: &mut Vec<u8>, seq: u64, now_s: f64, payload: &[u8]) {
    let start = buf.len();
    // The payload is bounded by MAX_PAYLOAD_BYTES, far below u32::MAX.
    #[allow(clippy::cast_possible_truncation)]
    buf.extend_from_slice(&(payload.len() as u32).to_le_bytes());
    buf.extend_from_slice(&[0; 4]);
    buf.extend_from_slice(&seq.to_le_bytes());
    buf.extend_from_slice(&now_s.to_le_bytes());
    buf.extend_from_slice(payload);
    let crc = crc32fast::hash(&buf[start + 8..]);
    buf[start + 4..start + 8].copy_from_slice(&crc.to_le_bytes());
}

struct Scan {
    records: u64,
    last_seq: Option<u64>,
    good_len: u64,
    file_len: u64,
}

fn scan_segment(path: &Path) -> Result<Scan, JournalError> {
    let mut records = 0;
    let mut last_seq = None;
    let (good_len, file_len) = read_segment(path, |r| {
        records += 1;
        last_seq = Some(r.seq);
    })?;
    Ok(Scan {
        records,
        last_seq,
        good_len,
        file_len,
    })
}

/// Calls `each` for every valid record of a segment, in order, up to the first invalid one;
/// returns (length of the valid prefix, file length).
fn read_segment(path: &Path, mut each: impl FnMut(Record)) -> Result<(u64, u64), JournalError> {
    let file = File::open(path).map_err(io(path))?;
    let file_len = file.metadata().map_err(io(path))?.len();
    let mut r = BufReader::with_capacity(1 << 20, file);
    let mut good = 0_u64;
    let mut header = [0_u8; HEADER_BYTES];
    let mut payload = Vec::new();
    loop {
        if !read_full(&mut r, &mut header).map_err(io(path))? {
            break;
        }
        let len = u32::from_le_bytes([header[0], header[1], header[2], header[3]]) as usize;
        if len > MAX_PAYLOAD_BYTES {
            break;
        }
        payload.resize(len, 0);
        if !read_full(&mut r, &mut payload).map_err(io(path))? {
            break;
        }
        let crc = u32::from_le_bytes([header[4], header[5], header[6], header[7]]);
        let mut h = crc32fast::Hasher::new();
        h.update(&header[8..]);
        h.update(&payload);
        if h.finalize() != crc {
            break;
        }
        let seq = u64::from_le_bytes(header[8..16].try_into().unwrap_or([0; 8]));
        let now_s = f64::from_le_bytes(header[16..24].try_into().unwrap_or([0; 8]));
        good += (HEADER_BYTES + len) as u64;
        each(Record {
            seq,
            now_s,
            payload: std::mem::take(&mut payload),
        });
    }
    Ok((good, file_len))
}

/// Reads exactly `buf.len()` bytes; `false` at a clean or torn end of file.
fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<bool> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..]) {
            Ok(0) => return Ok(false),
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(true)
}

/// One request to the committer: a record to make durable (if any) and the acks to send once
/// it, and everything before it, is.
#[derive(Debug)]
pub struct Append {
    /// The datagram to journal and its receive time (`None`: only an ack, e.g. of a
    /// duplicate, which must not overtake the records it covers).
    pub record: Option<(f64, Vec<u8>)>,
    /// The acks and where to send them, in order: one, or two when the ack also goes in its
    /// extended form (`docs/protocol.md`, "Ack datagram"); none for a record without one.
    pub acks: Vec<(Vec<u8>, SocketAddr)>,
    /// When ingest received the datagram (for the ack latency).
    pub received: Instant,
}

/// Shared state of the committer, read by health checks and the checkpoint writer.
#[derive(Debug, Default)]
pub struct JournalState {
    /// Every record with a smaller seq is on disk.
    pub durable_below: AtomicU64,
    /// A stored checkpoint covers the records below this: their segments may go.
    pub release_below: AtomicU64,
    /// Unix ms of the first failure of the current failing spell (0: healthy).
    pub failing_since_ms: AtomicU64,
    /// The last error's text while failing.
    pub last_error: std::sync::Mutex<Option<String>>,
}

impl JournalState {
    /// `None` while healthy, else the error.
    pub fn error(&self) -> Option<String> {
        if self.failing_since_ms.load(Ordering::Relaxed) == 0 {
            return None;
        }
        self.last_error.lock().ok().and_then(|e| e.clone())
    }
}

/// Starts the committer thread; it ends when every sender of `rx` is gone, after writing
/// and acknowledging what was queued. Acks go out on `acks` once durable; `durable` follows
/// [`JournalState::durable_below`].
pub fn committer(
    mut journal: Journal,
    mut rx: mpsc::Receiver<Append>,
    acks: mpsc::UnboundedSender<(Vec<u8>, SocketAddr)>,
    durable: watch::Sender<u64>,
    state: Arc<JournalState>,
) -> std::thread::JoinHandle<Journal> {
    std::thread::Builder::new()
        .name("belfry-journal".into())
        .spawn(move || {
            let mut batch: Vec<Append> = Vec::with_capacity(4096);
            state
                .durable_below
                .store(journal.next_seq(), Ordering::Relaxed);
            durable.send_replace(journal.next_seq());
            while let Some(first) = rx.blocking_recv() {
                batch.push(first);
                while batch.len() < 4096 {
                    match rx.try_recv() {
                        Ok(a) => batch.push(a),
                        Err(_) => break,
                    }
                }
                for a in &batch {
                    if let Some((now_s, bytes)) = &a.record
                        && let Err(e) = journal.append(*now_s, bytes)
                    {
                        // Ingest never sends more than a datagram; count and go on.
                        metrics::counter!(JOURNAL_ERRORS_TOTAL).increment(1);
                        tracing::error!(error = %e, "journal: record refused");
                    }
                }
                sync_until_done(&mut journal, &state);
                let below = journal.next_seq();
                state.durable_below.store(below, Ordering::Release);
                durable.send_replace(below);
                let now = Instant::now();
                for a in batch.drain(..) {
                    if !a.acks.is_empty() {
                        metrics::histogram!(ACK_LATENCY_SECONDS)
                            .record(now.duration_since(a.received).as_secs_f64());
                    }
                    for ack in a.acks {
                        let _ = acks.send(ack);
                    }
                }
                let release = state.release_below.load(Ordering::Acquire);
                if release > 0 {
                    journal.release_below(release);
                }
            }
            journal
        })
        .expect("spawning the journal thread")
}

/// Syncs, retrying with backoff (up to 1 s apart) until the disk takes the records.
fn sync_until_done(journal: &mut Journal, state: &JournalState) {
    let mut backoff = Duration::from_millis(10);
    loop {
        match journal.sync() {
            Ok(()) => {
                if state.failing_since_ms.swap(0, Ordering::Relaxed) != 0 {
                    tracing::info!("journal: writes succeed again");
                }
                return;
            }
            Err(e) => {
                metrics::counter!(JOURNAL_ERRORS_TOTAL).increment(1);
                let first = state.failing_since_ms.load(Ordering::Relaxed) == 0;
                if let Ok(mut last) = state.last_error.lock() {
                    *last = Some(e.to_string());
                }
                if first {
                    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
                    let ms = (belfry_proto::time::now_unix_s() * 1000.0) as u64;
                    state.failing_since_ms.store(ms.max(1), Ordering::Relaxed);
                    tracing::error!(error = %e,
                        "journal write failed: nothing more is acknowledged until it succeeds");
                }
                std::thread::sleep(backoff);
                backoff = (backoff * 2).min(Duration::from_secs(1));
            }
        }
    }
}
