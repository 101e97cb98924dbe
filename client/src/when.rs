//! Times as people write them on a command line: Unix seconds (`1797155162.5`), RFC 3339 /
//! ISO 8601 with an offset (`2026-12-15T20:00:00Z`, `2026-12-15T21:00:00+01:00`), a date
//! (`2026-12-15`, midnight UTC), `now`, or a span before now (`-15m`, `-2h`, `-1d`, `-90s`,
//! `-1w`); and Unix seconds printed as RFC 3339 UTC with milliseconds.
//!
//! Parsing and printing are the `time` crate's; this module only decides the accepted forms.

use belfry_proto::time::When;
use time::macros::format_description;
use time::{OffsetDateTime, UtcOffset};

/// `text` as Unix seconds, relative forms counted back from `now_s`: the forms of
/// [`belfry_proto::time::When`], the same rule as the server's query parameters.
///
/// # Errors
/// A message naming the accepted forms.
pub fn parse_when(text: &str, now_s: f64) -> Result<f64, String> {
    When::parse(text)
        .map(|w| w.resolve(now_s))
        .map_err(|e| e.to_string())
}

/// [`parse_when`] against the clock, for clap's `value_parser`.
///
/// # Errors
/// As [`parse_when`].
pub fn parse_when_now(text: &str) -> Result<f64, String> {
    parse_when(text, belfry_proto::time::now_unix_s())
}

/// Unix seconds as RFC 3339 UTC with milliseconds (`2026-12-15T20:00:00.000Z`); a time out
/// of the calendar's range as the number.
#[must_use]
pub fn format_when(t: f64) -> String {
    // Rounded to the millisecond first: an f64 near 1.8e9 s holds about 0.2 us, so
    // `t * 1e9` as nanoseconds could print .249 for .25.
    let ms = (t * 1e3).round();
    let Ok(dt) = OffsetDateTime::from_unix_timestamp_nanos(ms as i128 * 1_000_000) else {
        return format!("{t}");
    };
    let fmt =
        format_description!("[year]-[month]-[day]T[hour]:[minute]:[second].[subsecond digits:3]Z");
    dt.to_offset(UtcOffset::UTC)
        .format(&fmt)
        .unwrap_or_else(|_| format!("{t}"))
}

/// How the CLI prints a time for people: RFC 3339 with milliseconds, in local time with
/// its offset (the default; the offset of each instant, so daylight saving time is right
/// on both sides of a change) or in UTC (`--utc`). Either text parses back as a time
/// (`--from`).
#[derive(Debug, Clone)]
pub struct TimeStyle {
    /// `None`: UTC, printed with `Z`.
    zone: Option<jiff::tz::TimeZone>,
}

impl TimeStyle {
    /// UTC (`2026-12-15T20:00:00.000Z`).
    #[must_use]
    pub fn utc() -> TimeStyle {
        TimeStyle { zone: None }
    }

    /// The system's time zone (`TZ`, else `/etc/localtime`; UTC when neither is known).
    #[must_use]
    pub fn local() -> TimeStyle {
        TimeStyle {
            zone: Some(jiff::tz::TimeZone::try_system().unwrap_or(jiff::tz::TimeZone::UTC)),
        }
    }

    /// A given time zone (for tests, or a site's zone).
    #[must_use]
    pub fn zone(zone: jiff::tz::TimeZone) -> TimeStyle {
        TimeStyle { zone: Some(zone) }
    }

    /// `t` (Unix seconds) in this style; a time out of the calendar's range as the number.
    #[must_use]
    pub fn format(&self, t: f64) -> String {
        let Some(zone) = &self.zone else {
            return format_when(t);
        };
        // Rounded to the millisecond first, as [`format_when`] does.
        let ms = (t * 1e3).round();
        #[allow(clippy::cast_possible_truncation)]
        let Ok(ts) = jiff::Timestamp::from_millisecond(ms as i64) else {
            return format!("{t}");
        };
        ts.to_zoned(zone.clone())
            .strftime("%Y-%m-%dT%H:%M:%S%.3f%:z")
            .to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 2026-12-15T20:00:00Z by hand: 2026-01-01 is 1,767,225,600 (56 years of 365 days
    /// plus 14 leap days, 20,454 days; the css-floor scenario's start_t); 2026-12-15 is 348
    /// days later (Jan-Nov: 334 days, + 14), 1,797,292,800; + 20 h = 1,797,364,800.
    #[test]
    fn the_forms_agree_with_a_hand_computed_instant() {
        let want = 1_797_364_800.0;
        assert_eq!(parse_when("2026-12-15T20:00:00Z", 0.0), Ok(want));
        assert_eq!(parse_when("2026-12-15T21:00:00+01:00", 0.0), Ok(want));
        assert_eq!(parse_when("2026-12-15", 0.0), Ok(want - 20.0 * 3_600.0));
        assert_eq!(parse_when("1797364800", 0.0), Ok(want));
        assert_eq!(parse_when(" now ", want), Ok(want));
        assert_eq!(parse_when("-15m", want), Ok(want - 900.0));
        assert_eq!(parse_when("-1.5h", want), Ok(want - 5_400.0));
        assert_eq!(parse_when("-1d", want), Ok(want - 86_400.0));
        assert_eq!(parse_when("-90s", want), Ok(want - 90.0));
        assert_eq!(parse_when("-1w", want), Ok(want - 604_800.0));
        assert_eq!(
            parse_when("-12.5", 0.0),
            Ok(-12.5),
            "a negative number is a time"
        );
        assert_eq!(format_when(want), "2026-12-15T20:00:00.000Z");
        assert_eq!(format_when(want + 0.25), "2026-12-15T20:00:00.250Z");
        assert_eq!(parse_when(&format_when(want + 0.25), 0.0), Ok(want + 0.25));
        assert_eq!(parse_when("yesterday", want), Ok(want - 44.0 * 3_600.0));
        // Local time with each instant's own offset: Central European time (as POSIX TZ, no
        // zone database needed) is +01:00 in December,
        // +02:00 in summer (2026-07-01T12:00:00Z is 1,782,907,200: 181 days after 2026-01-01
        // plus 12 h), and the text parses back to the instant.
        let berlin =
            TimeStyle::zone(jiff::tz::TimeZone::posix("CET-1CEST,M3.5.0,M10.5.0/3").unwrap());
        assert_eq!(berlin.format(want + 0.25), "2026-12-15T21:00:00.250+01:00");
        let summer = 1_767_225_600.0 + 181.0 * 86_400.0 + 12.0 * 3_600.0;
        assert_eq!(berlin.format(summer), "2026-07-01T14:00:00.000+02:00");
        assert_eq!(parse_when(&berlin.format(summer), 0.0), Ok(summer));
        assert_eq!(TimeStyle::utc().format(want), "2026-12-15T20:00:00.000Z");
    }

    #[test]
    fn other_text_is_refused_with_the_forms() {
        for bad in ["-15x", "--3m", "2026-13-01", "NaN", "inf", "-m", ""] {
            let e = parse_when(bad, 0.0).unwrap_err();
            assert!(e.contains("RFC 3339"), "{bad}: {e}");
        }
    }
}
