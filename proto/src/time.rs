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

/// The accepted forms of a time, for error messages and documentation.
pub const WHEN_FORMS: &str = "Unix seconds (1797364800.5), RFC 3339 with an offset \
     (2026-12-15T20:00:00Z, 2026-12-15T21:00:00.250+01:00), a date (2026-12-15, midnight UTC), \
     `now`, `today` or `yesterday` (midnight UTC), or a span before now (-90s, -15m, -2h, -1d, \
     -1w); calendar years 1970-2199";

/// A time as people and scripts give one: an API query parameter (`from`, `to`) or a CLI
/// flag (`--from`). Relative forms are kept as such until [`When::resolve`] is given the
/// clock, so that the server resolves them against its own clock at request time (one
/// reading for every parameter of a request).
///
/// The text forms, exactly (spaces around the text are allowed; [`WHEN_PATTERN`] is the
/// same language as a regular expression, which the OpenAPI document publishes):
/// - Unix seconds: a decimal as Rust or JavaScript print one (`1797364800.5`, `-12`,
///   `1.8e9`), of the form of the geometry's numbers (`api::geometry`), always finite;
/// - RFC 3339 with `T`, seconds, an optional fraction of 1-9 digits and an offset `Z` or
///   `+HH:MM` / `-HH:MM` (`2026-12-15T20:00:00Z`);
/// - a date `YYYY-MM-DD`, midnight UTC; calendar years 1970-2199, real days only
///   (`2028-02-29` is one, `2026-02-29` is not);
/// - `now`, `today` and `yesterday` (midnight UTC of this day and the one before);
/// - a span before now: `-` a decimal and a unit `s`, `m`, `h`, `d` or `w` (`-15m`, `-1.5h`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum When {
    /// An instant, Unix seconds.
    At(f64),
    /// The clock's now.
    Now,
    /// This many seconds before now.
    Ago(f64),
    /// Midnight UTC this many days before today's (`today` 0, `yesterday` 1).
    DayStart(u32),
}

/// A text that is not one of the forms of a [`When`].
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{text:?} is not a time: give {WHEN_FORMS}")]
pub struct WhenError {
    /// The text as given.
    pub text: String,
}

/// [`When`]'s forms as an ECMA-262 regular expression, the `pattern` of every time
/// parameter in the OpenAPI document. [`When::parse`] accepts exactly the texts it matches
/// (the server's tests compare them).
pub const WHEN_PATTERN: &str = concat!(
    "^ *(",
    // Unix seconds (the geometry's number form, without its spaces).
    r"[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+))",
    "|now|today|yesterday",
    // A span before now.
    r"|-([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[smhdw]",
    // A date, 1970-2199: days 01-28 of every month, 29-30 but in February, 31 in the long
    // months, and February 29 of the leap years (2100 is none); then RFC 3339's time of day
    // and offset, optionally.
    r"|((19[7-9][0-9]|2[01][0-9]{2})-((0[1-9]|1[0-2])-(0[1-9]|1[0-9]|2[0-8])|(0[13-9]|1[0-2])-(29|30)|(0[13578]|1[02])-31)",
    r"|(19(7[26]|8[048]|9[26])|20([02468][048]|[13579][26])|21([02468][48]|[13579][26]))-02-29)",
    r"(T([01][0-9]|2[0-3]):[0-5][0-9]:[0-5][0-9](\.[0-9]{1,9})?(Z|[+-]([01][0-9]|2[0-3]):[0-5][0-9]))?",
    ") *$"
);

impl When {
    /// `text` in one of the forms (see [`When`]).
    ///
    /// # Errors
    /// [`WhenError`], whose message lists the forms.
    pub fn parse(text: &str) -> Result<When, WhenError> {
        parse_when(text.trim_matches(' ')).ok_or_else(|| WhenError {
            text: text.to_owned(),
        })
    }

    /// The time, Unix seconds, relative forms counted back from `now_s`.
    #[must_use]
    pub fn resolve(self, now_s: f64) -> f64 {
        match self {
            When::At(t) => t,
            When::Now => now_s,
            When::Ago(s) => now_s - s,
            When::DayStart(days) => {
                (now_s / 86_400.0).floor() * 86_400.0 - f64::from(days) * 86_400.0
            }
        }
    }
}

impl std::str::FromStr for When {
    type Err = WhenError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        When::parse(s)
    }
}

