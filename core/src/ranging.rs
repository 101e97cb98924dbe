//! From a ranging frame to a distance.
//!
//! Ultrasonic time of arrival uses the temperature-compensated speed of sound; RF two-way
//! ranging uses the double-sided formulas. The asymmetric formula
//! `T = (Tr1*Tr2 - Tp1*Tp2) / (Tr1 + Tr2 + Tp1 + Tp2)` is the default: it is exact for any pair
//! of reply delays (the symmetric `(Tr1 - Tp1 + Tr2 - Tp2) / 4` is only exact when they are
//! equal) and its clock-drift error is `tof * (e_a + e_b) / 2`, picoseconds for ppm crystals,
//! while the symmetric formula's drift error grows with `(e_a - e_b) * (Tp_a - Tp_b) / 4`, which
//! for 20 ppm and a 100 us reply-delay difference is already 0.3 m. Both are kept because some
//! hardware reports only what the symmetric formula needs to be right.

use belfry_proto::Body;

// Only the two enums: the anchor's configuration comes in as the plain values below, so that
// this module is a leaf that `config` and `sim` can both depend on.
use crate::config::{Ranging, TwrFormula};

/// Temperature assumed when neither the frame nor the anchor gives one, degrees Celsius.
pub const DEFAULT_TEMPERATURE_C: f64 = 20.0;
/// Ultrasonic carrier frequency assumed when the anchor gives none, Hz.
pub const DEFAULT_ULTRASONIC_FREQUENCY_HZ: f64 = 25_000.0;
/// Speed of light in vacuum, m/s (the RF flight-time constant of the spec).
pub const SPEED_OF_LIGHT_MPS: f64 = 299_792_458.0;

/// Why a frame gives no usable range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RangingError {
    /// The timings give a negative time of flight (a reply delay longer than its round).
    #[error("two-way ranging timings give a negative time of flight ({tof_s:e} s)")]
    NegativeTof {
        /// The computed time of flight.
        tof_s: f64,
    },
    /// The frame type cannot come from this anchor's technology.
    #[error("a {frame} frame cannot come from a {ranging:?} anchor")]
    Mismatch {
        /// The frame type.
        frame: &'static str,
        /// The anchor's technology.
        ranging: Ranging,
    },
    /// Odometry frames carry no range.
    #[error("odometry frames carry no range")]
    NotARange,
}

/// Speed of sound in air at `temp_c` degrees Celsius: `331.5 + 0.607 T` m/s.
#[must_use]
pub fn speed_of_sound_mps(temp_c: f64) -> f64 {
    331.5 + 0.607 * temp_c
}

/// Wavelength of the ultrasonic carrier, metres: the default bound of a threshold detector's
/// range error (about 1.37 cm at 25 kHz and 20 C).
#[must_use]
pub fn ultrasonic_wavelength_m(temp_c: f64, frequency_hz: f64) -> f64 {
    speed_of_sound_mps(temp_c) / frequency_hz
}

/// Ultrasonic range from a time of flight, metres.
#[must_use]
pub fn toa_range_m(tof_s: f64, temp_c: f64) -> f64 {
    speed_of_sound_mps(temp_c) * tof_s
}

/// Symmetric double-sided TWR time of flight: `(Tr_a - Tp_b + Tr_b - Tp_a) / 4`.
#[must_use]
pub fn sds_twr_symmetric_tof_s(
    round_a_s: f64,
    reply_a_s: f64,
    round_b_s: f64,
    reply_b_s: f64,
) -> f64 {
    (round_a_s - reply_b_s + round_b_s - reply_a_s) / 4.0
}

/// Asymmetric double-sided TWR time of flight:
/// `(Tr_a*Tr_b - Tp_a*Tp_b) / (Tr_a + Tr_b + Tp_a + Tp_b)`.
#[must_use]
pub fn sds_twr_asymmetric_tof_s(
    round_a_s: f64,
    reply_a_s: f64,
    round_b_s: f64,
    reply_b_s: f64,
) -> f64 {
    let den = round_a_s + round_b_s + reply_a_s + reply_b_s;
    if den <= 0.0 {
        return 0.0;
    }
    (round_a_s * round_b_s - reply_a_s * reply_b_s) / den
}

