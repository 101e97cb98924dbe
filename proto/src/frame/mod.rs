//! Measurement frames and their JSON form.
//!
//! A [`Frame`] is one measurement of one tag: a ranging observation against one anchor
//! (`toa`, `twr`, `range`) or the tag's own odometry (`odom`). The JSON form is fixed by
//! `design.md`; this module is the one place where text becomes a `Frame`, so every binary
//! rejects the same bad input with the same message.
//!
//! Parsing is strict about what it needs and lenient about the rest: unknown fields are
//! ignored, a missing or ill-typed required field is an error that names the field (and, when
//! reading a file, the line). Values are checked for physical plausibility here (finite,
//! non-negative durations, ...) because a NaN that slips into the filter poisons a track for
//! good. The parser is hand-written on top of `serde_json`'s tokenizer rather than derived so
//! that it can name the offending field and does not allocate for field names or short ids.

use std::borrow::Cow;
use std::fmt;
use std::io::BufRead;

use serde::de::{DeserializeSeed, IgnoredAny, MapAccess, SeqAccess, Visitor};
use serde::ser::SerializeMap;
use serde::{Deserializer, Serialize, Serializer};

use crate::ids::{AnchorId, GatewayId, IdError, TagId};
use crate::time::is_valid_t;

/// Longest duration accepted in a `toa` or `twr` frame, in seconds. One second of ultrasonic
/// flight is 340 m; a longer value is a unit mistake, not a measurement.
pub const MAX_DURATION_S: f64 = 1.0;
/// Longest distance accepted in a `range` frame, in metres.
pub const MAX_DISTANCE_M: f64 = 10_000.0;
/// Largest odometry displacement component accepted, in metres.
pub const MAX_DISPLACEMENT_M: f64 = 1_000.0;
/// Largest odometry speed accepted, in metres per second.
pub const MAX_SPEED_MPS: f64 = 100.0;
/// Accepted air temperature range for `temp_c`, in degrees Celsius.
pub const TEMP_RANGE_C: (f64, f64) = (-60.0, 90.0);

/// One measurement of one tag.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Measurement time, Unix seconds on the gateway's synchronised clock.
    pub t: f64,
    /// The tag measured.
    pub tag: TagId,
    /// The gateway that forwarded the frame, when the source says so.
    pub gateway: Option<GatewayId>,
    /// What was measured.
    pub body: Body,
}

/// The measurement carried by a [`Frame`].
#[derive(Debug, Clone, PartialEq)]
pub enum Body {
    /// Ultrasonic time of flight from `anchor` to the tag.
    Toa {
        /// The anchor ranged against.
        anchor: AnchorId,
        /// Ultrasonic time of flight, seconds.
        tof_s: f64,
        /// Air temperature at the measurement, when the hardware reports it.
        temp_c: Option<f64>,
    },
    /// Double-sided two-way ranging timings between `anchor` (node A) and the tag (node B).
    Twr {
        /// The anchor ranged against.
        anchor: AnchorId,
        /// Node A's round time: its poll out to the response back (includes B's reply delay).
        round_a_s: f64,
        /// Node A's reply delay: the response in to its final message out.
        reply_a_s: f64,
        /// Node B's round time: its response out to the final message back.
        round_b_s: f64,
        /// Node B's reply delay: the poll in to its response out.
        reply_b_s: f64,
    },
    /// A distance already computed by the hardware.
    Range {
        /// The anchor ranged against.
        anchor: AnchorId,
        /// Distance, metres.
        distance_m: f64,
    },
    /// The tag's own motion since its previous odometry frame.
    Odom(Odometry),
}

/// The two forms of odometry a tag can report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Odometry {
    /// Displacement since the tag's previous odom frame (wheel encoders).
    Displacement {
        /// Displacement along x, metres.
        dx_m: f64,
        /// Displacement along y, metres.
        dy_m: f64,
        /// Displacement along z, metres (absent for planar robots).
        dz_m: Option<f64>,
    },
    /// Speed and heading held over the time since the tag's previous odom frame (gyro and
    /// speedometer).
    Velocity {
        /// Speed, metres per second.
        speed_mps: f64,
        /// Heading, radians from the x axis towards y.
        heading_rad: f64,
    },
}

