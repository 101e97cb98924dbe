//! Frame sources: where a gateway's frames come from.
//!
//! Each source is a task that owns its input (a serial port, a UDP socket, a file, a
//! simulator), turns it into [`Frame`]s and hands them to the uplink over a bounded channel
//! (back-pressure: a source that outruns the uplink waits rather than growing a queue). The
//! line-oriented sources share [`LineIngest`]: the sans-IO splitter and parser of
//! [`crate::parse`] plus the counting of what they refuse.

use std::sync::Arc;
use std::sync::atomic::Ordering;

use belfry_proto::Frame;
use tokio::sync::mpsc;

use crate::parse::{Line, LineParser, LineSplitter, ParseError};
use crate::stats::{SourceCounters, Stats};

pub mod replay;
#[cfg(feature = "serial")]
pub mod serial;
pub mod simulate;
pub mod udp;

/// Lines to frames for one stream of bytes, with the counting.
#[derive(Debug)]
pub struct LineIngest {
    splitter: LineSplitter,
    parser: Box<dyn LineParser>,
    stats: Arc<Stats>,
    /// Where the bytes come from, for log messages (a port path, a peer address).
    origin: String,
    /// Lines seen so far (1-based number of the last one), for log messages.
    line_no: u64,
}

impl LineIngest {
    /// A stream read with `parser`.
    #[must_use]
    pub fn new(parser: Box<dyn LineParser>, stats: Arc<Stats>, origin: String) -> Self {
        Self {
            splitter: LineSplitter::new(),
            parser,
            stats,
            origin,
            line_no: 0,
        }
    }

    /// Feeds bytes; the frames of the lines they complete are appended to `out`.
    pub fn feed(&mut self, bytes: &[u8], arrival_t: f64, out: &mut Vec<Frame>) {
        let Self {
            splitter,
            parser,
            stats,
            origin,
            line_no,
        } = self;
        splitter.feed(bytes, |line| {
            *line_no += 1;
            let result = match line {
                Line::Complete(l) => parser.parse(l, arrival_t),
                Line::TooLong(n) => {
                    SourceCounters::add(&stats.source.too_long, 1);
                    Err(ParseError::TooLong(n))
                }
            };
            SourceCounters::add(&stats.source.lines, 1);
            match result {
                Ok(Some(p)) => {
                    if p.stamped {
                        SourceCounters::add(&stats.source.stamped, 1);
                    }
                    SourceCounters::add(&stats.source.frames, 1);
                    out.push(p.frame);
                }
                Ok(None) => {}
                Err(e) => note_malformed(stats, origin, *line_no, &e),
            }
        });
    }

    /// The stream broke: a partial line is forgotten.
    pub fn reset(&mut self) {
        self.splitter.reset();
    }
}

/// Counts a refused line and logs it; the log thins out (1st, 2nd, 4th, 8th, ...) so a
/// babbling device cannot flood it, and the counter always has the full figure.
pub fn note_malformed(stats: &Stats, origin: &str, line: u64, e: &ParseError) {
    let n = stats.source.malformed.fetch_add(1, Ordering::Relaxed) + 1;
    if n.is_power_of_two() {
        tracing::warn!(origin, line, error = %e, reason = e.reason(), malformed_total = n, "line skipped");
    } else {
        tracing::debug!(origin, line, error = %e, reason = e.reason(), "line skipped");
    }
}

/// Sends frames to the uplink in order; `false` when the uplink is gone.
pub async fn forward(tx: &mpsc::Sender<Frame>, frames: &mut Vec<Frame>) -> bool {
    for f in frames.drain(..) {
        if tx.send(f).await.is_err() {
            return false;
        }
    }
    true
}