/// What turning a frame into a range needs to know about its anchor. The facility's anchor
/// converts into it (`From<&AnchorConfig>`, with the defaults applied), so
/// [`range_m`] takes either.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AnchorRanging {
    /// The anchor's technology: which frame types it can give.
    pub ranging: Ranging,
    /// Air temperature at the anchor when a `toa` frame carries none, degrees Celsius.
    pub temperature_c: f64,
    /// The formula that turns a `twr` frame into a time of flight.
    pub twr_formula: TwrFormula,
}

/// The range a frame measures against `anchor`, metres.
///
/// # Errors
/// [`RangingError`] when the frame carries no range, does not fit the anchor's technology,
/// or its timings are impossible.
pub fn range_m(body: &Body, anchor: impl Into<AnchorRanging>) -> Result<f64, RangingError> {
    let anchor = anchor.into();
    match *body {
        Body::Range { distance_m, .. } => Ok(distance_m),
        Body::Toa { tof_s, temp_c, .. } => {
            if anchor.ranging != Ranging::Ultrasonic {
                return Err(RangingError::Mismatch {
                    frame: "toa",
                    ranging: anchor.ranging,
                });
            }
            Ok(toa_range_m(tof_s, temp_c.unwrap_or(anchor.temperature_c)))
        }
        Body::Twr {
            round_a_s,
            reply_a_s,
            round_b_s,
            reply_b_s,
            ..
        } => {
            if anchor.ranging == Ranging::Ultrasonic {
                return Err(RangingError::Mismatch {
                    frame: "twr",
                    ranging: anchor.ranging,
                });
            }
            let tof_s = match anchor.twr_formula {
                TwrFormula::Asymmetric => {
                    sds_twr_asymmetric_tof_s(round_a_s, reply_a_s, round_b_s, reply_b_s)
                }
                TwrFormula::Symmetric => {
                    sds_twr_symmetric_tof_s(round_a_s, reply_a_s, round_b_s, reply_b_s)
                }
            };
            if tof_s < 0.0 {
                return Err(RangingError::NegativeTof { tof_s });
            }
            Ok(SPEED_OF_LIGHT_MPS * tof_s)
        }
        Body::Odom(_) => Err(RangingError::NotARange),
    }
}

