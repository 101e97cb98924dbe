//! The binary datagram format between beacon gateways and the server.
//!
//! This module owns the bytes on the UDP link, specified byte for byte in `docs/protocol.md`:
//! the *data* datagram (gateway -> server: header, a batch of frames, an HMAC-SHA256 trailer),
//! the *ack* datagram (server -> gateway: cumulative and selective acknowledgement, also
//! authenticated), the keys ([`GatewayKey`]), the gateway-side packer ([`DatagramBuilder`]) and
//! the server-side sequence bookkeeping ([`ReceiveWindow`]). It does no I/O and reads no clock:
//! the server's ingest task and the gateway's uplink drive it.
//!
//! Decoding follows rustls' `codec.rs`: a borrowed [`Reader`] whose every read checks the
//! length first, a check that nothing trails, and errors instead of panics. Anything that comes
//! off the wire is checked in this order: size, version, kind, declared length, header, MAC,
//! and only then the frames, so forged input costs one HMAC and never a frame parse. Frames
//! are held to exactly the plausibility rules of their JSON form (`frame.rs`), so a value that
//! JSON refuses cannot sneak in through the binary path.
//!
//! All integers and floats are **little-endian**: every CPU a gateway runs on (x86, ARM,
//! Xtensa, RISC-V) is little-endian, so an embedded implementation can copy fields as they
//! are. The encoding is canonical (one byte string per datagram), which the fuzz target relies
//! on: decode, re-encode, compare.
//!
//! "MAC" here always means the authentication trailer; "tag" is reserved for the tracked
//! device, as everywhere else in Belfry.

use std::fmt;
use std::num::NonZeroU64;
use std::str::FromStr;

use hmac::{Hmac, Mac};
use sha2::Sha256;

use crate::frame::{Body, FieldError, Frame, Odometry, validate_body, validate_frame, validate_t};
use crate::ids::{AnchorId, GatewayId, IdError, TagId};

/// Largest datagram sent or accepted, in bytes (UDP payload). 1400 leaves room for IPv6, UDP
/// and a tunnel header or two within a 1500-byte Ethernet MTU, so datagrams are never
/// fragmented (a lost fragment loses the whole datagram).
pub const MAX_DATAGRAM_BYTES: usize = 1400;
/// The protocol version, the first byte of every datagram.
pub const VERSION: u8 = 0x01;
/// The second byte of a data datagram (gateway -> server).
pub const KIND_DATA: u8 = 0x01;
/// The second byte of an ack datagram (server -> gateway).
pub const KIND_ACK: u8 = 0x02;
/// Length of the HMAC-SHA256 trailer. The full 32 bytes are sent: truncating to 16 would save
/// 1.1 % of a datagram (less than one frame) and buy a second set of rules to get right.
pub const MAC_LEN: usize = 32;
/// How many unacknowledged datagrams a gateway may have outstanding: it sends `seq` only while
/// `seq - floor < MAX_IN_FLIGHT`. That is the oldest unacknowledged one plus the 64 that an
/// ack's selective bitmap can report, so the server can always remember what it got.
pub const MAX_IN_FLIGHT: u64 = 65;
/// Shortest acceptable key, in bytes (128 bits).
pub const MIN_KEY_LEN: usize = 16;
/// Longest acceptable key, in bytes: the SHA-256 block size. HMAC hashes longer keys down to
/// 32 bytes anyway, so a longer key adds nothing and is more likely a pasting mistake.
pub const MAX_KEY_LEN: usize = 64;

/// Version, kind and declared length: the part of every datagram read before anything else.
const PREFIX_LEN: usize = 4;
/// Data header without the gateway id bytes: prefix, id length, session, seq, floor, count.
const DATA_FIXED_LEN: usize = PREFIX_LEN + 1 + 8 + 8 + 8 + 2;
/// Ack without the gateway id bytes: prefix, id length, session, cumulative, selective, MAC.
const ACK_FIXED_LEN: usize = PREFIX_LEN + 1 + 8 + 8 + 8 + MAC_LEN;
/// Shortest possible data datagram: a one-character gateway id and no frames.
const DATA_MIN_LEN: usize = DATA_FIXED_LEN + 1 + MAC_LEN;
/// Shortest possible ack datagram: a one-character gateway id.
const ACK_MIN_LEN: usize = ACK_FIXED_LEN + 1;
/// Shortest encoded frame (a `range` with one-character ids); bounds the frame vector's
/// allocation by what the bytes can actually hold, whatever the count field claims.
const MIN_FRAME_LEN: usize = 1 + 8 + 2 + 2 + 8;

const TYPE_TOA: u8 = 0x01;
const TYPE_TWR: u8 = 0x02;
const TYPE_RANGE: u8 = 0x03;
const TYPE_ODOM_DISPLACEMENT: u8 = 0x04;
const TYPE_ODOM_VELOCITY: u8 = 0x05;

const ABSENT: u8 = 0x00;
const PRESENT: u8 = 0x01;

type HmacSha256 = Hmac<Sha256>;

// ---------------------------------------------------------------------------------------------
// Reader and Writer

/// Why a [`Reader`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReadError {
    /// Fewer bytes are left than a read needs.
    #[error("{needed} bytes needed at offset {offset}, {left} left")]
    Short {
        /// Offset of the read from the start of the outermost reader.
        offset: usize,
        /// Bytes the read needs.
        needed: usize,
        /// Bytes that were left.
        left: usize,
    },
    /// Bytes are left where the input should end.
    #[error("{left} unexpected bytes at offset {offset}")]
    Trailing {
        /// Offset of the first unexpected byte.
        offset: usize,
        /// How many bytes are left.
        left: usize,
    },
}

/// A cursor over borrowed bytes. Every read checks the length first and returns
/// [`ReadError::Short`] rather than panicking; nothing is copied. Multi-byte values are
/// little-endian.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    rest: &'a [u8],
    /// Offset of `rest` from the start of the outermost reader, for error messages and for
    /// sub-readers that report positions in the whole datagram.
    offset: usize,
}

impl<'a> Reader<'a> {
    /// A reader over `bytes`, at offset 0.
    #[must_use]
    pub fn new(bytes: &'a [u8]) -> Self {
        Self {
            rest: bytes,
            offset: 0,
        }
    }

    /// Offset of the next byte from the start of the outermost reader.
    #[must_use]
    pub fn offset(&self) -> usize {
        self.offset
    }

    /// Bytes not read yet.
    #[must_use]
    pub fn left(&self) -> usize {
        self.rest.len()
    }

    /// The next `n` bytes.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than `n` are left; the reader is then unchanged.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], ReadError> {
        let (head, tail) = self.rest.split_at_checked(n).ok_or(ReadError::Short {
            offset: self.offset,
            needed: n,
            left: self.rest.len(),
        })?;
        self.rest = tail;
        self.offset += n;
        Ok(head)
    }

    /// A reader over the next `len` bytes, which this reader skips. The sub-reader keeps
    /// reporting offsets from the start of the outermost reader.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than `len` bytes are left.
    pub fn sub(&mut self, len: usize) -> Result<Reader<'a>, ReadError> {
        let offset = self.offset;
        let rest = self.take(len)?;
        Ok(Reader { rest, offset })
    }

    /// Everything not read yet.
    pub fn rest(&mut self) -> &'a [u8] {
        let rest = self.rest;
        self.offset += rest.len();
        self.rest = &[];
        rest
    }

    /// Checks that everything has been read.
    ///
    /// # Errors
    /// [`ReadError::Trailing`] when bytes are left.
    pub fn expect_empty(&self) -> Result<(), ReadError> {
        if self.rest.is_empty() {
            Ok(())
        } else {
            Err(ReadError::Trailing {
                offset: self.offset,
                left: self.rest.len(),
            })
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], ReadError> {
        let (head, tail) = self.rest.split_first_chunk::<N>().ok_or(ReadError::Short {
            offset: self.offset,
            needed: N,
            left: self.rest.len(),
        })?;
        self.rest = tail;
        self.offset += N;
        Ok(*head)
    }

    /// One byte.
    ///
    /// # Errors
    /// [`ReadError::Short`] at the end of the input.
    pub fn u8(&mut self) -> Result<u8, ReadError> {
        self.array().map(u8::from_le_bytes)
    }

    /// A little-endian `u16`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 2 bytes are left.
    pub fn u16(&mut self) -> Result<u16, ReadError> {
        self.array().map(u16::from_le_bytes)
    }

    /// A little-endian `u32`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 4 bytes are left.
    pub fn u32(&mut self) -> Result<u32, ReadError> {
        self.array().map(u32::from_le_bytes)
    }

    /// A little-endian `u64`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 8 bytes are left.
    pub fn u64(&mut self) -> Result<u64, ReadError> {
        self.array().map(u64::from_le_bytes)
    }

    /// A little-endian IEEE 754 binary64, bit for bit (NaN payloads and `-0.0` survive, so
    /// re-encoding gives the same bytes; whether the value is acceptable is the caller's call).
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 8 bytes are left.
    pub fn f64(&mut self) -> Result<f64, ReadError> {
        self.array().map(f64::from_le_bytes)
    }
}

