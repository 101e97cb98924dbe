//! Validation of a `[simulation]` table against itself and its facility (anchor and tag ids,
//! the epoch window), and [`SimError`], whose errors name the key (`simulation.tags[1].path`).

use std::collections::HashMap;

use belfry_proto::frame::MAX_SPEED_MPS;
use belfry_proto::time::is_valid_t;

use super::motion::{Polyline, to_point};
use super::spec::{ObstacleKind, OdometrySpec, PathSpec, SimulationSpec, TagSpec, ranged_anchors};
use crate::config::Facility;

/// Highest ranging or odometry rate accepted, Hz.
pub const MAX_RATE_HZ: f64 = 1_000.0;
/// Random outages (`simulation.outage_rate_per_h`) are drawn up to this long after the
/// start, seconds (1000 hours): an endless run has none after it.
pub const MAX_OUTAGE_HORIZON_S: f64 = 3.6e6;

/// Why a scenario cannot be simulated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum SimError {
    /// The facility file has no `[simulation]` table.
    #[error("the facility file has no [simulation] table")]
    NoSimulation,
    /// A key has an invalid value.
    #[error("`{key}`: {reason}")]
    Invalid {
        /// The key, e.g. `simulation.tags[1].path`.
        key: String,
        /// Why it is refused.
        reason: String,
    },
}

pub(super) fn invalid(key: impl Into<String>, reason: impl Into<String>) -> SimError {
    SimError::Invalid {
        key: key.into(),
        reason: reason.into(),
    }
}

fn check(ok: bool, key: impl FnOnce() -> String, reason: &str) -> Result<(), SimError> {
    if ok {
        Ok(())
    } else {
        Err(invalid(key(), reason))
    }
}

fn finite(key: &str, v: f64) -> Result<(), SimError> {
    check(v.is_finite(), || key.to_owned(), "must be a finite number")
}

fn non_negative(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v >= 0.0,
        || key.to_owned(),
        "must be zero or positive",
    )
}

fn positive(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > 0.0,
        || key.to_owned(),
        "must be a positive number",
    )
}

fn rate(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > 0.0 && v <= MAX_RATE_HZ,
        || key.to_owned(),
        "must be a rate in (0, 1000] Hz",
    )
}

fn bias(key: &str, v: f64) -> Result<(), SimError> {
    check(
        v.is_finite() && v > -1.0,
        || key.to_owned(),
        "must be a finite number above -1",
    )
}

fn probability(key: &str, v: f64) -> Result<(), SimError> {
    check(
        (0.0..=1.0).contains(&v),
        || key.to_owned(),
        "must be a probability within 0..1",
    )
}

fn interval(key: &str, [lo, hi]: [f64; 2], what: &str) -> Result<(), SimError> {
    check(
        lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi,
        || key.to_owned(),
        &format!("must be [lo, hi] with 0 <= lo <= hi {what}"),
    )
}

fn point(key: &str, p: &[f64]) -> Result<(), SimError> {
    check(
        (p.len() == 2 || p.len() == 3) && p.iter().all(|v| v.is_finite()),
        || key.to_owned(),
        "must be 2 or 3 finite coordinates [x, y(, z)] in metres",
    )
}

pub(super) fn effect(
    key: &str,
    excess_m: Option<[f64; 2]>,
    drop: bool,
) -> Result<Effect, SimError> {
    match (excess_m, drop) {
        (Some([lo, hi]), false) => {
            check(
                lo.is_finite() && hi.is_finite() && 0.0 <= lo && lo <= hi,
                || format!("{key}.excess_m"),
                "must be [lo, hi] with 0 <= lo <= hi metres",
            )?;
            Ok(Effect::Excess { lo_m: lo, hi_m: hi })
        }
        (None, true) => Ok(Effect::Drop),
        (Some(_), true) => Err(invalid(
            format!("{key}.drop"),
            "give either excess_m or drop = true, not both",
        )),
        (None, false) => Err(invalid(key, "needs excess_m = [lo, hi] or drop = true")),
    }
}

