//! Fuzzes the parsers of the HTTP API's inputs: every query type as axum's `Query` reads it
//! and the anchor body as JSON. Nothing may panic; whatever parses must round-trip
//! (`belfry_proto::testing::check_api_input`, which a proptest also runs on stable).

#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    belfry_proto::testing::check_api_input(data);
});
