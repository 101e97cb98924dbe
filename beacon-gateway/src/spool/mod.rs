//! The gateway's spool: every frame it has read and the server has not acknowledged, on disk,
//! bounded, so that a gateway crash (`kill -9`), a power cut or an outage longer than memory
//! holds loses nothing the spool accepted.
//!
//! The spool owns a directory (one per gateway id; `docs/gateway.md` has the default path):
//!
//! ```text
//! DIR/lock                         flock(2)ed while a gateway process uses the spool
//! DIR/mark                         the release mark (two CRC'd slots, written alternately)
//! DIR/00000000000000123456.seg     a segment: a header, then one record per frame
//! ```
//!
//! **The spool is the buffer.** Frames from the source are appended here first; a frame
//! reaches the uplink only after its record is on disk (written and `fdatasync`ed), and the
//! uplink task feeds the in-memory [`Uplink`](belfry_uplink::Uplink) from the spool only as it
//! has room (a window's worth of frames, `uplink::FEED_AHEAD_FRAMES`). So the uplink never
//! reaches its own bound, a server outage of any length fills the spool rather than memory,
//! and what the spool evicts when it is full is the one place frames are given up. Every
//! frame gets an *index* (its position in the spool, growing across restarts); the
//! *feed cursor* is the next index to hand to the uplink; the *release mark* is the index
//! below which every frame is settled (acknowledged, evicted, or lost to damage).
//!
//! **Group commit.** The uplink task collects frames for `commit_interval` (10 ms by
//! default) and hands them over in one [`Job`], run on a blocking thread: one `write` and one
//! `fdatasync` per batch, however many frames it holds. While a job runs the next batch
//! collects, so the cadence is the interval or the disk's sync time, whichever is longer
//! (`docs/performance.md` has what that costs).
//!
//! **Release.** [`Uplink::released_prefix`](belfry_uplink::Uplink::released_prefix) says how
//! many frames pushed into this session's uplink are settled; the uplink task maps that back
//! to spool indices and sends the mark with the next job. Segments entirely below the mark are
//! deleted, so with the server up the spool holds one or two segments. The mark is written
//! to `DIR/mark` at every job that moves it (survives a process crash: it is in the page
//! cache) and synced at most once a second and at a clean stop: after a power cut it may be
//! up to a second behind, and those frames, already acknowledged, are sent again (the server
//! stores raw frames keyed by measurement, so a duplicate is not stored twice). A datagram
//! acknowledged selectively above one still in flight is not released either: it is resent
//! only if the gateway restarts before the gap fills.
//!
//! **Restart.** [`Spool::open`] takes the lock, reads the mark, checks every segment's header
//! (a bad one is counted and renamed `*.corrupt`), scans the newest segment and cuts a torn
//! tail (a record whose length or CRC-32 does not hold, from a write cut short by the crash).
//! The feed cursor starts at the mark, so the frames not yet acknowledged go to the new
//! uplink session first, in their original order, and new frames follow (they are appended
//! after them). Older segments are checked as they are read: a damaged record ends its
//! segment, the rest of it is counted (`frames_corrupt`) and reading goes on with the next.
//!
//! **Full.** The bound covers the segment files. A commit that would cross it first deletes
//! the oldest segments (the oldest frames go first), counting the unacknowledged frames in
//! them (`frames_evicted`) and logging (the 1st, 2nd, 4th, ... eviction). Segments are a
//! sixteenth of the bound (at most 4 MiB), so an eviction gives up a small slice. The uplink
//! may still hold some of the evicted frames in memory and deliver them.
//!
//! **Disk failure.** A batch whose write or sync fails is handed to the uplink from memory
//! (counted `frames_unspooled`, logged), so a full or broken disk degrades the gateway to the
//! memory-only uplink instead of stopping it.
//!
//! Everything here is blocking file I/O, called from a blocking thread (`spawn_blocking` in
//! `uplink::run_spooled`) and from tests; the bytes on disk are [`mod@format`].

pub mod format;

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{self, BufReader, Read as _, Write};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use belfry_proto::Frame;
use serde::Serialize;

use format::{HEADER_LEN, RECORD_HEADER_LEN, SLOT_LEN, Scan};