impl SimulationSpec {
    /// Checks every value against itself and the facility (anchor and tag ids, the epoch
    /// window).
    ///
    /// # Errors
    /// [`SimError::Invalid`] naming the first bad key, e.g. `simulation.tags[1].path`.
    pub fn validate(&self, facility: &Facility) -> Result<(), SimError> {
        let s = "simulation";
        check(
            is_valid_t(self.start_t),
            || format!("{s}.start_t"),
            "must be a Unix time in seconds",
        )?;
        let d = self.duration_s;
        check(
            d == f64::INFINITY || (d > 0.0 && is_valid_t(self.start_t + d)),
            || format!("{s}.duration_s"),
            "must be a positive number of seconds (inf: endless)",
        )?;
        check(
            (-60.0..=90.0).contains(&self.temperature_c),
            || format!("{s}.temperature_c"),
            "must be within -60..90",
        )?;
        non_negative(&format!("{s}.anchor_stagger_s"), self.anchor_stagger_s)?;
        if let Some(r) = self.max_range_m {
            positive(&format!("{s}.max_range_m"), r)?;
        }
        let t = &self.twr;
        positive(&format!("{s}.twr.reply_min_s"), t.reply_min_s)?;
        check(
            t.reply_max_s.is_finite() && t.reply_min_s <= t.reply_max_s && t.reply_max_s <= 0.1,
            || format!("{s}.twr.reply_max_s"),
            "must be within [reply_min_s, 0.1] seconds",
        )?;
        check(
            (0.0..=1000.0).contains(&t.clock_drift_ppm),
            || format!("{s}.twr.clock_drift_ppm"),
            "must be within 0..1000 ppm",
        )?;
        let n = &self.noise;
        non_negative(
            &format!("{s}.noise.ultrasonic.threshold_wavelengths"),
            n.ultrasonic.threshold_wavelengths,
        )?;
        non_negative(
            &format!("{s}.noise.ultrasonic.sigma_m"),
            n.ultrasonic.sigma_m,
        )?;
        for (tech, b, spread, var) in [
            ("css", n.css.bias, n.css.bias_spread, n.css.variance_m2),
            ("uwb", n.uwb.bias, n.uwb.bias_spread, n.uwb.variance_m2),
        ] {
            bias(&format!("{s}.noise.{tech}.bias"), b)?;
            non_negative(&format!("{s}.noise.{tech}.bias_spread"), spread)?;
            bias(&format!("{s}.noise.{tech}.bias_spread"), b - spread)?;
            non_negative(&format!("{s}.noise.{tech}.variance_m2"), var)?;
        }
        let e = &self.excess;
        positive(&format!("{s}.excess.correlation_m"), e.correlation_m)?;
        check(
            (1..=1024).contains(&e.field_terms),
            || format!("{s}.excess.field_terms"),
            "must be within 1..1024",
        )?;
        check(
            (0.0..1.0).contains(&e.tail_share),
            || format!("{s}.excess.tail_share"),
            "must be a share within [0, 1)",
        )?;
        non_negative(&format!("{s}.excess.tail_from_m"), e.tail_from_m)?;
        positive(&format!("{s}.excess.tail_median_m"), e.tail_median_m)?;
        check(
            e.tail_sigma.is_finite() && e.tail_sigma > 0.0 && e.tail_sigma <= 3.0,
            || format!("{s}.excess.tail_sigma"),
            "must be within (0, 3]",
        )?;
        non_negative(&format!("{s}.excess.loss_per_m"), e.loss_per_m)?;
        check(
            (0.0..=10.0).contains(&self.anchor_survey_error_m),
            || format!("{s}.anchor_survey_error_m"),
            "must be within 0..10 metres",
        )?;
        check(
            (0.0..=3600.0).contains(&self.outage_rate_per_h),
            || format!("{s}.outage_rate_per_h"),
            "must be within 0..3600 per hour",
        )?;
        let [lo, hi] = self.outage_duration_s;
        check(
            lo.is_finite() && hi.is_finite() && 0.0 < lo && lo <= hi,
            || format!("{s}.outage_duration_s"),
            "must be [lo, hi] with 0 < lo <= hi seconds",
        )?;
        for (i, o) in self.outages.iter().enumerate() {
            let k = format!("{s}.outages[{i}]");
            check(
                facility.anchor(o.anchor.as_str()).is_some(),
                || format!("{k}.anchor"),
                "names no anchor of [[anchors]]",
            )?;
            non_negative(&format!("{k}.from_s"), o.from_s)?;
            check(
                o.to_s > o.from_s && !o.to_s.is_nan(),
                || format!("{k}.to_s"),
                "must be after from_s",
            )?;
        }
        if self.tags.is_empty() {
            return Err(invalid(
                format!("{s}.tags"),
                "a simulation needs at least one tag",
            ));
        }
        if facility.anchors.is_empty() {
            return Err(invalid("anchors", "a simulation needs at least one anchor"));
        }
        let mut tag_ids = HashMap::new();
        for (i, tag) in self.tags.iter().enumerate() {
            let k = format!("{s}.tags[{i}]");
            if tag_ids.insert(tag.id.as_str(), i).is_some() {
                return Err(invalid(
                    format!("{k}.id"),
                    format!("duplicate tag id {:?}", tag.id.as_str()),
                ));
            }
            validate_tag(tag, &k, self, facility)?;
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            let k = format!("{s}.obstacles[{i}]");
            check(
                o.min.iter().chain(&o.max).all(|v| v.is_finite()),
                || format!("{k}.min"),
                "min and max must be finite [x, y, z] in metres",
            )?;
            check(
                o.min.iter().zip(&o.max).all(|(lo, hi)| lo < hi),
                || format!("{k}.max"),
                "must exceed min on every axis",
            )?;
            probability(&format!("{k}.loss"), o.loss)?;
            if o.kind == ObstacleKind::Soft {
                check(
                    !o.drop,
                    || format!("{k}.drop"),
                    "a soft obstacle delays the direct path; it cannot drop the frame",
                )?;
                if o.excess_m.is_none() {
                    continue;
                }
            }
            effect(&k, o.excess_m, o.drop)?;
        }
        for (i, w) in self.nlos.iter().enumerate() {
            let k = format!("{s}.nlos[{i}]");
            check(
                facility.anchor(w.anchor.as_str()).is_some(),
                || format!("{k}.anchor"),
                "names no anchor of [[anchors]]",
            )?;
            if let Some(tag) = &w.tag {
                check(
                    tag_ids.contains_key(tag.as_str()),
                    || format!("{k}.tag"),
                    "names no tag of [[simulation.tags]]",
                )?;
            }
            non_negative(&format!("{k}.from_s"), w.from_s)?;
            check(
                w.to_s > w.from_s,
                || format!("{k}.to_s"),
                "must be after from_s",
            )?;
            effect(&k, w.excess_m, w.drop)?;
        }
        let mut seen = HashMap::new();
        for (i, a) in self.anchors.iter().enumerate() {
            let k = format!("{s}.anchors[{i}]");
            check(
                facility.anchor(a.id.as_str()).is_some(),
                || format!("{k}.id"),
                "names no anchor of [[anchors]]",
            )?;
            check(
                seen.insert(a.id.as_str(), i).is_none(),
                || format!("{k}.id"),
                "anchor listed twice",
            )?;
            if let Some(r) = a.max_range_m {
                positive(&format!("{k}.max_range_m"), r)?;
            }
            if let Some(b) = a.bias {
                bias(&format!("{k}.bias"), b)?;
            }
            if let Some(e) = a.survey_error_m {
                check(
                    e.iter().all(|v| v.is_finite() && v.abs() <= 10.0),
                    || format!("{k}.survey_error_m"),
                    "must be [dx, dy, dz], each within -10..10 metres",
                )?;
            }
        }
        Ok(())
    }
}

