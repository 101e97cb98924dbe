//! The codec's tests: the byte vectors of `docs/protocol.md`, every rejection path, keys, and
//! the properties (encode-decode identity, no panics on any input, binary and JSON validation
//! agreeing).

use std::num::NonZeroU64;

use hmac::{Hmac, Mac};
use proptest::prelude::*;
use sha2::Sha256;

use super::data::write_frame;
use super::*;
use crate::frame::{Body, FieldError, Frame, Odometry, validate_frame};
use crate::ids::{AnchorId, GatewayId, IdError};
use crate::testing::{any_frame, frame, frame_with, id, short_id};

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
/// Vector 3: the ack for cumulative 41 with 43 and 45 received (the short form, as every
/// server sent it before the refusal report and as a server still sends it).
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
/// Vector 4: the same ack extended with the refusal report: 120 frames of the session
/// refused, the latest for a time too far in the future.
const VECTOR_ACK_REFUSED: &str = concat!(
    "01",                                                               // version
    "02",                                                               // kind ACK
    "4800",                                                             // length 72
    "024731",                                                           // gateway "G1"
    "00401e18240a0600",                                                 // session
    "2900000000000000",                                                 // cumulative 41
    "0500000000000000",                                                 // 43 and 45 too
    "7800000000000000",                                                 // 120 frames refused
    "01",                                                               // last: time_future
    "4ef73299f8ba7a1b0b18744206973449203f43411d6c952bc79c0ed2bc6214a7", // MAC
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
        refusals: None,
    }
}

fn vector_ack_refused() -> Ack {
    Ack {
        refusals: Some(Refusals {
            frames: 120,
            last: Some(RefusalReason::TimeFuture),
        }),
        ..vector_ack()
    }
}

/// An ack assembled by hand: the short form's fields, then `extra` (the refusal report, or
/// anything), with the declared length and MAC filled in.
fn seal_raw_ack(extra: &[u8]) -> Vec<u8> {
    let mut v: Vec<u8> = vec![0x01, 0x02, 0, 0, 0x02, b'G', b'1'];
    v.extend_from_slice(&SESSION.to_le_bytes());
    v.extend_from_slice(&41u64.to_le_bytes());
    v.extend_from_slice(&5u64.to_le_bytes());
    v.extend_from_slice(extra);
    let total = u16::try_from(v.len() + MAC_LEN).unwrap();
    v[2..4].copy_from_slice(&total.to_le_bytes());
    v.extend_from_slice(&reference_mac(&hex::decode(KEY_HEX).unwrap(), &v));
    v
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

#[test]
fn extended_ack_vector_matches_a_hand_assembled_datagram() {
    let mut report = 120u64.to_le_bytes().to_vec();
    report.push(0x01);
    let v = seal_raw_ack(&report);
    assert_eq!(v.len(), 72);
    let built = encode_ack(&vector_ack_refused(), &key());
    assert_eq!(hex::encode(&built), hex::encode(&v));
    assert_eq!(hex::encode(&built), VECTOR_ACK_REFUSED);
    assert_eq!(decode_ack(&built, &key()).unwrap(), vector_ack_refused());
}

/// The short form is what every server sent before the refusal report: its bytes (vector 3,
/// pinned as hex, not re-encoded) still decode, as "no report".
#[test]
fn the_short_ack_of_before_the_report_still_decodes() {
    let old = hex::decode(VECTOR_ACK).unwrap();
    assert_eq!(old.len(), 63);
    let ack = decode_ack(&old, &key()).unwrap();
    assert_eq!(ack.refusals, None);
    assert_eq!(ack, vector_ack());
    assert_eq!(seal_raw_ack(&[]), old);
}

/// Only the two lengths exist: anything else after the bitmap is `bad_length`, checked
/// before the MAC.
#[test]
fn an_ack_of_neither_length_is_refused() {
    for extra in [1, 8, 10, 17] {
        let bytes = seal_raw_ack(&vec![0x01; extra]);
        assert_eq!(
            decode_ack(&bytes, &key()),
            Err(DecodeError::BadLength(u16::try_from(bytes.len()).unwrap())),
            "{extra} extra bytes"
        );
    }
}

/// A reason code this build does not know is kept, not refused (a newer server's ack must
/// still acknowledge), and "no reason" is 0x00.
#[test]
fn unknown_refusal_reasons_are_kept_and_zero_is_none() {
    let mut report = 3u64.to_le_bytes().to_vec();
    report.push(0x7f);
    let bytes = seal_raw_ack(&report);
    let ack = decode_ack(&bytes, &key()).unwrap();
    let r = ack.refusals.unwrap();
    assert_eq!((r.frames, r.last), (3, Some(RefusalReason::Other(0x7f))));
    assert_eq!(encode_ack(&ack, &key()), bytes);
    assert_eq!(RefusalReason::from_code(0), None);
    for r in [
        RefusalReason::TimeFuture,
        RefusalReason::TimePast,
        RefusalReason::BadFrame,
        RefusalReason::Other(0x42),
    ] {
        assert_eq!(RefusalReason::from_code(r.code()), Some(r));
    }
    assert_eq!(
        serde_json::to_string(&RefusalReason::TimeFuture).unwrap(),
        r#""time_future""#
    );
    let none = Ack {
        refusals: Some(Refusals {
            frames: 0,
            last: None,
        }),
        ..vector_ack()
    };
    let bytes = encode_ack(&none, &key());
    assert_eq!(bytes[bytes.len() - MAC_LEN - 1], 0x00);
    assert_eq!(decode_ack(&bytes, &key()).unwrap(), none);
}

#[test]
fn declared_frames_reads_the_count_field() {
    assert_eq!(declared_frames(&vector_data()), Some(5));
    assert_eq!(declared_frames(&build("G1", &[], 2, 1)), Some(0));
    assert_eq!(declared_frames(&vector_data()[..40]), None);
    assert_eq!(declared_frames(&encode_ack(&vector_ack(), &key())), None);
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
    for ack in [vector_ack(), vector_ack_refused()] {
        let ack = encode_ack(&ack, &k);
        for n in 0..ack.len() {
            let e = decode_ack(&ack[..n], &k).unwrap_err();
            assert!(matches!(e, DecodeError::Truncated { .. }), "{n}: {e}");
        }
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
    let extended = encode_ack(&vector_ack_refused(), &k);
    for ack in [ack, extended] {
        for bit in 0..ack.len() * 8 {
            let mut d = ack.clone();
            d[bit / 8] ^= 1 << (bit % 8);
            assert!(decode_ack(&d, &k).is_err(), "bit {bit}");
        }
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
// Properties

fn all_finite(f: &Frame) -> bool {
    let vals: Vec<f64> = match &f.body {
        Body::Toa { tof_s, temp_c, .. } => [Some(*tof_s), *temp_c].into_iter().flatten().collect(),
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
        report in prop::option::of((any::<u64>(), any::<u8>())),
    ) {
        let refusals = report.map(|(frames, code)| Refusals { frames, last: RefusalReason::from_code(code) });
        let ack = Ack { gateway: gw(&gateway), session, cumulative, selective, refusals };
        let bytes = encode_ack(&ack, &key());
        let len = if refusals.is_some() { 70 } else { 61 };
        prop_assert_eq!(bytes.len(), len + gateway.len());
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
}
