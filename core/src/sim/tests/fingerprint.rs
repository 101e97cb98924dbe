//! The shipped scenarios' frames, pinned by a hash: the opt-in effects of the harder
//! simulator (correlated excess, tails, detection loss, body shadowing, survey errors,
//! outages, dwells) must leave every scenario that does not ask for them bit for bit as it
//! was. The hashes were taken from the simulator before those effects existed.

use super::*;
use crate::sim::streams::fnv1a;

/// FNV-1a over the JSON lines of every frame and the debug form of every truth sample of
/// the first `duration_s` seconds (truth positions bit for bit via `to_bits`).
fn fingerprint(text: &str, duration_s: f64) -> u64 {
    let scenario = Scenario::from_toml(text).unwrap();
    let sim = Simulator::with_options(
        &scenario,
        &SimOptions {
            duration_s: Some(duration_s),
            ..SimOptions::default()
        },
    )
    .unwrap();
    let mut parts: Vec<Vec<u8>> = Vec::new();
    for e in sim {
        match e {
            Event::Frame(f) => parts.push(f.to_json().into_bytes()),
            Event::Truth(s) => {
                let mut b = s.tag.as_str().as_bytes().to_vec();
                b.extend_from_slice(&s.t.to_bits().to_le_bytes());
                for v in s.position {
                    b.extend_from_slice(&v.to_bits().to_le_bytes());
                }
                parts.push(b);
            }
        }
    }
    let refs: Vec<&[u8]> = parts.iter().map(Vec::as_slice).collect();
    fnv1a(&refs)
}

#[test]
fn shipped_scenarios_are_bit_for_bit_unchanged() {
    let cases = [
        (
            "ceiling-room",
            include_str!("../../../../scenarios/ceiling-room.toml"),
            30.0,
        ),
        (
            "css-floor",
            include_str!("../../../../scenarios/css-floor.toml"),
            60.0,
        ),
        (
            "ultrasonic-room",
            include_str!("../../../../scenarios/ultrasonic-room.toml"),
            60.0,
        ),
        (
            "warehouse",
            include_str!("../../../../scenarios/warehouse.toml"),
            20.0,
        ),
        ("MIXED", super::MIXED, 20.0),
    ];
    let got: Vec<(&str, u64)> = cases
        .iter()
        .map(|(name, text, d)| (*name, fingerprint(text, *d)))
        .collect();
    let expected: [(&str, u64); 5] = [
        ("ceiling-room", 0x7479_7224_6200_0a74),
        ("css-floor", 0xc845_b9ac_613e_7747),
        ("ultrasonic-room", 0x62c4_ca45_bd51_48ac),
        ("warehouse", 0x6d9a_9c1b_5031_7ca3),
        ("MIXED", 0x4a7c_9ca5_e1ec_bc60),
    ];
    assert_eq!(got, expected);
}
