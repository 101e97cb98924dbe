//! The binary `extra` value of a `positions` row (format 0x01, laid out in
//! `migrations/0004_compact_positions.sql`): an estimate's rarely present fields (velocity,
//! scale factor, snapshot) and its ranges. This file owns the format: [`encode_extra`] and
//! [`decode_extra`], which reads what the file holds as untrusted bytes (a corrupt or foreign
//! value is an error, never a panic) and accepts only what [`encode_extra`] writes, so that a
//! value decodes to one thing and encodes back to the same bytes.

use belfry_proto::AnchorId;
use belfry_proto::api::{Fate, RangeReport};
use belfry_proto::ids::MAX_ID_LEN;

/// The first byte of an `extra` value: its format. A reader refuses formats it does not know
/// instead of guessing, so a later layout can be told apart.
const EXTRA_FORMAT: u8 = 0x01;
const FLAG_VELOCITY: u8 = 0x01;
const FLAG_SCALE: u8 = 0x02;
const FLAG_SNAPSHOT: u8 = 0x04;
const RANGE_FATE_MASK: u8 = 0x03;
const RANGE_USED_SEPARATE: u8 = 0x04;
const RANGE_NLOS: u8 = 0x08;

/// The fewest bytes a range takes: id length, a one-byte id, flags, `measured_m`.
const MIN_RANGE_BYTES: usize = 1 + 1 + 1 + 8;

/// The longest varint of a u64 (LEB128, 7 bits a byte).
const MAX_VARINT_BYTES: usize = 10;

// The anchor id's length is one byte.
const _: () = assert!(MAX_ID_LEN <= u8::MAX as usize);

/// The fields of an estimate that `extra` holds, decoded.
#[derive(Debug, Default, PartialEq)]
pub(super) struct Extra {
    /// Velocity (constant-velocity model), m/s.
    pub(super) velocity: Option<[f64; 3]>,
    /// The CSS scale factor applied this epoch.
    pub(super) scale_factor: Option<f64>,
    /// Whether the estimate was a (re-)acquisition from a snapshot fix.
    pub(super) snapshot: bool,
    /// The epoch's ranges.
    pub(super) ranges: Vec<RangeReport>,
}

/// The binary `extra` value of an estimate's fields, or `None` (SQL NULL: no bytes but the
/// column's header byte) when it has none of them, the common case without ranges. Every
/// number is kept bit for bit (NaN payloads, -0.0); what of an estimate is stored at all is
/// `positions::extra_of`'s choice.
///
/// `used_m` is written only when it differs bit for bit from `measured_m` (a range that was
/// used as measured, as every range of a UWB or ultrasonic anchor without scale correction
/// is): 8 bytes saved on most ranges.
pub(super) fn encode_extra(
    velocity: Option<[f64; 3]>,
    scale_factor: Option<f64>,
    snapshot: bool,
    ranges: &[RangeReport],
) -> Option<Vec<u8>> {
    if velocity.is_none() && scale_factor.is_none() && !snapshot && ranges.is_empty() {
        return None;
    }
    let mut out = Vec::with_capacity(2 + 32 + 2 + ranges.len() * 20);
    out.push(EXTRA_FORMAT);
    let mut flags = 0;
    if velocity.is_some() {
        flags |= FLAG_VELOCITY;
    }
    if scale_factor.is_some() {
        flags |= FLAG_SCALE;
    }
    if snapshot {
        flags |= FLAG_SNAPSHOT;
    }
    out.push(flags);
    for v in velocity.iter().flatten().chain(scale_factor.iter()) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    put_varint(&mut out, ranges.len() as u64);
    for r in ranges {
        let id = r.anchor.as_str().as_bytes();
        // An `AnchorId` is 1 to MAX_ID_LEN bytes (checked above to fit a byte).
        out.push(id.len() as u8);
        out.extend_from_slice(id);
        let separate = r.used_m.to_bits() != r.measured_m.to_bits();
        let mut flags = fate_code(r.fate);
        if separate {
            flags |= RANGE_USED_SEPARATE;
        }
        if r.nlos_probability.is_some() {
            flags |= RANGE_NLOS;
        }
        out.push(flags);
        out.extend_from_slice(&r.measured_m.to_le_bytes());
        if separate {
            out.extend_from_slice(&r.used_m.to_le_bytes());
        }
        if let Some(p) = r.nlos_probability {
            out.extend_from_slice(&p.to_le_bytes());
        }
    }
    Some(out)
}