/// 1 GiB: about 9 million frames in their JSON form (about 120 bytes a record), over an hour
/// and a half of the 56-tag demo warehouse (1,564 frames/s).
pub const DEFAULT_MAX_BYTES: u64 = 1 << 30;
/// 10 ms: the same as the uplink's batching delay, so the spool adds at most about one more
/// batching delay (plus the disk's sync time) to a frame's way to the server.
pub const DEFAULT_COMMIT_INTERVAL: Duration = Duration::from_millis(10);
/// How often a changed mark is synced (a power cut sends up to this much again).
const MARK_SYNC_INTERVAL: Duration = Duration::from_secs(1);

/// Where the spool is and how large it may grow.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct SpoolConfig {
    /// The spool's directory (created if missing).
    pub dir: PathBuf,
    /// Bound of the segment files' total size, bytes.
    pub max_bytes: u64,
    /// A segment is closed (and a new one started) once it reaches this size, bytes.
    pub segment_bytes: u64,
}

impl SpoolConfig {
    /// A spool in `dir` bounded by `max_bytes`, with segments of a sixteenth of the bound
    /// (between 4 KiB and 4 MiB): fine-grained eviction, and a healthy spool (server up)
    /// stays within two segments.
    #[must_use]
    pub fn new(dir: PathBuf, max_bytes: u64) -> Self {
        Self {
            dir,
            max_bytes,
            segment_bytes: (max_bytes / 16).clamp(4 << 10, 4 << 20),
        }
    }
}

/// Why the spool failed.
#[derive(Debug, thiserror::Error)]
pub enum SpoolError {
    /// Another process holds the spool's lock.
    #[error("spool {dir} is in use by another gateway process (give each gateway its own --spool)")]
    Locked {
        /// The spool directory.
        dir: PathBuf,
    },
    /// A file operation failed.
    #[error("spool: cannot {op} {path}: {source}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The file.
        path: PathBuf,
        /// Why.
        source: io::Error,
    },
}

fn io_err<'a>(op: &'static str, path: &'a Path) -> impl FnOnce(io::Error) -> SpoolError + 'a {
    move |source| SpoolError::Io {
        op,
        path: path.to_path_buf(),
        source,
    }
}

/// What the spool holds and has done since the process started (`spool` in `GET /status`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct SpoolCounters {
    /// Unacknowledged frames found at start, sent again in this session.
    pub frames_recovered: u64,
    /// Frames written (and synced) to the spool.
    pub frames_spooled: u64,
    /// Frames released: the server acknowledged them (or the uplink settled them otherwise).
    pub frames_released: u64,
    /// Unacknowledged frames deleted because the spool was full (the oldest first).
    pub frames_evicted: u64,
    /// Frames lost to damaged records found while reading the spool back.
    pub frames_corrupt: u64,
    /// Frames handed to the uplink without being spooled, after a write or sync error.
    pub frames_unspooled: u64,
    /// Unacknowledged frames in the spool now.
    pub frames_held: u64,
    /// Of those, frames not yet handed to the uplink (the backlog on disk).
    pub frames_backlog: u64,
    /// Size of the segment files now, bytes.
    pub bytes_on_disk: u64,
    /// Segment files now.
    pub segments: u64,
    /// Segments deleted because the spool was full.
    pub segments_evicted: u64,
    /// Group commits (one write and one `fdatasync` each).
    pub commits: u64,
    /// Duration of the last commit, microseconds.
    pub commit_us_last: u64,
    /// Longest commit, microseconds.
    pub commit_us_max: u64,
    /// Damaged files found at start: segments with a bad header (renamed `*.corrupt`) or an
    /// unreadable mark (everything in the spool is then sent again).
    pub files_corrupt: u64,
    /// Bytes of torn or damaged records cut from segment tails at start.
    pub bytes_cut: u64,
    /// Failed writes, syncs or deletions.
    pub write_errors: u64,
}

/// One segment file: records `first..end`.
#[derive(Debug)]
struct Segment {
    first: u64,
    /// One past the last index. For a segment closed before this process started, the next
    /// segment's first index (records are checked when read); for the rest, exact.
    end: u64,
    /// File length, bytes.
    bytes: u64,
    path: PathBuf,
}

