//! Proptest strategies for frames, shared by the tests of every crate that handles them.
//!
//! Compiled for this crate's own tests and, behind the `testing` feature, for other crates'
//! dev-dependencies (`belfry-proto = { workspace = true, features = ["testing"] }`), so that
//! the JSON parser's tests (`frame.rs`) and the codec's tests draw from the same frames.
//! [`frame`] and [`frame_with`] build valid frames only (valid by construction, so a failed
//! round trip is a bug, never bad luck); [`any_frame`] and [`num`] probe the plausibility
//! limits with any number at all, valid or not.

use proptest::prelude::*;

use crate::frame::{Body, Frame, Odometry};
use crate::ids::{AnchorId, GatewayId, TagId};

/// Valid ids of any allowed length (1 to 64 characters of `[A-Za-z0-9._:-]`).
pub fn id() -> impl Strategy<Value = String> {
    "[A-Za-z0-9._:-]{1,64}"
}

/// Valid ids of at most 6 characters, so that many frames fit into one datagram.
pub fn short_id() -> impl Strategy<Value = String> {
    "[A-Za-z0-9._:-]{1,6}"
}

/// Valid frames (every value within its plausibility limits) with ids from `ids`.
pub fn frame_with(ids: BoxedStrategy<String>) -> impl Strategy<Value = Frame> {
    let dur = 0.0..1.0f64;
    let body = prop_oneof![
        (
            ids.clone(),
            dur.clone(),
            proptest::option::of(-50.0..80.0f64)
        )
            .prop_map(|(a, tof_s, temp_c)| Body::Toa {
                anchor: AnchorId::new(&a).unwrap(),
                tof_s,
                temp_c
            }),
        (ids.clone(), dur.clone(), dur.clone(), dur.clone(), dur).prop_map(|(a, w, x, y, z)| {
            Body::Twr {
                anchor: AnchorId::new(&a).unwrap(),
                round_a_s: w,
                reply_a_s: x,
                round_b_s: y,
                reply_b_s: z,
            }
        }),
        (ids.clone(), 0.0..1e4f64).prop_map(|(a, d)| Body::Range {
            anchor: AnchorId::new(&a).unwrap(),
            distance_m: d
        }),
        (
            -1e3..1e3f64,
            -1e3..1e3f64,
            proptest::option::of(-1e3..1e3f64)
        )
            .prop_map(|(dx_m, dy_m, dz_m)| Body::Odom(Odometry::Displacement {
                dx_m,
                dy_m,
                dz_m
            })),
        (-100.0..100.0f64, -7.0..7.0f64).prop_map(|(speed_mps, heading_rad)| {
            Body::Odom(Odometry::Velocity {
                speed_mps,
                heading_rad,
            })
        }),
    ];
    (0.0..4e9f64, ids.clone(), proptest::option::of(ids), body).prop_map(|(t, tag, g, body)| {
        Frame {
            t,
            tag: TagId::new(&tag).unwrap(),
            gateway: g.map(|g| GatewayId::new(&g).unwrap()),
            body,
        }
    })
}

/// Valid frames with ids of any allowed length.
pub fn frame() -> impl Strategy<Value = Frame> {
    frame_with(id().boxed())
}

/// Numbers that probe the plausibility limits: anything, and the edges.
pub fn num() -> impl Strategy<Value = f64> {
    prop_oneof![
        any::<f64>(),
        -2e4..2e4f64,
        prop::sample::select(vec![
            0.0,
            -0.0,
            1.0,
            1.000_000_000_000_000_2,
            -1e-300,
            1e3,
            -1e3,
            1e4,
            90.0,
            -60.0,
            100.0,
            -100.0,
            7_258_118_400.0,
            7_258_118_401.0,
            f64::INFINITY,
            f64::NAN,
        ]),
    ]
}