fn fate_code(f: Fate) -> u8 {
    match f {
        Fate::Used => 0,
        Fate::ReplacedNlos => 1,
        Fate::Gated => 2,
    }
}

/// LEB128: 7 bits a byte, low first, the high bit set on every byte but the last.
fn put_varint(out: &mut Vec<u8>, mut v: u64) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

/// Why an `extra` value does not decode.
#[derive(Debug, thiserror::Error, PartialEq)]
pub(super) enum ExtraError {
    /// No bytes at all (NULL is how "nothing" is stored).
    #[error("empty")]
    Empty,
    /// A format byte this server does not know.
    #[error("unknown format {0:#04x}")]
    Format(u8),
    /// A flag bit this format does not define.
    #[error("unknown flags {0:#04x}")]
    Flags(u8),
    /// The value ends inside a field that starts at this byte.
    #[error("truncated at byte {0}")]
    Truncated(usize),
    /// The range count is not a minimal varint of at most 10 bytes, or larger than the bytes
    /// left could hold.
    #[error("invalid range count at byte {0}")]
    Count(usize),
    /// An anchor id that is not one (empty, too long, outside the id alphabet).
    #[error("invalid anchor id: {0:?}")]
    Anchor(String),
    /// Fate code 3.
    #[error("unknown fate {0}")]
    Fate(u8),
    /// A `used_m` written separately that is bit for bit `measured_m` (never written so).
    #[error("used_m at byte {0} repeats measured_m")]
    UsedRepeated(usize),
    /// A value with none of the fields (never written: that is NULL).
    #[error("a value with no fields")]
    Nothing,
    /// Bytes after the last range.
    #[error("{0} trailing bytes")]
    Trailing(usize),
}

/// A bounded reader over an `extra` value: every length is checked before it is used, and a
/// short or malformed value is an error, never a panic.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], ExtraError> {
        let start = self.at;
        let end = start.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or(ExtraError::Truncated(start))?;
        self.at = end;
        Ok(&self.bytes[start..end])
    }

    fn u8(&mut self) -> Result<u8, ExtraError> {
        let [b] = self.array::<1>()?;
        Ok(b)
    }

    fn f64(&mut self) -> Result<f64, ExtraError> {
        Ok(f64::from_le_bytes(self.array::<8>()?))
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], ExtraError> {
        let start = self.at;
        let s = self.take(N)?;
        s.try_into().map_err(|_| ExtraError::Truncated(start))
    }

    fn left(&self) -> usize {
        self.bytes.len() - self.at
    }

    /// A minimal LEB128 varint of at most [`MAX_VARINT_BYTES`] bytes (what `put_varint`
    /// writes): no trailing zero byte, no bits beyond 64.
    fn varint(&mut self) -> Result<u64, ExtraError> {
        let start = self.at;
        let mut v = 0u64;
        for i in 0..MAX_VARINT_BYTES {
            let b = self.u8()?;
            let payload = u64::from(b & 0x7f);
            let shift = 7 * i as u32;
            // The tenth byte holds bit 63 only.
            if i == MAX_VARINT_BYTES - 1 && payload > 1 {
                return Err(ExtraError::Count(start));
            }
            v |= payload << shift;
            if b & 0x80 == 0 {
                if i > 0 && payload == 0 {
                    return Err(ExtraError::Count(start));
                }
                return Ok(v);
            }
        }
        Err(ExtraError::Count(start))
    }
}