/// A sequential reader of one segment, positioned before record `next`.
#[derive(Debug)]
struct Reader {
    segment_first: u64,
    next: u64,
    file: BufReader<File>,
}

/// A batch of work for [`Spool::run_job`]: what the uplink task hands to the blocking thread
/// at each group commit.
#[derive(Debug, Default)]
pub struct Job {
    /// Frames from the source, in order, to append and commit.
    pub append: Vec<Frame>,
    /// Release every index below this (the uplink's settled prefix, mapped to indices).
    pub release_to: u64,
    /// At most this many committed frames to read back for the uplink.
    pub feed_max: usize,
    /// Sync the mark now (a clean stop).
    pub sync_mark: bool,
    /// The time of the job (the mark's sync cadence).
    pub now: Option<Instant>,
}

/// What a [`Job`] did.
#[derive(Debug, Default)]
pub struct JobDone {
    /// Frames for the uplink, in order, each with its spool index (`None`: not spooled, after
    /// a write error).
    pub feed: Vec<(Option<u64>, Frame)>,
    /// The counters after the job.
    pub counters: SpoolCounters,
}

/// The on-disk spool; see the module docs.
#[derive(Debug)]
pub struct Spool {
    config: SpoolConfig,
    /// Held for the flock(2); released when the spool is dropped (or the process dies).
    _lock: File,
    mark_file: File,
    mark_path: PathBuf,
    mark_generation: u64,
    /// Every index below is settled.
    mark: u64,
    /// The mark as last written to the file, and whether that write is synced.
    mark_written: u64,
    mark_synced: bool,
    last_mark_sync: Option<Instant>,
    /// Oldest first. The last one is the active segment when `active` is set.
    segments: VecDeque<Segment>,
    /// Append handle of the last segment, while it takes records.
    active: Option<File>,
    /// Encoded records appended and not yet committed.
    pending: Vec<u8>,
    /// Index of the next appended frame.
    next_index: u64,
    /// Every index below is on disk, synced.
    committed_end: u64,
    /// The next index to hand to the uplink.
    feed: u64,
    reader: Option<Reader>,
    total_bytes: u64,
    counters: SpoolCounters,
}

fn segment_name(first: u64) -> String {
    format!("{first:020}.seg")
}

fn parse_segment_name(name: &str) -> Option<u64> {
    let digits = name.strip_suffix(".seg")?;
    if digits.len() == 20 && digits.bytes().all(|b| b.is_ascii_digit()) {
        digits.parse().ok()
    } else {
        None
    }
}

/// Syncs a directory, so that a file created (or renamed) in it survives a power cut.
fn sync_dir(dir: &Path) -> Result<(), SpoolError> {
    File::open(dir)
        .and_then(|d| d.sync_all())
        .map_err(io_err("sync", dir))
}

