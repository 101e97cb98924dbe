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

mod feed;
pub mod format;
use feed::Reader;
mod mark;
mod write;

use std::collections::VecDeque;
use std::fs::{self, File, OpenOptions};
use std::io::{self, Read as _};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use belfry_proto::Frame;
use serde::Serialize;

use format::{HEADER_LEN, Scan};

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

#[cfg(test)]
mod tests;