fn validate_tag(
    tag: &TagSpec,
    k: &str,
    spec: &SimulationSpec,
    facility: &Facility,
) -> Result<(), SimError> {
    rate(&format!("{k}.rate_hz"), tag.rate_hz)?;
    if let Some(h) = tag.height_m {
        finite(&format!("{k}.height_m"), h)?;
    }
    check(
        tag.speed_mps.is_finite() && (0.0..=MAX_SPEED_MPS).contains(&tag.speed_mps),
        || format!("{k}.speed_mps"),
        "must be within 0..100 m/s",
    )?;
    if let Some(p) = tag.phase_s {
        check(
            p.is_finite() && p >= 0.0 && p * tag.rate_hz < 1.0,
            || format!("{k}.phase_s"),
            "must be within [0, 1 / rate_hz)",
        )?;
    }
    let moving = !matches!(tag.path, PathSpec::Stationary { .. });
    check(
        !moving || tag.speed_mps > 0.0,
        || format!("{k}.speed_mps"),
        "a moving path needs speed_mps > 0 (use kind = \"stationary\" for a still tag)",
    )?;
    let p = format!("{k}.path");
    match &tag.path {
        PathSpec::Stationary { position } => point(&format!("{p}.position"), position)?,
        PathSpec::Loop {
            waypoints,
            start_m,
            dwell_s,
        } => {
            check(
                dwell_s.is_empty() || dwell_s.len() == waypoints.len(),
                || format!("{p}.dwell_s"),
                "must give one dwell per waypoint (or be left out)",
            )?;
            for (j, d) in dwell_s.iter().enumerate() {
                non_negative(&format!("{p}.dwell_s[{j}]"), *d)?;
            }
            check(
                waypoints.len() >= 2,
                || format!("{p}.waypoints"),
                "a loop needs at least 2 waypoints",
            )?;
            for (j, w) in waypoints.iter().enumerate() {
                point(&format!("{p}.waypoints[{j}]"), w)?;
            }
            finite(&format!("{p}.start_m"), *start_m)?;
            let z = tag.height_m.unwrap_or(facility.tracking.tag_height_m);
            let pts: Vec<_> = waypoints.iter().map(|w| to_point(w, z)).collect();
            check(
                Polyline::new(pts, true).length_m > 0.0,
                || format!("{p}.waypoints"),
                "the loop has zero length",
            )?;
        }
        PathSpec::Line {
            from,
            to,
            pause_s,
            start_m,
            stops,
        } => {
            point(&format!("{p}.from"), from)?;
            point(&format!("{p}.to"), to)?;
            non_negative(&format!("{p}.pause_s"), *pause_s)?;
            finite(&format!("{p}.start_m"), *start_m)?;
            let z = tag.height_m.unwrap_or(facility.tracking.tag_height_m);
            let length_m = (to_point(to, z) - to_point(from, z)).norm();
            for (j, st) in stops.iter().enumerate() {
                check(
                    st.at_m.is_finite() && (0.0..=length_m).contains(&st.at_m),
                    || format!("{p}.stops[{j}].at_m"),
                    "must lie on the line, within 0..its length in metres",
                )?;
                non_negative(&format!("{p}.stops[{j}].dwell_s"), st.dwell_s)?;
            }
        }
        PathSpec::RandomWalk {
            min,
            max,
            start,
            pause_max_s,
        } => {
            check(
                min.iter().chain(max).all(|v| v.is_finite()) && min[0] < max[0] && min[1] < max[1],
                || format!("{p}.max"),
                "min and max must be finite [x, y] with max above min on both axes",
            )?;
            if let Some(st) = start {
                check(
                    (min[0]..=max[0]).contains(&st[0]) && (min[1]..=max[1]).contains(&st[1]),
                    || format!("{p}.start"),
                    "must lie within [min, max]",
                )?;
            }
            non_negative(&format!("{p}.pause_max_s"), *pause_max_s)?;
        }
    }
    if let Some(b) = &tag.body_shadowing {
        let kb = format!("{k}.body_shadowing");
        interval(&format!("{kb}.excess_m"), b.excess_m, "metres")?;
        probability(&format!("{kb}.loss"), b.loss)?;
        check(
            b.half_angle_deg > 0.0 && b.half_angle_deg <= 180.0,
            || format!("{kb}.half_angle_deg"),
            "must be within (0, 180] degrees",
        )?;
    }
    let o = format!("{k}.odometry");
    match &tag.odometry {
        OdometrySpec::None => {}
        OdometrySpec::Displacement {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            noise_m,
        } => {
            rate(&format!("{o}.rate_hz"), *rate_hz)?;
            bias(&format!("{o}.scale_error"), *scale_error)?;
            finite(
                &format!("{o}.heading_bias_rad_per_s"),
                *heading_bias_rad_per_s,
            )?;
            non_negative(&format!("{o}.noise_m"), *noise_m)?;
        }
        OdometrySpec::Velocity {
            rate_hz,
            scale_error,
            heading_bias_rad_per_s,
            speed_noise_mps,
            heading_noise_rad,
        } => {
            rate(&format!("{o}.rate_hz"), *rate_hz)?;
            bias(&format!("{o}.scale_error"), *scale_error)?;
            finite(
                &format!("{o}.heading_bias_rad_per_s"),
                *heading_bias_rad_per_s,
            )?;
            non_negative(&format!("{o}.speed_noise_mps"), *speed_noise_mps)?;
            non_negative(&format!("{o}.heading_noise_rad"), *heading_noise_rad)?;
        }
    }
    // The frames of one epoch must fall into one tracker epoch and before the next epoch.
    let slots = ranged_anchors(tag, facility).count();
    let span_s = slots.saturating_sub(1) as f64 * spec.anchor_stagger_s;
    check(
        span_s < facility.tracking.epoch_window_s || slots <= 1,
        || "simulation.anchor_stagger_s".to_owned(),
        "the frames of one epoch span tracking.epoch_window_s or more",
    )?;
    check(
        span_s * tag.rate_hz < 1.0,
        || format!("{k}.rate_hz"),
        "the frames of one epoch span the epoch period (lower rate_hz or anchor_stagger_s)",
    )?;
    Ok(())
}

#[derive(Debug, Clone, Copy)]
pub(super) enum Effect {
    Excess { lo_m: f64, hi_m: f64 },
    Drop,
}