/// Appends little-endian values to a `Vec<u8>`; the counterpart of [`Reader`].
#[derive(Debug)]
pub struct Writer<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> Writer<'a> {
    /// A writer appending to `buf`.
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        Self { buf }
    }

    /// Bytes in the underlying buffer (including what was there before this writer).
    #[must_use]
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Whether the underlying buffer is empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Appends raw bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }

    /// Appends one byte.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// Appends a little-endian `u16`.
    pub fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian `u32`.
    pub fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian `u64`.
    pub fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian IEEE 754 binary64, bit for bit.
    pub fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends an id: one length byte, then its ASCII characters. Ids are at most 64 bytes by
    /// construction (`ids.rs`), so the length always fits.
    fn id(&mut self, id: &str) {
        self.u8(u8::try_from(id.len()).unwrap_or(u8::MAX));
        self.bytes(id.as_bytes());
    }

    /// Appends an optional value: a presence byte, then the value if present.
    fn opt_f64(&mut self, v: Option<f64>) {
        match v {
            None => self.u8(ABSENT),
            Some(v) => {
                self.u8(PRESENT);
                self.f64(v);
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Keys

/// A gateway's HMAC-SHA256 key, from the facility file's `key_hex`.
///
/// Holds the keyed HMAC state rather than the raw key, which saves re-keying per datagram.
/// Its `Debug` output never shows key material, so a key can sit in a logged config struct.
#[derive(Clone)]
pub struct GatewayKey {
    mac: HmacSha256,
}

/// Why a key is refused. The messages never quote the key, not even one digit of it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum KeyError {
    /// The hex string has an odd number of digits.
    #[error("key_hex has an odd number of hex digits")]
    OddLength,
    /// The hex string has a character that is not a hex digit.
    #[error("key_hex has a character that is not a hex digit at position {0}")]
    NotHex(usize),
    /// The key is shorter than [`MIN_KEY_LEN`].
    #[error("key is {0} bytes long, at least 16 bytes (32 hex digits) are required")]
    TooShort(usize),
    /// The key is longer than [`MAX_KEY_LEN`].
    #[error("key is {0} bytes long, at most 64 bytes (128 hex digits) are allowed")]
    TooLong(usize),
}

impl GatewayKey {
    /// A key from its hex form (upper or lower case, no separators).
    ///
    /// # Errors
    /// [`KeyError`] for bad hex or a bad length.
    pub fn from_hex(key_hex: &str) -> Result<Self, KeyError> {
        let bytes = hex::decode(key_hex).map_err(|e| match e {
            hex::FromHexError::InvalidHexCharacter { index, .. } => KeyError::NotHex(index),
            hex::FromHexError::OddLength | hex::FromHexError::InvalidStringLength => {
                KeyError::OddLength
            }
        })?;
        Self::from_bytes(&bytes)
    }

    /// A key from raw bytes.
    ///
    /// # Errors
    /// [`KeyError::TooShort`] / [`KeyError::TooLong`] outside 16..=64 bytes.
    pub fn from_bytes(key: &[u8]) -> Result<Self, KeyError> {
        if key.len() < MIN_KEY_LEN {
            return Err(KeyError::TooShort(key.len()));
        }
        if key.len() > MAX_KEY_LEN {
            return Err(KeyError::TooLong(key.len()));
        }
        // HMAC takes keys of any length, so this cannot fail; map it anyway rather than unwrap.
        let mac = HmacSha256::new_from_slice(key).map_err(|_| KeyError::TooLong(key.len()))?;
        Ok(Self { mac })
    }

    /// HMAC-SHA256 of `bytes` under this key: the trailer of a datagram whose other bytes are
    /// `bytes`. Public so that tests and other implementations can build datagrams by hand.
    #[must_use]
    pub fn mac(&self, bytes: &[u8]) -> [u8; MAC_LEN] {
        let mut m = self.mac.clone();
        m.update(bytes);
        m.finalize().into_bytes().into()
    }

    /// Whether `mac` is the MAC of `bytes`, compared in constant time (`hmac`'s
    /// `verify_slice`), so response timing does not reveal how much of a forgery was right.
    fn verify(&self, bytes: &[u8], mac: &[u8]) -> bool {
        let mut m = self.mac.clone();
        m.update(bytes);
        m.verify_slice(mac).is_ok()
    }
}

impl fmt::Debug for GatewayKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("GatewayKey(<redacted>)")
    }
}

impl FromStr for GatewayKey {
    type Err = KeyError;
    fn from_str(s: &str) -> Result<Self, KeyError> {
        Self::from_hex(s)
    }
}

// ---------------------------------------------------------------------------------------------
// Errors

/// Why a received datagram is dropped. Each variant is one reason the server counts (see
/// [`DecodeError::reason`]); all but [`DecodeError::BadFrame`] are found before or by the MAC
/// check, so they say nothing trustworthy about who sent the datagram.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Longer than [`MAX_DATAGRAM_BYTES`].
    #[error("datagram of {len} bytes exceeds the maximum of 1400")]
    TooLarge {
        /// Received length.
        len: usize,
    },
    /// Shorter than its declared length, or too short to hold its header.
    #[error("datagram truncated: {len} bytes, {need} needed")]
    Truncated {
        /// Received length (or declared length, when the header overruns it).
        len: usize,
        /// Length needed to go on.
        need: usize,
    },
    /// Longer than its declared length.
    #[error("{extra} bytes after the declared end of the datagram")]
    TrailingBytes {
        /// Bytes beyond the declared length.
        extra: usize,
    },
    /// The first byte is not [`VERSION`].
    #[error("unsupported protocol version 0x{0:02x} (this build speaks 0x01)")]
    BadVersion(u8),
    /// The second byte is not the kind this decoder expects ([`KIND_DATA`] or [`KIND_ACK`]).
    #[error("unexpected datagram kind 0x{0:02x}")]
    BadKind(u8),
    /// The declared length is impossible for this kind (too small, above 1400, or not what
    /// the fields of an ack add up to).
    #[error("declared length {0} is impossible")]
    BadLength(u16),
    /// The gateway id breaks the id rules.
    #[error("gateway id: {0}")]
    BadId(IdError),
    /// `seq` or `floor` is 0, or `floor` is above `seq`.
    #[error("bad sequence numbers: {0}")]
    BadSequence(&'static str),
    /// The MAC does not match: wrong key, corrupted or forged.
    #[error("authentication failed (MAC mismatch)")]
    BadMac,
    /// The datagram is authentic but frame `index` (or, with `index` = count, what follows
    /// the last frame) is not valid.
    #[error("frame {index}: {reason}")]
    BadFrame {
        /// 0-based frame index.
        index: usize,
        /// What is wrong.
        reason: FrameFault,
    },
}

impl DecodeError {
    /// A stable `snake_case` label for metrics (`reason="bad_mac"`).
    #[must_use]
    pub fn reason(&self) -> &'static str {
        match self {
            Self::TooLarge { .. } => "too_large",
            Self::Truncated { .. } => "truncated",
            Self::TrailingBytes { .. } => "trailing_bytes",
            Self::BadVersion(_) => "bad_version",
            Self::BadKind(_) => "bad_kind",
            Self::BadLength(_) => "bad_length",
            Self::BadId(_) => "bad_id",
            Self::BadSequence(_) => "bad_sequence",
            Self::BadMac => "bad_mac",
            Self::BadFrame { .. } => "bad_frame",
        }
    }

    /// Whether the datagram passed the MAC check before it failed. The header that
    /// [`peek_gateway`] returned for it is then authentic, and the server acknowledges its
    /// `seq` anyway: resending the same bytes cannot fix a bad frame, and an unacknowledged
    /// datagram would block the gateway's window forever.
    #[must_use]
    pub fn is_authentic(&self) -> bool {
        matches!(self, Self::BadFrame { .. })
    }
}

/// What is wrong with one frame of an authentic datagram.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameFault {
    /// The batch ends inside this frame (the frame count is too high).
    #[error("truncated")]
    Truncated,
    /// Bytes follow the last frame (the frame count is too low).
    #[error("{0} bytes after the last frame")]
    TrailingBytes(usize),
    /// The frame type byte is unknown.
    #[error("unknown frame type 0x{0:02x}")]
    UnknownType(u8),
    /// A presence byte is neither 0x00 nor 0x01.
    #[error("presence byte 0x{0:02x} is neither 0x00 nor 0x01")]
    BadFlag(u8),
    /// An id or value breaks the same rule the JSON parser enforces.
    #[error("{0}")]
    Field(FieldError),
}

impl From<ReadError> for FrameFault {
    fn from(e: ReadError) -> Self {
        match e {
            ReadError::Short { .. } => Self::Truncated,
            ReadError::Trailing { left, .. } => Self::TrailingBytes(left),
        }
    }
}

impl From<FieldError> for FrameFault {
    fn from(e: FieldError) -> Self {
        Self::Field(e)
    }
}

/// Why a frame cannot go into a datagram.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PushError {
    /// The datagram has no room left for this frame: finish it and push into a new one.
    #[error("datagram is full")]
    Full,
    /// The frame does not fit even into an empty datagram (cannot happen with 64-character
    /// ids, whose largest frame is 171 bytes, but checked rather than assumed).
    #[error("a frame of {0} bytes does not fit into an empty datagram")]
    FrameTooLarge(usize),
    /// The frame breaks a plausibility rule; the server would refuse the whole datagram.
    #[error("invalid frame: {0}")]
    Invalid(FieldError),
}

// ---------------------------------------------------------------------------------------------
// Data datagrams

/// The header of a data datagram.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DataHeader {
    /// The sending gateway; selects the key.
    pub gateway: GatewayId,
    /// Identifies one run of the gateway's sequence numbers; greater in every later run (the
    /// gateway's start time in Unix microseconds), so the server can tell a restart (greater)
    /// from a replay or a straggler of an earlier run (smaller).
    pub session: u64,
    /// Position of this datagram in its session: 1, 2, 3, ... Resends repeat it.
    pub seq: NonZeroU64,
    /// The oldest `seq` the gateway still holds for resending when it sent this datagram:
    /// everything below is acknowledged or abandoned, so the server must not wait for it.
    /// This is what lets the cumulative ack move past data a full gateway buffer dropped, and
    /// what a restarted server starts its window from.
    pub floor: NonZeroU64,
}