impl Frame {
    /// The anchor of a ranging frame; `None` for odometry.
    #[must_use]
    pub fn anchor(&self) -> Option<&AnchorId> {
        match &self.body {
            Body::Toa { anchor, .. } | Body::Twr { anchor, .. } | Body::Range { anchor, .. } => {
                Some(anchor)
            }
            Body::Odom(_) => None,
        }
    }

    /// The JSON `type` of this frame.
    #[must_use]
    pub fn type_name(&self) -> &'static str {
        match self.body {
            Body::Toa { .. } => "toa",
            Body::Twr { .. } => "twr",
            Body::Range { .. } => "range",
            Body::Odom(_) => "odom",
        }
    }

    /// Parses one JSON object.
    ///
    /// # Errors
    /// [`FieldError`] for invalid JSON, a missing, ill-typed or implausible field.
    pub fn from_json(s: &str) -> Result<Self, FieldError> {
        Self::parse_raw(s)?.into_frame(None).map(|(f, _)| f)
    }

    /// Parses one JSON object whose `t` may be absent: such a frame gets `arrival_t` (a
    /// gateway stamping frames from hardware without a clock) and the flag says it did.
    /// Everything else is checked exactly as by [`Frame::from_json`].
    ///
    /// # Errors
    /// As [`Frame::from_json`], and when `arrival_t` is needed but is not a valid Unix time.
    pub fn from_json_or_stamp(s: &str, arrival_t: f64) -> Result<(Self, bool), FieldError> {
        Self::parse_raw(s)?.into_frame(Some(arrival_t))
    }

    fn parse_raw(s: &str) -> Result<Raw<'_>, FieldError> {
        let mut de = serde_json::Deserializer::from_str(s);
        let raw = (&mut de)
            .deserialize_map(RawVisitor)
            .map_err(|e| FieldError::Json(e.to_string()))?;
        de.end().map_err(|e| FieldError::Json(e.to_string()))?;
        Ok(raw)
    }

    /// The JSON form of this frame as one line (no trailing newline).
    #[must_use]
    pub fn to_json(&self) -> String {
        // Serialising plain numbers and validated ids into a String cannot fail.
        serde_json::to_string(self).unwrap_or_default()
    }
}

/// What is wrong with one frame.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FieldError {
    /// The text is not one JSON object.
    #[error("invalid JSON: {0}")]
    Json(String),
    /// A required field is absent.
    #[error("missing field `{0}`")]
    Missing(&'static str),
    /// A field appears twice.
    #[error("duplicate field `{0}`")]
    Duplicate(&'static str),
    /// A field has the wrong JSON type.
    #[error("field `{field}`: expected {expected}, found {found}")]
    Type {
        /// The field.
        field: &'static str,
        /// What it should be.
        expected: &'static str,
        /// What it is.
        found: &'static str,
    },
    /// A field has the right type but an impossible value.
    #[error("field `{field}`: {reason}")]
    Value {
        /// The field.
        field: &'static str,
        /// Why the value is refused.
        reason: String,
    },
    /// An id field breaks the id rules.
    #[error("field `{field}`: {source}")]
    Id {
        /// The field.
        field: &'static str,
        /// The rule broken.
        source: IdError,
    },
}

impl FieldError {
    /// The field this error is about, if any.
    #[must_use]
    pub fn field(&self) -> Option<&'static str> {
        match self {
            Self::Json(_) => None,
            Self::Missing(f) | Self::Duplicate(f) => Some(f),
            Self::Type { field, .. } | Self::Value { field, .. } | Self::Id { field, .. } => {
                Some(field)
            }
        }
    }
}