/// Two-way ranging timings for a true time of flight `tof_s`, reply delays `reply_a_s` (node A)
/// and `reply_b_s` (node B), and clock rate errors `drift_a`, `drift_b` (e.g. `20e-6`): what
/// each node's clock reads. Used by the simulator and the tests.
#[must_use]
pub fn twr_timings(
    tof_s: f64,
    reply_a_s: f64,
    reply_b_s: f64,
    drift_a: f64,
    drift_b: f64,
) -> [f64; 4] {
    let ka = 1.0 + drift_a;
    let kb = 1.0 + drift_b;
    [
        (2.0 * tof_s + reply_b_s) * ka,
        reply_a_s * ka,
        (2.0 * tof_s + reply_a_s) * kb,
        reply_b_s * kb,
    ]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::AnchorConfig;
    use approx::assert_relative_eq;

    #[test]
    fn speed_of_sound_by_hand() {
        assert_relative_eq!(speed_of_sound_mps(0.0), 331.5);
        assert_relative_eq!(speed_of_sound_mps(20.0), 343.64);
        assert_relative_eq!(speed_of_sound_mps(-10.0), 325.43);
        // 8.12 ms at 21 C: (331.5 + 12.747) * 0.00812 = 2.795285... m
        assert_relative_eq!(toa_range_m(0.00812, 21.0), 2.795_285_64, epsilon = 1e-9);
        // One wavelength at 25 kHz and 20 C: 343.64 / 25000 = 1.37456 cm.
        assert_relative_eq!(
            ultrasonic_wavelength_m(20.0, 25_000.0),
            0.013_745_6,
            epsilon = 1e-12
        );
    }

    #[test]
    fn twr_formulas_by_hand() {
        // tof 10 ns (about 3 m), reply delays 200 us and 300 us, no drift:
        // round_a = 20 ns + 300 us, round_b = 20 ns + 200 us.
        let [ra, pa, rb, pb] = twr_timings(10e-9, 200e-6, 300e-6, 0.0, 0.0);
        assert_relative_eq!(ra, 300.02e-6, epsilon = 1e-15);
        assert_relative_eq!(rb, 200.02e-6, epsilon = 1e-15);
        assert_relative_eq!(
            sds_twr_symmetric_tof_s(ra, pa, rb, pb),
            10e-9,
            epsilon = 1e-18
        );
        assert_relative_eq!(
            sds_twr_asymmetric_tof_s(ra, pa, rb, pb),
            10e-9,
            epsilon = 1e-18
        );
    }

    #[test]
    fn asymmetric_formula_survives_drift_where_symmetric_does_not() {
        // A fast by 20 ppm, B slow by 20 ppm, reply delays differ by 100 us.
        let tof = 10e-9;
        let [ra, pa, rb, pb] = twr_timings(tof, 200e-6, 300e-6, 20e-6, -20e-6);
        let sym = sds_twr_symmetric_tof_s(ra, pa, rb, pb);
        let asym = sds_twr_asymmetric_tof_s(ra, pa, rb, pb);
        // Symmetric error, by hand: ((ra - pb) + (rb - pa))/4 - tof
        //   = (2 tof (ka + kb) + pb (ka - kb) + pa (kb - ka)) / 4 - tof
        //   = (ka - kb)(pb - pa)/4 = 40e-6 * 100e-6 / 4 = 1e-9 s (0.30 m).
        assert_relative_eq!(sym - tof, 1e-9, epsilon = 1e-13);
        // Asymmetric: tof * (1 + (ea + eb)/2) to first order; here ea + eb = 0.
        assert!((asym - tof).abs() < 1e-15, "{}", asym - tof);
    }

    #[test]
    fn frames_to_ranges() {
        let mut anchor: AnchorConfig =
            toml::from_str("id='U1'\nposition=[0,0,2]\nranging='ultrasonic'\ntemperature_c=10.0")
                .unwrap();
        let toa = |temp_c| Body::Toa {
            anchor: anchor.id.clone(),
            tof_s: 0.01,
            temp_c,
        };
        // Frame temperature first, then the anchor's.
        assert_relative_eq!(
            range_m(&toa(Some(30.0)), &anchor).unwrap(),
            3.497_1,
            epsilon = 1e-12
        );
        assert_relative_eq!(
            range_m(&toa(None), &anchor).unwrap(),
            3.375_7,
            epsilon = 1e-12
        );
        let twr = Body::Twr {
            anchor: anchor.id.clone(),
            round_a_s: 1e-4,
            reply_a_s: 2e-4,
            round_b_s: 1e-4,
            reply_b_s: 2e-4,
        };
        assert!(matches!(
            range_m(&twr, &anchor),
            Err(RangingError::Mismatch { .. })
        ));
        anchor.ranging = Ranging::Css;
        assert!(matches!(
            range_m(&twr, &anchor),
            Err(RangingError::NegativeTof { .. })
        ));
        let [ra, pa, rb, pb] = twr_timings(4.5 / SPEED_OF_LIGHT_MPS, 1e-4, 1e-4, 0.0, 0.0);
        let ok = Body::Twr {
            anchor: anchor.id.clone(),
            round_a_s: ra,
            reply_a_s: pa,
            round_b_s: rb,
            reply_b_s: pb,
        };
        assert_relative_eq!(range_m(&ok, &anchor).unwrap(), 4.5, epsilon = 1e-6);
    }
}