/// Frames whose numbers are anything, valid or not.
pub fn any_frame() -> impl Strategy<Value = Frame> {
    let body = prop_oneof![
        (num(), proptest::option::of(num())).prop_map(|(tof_s, temp_c)| Body::Toa {
            anchor: AnchorId::new("U1").unwrap(),
            tof_s,
            temp_c
        }),
        (num(), num(), num(), num()).prop_map(|(w, x, y, z)| Body::Twr {
            anchor: AnchorId::new("A1").unwrap(),
            round_a_s: w,
            reply_a_s: x,
            round_b_s: y,
            reply_b_s: z
        }),
        num().prop_map(|d| Body::Range {
            anchor: AnchorId::new("A1").unwrap(),
            distance_m: d
        }),
        (num(), num(), proptest::option::of(num())).prop_map(|(dx_m, dy_m, dz_m)| {
            Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m })
        }),
        (num(), num()).prop_map(|(speed_mps, heading_rad)| {
            Body::Odom(Odometry::Velocity {
                speed_mps,
                heading_rad,
            })
        }),
    ];
    (prop_oneof![num(), 0.0..8e9f64], body).prop_map(|(t, body)| Frame {
        t,
        tag: TagId::new("T1").unwrap(),
        gateway: None,
        body,
    })
}

/// Feeds untrusted bytes to every parser of the API's inputs: as a query string into each
/// query type (with `serde_urlencoded`, what axum's `Query` uses) and as a JSON body into an
/// anchor, a zone, a tag registry entry and a registry import. Nothing may panic, and whatever parses must serialize and parse back to the same
/// text (a value the server accepted could otherwise be echoed or stored as something else).
/// Shared by the fuzz target `api` and this crate's proptest over arbitrary bytes.
///
/// # Panics
/// On a round trip that changes the value: a bug.
pub fn check_api_input(bytes: &[u8]) {
    use crate::api::{
        Anchor, FloorplanGetQuery, FloorplanQuery, GeometryQuery, GridQuery, RegistryImport,
        StreamQuery, TagInfo, TrackQuery, ZoneBody,
    };
    fn query<T: serde::Serialize + serde::de::DeserializeOwned>(bytes: &[u8]) {
        if let Ok(q) = serde_urlencoded::from_bytes::<T>(bytes) {
            let text = serde_urlencoded::to_string(&q).expect("a parsed query serializes");
            let back: T = serde_urlencoded::from_str(&text).expect("its own query parses");
            assert_eq!(
                serde_urlencoded::to_string(&back).expect("serializes"),
                text,
                "query round trip"
            );
        }
    }
    query::<TrackQuery>(bytes);
    query::<StreamQuery>(bytes);
    query::<GeometryQuery>(bytes);
    query::<GridQuery>(bytes);
    query::<FloorplanQuery>(bytes);
    query::<FloorplanGetQuery>(bytes);
    fn body<T: serde::Serialize + serde::de::DeserializeOwned>(bytes: &[u8], what: &str) {
        if let Ok(a) = serde_json::from_slice::<T>(bytes) {
            let text = serde_json::to_string(&a).expect("a parsed body serializes");
            let back: T = serde_json::from_str(&text).expect("its own JSON parses");
            assert_eq!(
                serde_json::to_string(&back).expect("serializes"),
                text,
                "{what} round trip"
            );
        }
    }
    body::<Anchor>(bytes, "anchor");
    body::<TagInfo>(bytes, "tag info");
    body::<RegistryImport>(bytes, "registry import");
    // Validation never panics, whatever the info holds.
    if let Ok(info) = serde_json::from_slice::<TagInfo>(bytes) {
        let _ = info.validate();
    }
    // A zone body: validation (the self-intersection check included) never panics, and a
    // body it accepts round-trips.
    if let Ok(z) = serde_json::from_slice::<ZoneBody>(bytes) {
        let id = crate::ZoneId::new("z").expect("a valid id");
        if let Ok(zone) = z.clone().into_zone(id) {
            let text = serde_json::to_string(&zone).expect("a zone serializes");
            let back: crate::api::Zone = serde_json::from_str(&text).expect("its JSON parses");
            assert_eq!(back.validate(), Ok(()), "a valid zone stays valid");
        }
    }
}