/// A frame that could not be read, with the line it was on.
#[derive(Debug, thiserror::Error)]
pub enum FrameError {
    /// Line `line` (1-based) does not hold a valid frame.
    #[error("line {line}: {error}")]
    Line {
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        error: FieldError,
    },
    /// The reader failed.
    #[error("read error after line {line}: {source}")]
    Io {
        /// The last line read successfully.
        line: usize,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Parses one line of a JSONL file.
///
/// # Errors
/// [`FrameError::Line`] naming `line_no` and the field.
pub fn parse_line(s: &str, line_no: usize) -> Result<Frame, FrameError> {
    Frame::from_json(s).map_err(|error| FrameError::Line {
        line: line_no,
        error,
    })
}

/// Reads frames from JSONL text, one object per line; blank lines are skipped.
///
/// The iterator yields an error for each bad line and carries on with the next, so a caller
/// can count and skip bad input; it ends after an I/O error.
#[derive(Debug)]
pub struct FrameReader<R> {
    reader: R,
    buf: String,
    line: usize,
    failed: bool,
}

impl<R: BufRead> FrameReader<R> {
    /// Wraps a buffered reader.
    pub fn new(reader: R) -> Self {
        Self {
            reader,
            buf: String::with_capacity(256),
            line: 0,
            failed: false,
        }
    }
}

impl<R: BufRead> Iterator for FrameReader<R> {
    type Item = Result<Frame, FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.failed {
            return None;
        }
        loop {
            self.buf.clear();
            match self.reader.read_line(&mut self.buf) {
                Ok(0) => return None,
                Ok(_) => {
                    self.line += 1;
                    let text = self.buf.trim();
                    if text.is_empty() {
                        continue;
                    }
                    return Some(parse_line(text, self.line));
                }
                Err(source) => {
                    self.failed = true;
                    return Some(Err(FrameError::Io {
                        line: self.line,
                        source,
                    }));
                }
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Serialisation

impl Serialize for Frame {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(None)?;
        m.serialize_entry("type", self.type_name())?;
        m.serialize_entry("t", &self.t)?;
        m.serialize_entry("tag", &self.tag)?;
        match &self.body {
            Body::Toa {
                anchor,
                tof_s,
                temp_c,
            } => {
                m.serialize_entry("anchor", anchor)?;
                m.serialize_entry("tof_s", tof_s)?;
                if let Some(temp) = temp_c {
                    m.serialize_entry("temp_c", temp)?;
                }
            }
            Body::Twr {
                anchor,
                round_a_s,
                reply_a_s,
                round_b_s,
                reply_b_s,
            } => {
                m.serialize_entry("anchor", anchor)?;
                m.serialize_entry("round_a_s", round_a_s)?;
                m.serialize_entry("reply_a_s", reply_a_s)?;
                m.serialize_entry("round_b_s", round_b_s)?;
                m.serialize_entry("reply_b_s", reply_b_s)?;
            }
            Body::Range { anchor, distance_m } => {
                m.serialize_entry("anchor", anchor)?;
                m.serialize_entry("distance_m", distance_m)?;
            }
            Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m }) => {
                m.serialize_entry("dx_m", dx_m)?;
                m.serialize_entry("dy_m", dy_m)?;
                if let Some(dz) = dz_m {
                    m.serialize_entry("dz_m", dz)?;
                }
            }
            Body::Odom(Odometry::Velocity {
                speed_mps,
                heading_rad,
            }) => {
                m.serialize_entry("speed_mps", speed_mps)?;
                m.serialize_entry("heading_rad", heading_rad)?;
            }
        }
        if let Some(g) = &self.gateway {
            m.serialize_entry("gateway", g)?;
        }
        m.end()
    }
}

// ---------------------------------------------------------------------------------------------
// Parsing

/// A JSON value reduced to what frame fields can be. Strings borrow from the input when they
/// have no escapes.
enum Scalar<'de> {
    Num(f64),
    Str(Cow<'de, str>),
    Other(&'static str),
}

impl Scalar<'_> {
    fn kind(&self) -> &'static str {
        match self {
            Scalar::Num(_) => "a number",
            Scalar::Str(_) => "a string",
            Scalar::Other(k) => k,
        }
    }
}

struct ScalarVisitor;

impl<'de> Visitor<'de> for ScalarVisitor {
    type Value = Scalar<'de>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("any JSON value")
    }
    fn visit_f64<E>(self, v: f64) -> Result<Self::Value, E> {
        Ok(Scalar::Num(v))
    }
    #[allow(clippy::cast_precision_loss)] // integers in frames are small; f64 is their unit
    fn visit_u64<E>(self, v: u64) -> Result<Self::Value, E> {
        Ok(Scalar::Num(v as f64))
    }
    #[allow(clippy::cast_precision_loss)]
    fn visit_i64<E>(self, v: i64) -> Result<Self::Value, E> {
        Ok(Scalar::Num(v as f64))
    }
    fn visit_borrowed_str<E>(self, v: &'de str) -> Result<Self::Value, E> {
        Ok(Scalar::Str(Cow::Borrowed(v)))
    }
    fn visit_str<E>(self, v: &str) -> Result<Self::Value, E> {
        Ok(Scalar::Str(Cow::Owned(v.to_owned())))
    }
    fn visit_bool<E>(self, _: bool) -> Result<Self::Value, E> {
        Ok(Scalar::Other("a boolean"))
    }
    fn visit_unit<E>(self) -> Result<Self::Value, E> {
        Ok(Scalar::Other("null"))
    }
    fn visit_none<E>(self) -> Result<Self::Value, E> {
        Ok(Scalar::Other("null"))
    }
    fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Self::Value, A::Error> {
        while seq.next_element::<IgnoredAny>()?.is_some() {}
        Ok(Scalar::Other("an array"))
    }
    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Self::Value, A::Error> {
        while map.next_entry::<IgnoredAny, IgnoredAny>()?.is_some() {}
        Ok(Scalar::Other("an object"))
    }
}

