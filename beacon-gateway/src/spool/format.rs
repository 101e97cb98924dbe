//! The spool's bytes on disk: segment headers, records and the release mark, without I/O.
//!
//! Everything here turns bytes into values and back and checks them; the file handling is in
//! the parent module. A reader of these bytes trusts nothing: every length is checked before
//! it is used and every record carries a CRC-32 (IEEE, the `crc32fast` crate) over its length
//! and payload, so a record torn by a crash or damaged on the medium is detected, never
//! misread (the odds that damage keeps a CRC-32 valid are 1 in 4 billion per record).
//!
//! ```text
//! segment  = header record*
//! header   = "BFSP" version:u8 (=1) reserved:[u8; 3] first_index:u64le          16 bytes
//! record   = len:u32le crc:u32le payload:[u8; len]         crc = CRC-32(len bytes ++ payload)
//! payload  = one frame in its JSON form (docs/protocol.md), UTF-8, no newline
//! mark     = slot slot                                                           48 bytes
//! slot     = generation:u64le mark:u64le crc:u32le reserved:[u8; 4]   crc = CRC-32(first 16)
//! ```
//!
//! Frames are stored in their JSON form rather than the datagram codec's binary form: the JSON
//! form is the fixed, documented one (`design.md`), carries every field of a [`Frame`]
//! (the optional `gateway` too) and round-trips `f64` exactly; the codec's frame encoder is
//! private to the wire format, which this work must not change. It costs about 110 bytes a
//! frame instead of 23, which the size bound absorbs (`docs/gateway.md`), and a spool can be
//! read with `strings`.

use belfry_proto::Frame;

/// First bytes of every segment file.
pub const MAGIC: [u8; 4] = *b"BFSP";
/// The segment format's version.
pub const VERSION: u8 = 1;
/// Length of a segment header.
pub const HEADER_LEN: usize = 16;
/// Length of a record's header (length and CRC).
pub const RECORD_HEADER_LEN: usize = 8;
/// Longest payload accepted. A frame's JSON form is under 600 bytes even with 64-character
/// ids; a length above this is damage, not data.
pub const MAX_PAYLOAD: usize = 16 * 1024;
/// Length of one slot of the mark file.
pub const SLOT_LEN: usize = 24;

/// A segment header.
#[must_use]
pub fn encode_header(first_index: u64) -> [u8; HEADER_LEN] {
    let mut h = [0_u8; HEADER_LEN];
    h[..4].copy_from_slice(&MAGIC);
    h[4] = VERSION;
    h[8..].copy_from_slice(&first_index.to_le_bytes());
    h
}

/// Why a segment header was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum HeaderError {
    /// Fewer bytes than a header: a file created just before a crash.
    #[error("shorter than a segment header")]
    Short,
    /// Not a Belfry spool segment.
    #[error("bad magic")]
    Magic,
    /// A version this build does not read.
    #[error("segment version {0}, this build reads {VERSION}")]
    Version(u8),
}

/// The first index a segment header names.
///
/// # Errors
/// [`HeaderError`].
pub fn decode_header(bytes: &[u8]) -> Result<u64, HeaderError> {
    let h = bytes.get(..HEADER_LEN).ok_or(HeaderError::Short)?;
    if h[..4] != MAGIC {
        return Err(HeaderError::Magic);
    }
    if h[4] != VERSION {
        return Err(HeaderError::Version(h[4]));
    }
    let mut first = [0_u8; 8];
    first.copy_from_slice(&h[8..]);
    Ok(u64::from_le_bytes(first))
}

fn record_crc(len: [u8; 4], payload: &[u8]) -> u32 {
    let mut c = crc32fast::Hasher::new();
    c.update(&len);
    c.update(payload);
    c.finalize()
}

/// Appends one frame's record to `out`; returns its length in bytes.
pub fn encode_record(frame: &Frame, out: &mut Vec<u8>) -> usize {
    let payload = frame.to_json();
    let len = (payload.len() as u32).to_le_bytes();
    out.extend_from_slice(&len);
    out.extend_from_slice(&record_crc(len, payload.as_bytes()).to_le_bytes());
    out.extend_from_slice(payload.as_bytes());
    RECORD_HEADER_LEN + payload.len()
}

/// What the bytes at the start of `bytes` are.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scan<'a> {
    /// A whole record with a valid CRC: its payload and its length on disk.
    Record(&'a [u8], usize),
    /// Nothing left.
    End,
    /// Fewer bytes than the record header or the length it names: the tail of a write cut
    /// short (or a damaged length).
    Truncated,
    /// A length beyond [`MAX_PAYLOAD`] or a CRC that does not match: damage, or a torn write.
    Corrupt,
}

/// Reads the record at the start of `bytes`.
#[must_use]
pub fn scan_record(bytes: &[u8]) -> Scan<'_> {
    if bytes.is_empty() {
        return Scan::End;
    }
    let Some(head) = bytes.get(..RECORD_HEADER_LEN) else {
        return Scan::Truncated;
    };
    let mut len = [0_u8; 4];
    len.copy_from_slice(&head[..4]);
    let mut crc = [0_u8; 4];
    crc.copy_from_slice(&head[4..]);
    let n = u32::from_le_bytes(len) as usize;
    if n > MAX_PAYLOAD {
        return Scan::Corrupt;
    }
    let Some(payload) = bytes.get(RECORD_HEADER_LEN..RECORD_HEADER_LEN + n) else {
        return Scan::Truncated;
    };
    if record_crc(len, payload) != u32::from_le_bytes(crc) {
        return Scan::Corrupt;
    }
    Scan::Record(payload, RECORD_HEADER_LEN + n)
}

