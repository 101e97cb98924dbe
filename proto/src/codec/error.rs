//! Why a datagram is refused ([`DecodeError`], with its metric label), what is wrong with one
//! frame of an authentic datagram ([`FrameFault`]), and why a frame cannot be packed
//! ([`PushError`]).

use super::ReadError;
use crate::frame::FieldError;
use crate::ids::IdError;

/// Why a received datagram is dropped. Each variant is one reason the server counts (see
/// [`DecodeError::reason`]); all but [`DecodeError::BadFrame`] are found before or by the MAC
/// check, so they say nothing trustworthy about who sent the datagram.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DecodeError {
    /// Longer than [`MAX_DATAGRAM_BYTES`](super::MAX_DATAGRAM_BYTES).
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
    /// The first byte is not [`VERSION`](super::VERSION).
    #[error("unsupported protocol version 0x{0:02x} (this build speaks 0x01)")]
    BadVersion(u8),
    /// The second byte is not the kind this decoder expects ([`KIND_DATA`](super::KIND_DATA) or [`KIND_ACK`](super::KIND_ACK)).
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
    /// [`peek_gateway`](super::peek_gateway) returned for it is then authentic, and the server acknowledges its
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