impl<'de> DeserializeSeed<'de> for ScalarVisitor {
    type Value = Scalar<'de>;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        d.deserialize_any(self)
    }
}

macro_rules! fields {
    ($($variant:ident => $name:literal),* $(,)?) => {
        #[derive(Clone, Copy)]
        enum Field { $($variant,)* Unknown }

        impl Field {
            fn from_name(s: &str) -> Self {
                match s { $($name => Field::$variant,)* _ => Field::Unknown }
            }
            fn name(self) -> &'static str {
                match self { $(Field::$variant => $name,)* Field::Unknown => "" }
            }
        }
    };
}

fields! {
    Type => "type", T => "t", Tag => "tag", Anchor => "anchor", Gateway => "gateway",
    TofS => "tof_s", TempC => "temp_c", RoundAS => "round_a_s", ReplyAS => "reply_a_s",
    RoundBS => "round_b_s", ReplyBS => "reply_b_s", DistanceM => "distance_m",
    DxM => "dx_m", DyM => "dy_m", DzM => "dz_m", SpeedMps => "speed_mps",
    HeadingRad => "heading_rad",
}

struct FieldVisitor;

impl Visitor<'_> for FieldVisitor {
    type Value = Field;
    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a field name")
    }
    fn visit_str<E>(self, v: &str) -> Result<Field, E> {
        Ok(Field::from_name(v))
    }
}

impl<'de> DeserializeSeed<'de> for FieldVisitor {
    type Value = Field;
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<Field, D::Error> {
        d.deserialize_identifier(self)
    }
}

/// Number of distinct known fields (the slots of [`Raw`]).
const N_FIELDS: usize = 17;

/// Fields as found, before the frame type decides which are required.
#[derive(Default)]
struct Raw<'de> {
    values: [Option<Scalar<'de>>; N_FIELDS],
    /// The first structural problem (duplicate field); reported after the object is read.
    duplicate: Option<&'static str>,
}

struct RawVisitor;

impl<'de> Visitor<'de> for RawVisitor {
    type Value = Raw<'de>;

    fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("a JSON object")
    }

    fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Raw<'de>, A::Error> {
        let mut raw = Raw::default();
        while let Some(field) = map.next_key_seed(FieldVisitor)? {
            if let Field::Unknown = field {
                map.next_value::<IgnoredAny>()?;
                continue;
            }
            let value = map.next_value_seed(ScalarVisitor)?;
            let slot = &mut raw.values[field as usize];
            if slot.is_some() && raw.duplicate.is_none() {
                raw.duplicate = Some(field.name());
            }
            *slot = Some(value);
        }
        Ok(raw)
    }
}