/// A decoded, authenticated data datagram.
#[derive(Debug, Clone, PartialEq)]
pub struct DataDatagram {
    /// Who sent it and where it is in the sequence.
    pub header: DataHeader,
    /// The frames, in order. Each has `gateway` set to the header's gateway: the binary form
    /// carries no per-frame gateway, because the authenticated sender is the only gateway
    /// worth believing.
    pub frames: Vec<Frame>,
}

/// Reads the header of a data datagram without authenticating it, so the server can look up
/// the gateway's key.
///
/// Nothing in the result is trustworthy until [`decode_data`] has verified the MAC with that
/// gateway's key.
///
/// # Errors
/// A structural [`DecodeError`] (never `BadMac` or `BadFrame`).
pub fn peek_gateway(bytes: &[u8]) -> Result<DataHeader, DecodeError> {
    let mut env = open(bytes, KIND_DATA)?;
    data_header(&mut env)
}

/// Verifies and decodes a data datagram: structure, then the MAC, then the frames.
///
/// # Errors
/// [`DecodeError`]; see [`DecodeError::is_authentic`] for what the server still acknowledges.
pub fn decode_data(bytes: &[u8], key: &GatewayKey) -> Result<DataDatagram, DecodeError> {
    let mut env = open(bytes, KIND_DATA)?;
    let header = data_header(&mut env)?;
    if !key.verify(env.signed, env.mac) {
        return Err(DecodeError::BadMac);
    }
    let r = &mut env.fields;
    let count = r.u16().map_err(|_| DecodeError::BadFrame {
        index: 0,
        reason: FrameFault::Truncated,
    })?;
    let count = usize::from(count);
    let mut frames = Vec::with_capacity(count.min(r.left() / MIN_FRAME_LEN));
    for index in 0..count {
        let frame = read_frame(r, &header.gateway)
            .map_err(|reason| DecodeError::BadFrame { index, reason })?;
        frames.push(frame);
    }
    r.expect_empty().map_err(|e| DecodeError::BadFrame {
        index: count,
        reason: e.into(),
    })?;
    Ok(DataDatagram { header, frames })
}

/// Encodes a data datagram (the inverse of [`decode_data`]); frames' own `gateway` fields are
/// not encoded.
///
/// # Errors
/// [`PushError`] when a frame is invalid or the frames do not fit into one datagram.
pub fn encode_data(datagram: &DataDatagram, key: &GatewayKey) -> Result<Vec<u8>, PushError> {
    let h = &datagram.header;
    let mut b = DatagramBuilder::new(h.gateway.clone(), h.session);
    for f in &datagram.frames {
        b.try_push(f)?;
    }
    Ok(b.finish(h.seq, h.floor, key))
}

/// Packs frames into one data datagram of at most [`MAX_DATAGRAM_BYTES`].
///
/// # Examples
/// ```
/// use std::num::NonZeroU64;
/// use belfry_proto::codec::{DatagramBuilder, GatewayKey, PushError, decode_data};
/// use belfry_proto::{Frame, GatewayId};
///
/// let key = GatewayKey::from_hex("00112233445566778899aabbccddeeff").unwrap();
/// let frame = Frame::from_json(
///     r#"{"type":"range","t":1.0,"tag":"R1","anchor":"A1","distance_m":3.21}"#,
/// ).unwrap();
/// let gateway = GatewayId::new("G1").unwrap();
/// let mut b = DatagramBuilder::new(gateway, 1_700_000_000_000_000);
/// loop {
///     match b.try_push(&frame) {
///         Ok(()) => {}
///         Err(PushError::Full) => break, // a real gateway sends and starts a new builder
///         Err(e) => panic!("{e}"),
///     }
/// }
/// let one = NonZeroU64::MIN;
/// let bytes = b.finish(one, one, &key);
/// assert!(bytes.len() <= 1400);
/// assert_eq!(decode_data(&bytes, &key).unwrap().frames.len(), 58);
/// ```
#[derive(Debug, Clone)]
pub struct DatagramBuilder {
    /// Written into the header by `finish`; its length decides how much room frames have.
    gateway: GatewayId,
    /// Written into the header by `finish`.
    session: u64,
    /// The encoded frames so far, appended one by one.
    body: Vec<u8>,
    /// Number of frames in `body`.
    count: u16,
}

impl DatagramBuilder {
    /// An empty datagram for `gateway`'s `session`.
    #[must_use]
    pub fn new(gateway: GatewayId, session: u64) -> Self {
        Self {
            gateway,
            session,
            body: Vec::with_capacity(MAX_DATAGRAM_BYTES),
            count: 0,
        }
    }

    /// Appends a frame if it is valid and fits.
    ///
    /// # Errors
    /// [`PushError::Full`] (nothing changed: finish this datagram and push the frame into the
    /// next), [`PushError::FrameTooLarge`], [`PushError::Invalid`].
    pub fn try_push(&mut self, frame: &Frame) -> Result<(), PushError> {
        validate_frame(frame).map_err(PushError::Invalid)?;
        if self.count == u16::MAX {
            return Err(PushError::Full);
        }
        // Encode, then measure: one encoder, so the size check cannot disagree with it.
        let before = self.body.len();
        write_frame(&mut Writer::new(&mut self.body), frame);
        let frame_len = self.body.len() - before;
        if self.encoded_len() > MAX_DATAGRAM_BYTES {
            self.body.truncate(before);
            return Err(if self.count == 0 {
                PushError::FrameTooLarge(frame_len)
            } else {
                PushError::Full
            });
        }
        self.count += 1;
        Ok(())
    }

    /// Frames pushed so far.
    #[must_use]
    pub fn len(&self) -> usize {
        usize::from(self.count)
    }

    /// Whether no frame has been pushed.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Length in bytes of the datagram [`finish`](Self::finish) would return now.
    #[must_use]
    pub fn encoded_len(&self) -> usize {
        DATA_FIXED_LEN + self.gateway.as_str().len() + self.body.len() + MAC_LEN
    }

    /// The datagram, sealed with `key`. Keep the bytes until an ack covers `seq`: a resend is
    /// the same bytes. `floor` above `seq` is lowered to `seq` (a lower floor is always safe:
    /// the server merely waits longer before it gives up on a gap).
    #[must_use]
    pub fn finish(self, seq: NonZeroU64, floor: NonZeroU64, key: &GatewayKey) -> Vec<u8> {
        let total = self.encoded_len();
        let mut out = Vec::with_capacity(total);
        let mut w = Writer::new(&mut out);
        w.u8(VERSION);
        w.u8(KIND_DATA);
        // `try_push` keeps `total` at or below 1400, so this always fits.
        w.u16(u16::try_from(total).unwrap_or(u16::MAX));
        w.id(self.gateway.as_str());
        w.u64(self.session);
        w.u64(seq.get());
        w.u64(floor.min(seq).get());
        w.u16(self.count);
        w.bytes(&self.body);
        let mac = key.mac(&out);
        out.extend_from_slice(&mac);
        out
    }
}

// ---------------------------------------------------------------------------------------------
// Ack datagrams

/// What the server has received of one gateway session.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Ack {
    /// The gateway acknowledged (the key's owner).
    pub gateway: GatewayId,
    /// The session acknowledged; a gateway ignores acks for any other.
    pub session: u64,
    /// Every `seq` in `1..=cumulative` was received (or abandoned by the gateway); 0 when
    /// nothing was.
    pub cumulative: u64,
    /// Selective acknowledgement: bit `i` (least significant first) set means `seq`
    /// `cumulative + 2 + i` was received. (`cumulative + 1` is by definition missing.)
    pub selective: u64,
}

impl Ack {
    /// Whether this ack reports `seq` as received.
    #[must_use]
    pub fn covers(&self, seq: u64) -> bool {
        if seq <= self.cumulative {
            return true;
        }
        match (seq - self.cumulative).checked_sub(2) {
            Some(i) if i < 64 => self.selective >> i & 1 == 1,
            _ => false,
        }
    }
}

/// Encodes an ack, sealed with the gateway's key so that a spoofed ack cannot make a gateway
/// discard data the server never got.
#[must_use]
pub fn encode_ack(ack: &Ack, key: &GatewayKey) -> Vec<u8> {
    let total = ACK_FIXED_LEN + ack.gateway.as_str().len();
    let mut out = Vec::with_capacity(total);
    let mut w = Writer::new(&mut out);
    w.u8(VERSION);
    w.u8(KIND_ACK);
    // At most 61 + 64 bytes.
    w.u16(u16::try_from(total).unwrap_or(u16::MAX));
    w.id(ack.gateway.as_str());
    w.u64(ack.session);
    w.u64(ack.cumulative);
    w.u64(ack.selective);
    let mac = key.mac(&out);
    out.extend_from_slice(&mac);
    out
}

/// Verifies and decodes an ack. The caller checks that `gateway` and `session` are its own.
///
/// # Errors
/// A structural [`DecodeError`] or [`DecodeError::BadMac`].
pub fn decode_ack(bytes: &[u8], key: &GatewayKey) -> Result<Ack, DecodeError> {
    let mut env = open(bytes, KIND_ACK)?;
    let len = env.declared;
    let r = &mut env.fields;
    let gateway = read_gateway(r, len)?;
    let short = |e| truncated(len, e);
    let session = r.u64().map_err(short)?;
    let cumulative = r.u64().map_err(short)?;
    let selective = r.u64().map_err(short)?;
    if r.expect_empty().is_err() {
        // An ack has no variable part besides the id, so its length is fixed by the id.
        return Err(DecodeError::BadLength(
            u16::try_from(len).unwrap_or(u16::MAX),
        ));
    }
    if !key.verify(env.signed, env.mac) {
        return Err(DecodeError::BadMac);
    }
    Ok(Ack {
        gateway,
        session,
        cumulative,
        selective,
    })
}

// ---------------------------------------------------------------------------------------------
// Server-side sequence bookkeeping

