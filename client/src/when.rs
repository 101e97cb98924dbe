//! Times as people write them on a command line: Unix seconds (`1797155162.5`), RFC 3339 /
//! ISO 8601 with an offset (`2026-12-15T20:00:00Z`, `2026-12-15T21:00:00+01:00`), a date
//! (`2026-12-15`, midnight UTC), `now`, or a span before now (`-15m`, `-2h`, `-1d`, `-90s`,
//! `-1w`); and Unix seconds printed as RFC 3339 UTC with milliseconds.
//!
//! Parsing and printing are the `time` crate's; this module only decides the accepted forms.

use time::format_description::well_known::Rfc3339;
use time::macros::format_description;
use time::{Date, OffsetDateTime, UtcOffset};

/// `text` as Unix seconds, relative forms counted back from `now_s`.
///
/// # Errors
/// A message naming the accepted forms.
pub fn parse_when(text: &str, now_s: f64) -> Result<f64, String> {
    let t = text.trim();
    if t.eq_ignore_ascii_case("now") {
        return Ok(now_s);
    }
    if let Some(span) = t.strip_prefix('-')
        && let Some(unit) = span.chars().last().filter(char::is_ascii_alphabetic)
    {
        let n: f64 = span[..span.len() - 1].parse().map_err(|_| bad(text))?;
        let scale = match unit {
            's' => 1.0,
            'm' => 60.0,
            'h' => 3_600.0,
            'd' => 86_400.0,
            'w' => 604_800.0,
            _ => return Err(bad(text)),
        };
        if !n.is_finite() || n < 0.0 {
            return Err(bad(text));
        }
        return Ok(now_s - n * scale);
    }
    if let Ok(v) = t.parse::<f64>() {
        return if v.is_finite() { Ok(v) } else { Err(bad(text)) };
    }
    if let Ok(dt) = OffsetDateTime::parse(t, &Rfc3339) {
        return Ok(unix_s(dt));
    }
    if let Ok(d) = Date::parse(t, format_description!("[year]-[month]-[day]")) {
        return Ok(unix_s(d.midnight().assume_utc()));
    }
    Err(bad(text))
}

/// [`parse_when`] against the clock, for clap's `value_parser`.
///
/// # Errors
/// As [`parse_when`].
pub fn parse_when_now(text: &str) -> Result<f64, String> {
    parse_when(text, belfry_proto::time::now_unix_s())
}

fn unix_s(dt: OffsetDateTime) -> f64 {
    // Seconds and the fraction apart: the nanoseconds as one f64 would round the fraction.
    dt.unix_timestamp() as f64 + f64::from(dt.nanosecond()) / 1e9
}

fn bad(text: &str) -> String {
    format!(
        "{text:?} is not a time: give Unix seconds, RFC 3339 (2026-12-15T20:00:00Z), a date \
         (2026-12-15, UTC), `now`, or a span before now (-90s, -15m, -2h, -1d, -1w)"
    )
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
    }

    #[test]
    fn other_text_is_refused_with_the_forms() {
        for bad in [
            "yesterday",
            "-15x",
            "--3m",
            "2026-13-01",
            "NaN",
            "inf",
            "-m",
            "",
        ] {
            let e = parse_when(bad, 0.0).unwrap_err();
            assert!(e.contains("RFC 3339"), "{bad}: {e}");
        }
    }
}
