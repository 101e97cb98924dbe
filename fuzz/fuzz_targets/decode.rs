//! Fuzzes the datagram decoder the way rustls fuzzes its message codec: decode, and whatever
//! decodes must re-encode to exactly the input bytes. Any panic is a bug, including the
//! asserts below.
//!
//! A fuzzer cannot forge HMAC-SHA256, so each input is tried twice: as received (which
//! exercises everything up to the MAC check), and *signed*: the input is taken as everything
//! before the MAC, its length field is patched and a valid MAC appended, which lets the fuzzer
//! reach the post-MAC header checks and the frame decoder. The input is also fed to the JSON
//! parser, and the two forms of a frame are held to accept the same frames.

#![no_main]

use std::num::NonZeroU64;
use std::sync::LazyLock;

use belfry_proto::codec::{
    DatagramBuilder, GatewayKey, MAC_LEN, MAX_DATAGRAM_BYTES, decode_ack, decode_data, encode_ack,
    encode_data, peek_gateway,
};
use belfry_proto::{Frame, GatewayId};
use libfuzzer_sys::fuzz_target;

static KEY: LazyLock<GatewayKey> = LazyLock::new(|| {
    GatewayKey::from_hex("00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff")
        .expect("fixed key")
});

fuzz_target!(|data: &[u8]| {
    let key = &*KEY;
    check(data, key);

    if data.len() >= 4 && data.len() + MAC_LEN <= MAX_DATAGRAM_BYTES {
        let mut signed = data.to_vec();
        let total = u16::try_from(signed.len() + MAC_LEN).expect("at most 1400");
        signed[2..4].copy_from_slice(&total.to_le_bytes());
        let mac = key.mac(&signed);
        signed.extend_from_slice(&mac);
        check(&signed, key);
    }

    if let Ok(text) = std::str::from_utf8(data) {
        if let Ok(frame) = Frame::from_json(text) {
            // Whatever JSON accepts, the binary form accepts and gives back unchanged.
            let gateway = GatewayId::new("fuzz").expect("valid id");
            let mut b = DatagramBuilder::new(gateway.clone(), 1);
            b.try_push(&frame)
                .expect("a frame JSON accepts is valid in binary");
            let bytes = b.finish(NonZeroU64::MIN, NonZeroU64::MIN, key);
            let back = decode_data(&bytes, key).expect("own datagram decodes");
            let want = Frame {
                gateway: Some(gateway),
                ..frame
            };
            assert_eq!(back.frames, [want]);
        }
    }
});

fn check(bytes: &[u8], key: &GatewayKey) {
    match decode_data(bytes, key) {
        Ok(d) => {
            let again = encode_data(&d, key).expect("a decoded datagram re-encodes");
            assert_eq!(
                again, bytes,
                "data datagram does not re-encode to its bytes"
            );
            assert_eq!(peek_gateway(bytes).as_ref(), Ok(&d.header));
            for f in &d.frames {
                // Whatever the binary form accepts, JSON accepts too.
                assert!(Frame::from_json(&f.to_json()).is_ok(), "{f:?}");
            }
        }
        Err(e) => {
            let _ = e.reason();
            // An authentic failure implies a readable header.
            if e.is_authentic() {
                assert!(peek_gateway(bytes).is_ok());
            }
        }
    }
    if let Ok(ack) = decode_ack(bytes, key) {
        assert_eq!(
            encode_ack(&ack, key),
            bytes,
            "ack does not re-encode to its bytes"
        );
    }
}