impl std::fmt::Display for When {
    /// A text [`When::parse`] reads back as the same value (an instant as the number
    /// Rust prints, which keeps every digit).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            When::At(t) => write!(f, "{t}"),
            When::Now => f.write_str("now"),
            When::Ago(s) => write!(f, "-{s}s"),
            When::DayStart(0) => f.write_str("today"),
            When::DayStart(1) => f.write_str("yesterday"),
            When::DayStart(d) => write!(f, "-{d}d"),
        }
    }
}

impl From<f64> for When {
    fn from(t: f64) -> Self {
        When::At(t)
    }
}

impl serde::Serialize for When {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for When {
    /// From its text (a query string's value), or from a JSON number (Unix seconds).
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct Visitor;
        impl serde::de::Visitor<'_> for Visitor {
            type Value = When;
            fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                write!(f, "a time: {WHEN_FORMS}")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<When, E> {
                When::parse(v).map_err(E::custom)
            }
            fn visit_f64<E: serde::de::Error>(self, v: f64) -> Result<When, E> {
                if v.is_finite() {
                    Ok(When::At(v))
                } else {
                    Err(E::custom("a time must be a finite number"))
                }
            }
            #[allow(clippy::cast_precision_loss)]
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<When, E> {
                Ok(When::At(v as f64))
            }
            #[allow(clippy::cast_precision_loss)]
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<When, E> {
                Ok(When::At(v as f64))
            }
        }
        d.deserialize_any(Visitor)
    }
}

#[cfg(feature = "openapi")]
impl utoipa::PartialSchema for When {
    fn schema() -> utoipa::openapi::RefOr<utoipa::openapi::schema::Schema> {
        utoipa::openapi::schema::ObjectBuilder::new()
            .schema_type(utoipa::openapi::schema::Type::String)
            .description(Some(format!(
                "A time: {WHEN_FORMS}. Relative forms are resolved against the server's \
                 clock when the request arrives."
            )))
            .pattern(Some(WHEN_PATTERN))
            .examples(["2026-12-15T20:00:00Z", "-15m", "1797364800.5"])
            .into()
    }
}

#[cfg(feature = "openapi")]
impl utoipa::ToSchema for When {
    fn name() -> std::borrow::Cow<'static, str> {
        std::borrow::Cow::Borrowed("Time")
    }
}

/// The parser of [`When::parse`] on trimmed text: `None` for anything outside the forms.
fn parse_when(t: &str) -> Option<When> {
    match t {
        "now" => return Some(When::Now),
        "today" => return Some(When::DayStart(0)),
        "yesterday" => return Some(When::DayStart(1)),
        _ => {}
    }
    let b = t.as_bytes();
    // A span before now: `-`, an unsigned decimal without exponent, a unit.
    if let (Some(b'-'), Some(&unit)) = (b.first(), b.last())
        && unit.is_ascii_alphabetic()
    {
        let scale = match unit {
            b's' => 1.0,
            b'm' => 60.0,
            b'h' => 3_600.0,
            b'd' => 86_400.0,
            b'w' => 604_800.0,
            _ => return None,
        };
        let n = &t[1..t.len() - 1];
        return (plain_decimal(n.as_bytes(), 15) == Some(n.len()))
            .then(|| n.parse::<f64>().ok())
            .flatten()
            .map(|n| When::Ago(n * scale));
    }
    // A calendar form starts with four digits and a dash.
    if b.len() >= 10 && b[..4].iter().all(u8::is_ascii_digit) && b[4] == b'-' {
        return calendar(b).map(When::At);
    }
    is_number(b)
        .then(|| t.parse::<f64>().ok())
        .flatten()
        .map(When::At)
}

/// The length of the longest prefix of `b` that is `[0-9]{1,max}(\.[0-9]*)?|\.[0-9]+`, if
/// any.
fn plain_decimal(b: &[u8], max_int_digits: usize) -> Option<usize> {
    let digits = |from: usize| b[from..].iter().take_while(|c| c.is_ascii_digit()).count();
    let int = digits(0);
    if int > 0 {
        if int > max_int_digits {
            return None;
        }
        if b.get(int) == Some(&b'.') {
            return Some(int + 1 + digits(int + 1));
        }
        return Some(int);
    }
    if b.first() == Some(&b'.') {
        let frac = digits(1);
        return (frac > 0).then_some(1 + frac);
    }
    None
}

