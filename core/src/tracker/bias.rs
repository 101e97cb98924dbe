//! The range-bias floor of a reported covariance (`tracking.range_bias_m`): what biases the
//! filter cannot average away leave of an epoch's geometry.

use belfry_proto::api::{Fate, RangeReport};

use super::Tracker;
use crate::Vector3;

/// How far the bias floor may exceed the filter's own covariance where the epoch's links
/// leave a direction unbounded ([`Tracker::bias_floor`]).
const FLOOR_BOUND_FACTOR: f64 = 25.0;

impl Tracker {
    /// What range biases the filter cannot average away (`tracking.range_bias_m`) leave of
    /// the geometry of this epoch's used ranges at `p`: `(sum_j H_j^T H_j / s_j^2 + C^-1 / 25)^-1`
    /// over the position coordinates, `s_j^2 = b^2 + gamma_j sigma_ej^2` (an NLOS link's
    /// excess is such a bias as well), `C` the filter's own position covariance; `None` when
    /// off or when the ranges do not fix a position.
    ///
    /// The filter's own information `C^-1` bounds it: where this epoch's links say nothing
    /// about a direction (a robot under a row of anchors, all of them straight ahead or
    /// behind), their biases cannot move the estimate along it either, which the motion model
    /// holds; the floor is then at most `25 C` there, not the unbounded inverse of a singular
    /// geometry (it once reported 10^9 m^2 across an anchor row).
    pub(super) fn bias_floor(
        &self,
        p: &Vector3<f64>,
        c: &nalgebra::Matrix3<f64>,
        ranges: &[RangeReport],
    ) -> Option<nalgebra::Matrix3<f64>> {
        let t = self.settings();
        let b2 = t.range_bias_m * t.range_bias_m;
        if b2 <= 0.0 {
            return None;
        }
        let d = t.dims().count();
        let mut j = nalgebra::Matrix3::<f64>::zeros();
        for r in ranges.iter().filter(|r| r.fate == Fate::Used) {
            let Some(i) = self.layout.anchor_index(r.anchor.as_str()) else {
                continue;
            };
            let diff = p - self.layout.anchors[i].position;
            let n = diff.norm();
            if n < 1e-9 {
                continue;
            }
            let mut h = diff / n;
            if d == 2 {
                h.z = 0.0;
            }
            // A link believed NLOS carries its excess as a bias too: behind a rack the same
            // unknown excess repeats epoch after epoch.
            let g = r.nlos_probability.unwrap_or(0.0);
            let var_e = self.layout.profiles[self.profile].links[i].excess.1;
            j += h * h.transpose() / (b2 + g * var_e);
        }
        if d == 2 {
            let mut j2 = j.fixed_view::<2, 2>(0, 0).into_owned();
            if let Some(ci) = c.fixed_view::<2, 2>(0, 0).into_owned().try_inverse()
                && ci.iter().all(|v| v.is_finite())
            {
                j2 += ci / FLOOR_BOUND_FACTOR;
            }
            let inv = j2
                .try_inverse()
                .filter(|m| m.iter().all(|v| v.is_finite()))?;
            let mut out = nalgebra::Matrix3::zeros();
            out.fixed_view_mut::<2, 2>(0, 0).copy_from(&inv);
            Some(out)
        } else {
            if let Some(ci) = c.try_inverse()
                && ci.iter().all(|v| v.is_finite())
            {
                j += ci / FLOOR_BOUND_FACTOR;
            }
            j.try_inverse().filter(|m| m.iter().all(|v| v.is_finite()))
        }
    }
}