/// What the server does with an authentic data datagram, per [`ReceiveWindow::on_datagram`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Verdict {
    /// New: process its frames.
    Accept,
    /// Already received (a resend whose ack was lost, or a network duplicate): drop it, count
    /// it, acknowledge again.
    Duplicate,
    /// From a session older than the gateway's current one: a replay or a straggler from
    /// before a restart. Drop it, count it, do not acknowledge.
    StaleSession,
    /// More than [`MAX_IN_FLIGHT`] ahead of what is acknowledged, so it cannot be remembered:
    /// drop it (the gateway resends it later) and acknowledge what is known.
    OutOfWindow,
}

/// The server's record of which datagrams of a gateway's current session have arrived; the
/// source of its acks. One per gateway. No clock, no I/O: the ingest task feeds it.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ReceiveWindow {
    /// The current session; `None` until the first authentic datagram.
    session: Option<u64>,
    /// Every `seq` up to here was received or abandoned.
    cumulative: u64,
    /// Bit `i` set: `cumulative + 2 + i` received (the same layout as [`Ack::selective`]).
    selective: u64,
}

impl ReceiveWindow {
    /// A window that has seen nothing.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// The current session, if any datagram has been seen.
    #[must_use]
    pub fn session(&self) -> Option<u64> {
        self.session
    }

    /// Highest `n` with every `seq` in `1..=n` received or abandoned.
    #[must_use]
    pub fn cumulative(&self) -> u64 {
        self.cumulative
    }

    /// Records an authentic datagram's header and says what to do with it. A greater session
    /// than the current one is a gateway restart and starts a fresh window.
    pub fn on_datagram(&mut self, session: u64, seq: NonZeroU64, floor: NonZeroU64) -> Verdict {
        match self.session {
            Some(current) if session < current => return Verdict::StaleSession,
            Some(current) if session == current => {}
            _ => {
                *self = Self {
                    session: Some(session),
                    cumulative: 0,
                    selective: 0,
                };
            }
        }
        let seq = seq.get();
        self.advance_to(floor.get().min(seq) - 1);
        if seq <= self.cumulative {
            return Verdict::Duplicate;
        }
        let ahead = seq - self.cumulative;
        if ahead == 1 {
            self.advance_to(seq);
            return Verdict::Accept;
        }
        let bit = ahead - 2;
        if bit >= 64 {
            return Verdict::OutOfWindow;
        }
        if self.selective >> bit & 1 == 1 {
            return Verdict::Duplicate;
        }
        self.selective |= 1 << bit;
        Verdict::Accept
    }

    /// The ack to send for the current session; `None` before any datagram.
    #[must_use]
    pub fn ack(&self, gateway: GatewayId) -> Option<Ack> {
        Some(Ack {
            gateway,
            session: self.session?,
            cumulative: self.cumulative,
            selective: self.selective,
        })
    }

    /// Marks every `seq` up to `n` as received and absorbs the run of received ones above it.
    fn advance_to(&mut self, n: u64) {
        if n <= self.cumulative {
            return;
        }
        // Re-base the bitmap from `cumulative + 2 + i` to `n + 1 + i`: a shift by the
        // distance minus one, which keeps the bit for `n + 1`.
        let shift = u32::try_from(n - self.cumulative - 1).unwrap_or(u32::MAX);
        self.selective = self.selective.checked_shr(shift).unwrap_or(0);
        self.cumulative = n;
        loop {
            let next_received = self.selective & 1 == 1;
            // From `cumulative + 1 + i` to `cumulative + 2 + i` ...
            self.selective >>= 1;
            if !next_received {
                break;
            }
            // ... and back, one higher.
            self.cumulative = self.cumulative.saturating_add(1);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Decoding internals

/// A datagram whose prefix and declared length have been checked.
struct Envelope<'a> {
    /// The declared (and received) length.
    declared: usize,
    /// The fields after the prefix, up to the MAC.
    fields: Reader<'a>,
    /// Everything the MAC covers.
    signed: &'a [u8],
    /// The MAC.
    mac: &'a [u8],
}

fn truncated(len: usize, e: ReadError) -> DecodeError {
    match e {
        // Reads inside the signed part stop short of the MAC, which is still needed.
        ReadError::Short { offset, needed, .. } => DecodeError::Truncated {
            len,
            need: offset + needed + MAC_LEN,
        },
        ReadError::Trailing { left, .. } => DecodeError::TrailingBytes { extra: left },
    }
}

/// Checks size, version, kind and declared length, and splits off the MAC.
fn open(bytes: &[u8], kind: u8) -> Result<Envelope<'_>, DecodeError> {
    let len = bytes.len();
    if len > MAX_DATAGRAM_BYTES {
        return Err(DecodeError::TooLarge { len });
    }
    // The prefix is not under a MAC yet, so a short read here means the datagram itself ends.
    let short = |e: ReadError| match e {
        ReadError::Short { offset, needed, .. } => DecodeError::Truncated {
            len,
            need: offset + needed,
        },
        ReadError::Trailing { left, .. } => DecodeError::TrailingBytes { extra: left },
    };
    let mut r = Reader::new(bytes);
    let version = r.u8().map_err(short)?;
    if version != VERSION {
        return Err(DecodeError::BadVersion(version));
    }
    let k = r.u8().map_err(short)?;
    if k != kind {
        return Err(DecodeError::BadKind(k));
    }
    let declared_u16 = r.u16().map_err(short)?;
    let declared = usize::from(declared_u16);
    let min = if kind == KIND_DATA {
        DATA_MIN_LEN
    } else {
        ACK_MIN_LEN
    };
    if !(min..=MAX_DATAGRAM_BYTES).contains(&declared) {
        return Err(DecodeError::BadLength(declared_u16));
    }
    if len < declared {
        return Err(DecodeError::Truncated {
            len,
            need: declared,
        });
    }
    if len > declared {
        return Err(DecodeError::TrailingBytes {
            extra: len - declared,
        });
    }
    // From here on `len == declared >= min > PREFIX_LEN + MAC_LEN`, so these cannot fail.
    let fields = r
        .sub(declared - PREFIX_LEN - MAC_LEN)
        .map_err(|e| truncated(len, e))?;
    let mac = r.take(MAC_LEN).map_err(short)?;
    let signed = bytes
        .get(..declared - MAC_LEN)
        .ok_or(DecodeError::Truncated {
            len,
            need: declared,
        })?;
    Ok(Envelope {
        declared,
        fields,
        signed,
        mac,
    })
}

fn data_header(env: &mut Envelope<'_>) -> Result<DataHeader, DecodeError> {
    let len = env.declared;
    let r = &mut env.fields;
    let gateway = read_gateway(r, len)?;
    let short = |e| truncated(len, e);
    let session = r.u64().map_err(short)?;
    let seq = r.u64().map_err(short)?;
    let floor = r.u64().map_err(short)?;
    let seq = NonZeroU64::new(seq).ok_or(DecodeError::BadSequence("seq is 0"))?;
    let floor = NonZeroU64::new(floor).ok_or(DecodeError::BadSequence("floor is 0"))?;
    if floor > seq {
        return Err(DecodeError::BadSequence("floor is above seq"));
    }
    Ok(DataHeader {
        gateway,
        session,
        seq,
        floor,
    })
}

/// The characters of a length-prefixed id, not yet checked against the id rules. Bytes that
/// are not UTF-8 cannot be a valid id; they are reported as U+FFFD.
fn read_id_str<'a>(r: &mut Reader<'a>) -> Result<Result<&'a str, IdError>, ReadError> {
    let n = r.u8()?;
    let bytes = r.take(usize::from(n))?;
    Ok(std::str::from_utf8(bytes).map_err(|_| IdError::BadChar(char::REPLACEMENT_CHARACTER)))
}

fn read_gateway(r: &mut Reader<'_>, len: usize) -> Result<GatewayId, DecodeError> {
    let s = read_id_str(r)
        .map_err(|e| truncated(len, e))?
        .map_err(DecodeError::BadId)?;
    GatewayId::new(s).map_err(DecodeError::BadId)
}

/// Reads an id of a frame field, with the JSON parser's error for a bad one.
fn read_id<T>(
    r: &mut Reader<'_>,
    field: &'static str,
    make: impl FnOnce(&str) -> Result<T, IdError>,
) -> Result<T, FrameFault> {
    read_id_str(r)?
        .and_then(make)
        .map_err(|source| FrameFault::Field(FieldError::Id { field, source }))
}

fn read_opt_f64(r: &mut Reader<'_>) -> Result<Option<f64>, FrameFault> {
    match r.u8()? {
        ABSENT => Ok(None),
        PRESENT => Ok(Some(r.f64()?)),
        other => Err(FrameFault::BadFlag(other)),
    }
}

/// Reads one frame and validates it in the JSON parser's order (type, t, tag, anchor,
/// values), so that a frame with several faults reports the same first one in both forms.
fn read_frame(r: &mut Reader<'_>, gateway: &GatewayId) -> Result<Frame, FrameFault> {
    let ty = r.u8()?;
    if !(TYPE_TOA..=TYPE_ODOM_VELOCITY).contains(&ty) {
        return Err(FrameFault::UnknownType(ty));
    }
    let t = r.f64()?;
    validate_t(t)?;
    let tag = read_id(r, "tag", TagId::new)?;
    let body = match ty {
        TYPE_TOA => Body::Toa {
            anchor: read_id(r, "anchor", AnchorId::new)?,
            tof_s: r.f64()?,
            temp_c: read_opt_f64(r)?,
        },
        TYPE_TWR => Body::Twr {
            anchor: read_id(r, "anchor", AnchorId::new)?,
            round_a_s: r.f64()?,
            reply_a_s: r.f64()?,
            round_b_s: r.f64()?,
            reply_b_s: r.f64()?,
        },
        TYPE_RANGE => Body::Range {
            anchor: read_id(r, "anchor", AnchorId::new)?,
            distance_m: r.f64()?,
        },
        TYPE_ODOM_DISPLACEMENT => Body::Odom(Odometry::Displacement {
            dx_m: r.f64()?,
            dy_m: r.f64()?,
            dz_m: read_opt_f64(r)?,
        }),
        _ => Body::Odom(Odometry::Velocity {
            speed_mps: r.f64()?,
            heading_rad: r.f64()?,
        }),
    };
    validate_body(&body)?;
    Ok(Frame {
        t,
        tag,
        gateway: Some(gateway.clone()),
        body,
    })
}