impl Spool {
    /// Opens (or creates) the spool in `config.dir`: takes its lock, reads the mark, checks
    /// the segments and cuts a torn tail (see the module docs). Damage is counted and logged,
    /// never fatal.
    ///
    /// # Errors
    /// [`SpoolError::Locked`] when another process uses the directory; [`SpoolError::Io`]
    /// when it cannot be created, listed or locked, or a file in it cannot be opened.
    pub fn open(config: SpoolConfig) -> Result<Self, SpoolError> {
        let dir = config.dir.clone();
        fs::create_dir_all(&dir).map_err(io_err("create", &dir))?;
        let lock_path = dir.join("lock");
        let lock = OpenOptions::new()
            .create(true)
            .truncate(false)
            .write(true)
            .open(&lock_path)
            .map_err(io_err("open", &lock_path))?;
        match rustix::fs::flock(&lock, rustix::fs::FlockOperation::NonBlockingLockExclusive) {
            Ok(()) => {}
            Err(e) if e == rustix::io::Errno::WOULDBLOCK => {
                return Err(SpoolError::Locked { dir });
            }
            Err(e) => return Err(io_err("lock", &lock_path)(e.into())),
        }
        let mut counters = SpoolCounters::default();

        let mark_path = dir.join("mark");
        let mark_file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(&mark_path)
            .map_err(io_err("open", &mark_path))?;
        let mut bytes = Vec::new();
        (&mark_file)
            .read_to_end(&mut bytes)
            .map_err(io_err("read", &mark_path))?;
        let (mark_generation, mark) = match format::decode_mark(&bytes) {
            Some(m) => m,
            None if bytes.iter().all(|&b| b == 0) => (0, 0),
            None => {
                // Sending everything again is safe (duplicates are not stored twice); guessing
                // a mark is not.
                counters.files_corrupt += 1;
                tracing::error!(path = %mark_path.display(), "spool mark unreadable: everything in the spool is sent again");
                (0, 0)
            }
        };

        let mut found = Vec::new();
        for entry in fs::read_dir(&dir).map_err(io_err("list", &dir))? {
            let entry = entry.map_err(io_err("list", &dir))?;
            if let Some(first) = entry.file_name().to_str().and_then(parse_segment_name) {
                found.push((first, entry.path()));
            }
        }
        found.sort_unstable();

        let mut segments: VecDeque<Segment> = VecDeque::new();
        let last = found.len().checked_sub(1);
        for (i, (first, path)) in found.into_iter().enumerate() {
            let is_last = Some(i) == last;
            if let Some((end, bytes)) = Self::check_segment(&path, first, is_last, &mut counters) {
                // A closed segment ends where the next one starts.
                if let Some(prev) = segments.back_mut()
                    && prev.end == u64::MAX
                {
                    prev.end = first;
                }
                segments.push_back(Segment {
                    first,
                    end: end.unwrap_or(u64::MAX),
                    bytes,
                    path,
                });
            }
        }
        // A closed segment whose successors were all unusable: read it to its end.
        if let Some(s) = segments.back_mut()
            && s.end == u64::MAX
        {
            match Self::check_segment(&s.path, s.first, true, &mut counters) {
                Some((Some(end), bytes)) => {
                    s.end = end;
                    s.bytes = bytes;
                }
                _ => s.end = s.first,
            }
        }
        let next_index = segments.back().map_or(0, |s| s.end).max(mark);
        let mut spool = Self {
            config,
            _lock: lock,
            mark_file,
            mark_path,
            mark_generation,
            mark,
            mark_written: mark,
            mark_synced: true,
            last_mark_sync: None,
            segments,
            active: None,
            pending: Vec::new(),
            next_index,
            committed_end: next_index,
            feed: mark,
            reader: None,
            total_bytes: 0,
            counters,
        };
        spool.total_bytes = spool.segments.iter().map(|s| s.bytes).sum();
        spool.delete_released();
        spool.counters.frames_recovered = spool.held();
        if spool.counters.frames_recovered > 0 {
            tracing::info!(
                dir = %spool.config.dir.display(),
                frames = spool.counters.frames_recovered,
                segments = spool.segments.len(),
                "spool: unacknowledged frames from an earlier run are sent first"
            );
        }
        Ok(spool)
    }

