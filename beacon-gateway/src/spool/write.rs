//! Appending to the spool: the group commit's write and sync, and making room by evicting the
//! oldest segments when the bound would be crossed (the module doc of [`super`] says why).

use std::fs::{self, OpenOptions};
use std::io::Write;
use std::time::Instant;

use belfry_proto::Frame;

use super::format::{self, HEADER_LEN};
use super::{Segment, Spool, SpoolError, io_err, segment_name, sync_dir};

impl Spool {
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

    pub(super) fn write_pending(&mut self) -> Result<(), SpoolError> {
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
    pub(super) fn evict_for(&mut self, incoming: u64) {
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

    pub(super) fn remove_segment(&mut self, s: &Segment) {
        self.total_bytes -= s.bytes;
        if let Err(e) = fs::remove_file(&s.path) {
            self.counters.write_errors += 1;
            tracing::warn!(path = %s.path.display(), error = %e, "spool: cannot delete a segment");
        }
    }

    /// Deletes the closed segments entirely below the mark.
    pub(super) fn delete_released(&mut self) {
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
}