/// Appends one frame, without validation (the builder validates first). `frame.gateway` is
/// not part of the binary form.
fn write_frame(w: &mut Writer<'_>, frame: &Frame) {
    let ty = match frame.body {
        Body::Toa { .. } => TYPE_TOA,
        Body::Twr { .. } => TYPE_TWR,
        Body::Range { .. } => TYPE_RANGE,
        Body::Odom(Odometry::Displacement { .. }) => TYPE_ODOM_DISPLACEMENT,
        Body::Odom(Odometry::Velocity { .. }) => TYPE_ODOM_VELOCITY,
    };
    w.u8(ty);
    w.f64(frame.t);
    w.id(frame.tag.as_str());
    match &frame.body {
        Body::Toa {
            anchor,
            tof_s,
            temp_c,
        } => {
            w.id(anchor.as_str());
            w.f64(*tof_s);
            w.opt_f64(*temp_c);
        }
        Body::Twr {
            anchor,
            round_a_s,
            reply_a_s,
            round_b_s,
            reply_b_s,
        } => {
            w.id(anchor.as_str());
            w.f64(*round_a_s);
            w.f64(*reply_a_s);
            w.f64(*round_b_s);
            w.f64(*reply_b_s);
        }
        Body::Range { anchor, distance_m } => {
            w.id(anchor.as_str());
            w.f64(*distance_m);
        }
        Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m }) => {
            w.f64(*dx_m);
            w.f64(*dy_m);
            w.opt_f64(*dz_m);
        }
        Body::Odom(Odometry::Velocity {
            speed_mps,
            heading_rad,
        }) => {
            w.f64(*speed_mps);
            w.f64(*heading_rad);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use hmac::{Hmac, Mac};
    use proptest::prelude::*;

    /// The example key of `design.md`.
    const KEY_HEX: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";
    /// A session as a gateway picks it: its start time in Unix microseconds.
    const SESSION: u64 = 1_700_000_000_000_000;

    /// Vector 1 of `docs/protocol.md`: seq 1, floor 1, one frame of each kind.
    const VECTOR_DATA: &str = concat!(
        "01",                                                               // version
        "01",                                                               // kind DATA
        "e000",                                                             // length 224
        "024731",                                                           // gateway "G1"
        "00401e18240a0600",                                                 // session
        "0100000000000000",                                                 // seq 1
        "0100000000000000",                                                 // floor 1
        "0500",                                                             // 5 frames
        "01",                                                               // toa
        "00002040fc54d941",                                                 // t
        "024d31",                                                           // tag "M1"
        "025531",                                                           // anchor "U1"
        "37548cf337a1803f",                                                 // tof_s
        "01",                                                               // temp_c present
        "0000000000003540",                                                 // temp_c
        "02",                                                               // twr
        "00002040fc54d941",                                                 // t
        "025231",                                                           // tag "R1"
        "024131",                                                           // anchor "A1"
        "fca9f1d24d62503f",                                                 // round_a_s
        "fca9f1d24d62403f",                                                 // reply_a_s
        "c7bab88d06f0463f",                                                 // round_b_s
        "2d431cebe2364a3f",                                                 // reply_b_s
        "03",                                                               // range
        "00001040fc54d941",                                                 // t
        "025231",                                                           // tag "R1"
        "024131",                                                           // anchor "A1"
        "ae47e17a14ae0940",                                                 // distance_m
        "04",                                                               // odom displacement
        "00003040fc54d941",                                                 // t
        "025231",                                                           // tag "R1"
        "7b14ae47e17a943f",                                                 // dx_m
        "7b14ae47e17a84bf",                                                 // dy_m
        "00",                                                               // dz_m absent
        "05",                                                               // odom velocity
        "00003040fc54d941",                                                 // t
        "024d31",                                                           // tag "M1"
        "000000000000d03f",                                                 // speed_mps
        "1f85eb51b81ef93f",                                                 // heading_rad
        "51a7a4a9d6f778f59927c56c1ff521682858326e1d75921a6f4cd47001d30fda", // MAC
    );
    /// Vector 2: an empty data datagram (seq 2, floor 1).
    const VECTOR_EMPTY: &str = concat!(
        "01",                                                               // version
        "01",                                                               // kind DATA
        "4100",                                                             // length 65
        "024731",                                                           // gateway "G1"
        "00401e18240a0600",                                                 // session
        "0200000000000000",                                                 // seq 2
        "0100000000000000",                                                 // floor 1
        "0000",                                                             // no frames
        "7569015bdccecd7ab3a5ed41ab77ba2d86625b998d624e726e7b458995257a38", // MAC
    );
    /// Vector 3: the ack for cumulative 41 with 43 and 45 received.
    const VECTOR_ACK: &str = concat!(
        "01",                                                               // version
        "02",                                                               // kind ACK
        "3f00",                                                             // length 63
        "024731",                                                           // gateway "G1"
        "00401e18240a0600",                                                 // session
        "2900000000000000",                                                 // cumulative 41
        "0500000000000000",                                                 // 43 and 45 too
        "435f793da1bbe1348bce65192b4e993f37b89ed7bfaa7f7bb6ddaf82a0610067", // MAC
    );

    fn key() -> GatewayKey {
        GatewayKey::from_hex(KEY_HEX).unwrap()
    }

    fn gw(s: &str) -> GatewayId {
        GatewayId::new(s).unwrap()
    }

    fn nz(n: u64) -> NonZeroU64 {
        NonZeroU64::new(n).unwrap()
    }

    fn json(s: &str) -> Frame {
        Frame::from_json(s).unwrap()
    }

    fn vector_frames() -> Vec<Frame> {
        [
            r#"{"type":"toa","t":1700000000.5,"tag":"M1","anchor":"U1","tof_s":0.00812,"temp_c":21.0}"#,
            r#"{"type":"twr","t":1700000000.5,"tag":"R1","anchor":"A1","round_a_s":0.001,"reply_a_s":0.0005,"round_b_s":0.0007,"reply_b_s":0.0008}"#,
            r#"{"type":"range","t":1700000000.25,"tag":"R1","anchor":"A1","distance_m":3.21}"#,
            r#"{"type":"odom","t":1700000000.75,"tag":"R1","dx_m":0.02,"dy_m":-0.01}"#,
            r#"{"type":"odom","t":1700000000.75,"tag":"M1","speed_mps":0.25,"heading_rad":1.57}"#,
        ]
        .into_iter()
        .map(json)
        .collect()
    }

    fn build(gateway: &str, frames: &[Frame], seq: u64, floor: u64) -> Vec<u8> {
        let mut b = DatagramBuilder::new(gw(gateway), SESSION);
        for f in frames {
            b.try_push(f).unwrap();
        }
        b.finish(nz(seq), nz(floor), &key())
    }

    fn vector_data() -> Vec<u8> {
        build("G1", &vector_frames(), 1, 1)
    }

    fn vector_ack() -> Ack {
        Ack {
            gateway: gw("G1"),
            session: SESSION,
            cumulative: 41,
            selective: 0b101,
        }
    }

    /// The frames as the decoder returns them: stamped with the datagram's gateway.
    fn stamped(frames: &[Frame], gateway: &GatewayId) -> Vec<Frame> {
        frames
            .iter()
            .map(|f| Frame {
                gateway: Some(gateway.clone()),
                ..f.clone()
            })
            .collect()
    }

    /// HMAC-SHA256 straight from the `hmac` crate, bypassing `GatewayKey`.
    fn reference_mac(key: &[u8], bytes: &[u8]) -> Vec<u8> {
        let mut m = Hmac::<Sha256>::new_from_slice(key).unwrap();
        m.update(bytes);
        m.finalize().into_bytes().to_vec()
    }

    /// A data datagram assembled by hand around `batch` (count and frames), with the declared
    /// length and MAC filled in.
    fn seal_raw(gateway: &[u8], seq: u64, floor: u64, batch: &[u8]) -> Vec<u8> {
        let mut v = vec![VERSION, KIND_DATA, 0, 0];
        v.push(u8::try_from(gateway.len()).unwrap());
        v.extend_from_slice(gateway);
        v.extend_from_slice(&SESSION.to_le_bytes());
        v.extend_from_slice(&seq.to_le_bytes());
        v.extend_from_slice(&floor.to_le_bytes());
        v.extend_from_slice(batch);
        let total = u16::try_from(v.len() + MAC_LEN).unwrap();
        v[2..4].copy_from_slice(&total.to_le_bytes());
        let mac = key().mac(&v);
        v.extend_from_slice(&mac);
        v
    }

    /// A batch of frames encoded without validation.
    fn raw_batch(frames: &[Frame]) -> Vec<u8> {
        let mut v = Vec::new();
        let mut w = Writer::new(&mut v);
        w.u16(u16::try_from(frames.len()).unwrap());
        for f in frames {
            write_frame(&mut w, f);
        }
        v
    }

    /// The encoded size of a frame, from the layout table of `docs/protocol.md`.
    fn expected_len(f: &Frame) -> usize {
        let opt = |v: Option<f64>| 1 + if v.is_some() { 8 } else { 0 };
        let id = |s: &str| 1 + s.len();
        1 + 8
            + id(f.tag.as_str())
            + match &f.body {
                Body::Toa { anchor, temp_c, .. } => id(anchor.as_str()) + 8 + opt(*temp_c),
                Body::Twr { anchor, .. } => id(anchor.as_str()) + 4 * 8,
                Body::Range { anchor, .. } => id(anchor.as_str()) + 8,
                Body::Odom(Odometry::Displacement { dz_m, .. }) => 16 + opt(*dz_m),
                Body::Odom(Odometry::Velocity { .. }) => 16,
            }
    }

    // -----------------------------------------------------------------------------------------
    // Test vectors

    #[test]
    fn hmac_matches_rfc_4231_test_case_1() {
        let k = GatewayKey::from_bytes(&[0x0b; 20]).unwrap();
        assert_eq!(
            hex::encode(k.mac(b"Hi There")),
            "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7"
        );
    }

    #[test]
    fn data_vector_matches_a_hand_assembled_datagram() {
        let f64le = |v: f64| v.to_le_bytes();
        let mut v: Vec<u8> = vec![0x01, 0x01]; // version, kind DATA
        v.extend_from_slice(&224u16.to_le_bytes()); // total length
        v.extend_from_slice(&[0x02, b'G', b'1']); // gateway id
        v.extend_from_slice(&SESSION.to_le_bytes());
        v.extend_from_slice(&1u64.to_le_bytes()); // seq
        v.extend_from_slice(&1u64.to_le_bytes()); // floor
        v.extend_from_slice(&5u16.to_le_bytes()); // frame count
        // toa
        v.push(0x01);
        v.extend_from_slice(&f64le(1_700_000_000.5));
        v.extend_from_slice(&[0x02, b'M', b'1', 0x02, b'U', b'1']);
        v.extend_from_slice(&f64le(0.00812));
        v.push(0x01);
        v.extend_from_slice(&f64le(21.0));
        // twr
        v.push(0x02);
        v.extend_from_slice(&f64le(1_700_000_000.5));
        v.extend_from_slice(&[0x02, b'R', b'1', 0x02, b'A', b'1']);
        for x in [0.001, 0.0005, 0.0007, 0.0008] {
            v.extend_from_slice(&f64le(x));
        }
        // range
        v.push(0x03);
        v.extend_from_slice(&f64le(1_700_000_000.25));
        v.extend_from_slice(&[0x02, b'R', b'1', 0x02, b'A', b'1']);
        v.extend_from_slice(&f64le(3.21));
        // odom displacement, no dz
        v.push(0x04);
        v.extend_from_slice(&f64le(1_700_000_000.75));
        v.extend_from_slice(&[0x02, b'R', b'1']);
        v.extend_from_slice(&f64le(0.02));
        v.extend_from_slice(&f64le(-0.01));
        v.push(0x00);
        // odom velocity
        v.push(0x05);
        v.extend_from_slice(&f64le(1_700_000_000.75));
        v.extend_from_slice(&[0x02, b'M', b'1']);
        v.extend_from_slice(&f64le(0.25));
        v.extend_from_slice(&f64le(1.57));
        assert_eq!(v.len(), 224 - 32);
        v.extend_from_slice(&reference_mac(&hex::decode(KEY_HEX).unwrap(), &v));

        let built = vector_data();
        assert_eq!(hex::encode(&built), hex::encode(&v));
        assert_eq!(hex::encode(&built), VECTOR_DATA);
        let d = decode_data(&built, &key()).unwrap();
        assert_eq!(d.frames, stamped(&vector_frames(), &gw("G1")));
    }

    #[test]
    fn empty_vector_matches_a_hand_assembled_datagram() {
        let mut v: Vec<u8> = vec![0x01, 0x01, 65, 0x00, 0x02, b'G', b'1'];
        v.extend_from_slice(&SESSION.to_le_bytes());
        v.extend_from_slice(&2u64.to_le_bytes());
        v.extend_from_slice(&1u64.to_le_bytes());
        v.extend_from_slice(&[0x00, 0x00]);
        v.extend_from_slice(&reference_mac(&hex::decode(KEY_HEX).unwrap(), &v));
        let built = build("G1", &[], 2, 1);
        assert_eq!(hex::encode(&built), hex::encode(&v));
        assert_eq!(hex::encode(&built), VECTOR_EMPTY);
    }

    #[test]
    fn ack_vector_matches_a_hand_assembled_datagram() {
        let mut v: Vec<u8> = vec![0x01, 0x02, 63, 0x00, 0x02, b'G', b'1'];
        v.extend_from_slice(&SESSION.to_le_bytes());
        v.extend_from_slice(&41u64.to_le_bytes());
        v.extend_from_slice(&5u64.to_le_bytes());
        v.extend_from_slice(&reference_mac(&hex::decode(KEY_HEX).unwrap(), &v));
        let built = encode_ack(&vector_ack(), &key());
        assert_eq!(hex::encode(&built), hex::encode(&v));
        assert_eq!(hex::encode(&built), VECTOR_ACK);
        let ack = decode_ack(&built, &key()).unwrap();
        assert_eq!(ack, vector_ack());
        let covered: Vec<u64> = (0..=50).filter(|&s| ack.covers(s)).collect();
        assert_eq!(
            covered,
            [(0..=41).collect::<Vec<_>>(), vec![43, 45]].concat()
        );
    }

    // -----------------------------------------------------------------------------------------
    // Rejection

    #[test]
    fn peek_reads_the_header_without_a_key() {
        let h = peek_gateway(&build("G1", &vector_frames(), 7, 3)).unwrap();
        assert_eq!(
            h,
            DataHeader {
                gateway: gw("G1"),
                session: SESSION,
                seq: nz(7),
                floor: nz(3),
            }
        );
    }

    #[test]
    fn wrong_key_and_wrong_kind_are_refused() {
        let other = GatewayKey::from_bytes(&[0x42; 32]).unwrap();
        assert_eq!(
            decode_data(&vector_data(), &other),
            Err(DecodeError::BadMac)
        );
        let ack = encode_ack(&vector_ack(), &key());
        assert_eq!(decode_ack(&ack, &other), Err(DecodeError::BadMac));
        assert_eq!(
            decode_data(&ack, &key()),
            Err(DecodeError::BadKind(KIND_ACK))
        );
        assert_eq!(peek_gateway(&ack), Err(DecodeError::BadKind(KIND_ACK)));
        assert_eq!(
            decode_ack(&vector_data(), &key()),
            Err(DecodeError::BadKind(KIND_DATA))
        );
    }

    #[test]
    fn every_truncation_is_reported_as_truncated() {
        let k = key();
        for full in [vector_data(), build("G1", &[], 2, 1)] {
            for n in 0..full.len() {
                let e = decode_data(&full[..n], &k).unwrap_err();
                assert!(matches!(e, DecodeError::Truncated { .. }), "{n}: {e}");
                assert_eq!(e.reason(), "truncated");
            }
        }
        let ack = encode_ack(&vector_ack(), &k);
        for n in 0..ack.len() {
            let e = decode_ack(&ack[..n], &k).unwrap_err();
            assert!(matches!(e, DecodeError::Truncated { .. }), "{n}: {e}");
        }
    }

    #[test]
    fn extra_bytes_and_oversize_are_refused() {
        let mut d = vector_data();
        d.push(0);
        assert_eq!(
            decode_data(&d, &key()),
            Err(DecodeError::TrailingBytes { extra: 1 })
        );
        let big = vec![0x01; MAX_DATAGRAM_BYTES + 1];
        assert_eq!(
            decode_data(&big, &key()),
            Err(DecodeError::TooLarge { len: 1401 })
        );
        assert_eq!(peek_gateway(&[0x02]), Err(DecodeError::BadVersion(0x02)));
        assert_eq!(peek_gateway(&[0x01, 0x07]), Err(DecodeError::BadKind(0x07)));
        assert_eq!(
            peek_gateway(&[0x01, 0x01, 0x10, 0x00]),
            Err(DecodeError::BadLength(16))
        );
    }

    #[test]
    fn every_single_bit_flip_is_refused_before_the_frames() {
        let k = key();
        let data = vector_data();
        let ack = encode_ack(&vector_ack(), &k);
        for bit in 0..data.len() * 8 {
            let mut d = data.clone();
            d[bit / 8] ^= 1 << (bit % 8);
            let e = decode_data(&d, &k).unwrap_err();
            assert!(!e.is_authentic(), "bit {bit}: {e}");
        }
        for bit in 0..ack.len() * 8 {
            let mut d = ack.clone();
            d[bit / 8] ^= 1 << (bit % 8);
            assert!(decode_ack(&d, &k).is_err(), "bit {bit}");
        }
    }

    #[test]
    fn header_faults_are_named() {
        let batch = raw_batch(&[]);
        let cases = [
            (seal_raw(b"G 1", 1, 1, &batch), "bad_id"),
            (seal_raw(b"", 1, 1, &raw_batch(&vector_frames())), "bad_id"),
            // Too short for even a one-character id, so the length is refused first.
            (seal_raw(b"", 1, 1, &batch), "bad_length"),
            (seal_raw(&[0xff], 1, 1, &batch), "bad_id"),
            (seal_raw(b"G1", 0, 0, &batch), "bad_sequence"),
            (seal_raw(b"G1", 1, 0, &batch), "bad_sequence"),
            (seal_raw(b"G1", 3, 4, &batch), "bad_sequence"),
        ];
        for (bytes, reason) in cases {
            assert_eq!(decode_data(&bytes, &key()).unwrap_err().reason(), reason);
            assert_eq!(peek_gateway(&bytes).unwrap_err().reason(), reason);
        }
        assert_eq!(
            decode_data(&seal_raw(&[0xff], 1, 1, &batch), &key()),
            Err(DecodeError::BadId(IdError::BadChar('\u{fffd}')))
        );
    }

    #[test]
    fn frame_faults_are_authentic_and_indexed() {
        let frames = vector_frames();
        let good = raw_batch(&frames);
        let bad = |batch: &[u8]| decode_data(&seal_raw(b"G1", 1, 1, batch), &key()).unwrap_err();

        // Count one too high: the batch ends inside frame 5.
        let mut b = good.clone();
        b[0] = 6;
        let e = bad(&b);
        assert_eq!(
            e,
            DecodeError::BadFrame {
                index: 5,
                reason: FrameFault::Truncated
            }
        );
        assert!(e.is_authentic());
        // Count one too low: the last frame is left over.
        b[0] = 4;
        assert_eq!(
            bad(&b),
            DecodeError::BadFrame {
                index: 4,
                reason: FrameFault::TrailingBytes(28)
            }
        );
        // Unknown frame type.
        b[0] = 5;
        b[2] = 0x06;
        assert_eq!(
            bad(&b),
            DecodeError::BadFrame {
                index: 0,
                reason: FrameFault::UnknownType(0x06)
            }
        );
        // Presence byte of temp_c (frame 0 ends with it and the temperature).
        let mut b = good.clone();
        b[2 + 32 - 9] = 0x02;
        assert_eq!(
            bad(&b),
            DecodeError::BadFrame {
                index: 0,
                reason: FrameFault::BadFlag(0x02)
            }
        );
        // An implausible value, named like the JSON parser names it.
        let mut f = frames.clone();
        f[2].body = Body::Range {
            anchor: AnchorId::new("A1").unwrap(),
            distance_m: -1.0,
        };
        let e = bad(&raw_batch(&f));
        let DecodeError::BadFrame {
            index: 2,
            reason: FrameFault::Field(fe),
        } = e
        else {
            panic!("{e:?}")
        };
        assert_eq!(fe.field(), Some("distance_m"));
        // A non-UTF-8 tag.
        let mut b = good.clone();
        b[2 + 1 + 8 + 1] = 0xc3;
        let e = bad(&b);
        assert_eq!(
            e,
            DecodeError::BadFrame {
                index: 0,
                reason: FrameFault::Field(FieldError::Id {
                    field: "tag",
                    source: IdError::BadChar('\u{fffd}')
                })
            }
        );
    }

    #[test]
    fn builder_refuses_invalid_frames() {
        let mut b = DatagramBuilder::new(gw("G1"), SESSION);
        let mut f = vector_frames().remove(0);
        f.t = f64::NAN;
        assert!(matches!(b.try_push(&f), Err(PushError::Invalid(e)) if e.field() == Some("t")));
        assert!(b.is_empty());
    }

    #[test]
    fn largest_frame_fits_and_the_builder_stays_within_the_mtu() {
        let id = "x".repeat(64);
        let f = json(&format!(
            r#"{{"type":"twr","t":1,"tag":"{id}","anchor":"{id}","round_a_s":0,"reply_a_s":0,"round_b_s":0,"reply_b_s":0}}"#
        ));
        assert_eq!(expected_len(&f), 171);
        let mut b = DatagramBuilder::new(gw(&id), SESSION);
        while b.try_push(&f).is_ok() {}
        assert_eq!(b.try_push(&f), Err(PushError::Full));
        assert_eq!(b.len(), (1400 - 95 - 32) / 171);
        let bytes = b.finish(nz(1), nz(1), &key());
        assert!(bytes.len() <= MAX_DATAGRAM_BYTES);
        assert_eq!(decode_data(&bytes, &key()).unwrap().frames.len(), 7);
    }

    // -----------------------------------------------------------------------------------------
    // Keys

    #[test]
    fn keys_are_checked_and_never_shown() {
        let k = key();
        let shown = format!("{k:?}");
        assert_eq!(shown, "GatewayKey(<redacted>)");
        assert!(!shown.contains("0011"));
        assert_eq!(
            GatewayKey::from_hex("0011").unwrap_err(),
            KeyError::TooShort(2)
        );
        assert_eq!(
            GatewayKey::from_hex("001").unwrap_err(),
            KeyError::OddLength
        );
        assert_eq!(
            GatewayKey::from_hex(&"ab".repeat(65)).unwrap_err(),
            KeyError::TooLong(65)
        );
        let e = GatewayKey::from_hex("00112233445566778899aabbccddeefz").unwrap_err();
        assert_eq!(e, KeyError::NotHex(31));
        assert!(!e.to_string().contains('z'));
        assert!(
            "00112233445566778899AABBCCDDEEFF"
                .parse::<GatewayKey>()
                .is_ok()
        );
    }

    // -----------------------------------------------------------------------------------------
    // The receive window

    #[test]
    fn window_accepts_once_in_any_order() {
        let mut w = ReceiveWindow::new();
        assert_eq!(w.ack(gw("G1")), None);
        let one = nz(1);
        assert_eq!(w.on_datagram(SESSION, nz(1), one), Verdict::Accept);
        assert_eq!(w.on_datagram(SESSION, nz(3), one), Verdict::Accept);
        assert_eq!(w.on_datagram(SESSION, nz(3), one), Verdict::Duplicate);
        assert_eq!(w.on_datagram(SESSION, nz(1), one), Verdict::Duplicate);
        assert_eq!(w.cumulative(), 1);
        assert_eq!(w.ack(gw("G1")).unwrap().selective, 0b1);
        assert_eq!(w.on_datagram(SESSION, nz(2), one), Verdict::Accept);
        assert_eq!(w.cumulative(), 3);
        assert_eq!(w.on_datagram(SESSION, nz(69), one), Verdict::OutOfWindow);
        assert_eq!(w.on_datagram(SESSION, nz(68), one), Verdict::Accept);
        // The gateway gave up on 4..=9: the window moves past them.
        assert_eq!(w.on_datagram(SESSION, nz(11), nz(10)), Verdict::Accept);
        assert_eq!(w.cumulative(), 9);
        assert_eq!(w.ack(gw("G1")).unwrap().selective, 1 | 1 << 57);
        // A restart starts over; the old session is refused from then on.
        assert_eq!(w.on_datagram(SESSION + 1, nz(1), one), Verdict::Accept);
        assert_eq!(w.cumulative(), 1);
        assert_eq!(w.on_datagram(SESSION, nz(12), one), Verdict::StaleSession);
        // A server that starts late begins at the gateway's floor.
        let mut late = ReceiveWindow::new();
        assert_eq!(late.on_datagram(SESSION, nz(500), nz(490)), Verdict::Accept);
        assert_eq!(late.cumulative(), 489);
        assert_eq!(late.session(), Some(SESSION));
    }

    // -----------------------------------------------------------------------------------------
    // Properties

    fn id() -> impl Strategy<Value = String> {
        "[A-Za-z0-9._:-]{1,64}"
    }

    fn short_id() -> impl Strategy<Value = String> {
        "[A-Za-z0-9._:-]{1,6}"
    }

    /// Valid frames, as in `frame.rs`'s tests, with ids from `ids`.
    fn frame_with(ids: BoxedStrategy<String>) -> impl Strategy<Value = Frame> {
        let dur = 0.0..1.0f64;
        let body =
            prop_oneof![
                (
                    ids.clone(),
                    dur.clone(),
                    proptest::option::of(-50.0..80.0f64)
                )
                    .prop_map(|(a, tof_s, temp_c)| Body::Toa {
                        anchor: AnchorId::new(&a).unwrap(),
                        tof_s,
                        temp_c
                    }),
                (ids.clone(), dur.clone(), dur.clone(), dur.clone(), dur).prop_map(
                    |(a, w, x, y, z)| Body::Twr {
                        anchor: AnchorId::new(&a).unwrap(),
                        round_a_s: w,
                        reply_a_s: x,
                        round_b_s: y,
                        reply_b_s: z
                    }
                ),
                (ids.clone(), 0.0..1e4f64).prop_map(|(a, d)| Body::Range {
                    anchor: AnchorId::new(&a).unwrap(),
                    distance_m: d
                }),
                (
                    -1e3..1e3f64,
                    -1e3..1e3f64,
                    proptest::option::of(-1e3..1e3f64)
                )
                    .prop_map(|(dx_m, dy_m, dz_m)| Body::Odom(
                        Odometry::Displacement { dx_m, dy_m, dz_m }
                    )),
                (-100.0..100.0f64, -7.0..7.0f64).prop_map(|(speed_mps, heading_rad)| {
                    Body::Odom(Odometry::Velocity {
                        speed_mps,
                        heading_rad,
                    })
                }),
            ];
        (0.0..4e9f64, ids.clone(), proptest::option::of(ids), body).prop_map(|(t, tag, g, body)| {
            Frame {
                t,
                tag: TagId::new(&tag).unwrap(),
                gateway: g.map(|g| GatewayId::new(&g).unwrap()),
                body,
            }
        })
    }

    fn frame() -> impl Strategy<Value = Frame> {
        frame_with(id().boxed())
    }

    /// Numbers that probe the plausibility limits: anything, and the edges.
    fn num() -> impl Strategy<Value = f64> {
        prop_oneof![
            any::<f64>(),
            -2e4..2e4f64,
            prop::sample::select(vec![
                0.0,
                -0.0,
                1.0,
                1.000_000_000_000_000_2,
                -1e-300,
                1e3,
                -1e3,
                1e4,
                90.0,
                -60.0,
                100.0,
                -100.0,
                7_258_118_400.0,
                7_258_118_401.0,
                f64::INFINITY,
                f64::NAN,
            ]),
        ]
    }

    /// Frames whose numbers are anything, valid or not.
    fn any_frame() -> impl Strategy<Value = Frame> {
        let body = prop_oneof![
            (num(), proptest::option::of(num())).prop_map(|(tof_s, temp_c)| Body::Toa {
                anchor: AnchorId::new("U1").unwrap(),
                tof_s,
                temp_c
            }),
            (num(), num(), num(), num()).prop_map(|(w, x, y, z)| Body::Twr {
                anchor: AnchorId::new("A1").unwrap(),
                round_a_s: w,
                reply_a_s: x,
                round_b_s: y,
                reply_b_s: z
            }),
            num().prop_map(|d| Body::Range {
                anchor: AnchorId::new("A1").unwrap(),
                distance_m: d
            }),
            (num(), num(), proptest::option::of(num())).prop_map(|(dx_m, dy_m, dz_m)| {
                Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m })
            }),
            (num(), num()).prop_map(|(speed_mps, heading_rad)| {
                Body::Odom(Odometry::Velocity {
                    speed_mps,
                    heading_rad,
                })
            }),
        ];
        (prop_oneof![num(), 0.0..8e9f64], body).prop_map(|(t, body)| Frame {
            t,
            tag: TagId::new("T1").unwrap(),
            gateway: None,
            body,
        })
    }

    fn all_finite(f: &Frame) -> bool {
        let vals: Vec<f64> = match &f.body {
            Body::Toa { tof_s, temp_c, .. } => {
                [Some(*tof_s), *temp_c].into_iter().flatten().collect()
            }
            Body::Twr {
                round_a_s,
                reply_a_s,
                round_b_s,
                reply_b_s,
                ..
            } => vec![*round_a_s, *reply_a_s, *round_b_s, *reply_b_s],
            Body::Range { distance_m, .. } => vec![*distance_m],
            Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m }) => {
                [Some(*dx_m), Some(*dy_m), *dz_m]
                    .into_iter()
                    .flatten()
                    .collect()
            }
            Body::Odom(Odometry::Velocity {
                speed_mps,
                heading_rad,
            }) => vec![*speed_mps, *heading_rad],
        };
        f.t.is_finite() && vals.iter().all(|v| v.is_finite())
    }

    proptest! {
        #[test]
        fn encode_decode_is_the_identity(
            gateway in id(),
            session in any::<u64>(),
            seq in 1..u64::MAX,
            back in any::<u64>(),
            frames in prop::collection::vec(frame(), 0..8),
        ) {
            let k = key();
            let floor = seq - back % seq;
            let mut b = DatagramBuilder::new(gw(&gateway), session);
            let mut pushed = Vec::new();
            for f in &frames {
                if b.try_push(f).is_err() {
                    break;
                }
                pushed.push(f.clone());
            }
            let bytes = b.finish(nz(seq), nz(floor), &k);
            let d = decode_data(&bytes, &k).unwrap();
            let header = DataHeader { gateway: gw(&gateway), session, seq: nz(seq), floor: nz(floor) };
            prop_assert_eq!(&d.header, &header);
            prop_assert_eq!(&peek_gateway(&bytes).unwrap(), &header);
            prop_assert_eq!(&d.frames, &stamped(&pushed, &header.gateway));
            prop_assert_eq!(encode_data(&d, &k).unwrap(), bytes);
        }

        #[test]
        fn ack_encode_decode_is_the_identity(
            gateway in id(), session in any::<u64>(), cumulative in any::<u64>(), selective in any::<u64>(),
        ) {
            let ack = Ack { gateway: gw(&gateway), session, cumulative, selective };
            let bytes = encode_ack(&ack, &key());
            prop_assert_eq!(bytes.len(), 61 + gateway.len());
            prop_assert_eq!(decode_ack(&bytes, &key()).unwrap(), ack);
        }

        #[test]
        fn a_flipped_bit_is_never_accepted(
            frames in prop::collection::vec(frame(), 0..6),
            pick in any::<prop::sample::Index>(),
        ) {
            let k = key();
            let mut b = DatagramBuilder::new(gw("gateway-7"), SESSION);
            for f in &frames {
                let _ = b.try_push(f);
            }
            let mut bytes = b.finish(nz(9), nz(4), &k);
            let bit = pick.index(bytes.len() * 8);
            bytes[bit / 8] ^= 1 << (bit % 8);
            let e = decode_data(&bytes, &k).unwrap_err();
            prop_assert!(!e.is_authentic(), "{}", e);
        }

        #[test]
        fn arbitrary_bytes_never_panic(bytes in prop::collection::vec(any::<u8>(), 0..1500)) {
            let k = key();
            let _ = peek_gateway(&bytes);
            prop_assert!(decode_data(&bytes, &k).is_err());
            prop_assert!(decode_ack(&bytes, &k).is_err());
        }

        #[test]
        fn signed_arbitrary_batches_never_panic_and_reencode_exactly(
            batch in prop::collection::vec(any::<u8>(), 0..600),
            frames in prop::collection::vec(any_frame(), 0..4),
            cut in any::<prop::sample::Index>(),
        ) {
            // Random bytes, and valid batches cut short, behind a valid header and MAC: this
            // reaches the frame decoder, which unauthenticated random bytes never do.
            let mut structured = raw_batch(&frames);
            structured.truncate(cut.index(structured.len() + 1));
            for batch in [batch, structured] {
                let bytes = seal_raw(b"G1", 1, 1, &batch);
                if bytes.len() > MAX_DATAGRAM_BYTES {
                    continue;
                }
                match decode_data(&bytes, &key()) {
                    Ok(d) => prop_assert_eq!(encode_data(&d, &key()).unwrap(), bytes),
                    // Below two bytes there is not even a frame count.
                    Err(e) => prop_assert!(
                        e.is_authentic() || bytes.len() < DATA_MIN_LEN,
                        "{}",
                        e
                    ),
                }
            }
        }

        #[test]
        fn binary_validation_agrees_with_json(f in any_frame()) {
            let bytes = seal_raw(b"G1", 1, 1, &raw_batch(std::slice::from_ref(&f)));
            let binary = decode_data(&bytes, &key()).map(|mut d| d.frames.remove(0));
            let rules = validate_frame(&f);
            match (&binary, &rules) {
                (Ok(back), Ok(())) => prop_assert_eq!(back, &stamped(std::slice::from_ref(&f), &gw("G1"))[0]),
                (Err(DecodeError::BadFrame { index: 0, reason: FrameFault::Field(e) }), Err(want)) => {
                    prop_assert_eq!(e, want)
                }
                _ => prop_assert!(false, "binary {:?} vs rules {:?}", binary, rules),
            }
            let mut b = DatagramBuilder::new(gw("G1"), SESSION);
            prop_assert_eq!(b.try_push(&f).err(), rules.clone().err().map(PushError::Invalid));
            // JSON cannot spell NaN or infinity; for finite numbers it must accept and refuse
            // the same frames, naming the same field. (Not the same message: serde_json
            // without its `float_roundtrip` feature may read a printed f64 back one ulp off.)
            if all_finite(&f) {
                let via_json = Frame::from_json(&f.to_json());
                prop_assert_eq!(
                    via_json.map(|_| ()).map_err(|e| e.field()),
                    rules.map_err(|e| e.field())
                );
            }
        }

        #[test]
        fn builder_packs_as_many_frames_as_fit(
            gateway in id(),
            frames in prop::collection::vec(frame_with(prop_oneof![short_id(), id()].boxed()), 1..120),
        ) {
            let k = key();
            let gateway = gw(&gateway);
            let header = 31 + gateway.as_str().len();
            let mut datagrams = Vec::new();
            let mut b = DatagramBuilder::new(gateway.clone(), SESSION);
            let mut used = 0;
            for f in &frames {
                match b.try_push(f) {
                    Ok(()) => used += expected_len(f),
                    Err(PushError::Full) => {
                        // Full means: this frame really would not have fitted.
                        prop_assert!(header + used + expected_len(f) + MAC_LEN > MAX_DATAGRAM_BYTES);
                        prop_assert_eq!(b.encoded_len(), header + used + MAC_LEN);
                        datagrams.push(b.finish(nz(datagrams.len() as u64 + 1), nz(1), &k));
                        b = DatagramBuilder::new(gateway.clone(), SESSION);
                        b.try_push(f).unwrap();
                        used = expected_len(f);
                    }
                    Err(e) => prop_assert!(false, "{}", e),
                }
            }
            prop_assert_eq!(b.encoded_len(), header + used + MAC_LEN);
            datagrams.push(b.finish(nz(datagrams.len() as u64 + 1), nz(1), &k));
            let mut back = Vec::new();
            for d in &datagrams {
                prop_assert!(d.len() <= MAX_DATAGRAM_BYTES);
                back.extend(decode_data(d, &k).unwrap().frames);
            }
            prop_assert_eq!(back, stamped(&frames, &gateway));
        }

        #[test]
        fn window_matches_a_set_model(
            events in prop::collection::vec((1..150u64, 0..150u64), 1..300),
        ) {
            let mut w = ReceiveWindow::new();
            let mut done = std::collections::BTreeSet::new();
            let contiguous = |done: &std::collections::BTreeSet<u64>| {
                (1..).take_while(|s| done.contains(s)).last().unwrap_or(0)
            };
            for (seq, back) in events {
                // Floors mostly stay at 1 and sometimes jump, as when a gateway sheds data.
                let floor = if back < 140 { 1 } else { seq - back % seq };
                done.extend(1..floor);
                let cum = contiguous(&done);
                let want = if done.contains(&seq) {
                    Verdict::Duplicate
                } else if seq > cum + MAX_IN_FLIGHT {
                    Verdict::OutOfWindow
                } else {
                    done.insert(seq);
                    Verdict::Accept
                };
                prop_assert_eq!(w.on_datagram(SESSION, nz(seq), nz(floor)), want);
                let cum = contiguous(&done);
                prop_assert_eq!(w.cumulative(), cum);
                let ack = w.ack(gw("G1")).unwrap();
                for s in 1..cum + 80 {
                    prop_assert_eq!(ack.covers(s), done.contains(&s), "seq {}", s);
                }
            }
        }
    }
}