    /// Checks a segment found at start: its header, and for the newest (`scan`) every
    /// record, cutting a torn tail. Returns `(exact end if scanned, file length)`, or `None`
    /// when the file is unusable (moved aside, or deleted when it holds nothing).
    fn check_segment(
        path: &Path,
        first: u64,
        scan: bool,
        counters: &mut SpoolCounters,
    ) -> Option<(Option<u64>, u64)> {
        let bytes = if scan {
            fs::read(path)
        } else {
            File::open(path).and_then(|f| {
                let mut h = Vec::with_capacity(HEADER_LEN);
                f.take(HEADER_LEN as u64).read_to_end(&mut h).map(|_| h)
            })
        };
        let bytes = match bytes {
            Ok(b) => b,
            Err(e) => {
                counters.files_corrupt += 1;
                tracing::error!(path = %path.display(), error = %e, "spool segment unreadable, skipped");
                return None;
            }
        };
        match format::decode_header(&bytes) {
            Ok(f) if f == first => {}
            Err(format::HeaderError::Short) if scan => {
                // Created just before a crash, before its first commit finished: nothing in
                // it was ever acknowledged as spooled.
                counters.bytes_cut += bytes.len() as u64;
                let _ = fs::remove_file(path);
                return None;
            }
            other => {
                counters.files_corrupt += 1;
                let aside = path.with_extension("seg.corrupt");
                tracing::error!(path = %path.display(), header = ?other, aside = %aside.display(), "spool segment has a bad header: moved aside, its frames are lost");
                if fs::rename(path, &aside).is_err() {
                    let _ = fs::remove_file(path);
                }
                return None;
            }
        }
        let len = fs::metadata(path).map_or(bytes.len() as u64, |m| m.len());
        if !scan {
            return Some((None, len));
        }
        let mut at = HEADER_LEN;
        let mut index = first;
        let problem = loop {
            match format::scan_record(&bytes[at..]) {
                Scan::Record(_, n) => {
                    at += n;
                    index += 1;
                }
                Scan::End => break None,
                other => break Some(other),
            }
        };
        if let Some(problem) = problem {
            let cut = bytes.len() - at;
            counters.bytes_cut += cut as u64;
            tracing::warn!(path = %path.display(), at, cut_bytes = cut, ?problem, "spool: torn tail cut (a write cut short by a crash)");
            if let Err(e) = OpenOptions::new()
                .write(true)
                .open(path)
                .and_then(|f| f.set_len(at as u64).and_then(|()| f.sync_all()))
            {
                counters.write_errors += 1;
                tracing::error!(path = %path.display(), error = %e, "spool: cannot cut the torn tail; it is skipped when read");
            }
        }
        if index == first {
            // Only a header: nothing to keep.
            let _ = fs::remove_file(path);
            return None;
        }
        Some((Some(index), at as u64))
    }

    /// The spool's directory.
    #[must_use]
    pub fn dir(&self) -> &Path {
        &self.config.dir
    }

    /// The release mark: every index below it is settled.
    #[must_use]
    pub fn mark(&self) -> u64 {
        self.mark
    }

    /// Index the next appended frame gets.
    #[must_use]
    pub fn next_index(&self) -> u64 {
        self.next_index
    }

