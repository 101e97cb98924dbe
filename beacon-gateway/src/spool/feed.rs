//! Reading the spool for the uplink: from the feed cursor on, segment by segment; a damaged
//! record ends its segment (counted), reading goes on with the next.

use std::fs::File;
use std::io::{self, BufReader, Read as _};

use belfry_proto::Frame;

use super::format::{self, HEADER_LEN, RECORD_HEADER_LEN, Scan};
use super::{Spool, SpoolError, io_err};

/// A sequential reader of one segment, positioned before record `next`.
#[derive(Debug)]
pub(super) struct Reader {
    pub(super) segment_first: u64,
    next: u64,
    file: BufReader<File>,
}

impl Spool {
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
    pub(super) fn position(&mut self, seg: usize) -> Result<Reader, SpoolError> {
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