/// The frame a record's payload holds, if it is one.
#[must_use]
pub fn decode_payload(payload: &[u8]) -> Option<Frame> {
    Frame::from_json(std::str::from_utf8(payload).ok()?).ok()
}

/// One slot of the mark file: `generation` orders the writes (the valid slot with the greater
/// one wins), `mark` is the release mark.
#[must_use]
pub fn encode_slot(generation: u64, mark: u64) -> [u8; SLOT_LEN] {
    let mut s = [0_u8; SLOT_LEN];
    s[..8].copy_from_slice(&generation.to_le_bytes());
    s[8..16].copy_from_slice(&mark.to_le_bytes());
    let crc = crc32fast::hash(&s[..16]);
    s[16..20].copy_from_slice(&crc.to_le_bytes());
    s
}

/// A slot's `(generation, mark)`, if its CRC holds.
#[must_use]
pub fn decode_slot(bytes: &[u8]) -> Option<(u64, u64)> {
    let s = bytes.get(..SLOT_LEN)?;
    let mut crc = [0_u8; 4];
    crc.copy_from_slice(&s[16..20]);
    if crc32fast::hash(&s[..16]) != u32::from_le_bytes(crc) {
        return None;
    }
    let mut g = [0_u8; 8];
    g.copy_from_slice(&s[..8]);
    let mut m = [0_u8; 8];
    m.copy_from_slice(&s[8..16]);
    Some((u64::from_le_bytes(g), u64::from_le_bytes(m)))
}

/// The mark file's current `(generation, mark)`: the valid slot with the greater generation.
/// Writes alternate between the two slots, so a write torn by a crash leaves the other,
/// one step older, intact.
#[must_use]
pub fn decode_mark(bytes: &[u8]) -> Option<(u64, u64)> {
    let a = decode_slot(bytes);
    let b = bytes.get(SLOT_LEN..).and_then(decode_slot);
    match (a, b) {
        (Some(a), Some(b)) => Some(if b.0 > a.0 { b } else { a }),
        (a, b) => a.or(b),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use belfry_proto::Body;

    fn frame(i: u64) -> Frame {
        Frame {
            t: 1_767_225_600.0 + i as f64 / 3.0,
            tag: "R1".parse().unwrap(),
            gateway: None,
            body: Body::Range {
                anchor: "A1".parse().unwrap(),
                distance_m: 1.0 + i as f64 / 7.0,
            },
        }
    }

    #[test]
    fn records_round_trip_and_every_cut_or_flip_is_detected() {
        let mut bytes = Vec::new();
        let n = encode_record(&frame(1), &mut bytes);
        assert_eq!(n, bytes.len());
        let Scan::Record(p, len) = scan_record(&bytes) else {
            panic!("a whole record")
        };
        assert_eq!(len, n);
        assert_eq!(decode_payload(p), Some(frame(1)));
        for cut in 1..n {
            assert_eq!(scan_record(&bytes[..cut]), Scan::Truncated, "cut at {cut}");
        }
        assert_eq!(scan_record(&[]), Scan::End);
        for i in 0..n {
            let mut bad = bytes.clone();
            bad[i] ^= 0x20;
            let s = scan_record(&bad);
            assert!(
                matches!(s, Scan::Corrupt | Scan::Truncated),
                "flip at {i}: {s:?}"
            );
        }
        let mut huge = bytes.clone();
        huge[..4].copy_from_slice(&(MAX_PAYLOAD as u32 + 1).to_le_bytes());
        assert_eq!(scan_record(&huge), Scan::Corrupt);
    }

    #[test]
    fn headers_and_marks_round_trip_and_a_torn_slot_falls_back() {
        assert_eq!(decode_header(&encode_header(42)), Ok(42));
        assert_eq!(decode_header(&[0; 3]), Err(HeaderError::Short));
        let mut h = encode_header(42);
        h[0] = b'X';
        assert_eq!(decode_header(&h), Err(HeaderError::Magic));
        let mut h = encode_header(42);
        h[4] = 9;
        assert_eq!(decode_header(&h), Err(HeaderError::Version(9)));

        let mut file = [0_u8; 2 * SLOT_LEN];
        assert_eq!(decode_mark(&file), None);
        file[..SLOT_LEN].copy_from_slice(&encode_slot(2, 500));
        assert_eq!(decode_mark(&file), Some((2, 500)));
        file[SLOT_LEN..].copy_from_slice(&encode_slot(3, 700));
        assert_eq!(decode_mark(&file), Some((3, 700)));
        // The newer slot torn: the older one stands.
        file[SLOT_LEN + 9] ^= 1;
        assert_eq!(decode_mark(&file), Some((2, 500)));
        assert_eq!(decode_mark(&file[..10]), None);
    }
}