/// Whether `b` is a number of the geometry's form (`api::geometry`, without spaces):
/// `[+-]?([0-9]{1,308}(\.[0-9]*)?|\.[0-9]+|([0-9]{1,15}(\.[0-9]*)?|\.[0-9]+)[eE](\+?[0-9]{1,2}|-[0-9]+))`.
fn is_number(b: &[u8]) -> bool {
    let b = match b.first() {
        Some(b'+' | b'-') => &b[1..],
        _ => b,
    };
    let Some(mantissa) = plain_decimal(b, 308) else {
        return false;
    };
    if mantissa == b.len() {
        return true;
    }
    if !matches!(b[mantissa], b'e' | b'E') || plain_decimal(b, 15) != Some(mantissa) {
        return false;
    }
    let exp = &b[mantissa + 1..];
    let all_digits = |d: &[u8]| !d.is_empty() && d.iter().all(u8::is_ascii_digit);
    match exp.first() {
        Some(b'-') => all_digits(&exp[1..]),
        Some(b'+') => all_digits(&exp[1..]) && exp.len() <= 3,
        _ => all_digits(exp) && exp.len() <= 2,
    }
}

/// A date `YYYY-MM-DD` (midnight UTC) or RFC 3339 `YYYY-MM-DDTHH:MM:SS[.f]OFFSET`, as Unix
/// seconds; years 1970-2199.
fn calendar(b: &[u8]) -> Option<f64> {
    let num = |r: std::ops::Range<usize>| -> Option<i64> {
        let s = b.get(r)?;
        s.iter()
            .all(u8::is_ascii_digit)
            .then(|| s.iter().fold(0, |n, d| n * 10 + i64::from(d - b'0')))
    };
    let (y, m, d) = (num(0..4)?, num(5..7)?, num(8..10)?);
    if b.get(7) != Some(&b'-') || !(1970..=2199).contains(&y) || !(1..=12).contains(&m) {
        return None;
    }
    let leap = (y % 4 == 0 && y % 100 != 0) || y % 400 == 0;
    let month_days = [
        31,
        if leap { 29 } else { 28 },
        31,
        30,
        31,
        30,
        31,
        31,
        30,
        31,
        30,
        31,
    ];
    if d < 1 || d > month_days[(m - 1) as usize] {
        return None;
    }
    #[allow(clippy::cast_precision_loss)]
    let midnight = (days_from_civil(y, m, d) * 86_400) as f64;
    if b.len() == 10 {
        return Some(midnight);
    }
    // THH:MM:SS
    if b.len() < 20 || b[10] != b'T' || b[13] != b':' || b[16] != b':' {
        return None;
    }
    let (hh, mm, ss) = (num(11..13)?, num(14..16)?, num(17..19)?);
    if hh > 23 || mm > 59 || ss > 59 {
        return None;
    }
    let mut i = 19;
    let mut frac = 0.0;
    if b[i] == b'.' {
        let n = b[i + 1..].iter().take_while(|c| c.is_ascii_digit()).count();
        if !(1..=9).contains(&n) {
            return None;
        }
        // The digits as one decimal fraction, rounded once.
        frac = std::str::from_utf8(&b[i..=i + n])
            .ok()?
            .parse::<f64>()
            .ok()?;
        i += 1 + n;
    }
    let offset_s = match &b[i..] {
        [b'Z'] => 0,
        [sign @ (b'+' | b'-'), h1, h2, b':', m1, m2] => {
            let two = |a: u8, c: u8| -> Option<i64> {
                (a.is_ascii_digit() && c.is_ascii_digit())
                    .then(|| i64::from(a - b'0') * 10 + i64::from(c - b'0'))
            };
            let (oh, om) = (two(*h1, *h2)?, two(*m1, *m2)?);
            if oh > 23 || om > 59 {
                return None;
            }
            let s = oh * 3_600 + om * 60;
            if *sign == b'-' { -s } else { s }
        }
        _ => return None,
    };
    let whole = days_from_civil(y, m, d) * 86_400 + hh * 3_600 + mm * 60 + ss - offset_s;
    #[allow(clippy::cast_precision_loss)]
    Some(whole as f64 + frac)
}

