//! Timestamps.
//!
//! Every frame carries `t`, the measurement time in Unix seconds as an `f64` on the gateway's
//! synchronised clock. An `f64` keeps about a microsecond of resolution for present-day Unix
//! times, which is finer than any ranging epoch, so no newtype wraps it; this module only owns
//! the checks that a time is usable.

/// The earliest time accepted in a frame: 1970-01-01. Negative times are never valid.
pub const MIN_T: f64 = 0.0;
/// The latest time accepted in a frame: year 2200. Beyond that a value is a unit mistake
/// (milliseconds instead of seconds) rather than a real time.
pub const MAX_T: f64 = 7_258_118_400.0;

/// Whether `t` is a usable frame time: finite and within [`MIN_T`, `MAX_T`].
#[must_use]
pub fn is_valid_t(t: f64) -> bool {
    t.is_finite() && (MIN_T..=MAX_T).contains(&t)
}

/// Now, Unix seconds (`f64`), from the system clock; 0 for a clock before 1970.
///
/// The one place the binaries read the wall clock as a Unix time (the server's `now` for
/// stored rows, `/api/v1/tags`' lost check and the floor plan's `updated_t`; the gateway's
/// frame times; the test kit). The sans-IO crates never call it: their time comes in as an
/// argument.
#[must_use]
pub fn now_unix_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}
