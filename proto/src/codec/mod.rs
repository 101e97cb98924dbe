//! The binary datagram format between beacon gateways and the server.
//!
//! This module owns the bytes on the UDP link, specified byte for byte in `docs/protocol.md`:
//! the *data* datagram (gateway -> server: header, a batch of frames, an HMAC-SHA256 trailer),
//! the *ack* datagram (server -> gateway: cumulative and selective acknowledgement and, in its
//! extended form, the count of the session's frames the server refused; also authenticated),
//! the keys ([`GatewayKey`]) and the gateway-side packer ([`DatagramBuilder`]).
//! It does no I/O and reads no clock: the server's ingest task and the gateway's uplink drive
//! it. Which datagrams were received, and what to acknowledge, is the link's bookkeeping, not
//! the format's: it lives in `belfry-uplink` (`ReceiveWindow`, `Uplink`).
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
//!
//! One concept per file: `reader` (the bounded cursor and its writer), `key` (the HMAC
//! key), `envelope` (the checks every datagram passes first: size, version, kind, declared
//! length, and the split of the MAC), `data` (data datagrams and the frames' binary form),
//! `ack` (ack datagrams), `error` (why a datagram or frame is refused). Every public item is
//! re-exported here, so `belfry_proto::codec::X` is the path to use.

mod ack;
mod data;
mod envelope;
mod error;
mod key;
mod reader;

pub use ack::{Ack, RefusalReason, Refusals, decode_ack, encode_ack};
pub use data::{
    DataDatagram, DataHeader, DatagramBuilder, declared_frames, decode_data, encode_data,
    peek_gateway,
};
pub use error::{DecodeError, FrameFault, PushError};
pub use key::{GatewayKey, KeyError};
pub use reader::{ReadError, Reader, Writer};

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
/// The refusal report of an extended ack, after the bitmap: refused frames, last reason.
const ACK_REFUSALS_LEN: usize = 8 + 1;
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

#[cfg(test)]
mod tests;
