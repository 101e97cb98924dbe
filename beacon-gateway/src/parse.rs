//! Hardware lines to frames: the sans-IO half of every line-oriented source.
//!
//! This module owns two things, both pure (no I/O, no clock: the arrival time is an
//! argument), so they are unit-tested byte for byte and fuzzed:
//!
//! - [`LineSplitter`] cuts a byte stream (a serial port delivers arbitrary chunks) into lines,
//!   accepting `\n` and `\r\n`, and bounds the memory a line may take: a line longer than
//!   [`MAX_LINE_BYTES`] (a babbling device, a wrong baud rate that never yields a newline) is
//!   discarded up to its newline and reported once, not accumulated.
//! - [`LineParser`] turns one line into a [`Frame`]. [`JsonLines`] is the format of
//!   `docs/protocol.md` ("Serial and debug line format"): the design's JSON form of a frame.
//!   Vendor formats are further implementations of the same trait.
//!
//! Timestamps: a line with `t` keeps the hardware's time; a line without one is stamped with
//! the arrival time the caller passes (the gateway clock) and reported as stamped, so the
//! source can count it. Nothing is stamped silently.

use belfry_proto::Frame;
use belfry_proto::frame::FieldError;

/// Longest line accepted, in bytes. The longest valid frame in the JSON form is well under
/// 1 KiB; 4 KiB leaves room for unknown fields (RSSI, diagnostics) some hardware adds.
pub const MAX_LINE_BYTES: usize = 4096;

/// One frame read from a line.
#[derive(Debug, Clone, PartialEq)]
pub struct Parsed {
    /// The frame.
    pub frame: Frame,
    /// Whether its `t` is the arrival time (the line had none).
    pub stamped: bool,
}

/// Why a line is not a frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    /// The line is not UTF-8.
    #[error("not UTF-8 text")]
    NotUtf8,
    /// The line is longer than [`MAX_LINE_BYTES`].
    #[error("line of {0} bytes is longer than {MAX_LINE_BYTES}")]
    TooLong(usize),
    /// The line is text but not a valid frame.
    #[error(transparent)]
    Frame(#[from] FieldError),
}

impl ParseError {
    /// A short label for counters and logs.
    #[must_use]
    pub fn reason(&self) -> &'static str {
        match self {
            Self::NotUtf8 => "not_utf8",
            Self::TooLong(_) => "too_long",
            Self::Frame(_) => "bad_frame",
        }
    }
}

/// A hardware line format.
pub trait LineParser: Send + std::fmt::Debug {
    /// Parses one line (without its line ending). `Ok(None)`: nothing to forward (a blank
    /// line, a comment, a status line of the hardware).
    ///
    /// # Errors
    /// [`ParseError`] when the line is meant as a frame but is not a valid one.
    fn parse(&mut self, line: &[u8], arrival_t: f64) -> Result<Option<Parsed>, ParseError>;
}

/// The JSON form of frames, one object per line (`design.md`). Blank lines and lines
/// starting with `#` (a debug console's comments) are skipped.
#[derive(Debug, Default, Clone, Copy)]
pub struct JsonLines;

impl LineParser for JsonLines {
    fn parse(&mut self, line: &[u8], arrival_t: f64) -> Result<Option<Parsed>, ParseError> {
        let text = std::str::from_utf8(line).map_err(|_| ParseError::NotUtf8)?;
        let text = text.trim();
        if text.is_empty() || text.starts_with('#') {
            return Ok(None);
        }
        let (frame, stamped) = Frame::from_json_or_stamp(text, arrival_t)?;
        Ok(Some(Parsed { frame, stamped }))
    }
}

/// One piece of output of a [`LineSplitter`].
#[derive(Debug, PartialEq, Eq)]
pub enum Line<'a> {
    /// A complete line, without its `\n` or `\r\n`.
    Complete(&'a [u8]),
    /// A line that exceeded [`MAX_LINE_BYTES`] and was discarded; the number of bytes lost.
    TooLong(usize),
}

/// Cuts a byte stream into lines with bounded memory.
#[derive(Debug, Default)]
pub struct LineSplitter {
    buf: Vec<u8>,
    /// Bytes of an overlong line discarded so far; `Some` while skipping to its newline.
    discarding: Option<usize>,
}

