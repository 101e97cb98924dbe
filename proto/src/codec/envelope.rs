//! The envelope of every datagram: the checks that come before anything else is read.
//!
//! [`open`] checks, in this order, size, version, kind and declared length, and splits off
//! the MAC; only then do the data and ack decoders read their header fields, verify the MAC,
//! and (data only) read the frames. The order is what makes forged input cost one HMAC and
//! never a frame parse.

use super::{
    ACK_MIN_LEN, DATA_MIN_LEN, DecodeError, KIND_DATA, MAC_LEN, MAX_DATAGRAM_BYTES, PREFIX_LEN,
    ReadError, Reader, VERSION,
};
use crate::ids::{GatewayId, IdError};

/// A datagram whose prefix and declared length have been checked.
pub(super) struct Envelope<'a> {
    /// The declared (and received) length.
    pub(super) declared: usize,
    /// The fields after the prefix, up to the MAC.
    pub(super) fields: Reader<'a>,
    /// Everything the MAC covers.
    pub(super) signed: &'a [u8],
    /// The MAC.
    pub(super) mac: &'a [u8],
}

pub(super) fn truncated(len: usize, e: ReadError) -> DecodeError {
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
pub(super) fn open(bytes: &[u8], kind: u8) -> Result<Envelope<'_>, DecodeError> {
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

/// The characters of a length-prefixed id, not yet checked against the id rules. Bytes that
/// are not UTF-8 cannot be a valid id; they are reported as U+FFFD.
pub(super) fn read_id_str<'a>(r: &mut Reader<'a>) -> Result<Result<&'a str, IdError>, ReadError> {
    let n = r.u8()?;
    let bytes = r.take(usize::from(n))?;
    Ok(std::str::from_utf8(bytes).map_err(|_| IdError::BadChar(char::REPLACEMENT_CHARACTER)))
}

pub(super) fn read_gateway(r: &mut Reader<'_>, len: usize) -> Result<GatewayId, DecodeError> {
    let s = read_id_str(r)
        .map_err(|e| truncated(len, e))?
        .map_err(DecodeError::BadId)?;
    GatewayId::new(s).map_err(DecodeError::BadId)
}