    /// Whether nothing is held: every frame spooled is released.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.held() == 0 && self.pending.is_empty()
    }

    /// Unsettled frames on disk, from the mark on.
    fn held(&self) -> u64 {
        self.count_from(self.mark)
    }

    /// Frames on disk with an index from `from` on.
    fn count_from(&self, from: u64) -> u64 {
        self.segments
            .iter()
            .map(|s| s.end.saturating_sub(s.first.max(from)))
            .sum()
    }

    /// The counters, with the figures of now.
    #[must_use]
    pub fn counters(&self) -> SpoolCounters {
        let mut c = self.counters;
        c.frames_held = self.held();
        c.frames_backlog = self.count_from(self.feed);
        c.bytes_on_disk = self.total_bytes;
        c.segments = self.segments.len() as u64;
        c
    }

    /// Appends a frame (in memory until [`commit`](Self::commit)); returns its index.
    pub fn append(&mut self, frame: &Frame) -> u64 {
        format::encode_record(frame, &mut self.pending);
        let i = self.next_index;
        self.next_index += 1;
        i
    }

    /// Writes and syncs what was appended: one `write` and one `fdatasync`. Makes room
    /// first, evicting the oldest segments when the bound would be crossed.
    ///
    /// # Errors
    /// The write or sync failed: the appended frames are not in the spool (their indices are
    /// reused); the segment is closed, so the next commit starts a new file.
    pub fn commit(&mut self) -> Result<(), SpoolError> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let started = Instant::now();
        let incoming = self.pending.len() as u64
            + if self.active.is_none() {
                HEADER_LEN as u64
            } else {
                0
            };
        self.evict_for(incoming);
        let result = self.write_pending();
        let frames = self.next_index - self.committed_end;
        self.pending.clear();
        match result {
            Ok(()) => {
                self.committed_end = self.next_index;
                self.counters.frames_spooled += frames;
                self.counters.commits += 1;
                let us = started.elapsed().as_micros() as u64;
                self.counters.commit_us_last = us;
                self.counters.commit_us_max = self.counters.commit_us_max.max(us);
                if self
                    .segments
                    .back()
                    .is_some_and(|s| s.bytes >= self.config.segment_bytes)
                {
                    // Full: the next commit starts a new segment, and this one can be deleted
                    // as a whole once released.
                    self.active = None;
                }
                Ok(())
            }
            Err(e) => {
                self.counters.write_errors += 1;
                self.next_index = self.committed_end;
                // What is on disk past the last commit is unknown: cut it, start afresh.
                if let (Some(f), Some(s)) = (self.active.take(), self.segments.back()) {
                    let _ = f.set_len(s.bytes);
                }
                if let Some(s) = self.segments.back()
                    && s.end == s.first
                {
                    let _ = fs::remove_file(&s.path);
                    self.total_bytes -= s.bytes;
                    self.segments.pop_back();
                }
                Err(e)
            }
        }
    }

    fn write_pending(&mut self) -> Result<(), SpoolError> {
        let mut created = false;
        if self.active.is_none() {
            let first = self.committed_end;
            let path = self.config.dir.join(segment_name(first));
            let mut f = OpenOptions::new()
                .create(true)
                .truncate(true)
                .write(true)
                .open(&path)
                .map_err(io_err("create", &path))?;
            f.write_all(&format::encode_header(first))
                .map_err(io_err("write", &path))?;
            self.total_bytes += HEADER_LEN as u64;
            self.segments.push_back(Segment {
                first,
                end: first,
                bytes: HEADER_LEN as u64,
                path,
            });
            self.active = Some(f);
            created = true;
        }
        let (Some(f), Some(seg)) = (self.active.as_mut(), self.segments.back_mut()) else {
            unreachable!("an active segment was just ensured");
        };
        f.write_all(&self.pending)
            .and_then(|()| f.sync_data())
            .map_err(io_err("write", &seg.path))?;
        seg.bytes += self.pending.len() as u64;
        seg.end = self.next_index;
        self.total_bytes += self.pending.len() as u64;
        if created && let Err(e) = sync_dir(&self.config.dir) {
            // The records are synced; only the new file's name might not survive a power cut.
            self.counters.write_errors += 1;
            tracing::warn!(error = %e, "spool: cannot sync the directory");
        }
        Ok(())
    }

    /// Deletes the oldest closed segments until `incoming` more bytes fit the bound.
    fn evict_for(&mut self, incoming: u64) {
        while self.total_bytes + incoming > self.config.max_bytes {
            let closed = self.segments.len() - usize::from(self.active.is_some());
            if closed == 0 {
                break;
            }
            let Some(s) = self.segments.pop_front() else {
                break;
            };
            let lost = s.end.saturating_sub(s.first.max(self.mark));
            self.remove_segment(&s);
            self.counters.frames_evicted += lost;
            self.counters.segments_evicted += 1;
            self.mark = self.mark.max(s.end);
            self.feed = self.feed.max(s.end);
            if self
                .reader
                .as_ref()
                .is_some_and(|r| r.segment_first == s.first)
            {
                self.reader = None;
            }
            let n = self.counters.segments_evicted;
            if n.is_power_of_two() {
                tracing::warn!(
                    dir = %self.config.dir.display(),
                    frames = lost,
                    frames_evicted_total = self.counters.frames_evicted,
                    segments_evicted_total = n,
                    "spool full: the oldest unacknowledged frames dropped"
                );
            } else {
                tracing::debug!(frames = lost, "spool full: oldest segment dropped");
            }
        }
    }

    fn remove_segment(&mut self, s: &Segment) {
        self.total_bytes -= s.bytes;
        if let Err(e) = fs::remove_file(&s.path) {
            self.counters.write_errors += 1;
            tracing::warn!(path = %s.path.display(), error = %e, "spool: cannot delete a segment");
        }
    }

    /// Deletes the closed segments entirely below the mark.
    fn delete_released(&mut self) {
        while self.segments.len() > usize::from(self.active.is_some()) {
            match self.segments.front() {
                Some(s) if s.end <= self.mark => {
                    if let Some(s) = self.segments.pop_front() {
                        self.remove_segment(&s);
                    }
                }
                _ => break,
            }
        }
    }

    /// Releases every frame with an index below `upto` (the server has them): moves the
    /// mark, deletes segments that are entirely released and writes the mark (not synced:
    /// see [`sync_mark`](Self::sync_mark)). Only committed frames can be released.
    ///
    /// # Errors
    /// The mark cannot be written.
    pub fn release(&mut self, upto: u64) -> Result<(), SpoolError> {
        let upto = upto.min(self.committed_end);
        if upto <= self.mark {
            return Ok(());
        }
        self.counters.frames_released += self.held() - self.count_from(upto);
        self.mark = upto;
        self.delete_released();
        self.write_mark()
    }

    fn write_mark(&mut self) -> Result<(), SpoolError> {
        if self.mark == self.mark_written {
            return Ok(());
        }
        let generation = self.mark_generation + 1;
        let slot = format::encode_slot(generation, self.mark);
        let at = (generation % 2) * SLOT_LEN as u64;
        self.mark_file
            .write_all_at(&slot, at)
            .map_err(io_err("write", &self.mark_path))?;
        self.mark_generation = generation;
        self.mark_written = self.mark;
        self.mark_synced = false;
        Ok(())
    }

    /// Writes the mark if it moved (an eviction moves it too) and syncs it to disk.
    ///
    /// # Errors
    /// The mark cannot be written or synced.
    pub fn sync_mark(&mut self) -> Result<(), SpoolError> {
        self.write_mark()?;
        if !self.mark_synced {
            self.mark_file
                .sync_data()
                .map_err(io_err("sync", &self.mark_path))?;
            self.mark_synced = true;
        }
        Ok(())
    }

    /// Reads up to `max` committed frames from the feed cursor on, for the uplink, with their
    /// indices. Damaged records end their segment (counted, logged); reading goes on with the
    /// next.
    ///
    /// # Errors
    /// A segment cannot be opened or read.
    pub fn read_feed(
        &mut self,
        max: usize,
        out: &mut Vec<(Option<u64>, Frame)>,
    ) -> Result<(), SpoolError> {
        let mut payload = Vec::new();
        let mut taken = 0;
        while taken < max && self.feed < self.committed_end {
            let Some(seg) = self
                .segments
                .iter()
                .position(|s| s.end > self.feed && s.end > s.first)
            else {
                self.feed = self.committed_end;
                break;
            };
            let (seg_first, seg_end) = (self.segments[seg].first, self.segments[seg].end);
            if self.feed < seg_first {
                // A gap (a segment lost at start): skip to what is there.
                self.feed = seg_first;
            }
            let positioned = self
                .reader
                .as_ref()
                .is_some_and(|r| r.segment_first == seg_first && r.next == self.feed);
            if !positioned {
                self.reader = Some(self.position(seg)?);
            }
            let Some(r) = self.reader.as_mut() else {
                break;
            };
            match read_record(&mut r.file, &mut payload) {
                Ok(Read::Record) => {
                    let i = r.next;
                    r.next += 1;
                    self.feed = r.next;
                    match format::decode_payload(&payload) {
                        Some(f) => {
                            out.push((Some(i), f));
                            taken += 1;
                        }
                        None => {
                            // A valid CRC over something that is not a frame: written by
                            // another program, or a bug. Skip it, keep going.
                            self.counters.frames_corrupt += 1;
                            tracing::error!(index = i, "spool record is not a frame, skipped");
                        }
                    }
                }
                Ok(problem) => {
                    let lost = seg_end - r.next;
                    self.counters.frames_corrupt += lost;
                    let path = self.segments[seg].path.display().to_string();
                    tracing::error!(
                        path,
                        index = r.next,
                        frames_lost = lost,
                        ?problem,
                        "spool segment damaged: the rest of it is skipped"
                    );
                    self.feed = seg_end;
                    self.reader = None;
                }
                Err(e) => return Err(io_err("read", &self.segments[seg].path)(e)),
            }
        }
        Ok(())
    }

    /// A reader of segment `seg` positioned at the feed cursor (records before it skipped).
    fn position(&mut self, seg: usize) -> Result<Reader, SpoolError> {
        let s = &self.segments[seg];
        let file = File::open(&s.path).map_err(io_err("open", &s.path))?;
        let mut r = Reader {
            segment_first: s.first,
            next: s.first,
            file: BufReader::with_capacity(64 << 10, file),
        };
        let mut header = [0_u8; HEADER_LEN];
        r.file
            .read_exact(&mut header)
            .map_err(io_err("read", &s.path))?;
        let mut skip = Vec::new();
        while r.next < self.feed {
            match read_record(&mut r.file, &mut skip).map_err(io_err("read", &s.path))? {
                Read::Record => r.next += 1,
                // Damage before the cursor: reading on from here reports it.
                _ => break,
            }
        }
        self.feed = r.next;
        Ok(r)
    }

    /// One group commit and what goes with it: release, append, commit, the mark, and the
    /// frames for the uplink. Errors are counted and logged, never returned: a batch that
    /// cannot be written is handed to the uplink from memory.
    pub fn run_job(&mut self, job: Job) -> JobDone {
        let mut done = JobDone::default();
        if let Err(e) = self.release(job.release_to) {
            self.note_error(&e);
        }
        for f in &job.append {
            self.append(f);
        }
        let unspooled = match self.commit() {
            Ok(()) => Vec::new(),
            Err(e) => {
                self.note_error(&e);
                self.counters.frames_unspooled += job.append.len() as u64;
                job.append
            }
        };
        let sync_due = job.sync_mark
            || match (job.now, self.last_mark_sync) {
                (Some(now), Some(last)) => now.duration_since(last) >= MARK_SYNC_INTERVAL,
                _ => true,
            };
        let mark = if sync_due {
            self.last_mark_sync = job.now.or(self.last_mark_sync);
            self.sync_mark()
        } else {
            self.write_mark()
        };
        if let Err(e) = mark {
            self.note_error(&e);
        }
        if let Err(e) = self.read_feed(job.feed_max, &mut done.feed) {
            self.note_error(&e);
        }
        done.feed.extend(unspooled.into_iter().map(|f| (None, f)));
        done.counters = self.counters();
        done
    }

    fn note_error(&mut self, e: &SpoolError) {
        self.counters.write_errors += 1;
        let n = self.counters.write_errors;
        if n.is_power_of_two() {
            tracing::error!(error = %e, errors_total = n, "spool error (frames go to the uplink from memory)");
        } else {
            tracing::debug!(error = %e, "spool error");
        }
    }
}