impl LineSplitter {
    /// A splitter with nothing buffered.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Feeds a chunk and calls `out` for each line it completes, in order.
    pub fn feed(&mut self, mut bytes: &[u8], mut out: impl FnMut(Line<'_>)) {
        while !bytes.is_empty() {
            let newline = bytes.iter().position(|&b| b == b'\n');
            let (chunk, rest, ends) = match newline {
                Some(i) => (&bytes[..i], &bytes[i + 1..], true),
                None => (bytes, &[][..], false),
            };
            bytes = rest;
            if let Some(lost) = &mut self.discarding {
                *lost += chunk.len() + usize::from(ends);
                if ends {
                    out(Line::TooLong(*lost));
                    self.discarding = None;
                }
                continue;
            }
            if self.buf.len() + chunk.len() > MAX_LINE_BYTES {
                let lost = self.buf.len() + chunk.len() + usize::from(ends);
                self.buf.clear();
                if ends {
                    out(Line::TooLong(lost));
                } else {
                    self.discarding = Some(lost);
                }
                continue;
            }
            if !ends {
                self.buf.extend_from_slice(chunk);
                continue;
            }
            if self.buf.is_empty() {
                out(Line::Complete(strip_cr(chunk)));
            } else {
                self.buf.extend_from_slice(chunk);
                out(Line::Complete(strip_cr(&self.buf)));
                self.buf.clear();
            }
        }
    }

    /// Forgets a partial line: the stream broke (a port closed mid-line), and the next bytes
    /// belong to a new line.
    pub fn reset(&mut self) {
        self.buf.clear();
        self.discarding = None;
    }

    /// Bytes of an incomplete line held.
    #[must_use]
    pub fn pending(&self) -> usize {
        self.buf.len()
    }
}

fn strip_cr(line: &[u8]) -> &[u8] {
    line.strip_suffix(b"\r").unwrap_or(line)
}

#[cfg(test)]
mod tests {
    use super::*;
    use belfry_proto::codec::DatagramBuilder;
    use proptest::prelude::*;

    proptest! {
        // What the fuzz target `lines` checks, on every CI run: arbitrary bytes in arbitrary
        // chunks never panic, lines fit the bound, and the parser and the encoder agree.
        #[test]
        fn arbitrary_bytes_in_arbitrary_chunks(
            bytes in prop::collection::vec(any::<u8>(), 0..6000),
            chunk in 1usize..300,
        ) {
            let mut splitter = LineSplitter::new();
            let mut parser = JsonLines;
            let mut failures = Vec::new();
            for piece in bytes.chunks(chunk) {
                splitter.feed(piece, |line| {
                    if let Line::Complete(l) = line {
                        if l.len() > MAX_LINE_BYTES {
                            failures.push("line over the bound");
                        }
                        if let Ok(Some(p)) = parser.parse(l, 1_800_000_000.0) {
                            let mut b = DatagramBuilder::new("G1".parse().unwrap(), 1);
                            if b.try_push(&p.frame).is_err() {
                                failures.push("encoder refused a parsed frame");
                            }
                        }
                    }
                });
            }
            prop_assert!(failures.is_empty(), "{:?}", failures);
        }

        // Valid frames, split anywhere and mixed with noise lines, all come out, in order.
        #[test]
        fn valid_frames_survive_any_chunking(
            ds in prop::collection::vec(0.0..100.0f64, 1..40),
            chunk in 1usize..200,
        ) {
            let mut text = String::new();
            for (i, d) in ds.iter().enumerate() {
                text.push_str(&format!(
                    "{{\"type\":\"range\",\"t\":{},\"tag\":\"R1\",\"anchor\":\"A1\",\"distance_m\":{d}}}\r\n",
                    1_700_000_000.0 + i as f64
                ));
                if i % 3 == 0 {
                    text.push_str("noise {\n");
                }
            }
            let mut splitter = LineSplitter::new();
            let mut parser = JsonLines;
            let mut got = Vec::new();
            for piece in text.as_bytes().chunks(chunk) {
                splitter.feed(piece, |line| {
                    if let Line::Complete(l) = line
                        && let Ok(Some(p)) = parser.parse(l, 0.0)
                    {
                        got.push(p.frame);
                    }
                });
            }
            prop_assert_eq!(got.len(), ds.len());
            for (f, d) in got.iter().zip(&ds) {
                let same = matches!(f.body, belfry_proto::Body::Range { distance_m, .. } if distance_m == *d);
                prop_assert!(same, "{:?} vs {}", f, d);
            }
        }
    }