/// Days from 1970-01-01 to the proleptic Gregorian date (H. Hinnant's `days_from_civil`).
fn days_from_civil(y: i64, m: i64, d: i64) -> i64 {
    let y = if m <= 2 { y - 1 } else { y };
    let era = y.div_euclid(400);
    let yoe = y - era * 400;
    let doy = (153 * (m + if m > 2 { -3 } else { 9 }) + 2) / 5 + d - 1;
    let doe = yoe * 365 + yoe / 4 - yoe / 100 + doy;
    era * 146_097 + doe - 719_468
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
        let at = |s: &str| When::parse(s).map(|w| w.resolve(want));
        assert_eq!(at("2026-12-15T20:00:00Z"), Ok(want));
        assert_eq!(at("2026-12-15T21:00:00+01:00"), Ok(want));
        assert_eq!(at("2026-12-15T19:30:00-00:30"), Ok(want));
        assert_eq!(at("2026-12-15T20:00:00.25Z"), Ok(want + 0.25));
        assert_eq!(at("2026-12-15"), Ok(want - 20.0 * 3_600.0));
        assert_eq!(at("1970-01-01"), Ok(0.0));
        assert_eq!(at("1797364800"), Ok(want));
        assert_eq!(at(" 1797364800.5 "), Ok(want + 0.5));
        assert_eq!(at("1.7973648e9"), Ok(want));
        assert_eq!(at("-12.5"), Ok(-12.5), "a negative number is a time");
        assert_eq!(at("now"), Ok(want));
        assert_eq!(at("-15m"), Ok(want - 900.0));
        assert_eq!(at("-1.5h"), Ok(want - 5_400.0));
        assert_eq!(at("-.5d"), Ok(want - 43_200.0));
        assert_eq!(at("-90s"), Ok(want - 90.0));
        assert_eq!(at("-1w"), Ok(want - 604_800.0));
        // Midnight UTC of the day of `now` (20:00 on the 15th) and of the day before.
        assert_eq!(at("today"), Ok(want - 20.0 * 3_600.0));
        assert_eq!(at("yesterday"), Ok(want - 44.0 * 3_600.0));
        // Leap days: 2028 and 2000 have one, 2100 has none.
        // 2026-12-15 to 2027-12-15 is 365 days, then 31 to 2028-01-15, 31 to 2028-02-15, 14.
        assert_eq!(
            at("2028-02-29"),
            Ok(want - 20.0 * 3_600.0 + 441.0 * 86_400.0)
        );
        assert!(When::parse("2000-02-29").is_ok());
        assert!(When::parse("2100-02-29").is_err());
    }

    #[test]
    fn text_round_trips() {
        for w in [
            When::At(1_797_364_800.123_456_7),
            When::Now,
            When::Ago(900.0),
            When::DayStart(0),
            When::DayStart(1),
        ] {
            assert_eq!(When::parse(&w.to_string()), Ok(w), "{w}");
        }
        let json: When = serde_json::from_str("1797364800.5").unwrap();
        assert_eq!(json, When::At(1_797_364_800.5));
        let text: When = serde_json::from_str("\"-2h\"").unwrap();
        assert_eq!(text, When::Ago(7_200.0));
        assert_eq!(serde_json::to_string(&When::Ago(60.0)).unwrap(), "\"-60s\"");
    }

    #[test]
    fn other_text_is_refused_with_the_forms() {
        for bad in [
            "Now",
            "NOW",
            "tomorrow",
            "-15x",
            "--3m",
            "-15 m",
            "-m",
            "-1e3m",
            "+15m",
            "2026-13-01",
            "2026-02-29",
            "2026-04-31",
            "2026-00-10",
            "1969-12-31",
            "2200-01-01",
            "2026-12-15T20:00:00",
            "2026-12-15T24:00:00Z",
            "2026-12-15T20:00:60Z",
            "2026-12-15 20:00:00Z",
            "2026-12-15t20:00:00z",
            "2026-12-15T20:00:00.Z",
            "2026-12-15T20:00:00.1234567890Z",
            "2026-12-15T20:00:00+24:00",
            "2026-12-15T20:00:00+0100",
            "2026-12-15T20:00Z",
            "NaN",
            "inf",
            "1e400",
            "1e999",
            "0x10",
            "1_000",
            "",
            " ",
            "\t1",
            "1797364800\n",
        ] {
            let e = When::parse(bad).unwrap_err();
            assert!(e.to_string().contains("RFC 3339"), "{bad}: {e}");
        }
    }
}
