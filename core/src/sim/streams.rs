//! The seeded random streams: one ChaCha8 stream per purpose of each tag and anchor, keyed
//! by the seed and the owner's id (not its index), so that adding, removing or reordering a
//! tag, or changing one noise setting, leaves every other stream unchanged.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

/// FNV-1a over the parts: a stable hash (std's hasher may change between releases, and the
/// streams must not).
pub(super) fn fnv1a(parts: &[&[u8]]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for &b in *part {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
        // Separator, so that ("ab", "c") and ("a", "bc") differ.
        h ^= 0xff;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

/// What a random stream is for; each purpose of each tag or anchor has its own stream, so
/// that, e.g., turning the odometry noise up does not change the ranging noise.
#[derive(Clone, Copy)]
pub(super) enum Purpose {
    Motion = 0,
    Ranging = 1,
    Odometry = 2,
    Clock = 3,
    /// An anchor's survey error.
    Survey = 4,
    /// The excess field of an anchor and obstacle.
    Field = 5,
    /// A tag's body-shadowing excess per epoch.
    Body = 6,
    /// A tag's detection-loss draws.
    Loss = 7,
    /// An anchor's random outages.
    Outage = 8,
    /// The facing of a still wearer.
    Facing = 9,
}

/// ChaCha8 keyed by the seed, on a stream chosen by the owner's kind, id and purpose.
pub(super) fn stream(seed: u64, kind: &str, id: &str, purpose: Purpose) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(fnv1a(&[kind.as_bytes(), id.as_bytes(), &[purpose as u8]]));
    rng
}

pub(super) fn normal(rng: &mut ChaCha8Rng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}