impl Raw<'_> {
    fn take(&mut self, f: Field) -> Option<Scalar<'_>> {
        self.values[f as usize].take()
    }

    fn num_opt(&mut self, f: Field) -> Result<Option<f64>, FieldError> {
        match self.values[f as usize].take() {
            None => Ok(None),
            Some(Scalar::Num(v)) => Ok(Some(v)),
            Some(other) => Err(FieldError::Type {
                field: f.name(),
                expected: "a number",
                found: other.kind(),
            }),
        }
    }

    fn num(&mut self, f: Field) -> Result<f64, FieldError> {
        self.num_opt(f)?.ok_or(FieldError::Missing(f.name()))
    }

    fn str_opt(&mut self, f: Field) -> Result<Option<Cow<'_, str>>, FieldError> {
        match self.take(f) {
            None => Ok(None),
            Some(Scalar::Str(s)) => Ok(Some(s)),
            Some(other) => Err(FieldError::Type {
                field: f.name(),
                expected: "a string",
                found: other.kind(),
            }),
        }
    }

    fn id<T>(
        &mut self,
        f: Field,
        make: impl FnOnce(&str) -> Result<T, IdError>,
    ) -> Result<Option<T>, FieldError> {
        match self.str_opt(f)? {
            None => Ok(None),
            Some(s) => make(&s).map(Some).map_err(|source| FieldError::Id {
                field: f.name(),
                source,
            }),
        }
    }

    fn anchor(&mut self) -> Result<AnchorId, FieldError> {
        self.id(Field::Anchor, AnchorId::new)?
            .ok_or(FieldError::Missing("anchor"))
    }

    /// `default_t`: the time of a frame without `t` (none: `t` is required). Returns whether
    /// the default was used.
    fn into_frame(mut self, default_t: Option<f64>) -> Result<(Frame, bool), FieldError> {
        if let Some(f) = self.duplicate {
            return Err(FieldError::Duplicate(f));
        }
        let ty = self
            .str_opt(Field::Type)?
            .ok_or(FieldError::Missing("type"))?
            .into_owned();
        let (t, stamped) = match (self.num_opt(Field::T)?, default_t) {
            (Some(t), _) => (t, false),
            (None, Some(t)) => (t, true),
            (None, None) => return Err(FieldError::Missing("t")),
        };
        if !is_valid_t(t) {
            return Err(value_err(
                Field::T,
                format!("{t} is not a Unix time in seconds"),
            ));
        }
        let tag = self
            .id(Field::Tag, TagId::new)?
            .ok_or(FieldError::Missing("tag"))?;
        let gateway = self.id(Field::Gateway, GatewayId::new)?;
        let body = match ty.as_str() {
            "toa" => {
                let anchor = self.anchor()?;
                let tof_s = duration(Field::TofS, self.num(Field::TofS)?)?;
                let temp_c = self.num_opt(Field::TempC)?;
                if let Some(temp) = temp_c {
                    in_range(Field::TempC, temp, TEMP_RANGE_C.0, TEMP_RANGE_C.1)?;
                }
                Body::Toa {
                    anchor,
                    tof_s,
                    temp_c,
                }
            }
            "twr" => Body::Twr {
                anchor: self.anchor()?,
                round_a_s: duration(Field::RoundAS, self.num(Field::RoundAS)?)?,
                reply_a_s: duration(Field::ReplyAS, self.num(Field::ReplyAS)?)?,
                round_b_s: duration(Field::RoundBS, self.num(Field::RoundBS)?)?,
                reply_b_s: duration(Field::ReplyBS, self.num(Field::ReplyBS)?)?,
            },
            "range" => {
                let anchor = self.anchor()?;
                let d = self.num(Field::DistanceM)?;
                in_range(Field::DistanceM, d, 0.0, MAX_DISTANCE_M)?;
                Body::Range {
                    anchor,
                    distance_m: d,
                }
            }
            "odom" => Body::Odom(self.odometry()?),
            other => {
                return Err(value_err(
                    Field::Type,
                    format!("unknown frame type {other:?} (toa, twr, range, odom)"),
                ));
            }
        };
        Ok((
            Frame {
                t,
                tag,
                gateway,
                body,
            },
            stamped,
        ))
    }

    fn odometry(&mut self) -> Result<Odometry, FieldError> {
        let dx = self.num_opt(Field::DxM)?;
        let dy = self.num_opt(Field::DyM)?;
        let dz = self.num_opt(Field::DzM)?;
        let speed = self.num_opt(Field::SpeedMps)?;
        let heading = self.num_opt(Field::HeadingRad)?;
        let displacement = dx.is_some() || dy.is_some() || dz.is_some();
        let velocity = speed.is_some() || heading.is_some();
        let m = MAX_DISPLACEMENT_M;
        match (displacement, velocity) {
            (true, true) => Err(value_err(
                Field::SpeedMps,
                "an odom frame has either dx_m/dy_m or speed_mps/heading_rad, not both".into(),
            )),
            (true, false) => {
                let dx_m = dx.ok_or(FieldError::Missing("dx_m"))?;
                let dy_m = dy.ok_or(FieldError::Missing("dy_m"))?;
                in_range(Field::DxM, dx_m, -m, m)?;
                in_range(Field::DyM, dy_m, -m, m)?;
                if let Some(dz) = dz {
                    in_range(Field::DzM, dz, -m, m)?;
                }
                Ok(Odometry::Displacement {
                    dx_m,
                    dy_m,
                    dz_m: dz,
                })
            }
            (false, true) => {
                let speed_mps = speed.ok_or(FieldError::Missing("speed_mps"))?;
                let heading_rad = heading.ok_or(FieldError::Missing("heading_rad"))?;
                in_range(Field::SpeedMps, speed_mps, -MAX_SPEED_MPS, MAX_SPEED_MPS)?;
                in_range(Field::HeadingRad, heading_rad, -1e3, 1e3)?;
                Ok(Odometry::Velocity {
                    speed_mps,
                    heading_rad,
                })
            }
            (false, false) => Err(FieldError::Missing("dx_m")),
        }
    }
}