/// What [`read_record`] found.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Read {
    /// A whole record with a valid CRC; its payload is in the buffer.
    Record,
    /// The end of the file.
    End,
    /// A record cut short, an implausible length or a CRC that does not match.
    Damaged(&'static str),
}

/// Reads the record at the reader's position; its payload goes into `payload`.
fn read_record(r: &mut impl io::Read, payload: &mut Vec<u8>) -> io::Result<Read> {
    let mut head = [0_u8; RECORD_HEADER_LEN];
    let got = read_full(r, &mut head)?;
    if got == 0 {
        return Ok(Read::End);
    }
    if got < head.len() {
        return Ok(Read::Damaged("truncated header"));
    }
    let mut len = [0_u8; 4];
    len.copy_from_slice(&head[..4]);
    let n = u32::from_le_bytes(len) as usize;
    if n > format::MAX_PAYLOAD {
        return Ok(Read::Damaged("implausible length"));
    }
    payload.clear();
    payload.extend_from_slice(&head);
    payload.resize(RECORD_HEADER_LEN + n, 0);
    if read_full(r, &mut payload[RECORD_HEADER_LEN..])? < n {
        return Ok(Read::Damaged("truncated record"));
    }
    match format::scan_record(payload) {
        Scan::Record(..) => {
            payload.drain(..RECORD_HEADER_LEN);
            Ok(Read::Record)
        }
        _ => Ok(Read::Damaged("bad CRC")),
    }
}

/// Reads until `buf` is full or the file ends; how many bytes were read.
fn read_full(r: &mut impl io::Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut at = 0;
    while at < buf.len() {
        match r.read(&mut buf[at..]) {
            Ok(0) => break,
            Ok(n) => at += n,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(at)
}

#[cfg(test)]
mod tests;
