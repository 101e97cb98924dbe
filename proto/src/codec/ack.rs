//! Ack datagrams (server -> gateway): what the server has received of one gateway session,
//! and, in the extended form, how many of that session's frames it refused, sealed with that
//! gateway's key.
//!
//! Two lengths, one kind byte (`docs/protocol.md`, "Ack datagram"): the original
//! `61 + L` bytes, and `70 + L` bytes with the refusal report ([`Refusals`]) after the
//! bitmap. The decoder takes both and tells them apart by what is left after the bitmap;
//! [`Ack::refusals`] is `None` for the short form, so decode and re-encode give back the same
//! bytes either way. A server sends the short form always and, once it has refused frames of
//! the session, the extended form just before it: a gateway built before the extension
//! refuses the longer datagram (a `bad_length`) and goes on with the short one.

use serde::Serialize;

use super::envelope::{open, read_gateway, truncated};
use super::{ACK_FIXED_LEN, ACK_REFUSALS_LEN, DecodeError, GatewayKey, KIND_ACK, VERSION, Writer};
use crate::ids::GatewayId;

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
    /// The refusal report of the extended form; `None`: the short form, which says nothing
    /// about refusals (a server that refused nothing of the session, or one that predates
    /// the report).
    pub refusals: Option<Refusals>,
}

/// Frames of a session the server received, acknowledged, and refused: an acknowledged
/// datagram is not resent, so without this report its refused frames would be lost without
/// the gateway knowing.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Refusals {
    /// Frames of this session refused so far, cumulative from the session's first datagram,
    /// so a lost ack loses nothing: the next one carries the total. Counted in frames as the
    /// gateway packed them, and part of what the acks acknowledge.
    pub frames: u64,
    /// Why the most recent refusal happened; `None` only while `frames` is 0.
    pub last: Option<RefusalReason>,
}

/// Why the server refused frames of an acknowledged datagram: the `last reason` byte of the
/// extended ack. The labels are those of the server's metrics for the same drops.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum RefusalReason {
    /// `0x01`: `t` more than the server's future limit (60 s) ahead of its clock
    /// (`belfry_frames_dropped_total{reason="time_future"}`): a gateway clock that runs ahead,
    /// or a recording replayed faster than real time from now.
    TimeFuture,
    /// `0x02`: `t` more than the server's age limit (1 h) behind its clock
    /// (`reason="time_past"`).
    TimePast,
    /// `0x03`: a frame of the datagram does not decode (`bad_frame`), so every frame of that
    /// datagram is dropped.
    BadFrame,
    /// A code this build does not know (from a newer server); never `0x00`, which is "no
    /// reason" (`None`).
    Other(u8),
}

impl RefusalReason {
    /// The byte on the wire.
    #[must_use]
    pub fn code(self) -> u8 {
        match self {
            Self::TimeFuture => 0x01,
            Self::TimePast => 0x02,
            Self::BadFrame => 0x03,
            Self::Other(c) => c,
        }
    }

    /// The reason of a wire byte; `None` for `0x00` (no refusal yet). Unknown codes are
    /// kept ([`RefusalReason::Other`]), not refused: a newer server's reason must not make
    /// an older gateway drop the ack.
    #[must_use]
    pub fn from_code(code: u8) -> Option<Self> {
        match code {
            0x00 => None,
            0x01 => Some(Self::TimeFuture),
            0x02 => Some(Self::TimePast),
            0x03 => Some(Self::BadFrame),
            c => Some(Self::Other(c)),
        }
    }

    /// A stable `snake_case` label (the server's metric label for the same drop; `other` for
    /// an unknown code).
    #[must_use]
    pub fn label(self) -> &'static str {
        match self {
            Self::TimeFuture => "time_future",
            Self::TimePast => "time_past",
            Self::BadFrame => "bad_frame",
            Self::Other(_) => "other",
        }
    }
}

impl std::fmt::Display for RefusalReason {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Other(c) => write!(f, "reason 0x{c:02x}"),
            r => f.write_str(r.label()),
        }
    }
}

/// Serialised as its label (`"time_future"`), as the gateway's status JSON shows it.
impl Serialize for RefusalReason {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(self.label())
    }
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
/// discard data the server never got. With [`Ack::refusals`] the extended form, else the
/// short one.
#[must_use]
pub fn encode_ack(ack: &Ack, key: &GatewayKey) -> Vec<u8> {
    let extra = if ack.refusals.is_some() {
        ACK_REFUSALS_LEN
    } else {
        0
    };
    let total = ACK_FIXED_LEN + ack.gateway.as_str().len() + extra;
    let mut out = Vec::with_capacity(total);
    let mut w = Writer::new(&mut out);
    w.u8(VERSION);
    w.u8(KIND_ACK);
    // At most 70 + 64 bytes.
    w.u16(u16::try_from(total).unwrap_or(u16::MAX));
    w.id(ack.gateway.as_str());
    w.u64(ack.session);
    w.u64(ack.cumulative);
    w.u64(ack.selective);
    if let Some(r) = &ack.refusals {
        w.u64(r.frames);
        w.u8(r.last.map_or(0x00, RefusalReason::code));
    }
    let mac = key.mac(&out);
    out.extend_from_slice(&mac);
    out
}

/// Verifies and decodes an ack, short or extended. The caller checks that `gateway` and
/// `session` are its own.
///
/// # Errors
/// A structural [`DecodeError`] (a length that is neither form's is [`DecodeError::BadLength`])
/// or [`DecodeError::BadMac`].
pub fn decode_ack(bytes: &[u8], key: &GatewayKey) -> Result<Ack, DecodeError> {
    let mut env = open(bytes, KIND_ACK)?;
    let len = env.declared;
    let r = &mut env.fields;
    let gateway = read_gateway(r, len)?;
    let short = |e| truncated(len, e);
    let session = r.u64().map_err(short)?;
    let cumulative = r.u64().map_err(short)?;
    let selective = r.u64().map_err(short)?;
    // Besides the id an ack has one optional part, so its length is one of two, fixed by the
    // id: nothing more (short form), or the refusal report (extended form).
    let refusals = match r.left() {
        0 => None,
        ACK_REFUSALS_LEN => {
            let frames = r.u64().map_err(short)?;
            let last = RefusalReason::from_code(r.u8().map_err(short)?);
            Some(Refusals { frames, last })
        }
        _ => {
            return Err(DecodeError::BadLength(
                u16::try_from(len).unwrap_or(u16::MAX),
            ));
        }
    };
    if !key.verify(env.signed, env.mac) {
        return Err(DecodeError::BadMac);
    }
    Ok(Ack {
        gateway,
        session,
        cumulative,
        selective,
        refusals,
    })
}