fn value_err(f: Field, reason: String) -> FieldError {
    FieldError::Value {
        field: f.name(),
        reason,
    }
}

fn in_range(f: Field, v: f64, lo: f64, hi: f64) -> Result<f64, FieldError> {
    if v.is_finite() && (lo..=hi).contains(&v) {
        Ok(v)
    } else {
        Err(value_err(f, format!("{v} is outside [{lo}, {hi}]")))
    }
}

fn duration(f: Field, v: f64) -> Result<f64, FieldError> {
    in_range(f, v, 0.0, MAX_DURATION_S)
}

/// Checks a frame that was built without the JSON parser (the binary codec, a gateway) against
/// the parser's plausibility rules, in the parser's order and with its errors, so that every
/// form of a frame accepts exactly the same values. Ids need no check: their types guarantee it.
pub(crate) fn validate_frame(frame: &Frame) -> Result<(), FieldError> {
    validate_t(frame.t)?;
    validate_body(&frame.body)
}

/// The parser's check of `t`, with its error.
pub(crate) fn validate_t(t: f64) -> Result<(), FieldError> {
    if is_valid_t(t) {
        Ok(())
    } else {
        Err(value_err(
            Field::T,
            format!("{t} is not a Unix time in seconds"),
        ))
    }
}

/// The parser's checks of a body's values, in its order and with its errors.
pub(crate) fn validate_body(body: &Body) -> Result<(), FieldError> {
    let m = MAX_DISPLACEMENT_M;
    match body {
        Body::Toa { tof_s, temp_c, .. } => {
            duration(Field::TofS, *tof_s)?;
            if let Some(temp) = temp_c {
                in_range(Field::TempC, *temp, TEMP_RANGE_C.0, TEMP_RANGE_C.1)?;
            }
        }
        Body::Twr {
            round_a_s,
            reply_a_s,
            round_b_s,
            reply_b_s,
            ..
        } => {
            duration(Field::RoundAS, *round_a_s)?;
            duration(Field::ReplyAS, *reply_a_s)?;
            duration(Field::RoundBS, *round_b_s)?;
            duration(Field::ReplyBS, *reply_b_s)?;
        }
        Body::Range { distance_m, .. } => {
            in_range(Field::DistanceM, *distance_m, 0.0, MAX_DISTANCE_M)?;
        }
        Body::Odom(Odometry::Displacement { dx_m, dy_m, dz_m }) => {
            in_range(Field::DxM, *dx_m, -m, m)?;
            in_range(Field::DyM, *dy_m, -m, m)?;
            if let Some(dz) = dz_m {
                in_range(Field::DzM, *dz, -m, m)?;
            }
        }
        Body::Odom(Odometry::Velocity {
            speed_mps,
            heading_rad,
        }) => {
            in_range(Field::SpeedMps, *speed_mps, -MAX_SPEED_MPS, MAX_SPEED_MPS)?;
            // The same bound as `Raw::odometry`.
            in_range(Field::HeadingRad, *heading_rad, -1e3, 1e3)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests;
