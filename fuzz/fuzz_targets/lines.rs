//! The gateway's serial line path: arbitrary bytes, cut into arbitrary chunks, through the
//! line splitter and the JSON line parser. Nothing may panic; every line handed out fits the
//! bound; every frame the parser accepts is one the datagram encoder accepts too (the two
//! validations agree) and survives its JSON form.
#![no_main]

use belfry_gateway::parse::{JsonLines, Line, LineParser, LineSplitter, MAX_LINE_BYTES};
use belfry_proto::Frame;
use belfry_proto::codec::DatagramBuilder;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&chunk, bytes)) = data.split_first() else {
        return;
    };
    let chunk = usize::from(chunk).max(1);
    let mut splitter = LineSplitter::new();
    let mut parser = JsonLines;
    for piece in bytes.chunks(chunk) {
        splitter.feed(piece, |line| {
            if let Line::Complete(l) = line {
                assert!(l.len() <= MAX_LINE_BYTES);
                if let Ok(Some(p)) = parser.parse(l, 1_800_000_000.0) {
                    let mut b = DatagramBuilder::new("G1".parse().unwrap(), 1);
                    b.try_push(&p.frame).expect("the encoder accepts what the parser accepts");
                    assert_eq!(Frame::from_json(&p.frame.to_json()).unwrap(), p.frame);
                }
            }
        });
    }
});
