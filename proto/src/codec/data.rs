//! Data datagrams (gateway -> server): the header, the packer ([`DatagramBuilder`]), the
//! decoder, and the binary form of each frame type.

use std::num::NonZeroU64;

use super::envelope::{Envelope, open, read_gateway, read_id_str, truncated};
use super::{
    ABSENT, DATA_FIXED_LEN, DecodeError, FrameFault, GatewayKey, KIND_DATA, MAC_LEN,
    MAX_DATAGRAM_BYTES, MIN_FRAME_LEN, PRESENT, PushError, Reader, TYPE_ODOM_DISPLACEMENT,
    TYPE_ODOM_VELOCITY, TYPE_RANGE, TYPE_TOA, TYPE_TWR, VERSION, Writer,
};
use crate::frame::{Body, FieldError, Frame, Odometry, validate_body, validate_frame, validate_t};
use crate::ids::{AnchorId, GatewayId, IdError, TagId};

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

/// The frame count a data datagram declares (the field after the header), without
/// verifying the MAC or reading a frame; `None` when the datagram's structure does not get
/// that far. For the server's accounting of an authentic datagram that failed with
/// [`DecodeError::BadFrame`]: every frame the gateway packed into it is refused, and the
/// count says how many that is.
#[must_use]
pub fn declared_frames(bytes: &[u8]) -> Option<u16> {
    let mut env = open(bytes, KIND_DATA).ok()?;
    data_header(&mut env).ok()?;
    env.fields.u16().ok()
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
pub(super) fn write_frame(w: &mut Writer<'_>, frame: &Frame) {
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