    fn split_all(chunks: &[&[u8]]) -> Vec<Result<String, usize>> {
        let mut s = LineSplitter::new();
        let mut out = Vec::new();
        for c in chunks {
            s.feed(c, |l| {
                out.push(match l {
                    Line::Complete(b) => Ok(String::from_utf8_lossy(b).into_owned()),
                    Line::TooLong(n) => Err(n),
                });
            });
        }
        out
    }

    #[test]
    fn lines_are_reassembled_across_chunks_and_crlf_is_accepted() {
        let got = split_all(&[b"ab", b"c\r\nde", b"f\n\n", b"g"]);
        assert_eq!(
            got,
            vec![Ok("abc".to_string()), Ok("def".into()), Ok(String::new())]
        );
    }

    #[test]
    fn every_split_of_a_stream_gives_the_same_lines() {
        let text = b"{\"a\":1}\r\nxyz\n\nlast line\n";
        let whole = split_all(&[text]);
        for cut in 0..text.len() {
            for cut2 in cut..text.len() {
                let parts = [&text[..cut], &text[cut..cut2], &text[cut2..]];
                assert_eq!(split_all(&parts), whole, "cuts at {cut}, {cut2}");
            }
        }
    }

    #[test]
    fn an_overlong_line_is_dropped_once_and_the_next_line_survives() {
        let long = vec![b'x'; MAX_LINE_BYTES + 10];
        // Fed in pieces, so the splitter must stop buffering before the newline arrives.
        let got = split_all(&[&long[..3000], &long[3000..], b"\nok\n"]);
        assert_eq!(got, vec![Err(MAX_LINE_BYTES + 11), Ok("ok".to_string())]);
        // Exactly the limit is fine.
        let max = vec![b'y'; MAX_LINE_BYTES];
        let got = split_all(&[&max, b"\n"]);
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].as_ref().map(String::len), Ok(MAX_LINE_BYTES));
    }

    #[test]
    fn reset_forgets_a_partial_line() {
        let mut s = LineSplitter::new();
        let mut n = 0;
        s.feed(b"{\"type\":\"ra", |_| n += 1);
        assert_eq!(s.pending(), 11);
        s.reset();
        let mut lines = Vec::new();
        s.feed(b"ok\n", |l| {
            if let Line::Complete(b) = l {
                lines.push(b.to_vec());
            }
        });
        assert_eq!((n, lines), (0, vec![b"ok".to_vec()]));
    }

    #[test]
    fn json_lines_keep_hardware_time_and_stamp_only_frames_without_it() {
        let mut p = JsonLines;
        let with_t =
            br#"{"type":"range","t":1700000000.5,"tag":"R1","anchor":"A1","distance_m":3.21}"#;
        let got = p.parse(with_t, 1_800_000_000.0).unwrap().unwrap();
        assert!(!got.stamped);
        assert_eq!(got.frame.t, 1_700_000_000.5);
        let without = br#" {"type":"toa","tag":"M1","anchor":"U1","tof_s":0.00812} "#;
        let got = p.parse(without, 1_800_000_000.0).unwrap().unwrap();
        assert!(got.stamped);
        assert_eq!(got.frame.t, 1_800_000_000.0);
        assert_eq!(p.parse(b"", 1.0), Ok(None));
        assert_eq!(p.parse(b"  # boot v1.2", 1.0), Ok(None));
    }

    #[test]
    fn bad_lines_say_what_is_wrong() {
        let mut p = JsonLines;
        assert_eq!(p.parse(b"\xff\xfe", 1.0), Err(ParseError::NotUtf8));
        let e = p
            .parse(
                br#"{"type":"range","t":1,"tag":"R1","anchor":"A1"}"#,
                1_700_000_000.0,
            )
            .unwrap_err();
        assert_eq!(e, ParseError::Frame(FieldError::Missing("distance_m")));
        assert_eq!(e.reason(), "bad_frame");
        assert!(p.parse(b"garbage", 1.0).is_err());
    }
}
