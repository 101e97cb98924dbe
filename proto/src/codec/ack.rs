//! Ack datagrams (server -> gateway): what the server has received of one gateway session,
//! sealed with that gateway's key.

use super::envelope::{open, read_gateway, truncated};
use super::{ACK_FIXED_LEN, DecodeError, GatewayKey, KIND_ACK, VERSION, Writer};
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