/// Decodes an `extra` value of format 0x01 (see [`encode_extra`]). Accepts exactly the values
/// [`encode_extra`] writes: for every `bytes` it accepts, encoding the result gives `bytes`.
///
/// # Errors
/// [`ExtraError`] naming the first thing wrong: a short value, an unknown format, flag or
/// fate, an invalid anchor id, a range count beyond what the bytes hold, trailing bytes.
pub(super) fn decode_extra(bytes: &[u8]) -> Result<Extra, ExtraError> {
    let mut r = Reader { bytes, at: 0 };
    let format = r.u8().map_err(|_| ExtraError::Empty)?;
    if format != EXTRA_FORMAT {
        return Err(ExtraError::Format(format));
    }
    let flags = r.u8()?;
    if flags & !(FLAG_VELOCITY | FLAG_SCALE | FLAG_SNAPSHOT) != 0 {
        return Err(ExtraError::Flags(flags));
    }
    let velocity = if flags & FLAG_VELOCITY != 0 {
        Some([r.f64()?, r.f64()?, r.f64()?])
    } else {
        None
    };
    let scale_factor = if flags & FLAG_SCALE != 0 {
        Some(r.f64()?)
    } else {
        None
    };
    let count_at = r.at;
    let n = r.varint()?;
    // A count larger than what is left could hold is corrupt, and must not become a huge
    // allocation.
    if n > (r.left() / MIN_RANGE_BYTES) as u64 {
        return Err(ExtraError::Count(count_at));
    }
    let mut ranges = Vec::with_capacity(n as usize);
    for _ in 0..n {
        let len = usize::from(r.u8()?);
        let id = r.take(len)?;
        let anchor = std::str::from_utf8(id)
            .ok()
            .and_then(|s| AnchorId::new(s).ok())
            .ok_or_else(|| ExtraError::Anchor(String::from_utf8_lossy(id).into_owned()))?;
        let range_flags = r.u8()?;
        if range_flags & !(RANGE_FATE_MASK | RANGE_USED_SEPARATE | RANGE_NLOS) != 0 {
            return Err(ExtraError::Flags(range_flags));
        }
        let fate = match range_flags & RANGE_FATE_MASK {
            0 => Fate::Used,
            1 => Fate::ReplacedNlos,
            2 => Fate::Gated,
            other => return Err(ExtraError::Fate(other)),
        };
        let measured_m = r.f64()?;
        let used_m = if range_flags & RANGE_USED_SEPARATE != 0 {
            let at = r.at;
            let used = r.f64()?;
            if used.to_bits() == measured_m.to_bits() {
                return Err(ExtraError::UsedRepeated(at));
            }
            used
        } else {
            measured_m
        };
        let nlos_probability = if range_flags & RANGE_NLOS != 0 {
            Some(r.f64()?)
        } else {
            None
        };
        ranges.push(RangeReport {
            anchor,
            measured_m,
            used_m,
            fate,
            nlos_probability,
        });
    }
    if r.left() != 0 {
        return Err(ExtraError::Trailing(r.left()));
    }
    if flags == 0 && ranges.is_empty() {
        return Err(ExtraError::Nothing);
    }
    Ok(Extra {
        velocity,
        scale_factor,
        snapshot: flags & FLAG_SNAPSHOT != 0,
        ranges,
    })
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    fn encode(e: &Extra) -> Option<Vec<u8>> {
        encode_extra(e.velocity, e.scale_factor, e.snapshot, &e.ranges)
    }

    /// Bit patterns, so that NaN payloads and -0.0 are compared exactly.
    fn bits(e: &Extra) -> impl PartialEq + std::fmt::Debug {
        (
            e.velocity.map(|v| v.map(f64::to_bits)),
            e.scale_factor.map(f64::to_bits),
            e.snapshot,
            e.ranges
                .iter()
                .map(|r| {
                    (
                        r.anchor.to_string(),
                        r.measured_m.to_bits(),
                        r.used_m.to_bits(),
                        r.fate,
                        r.nlos_probability.map(f64::to_bits),
                    )
                })
                .collect::<Vec<_>>(),
        )
    }

    /// Any f64, the odd ones often: every bit pattern, NaNs with payloads, ±0, ±inf.
    fn any_f64() -> impl Strategy<Value = f64> {
        prop_oneof![
            any::<u64>().prop_map(f64::from_bits),
            Just(f64::NAN),
            Just(-f64::NAN),
            Just(0.0),
            Just(-0.0),
            Just(f64::INFINITY),
            Just(f64::NEG_INFINITY),
            0.0..40.0f64,
        ]
    }

    fn any_range() -> impl Strategy<Value = RangeReport> {
        (
            "[A-Za-z0-9._:-]{1,64}",
            any_f64(),
            prop_oneof![Just(None), any_f64().prop_map(Some)],
            0..3u8,
            prop_oneof![Just(None), any_f64().prop_map(Some)],
        )
            .prop_map(
                |(id, measured_m, used_m, fate, nlos_probability)| RangeReport {
                    anchor: AnchorId::new(&id).unwrap(),
                    measured_m,
                    // Mostly used as measured, as in the store.
                    used_m: used_m.unwrap_or(measured_m),
                    fate: [Fate::Used, Fate::ReplacedNlos, Fate::Gated][usize::from(fate)],
                    nlos_probability,
                },
            )
    }

    fn any_extra() -> impl Strategy<Value = Extra> {
        (
            prop_oneof![Just(None), [any_f64(), any_f64(), any_f64()].prop_map(Some)],
            prop_oneof![Just(None), any_f64().prop_map(Some)],
            any::<bool>(),
            proptest::collection::vec(any_range(), 0..12),
        )
            .prop_map(|(velocity, scale_factor, snapshot, ranges)| Extra {
                velocity,
                scale_factor,
                snapshot,
                ranges,
            })
    }

    proptest! {
        /// Every value round-trips bit for bit; no proper prefix of it decodes, and neither
        /// does it with a byte appended (truncated and over-long rows are told apart).
        #[test]
        fn encode_decode_is_the_identity(e in any_extra()) {
            match encode(&e) {
                None => prop_assert!(e == Extra::default()),
                Some(bytes) => {
                    let d = decode_extra(&bytes).unwrap();
                    prop_assert_eq!(bits(&d), bits(&e));
                    for cut in 0..bytes.len() {
                        prop_assert!(decode_extra(&bytes[..cut]).is_err(), "prefix {}", cut);
                    }
                    let mut longer = bytes.clone();
                    longer.push(0);
                    prop_assert!(decode_extra(&longer).is_err());
                }
            }
        }

        /// Random bytes, and valid values with random bytes changed: never a panic, and
        /// whatever does decode encodes back to exactly the bytes it came from.
        #[test]
        fn corrupt_values_are_errors_never_panics(
            raw in proptest::collection::vec(any::<u8>(), 0..300),
            e in any_extra(),
            edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
        ) {
            let mut corrupted = encode(&e).unwrap_or_else(|| vec![EXTRA_FORMAT]);
            for (at, byte) in edits {
                let i = at % corrupted.len();
                corrupted[i] = byte;
            }
            // A valid format byte in front, so that the fuzzing gets past the first check.
            let mut formatted = raw.clone();
            formatted.insert(0, EXTRA_FORMAT);
            for bytes in [raw, formatted, corrupted] {
                if let Ok(d) = decode_extra(&bytes) {
                    prop_assert_eq!(encode(&d), Some(bytes));
                }
            }
        }
    }

    #[test]
    fn malformed_values_name_what_is_wrong() {
        let e = Extra {
            velocity: Some([1.0, 2.0, 3.0]),
            scale_factor: None,
            snapshot: false,
            ranges: vec![RangeReport {
                anchor: AnchorId::new("A1").unwrap(),
                measured_m: 3.0,
                used_m: 3.5,
                fate: Fate::Gated,
                nlos_probability: None,
            }],
        };
        let ok = encode(&e).unwrap();
        assert_eq!(decode_extra(&[]), Err(ExtraError::Empty));
        assert_eq!(decode_extra(&[0x02]), Err(ExtraError::Format(0x02)));
        assert_eq!(decode_extra(&[0x01, 0x80]), Err(ExtraError::Flags(0x80)));
        assert_eq!(decode_extra(&ok[..10]), Err(ExtraError::Truncated(10)));
        assert_eq!(decode_extra(&[0x01, 0x00, 0x00]), Err(ExtraError::Nothing));
        // A count beyond the value's length is refused before any allocation, and so are
        // counts that are not minimal or longer than a u64.
        let huge = [0x01, 0x00, 0xff, 0xff, 0xff, 0xff, 0x0f];
        assert_eq!(decode_extra(&huge), Err(ExtraError::Count(2)));
        assert_eq!(
            decode_extra(&[0x01, 0x04, 0x80, 0x00]),
            Err(ExtraError::Count(2))
        );
        let mut long = vec![0x01, 0x04];
        long.extend([0xff; 9]);
        long.push(0x02);
        assert_eq!(decode_extra(&long), Err(ExtraError::Count(2)));
        // The count at 26, the range: id length at 27, "A1" at 28..30, flags at 30,
        // measured_m at 31..39, used_m at 39..47.
        let mut bad = ok.clone();
        bad[28] = b' ';
        assert_eq!(decode_extra(&bad), Err(ExtraError::Anchor(" 1".into())));
        let mut bad = ok.clone();
        bad[30] |= 0x03;
        assert_eq!(decode_extra(&bad), Err(ExtraError::Fate(3)));
        let mut bad = ok.clone();
        bad[39..47].copy_from_slice(&3.0f64.to_le_bytes());
        assert_eq!(decode_extra(&bad), Err(ExtraError::UsedRepeated(39)));
        let mut bad = ok.clone();
        bad.extend([0, 0]);
        assert_eq!(decode_extra(&bad), Err(ExtraError::Trailing(2)));
        let mut bad = ok;
        bad[27] = 0;
        assert_eq!(
            decode_extra(&bad),
            Err(ExtraError::Anchor(String::new())),
            "a zero-length id"
        );
    }
}
