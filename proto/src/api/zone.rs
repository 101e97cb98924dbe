//! A zone of the facility: a named simple polygon on the floor, optionally limited to a
//! height range ([`Zone`], a `[[zones]]` entry of the facility file and an element of
//! `GET /api/v1/zones`), the body of `PUT /api/v1/zones/{id}` ([`ZoneBody`], the same keys
//! without the id, which comes from the path), and their validation ([`ZoneError`]).
//!
//! Validation lives here, next to the keys, so that the facility file and the API refuse
//! exactly the same zones with the same words (the server answers 422 with the message).
//! The geometry it needs (area, edge intersections) is plain `f64` arithmetic; the
//! containment and distance tests the zone engine runs per position are in
//! `belfry_core::zones`.

use serde::{Deserialize, Serialize};

use crate::ZoneId;
use crate::api::MAX_ANCHOR_COORDINATE_M;

/// Longest zone name, in characters.
pub const MAX_ZONE_NAME_LEN: usize = 128;
/// Longest zone kind, in characters.
pub const MAX_ZONE_KIND_LEN: usize = 64;
/// Most vertices of a zone's polygon: the self-intersection check is quadratic in them, and
/// a floor zone needs tens, not thousands.
pub const MAX_ZONE_VERTICES: usize = 1_024;
/// Smallest area of a zone's polygon, m^2 (10 cm x 10 cm): below that the polygon is
/// degenerate (collinear vertices) for any purpose a position estimate can serve.
pub const MIN_ZONE_AREA_M2: f64 = 0.01;

/// One zone: the keys of a `[[zones]]` entry of the facility file, and an element of
/// `GET /api/v1/zones` (and the answer of `PUT /api/v1/zones/{id}`). Unknown keys are
/// refused, so a typo (`dwel_s`) is an error rather than a silently ignored setting.
///
/// The polygon is in the facility frame, in either orientation, without repeating the
/// first vertex at the end; [`Zone::validate`] says what else it must be.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct Zone {
    /// The zone's id, as events and `/api/v1/zones/{id}` name it.
    pub id: ZoneId,
    /// What people call it (1-128 characters, no control characters), for the dashboard and
    /// reports.
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 128,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,128}$"
        )
    )]
    pub name: String,
    /// The outline `[[x, y], ...]`, metres, facility frame: at least 3 vertices, a simple
    /// polygon (no edge crosses another) of at least 0.01 m^2.
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 1024))]
    pub polygon: Vec<[f64; 2]>,
    /// Lowest height a tag may have to be inside, metres (absent: no floor).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_min_m: Option<f64>,
    /// Highest height a tag may have to be inside, metres (absent: no ceiling).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_max_m: Option<f64>,
    /// A free label (1-64 characters, no control characters) grouping zones, e.g. `dock`,
    /// `restricted`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 64,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,64}$"
        )
    )]
    pub kind: Option<String>,
    /// The dashboard's fill colour, CSS hex: `#rgb`, `#rgba`, `#rrggbb` or `#rrggbbaa`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(pattern = "^#([0-9a-fA-F]{3,4}|[0-9a-fA-F]{6}|[0-9a-fA-F]{8})$")
    )]
    pub colour: Option<String>,
    /// Seconds inside after which a `dwell` event fires, once per visit (> 0; absent: none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0))]
    pub dwell_s: Option<f64>,
}

/// The body of `PUT /api/v1/zones/{id}`: a [`Zone`]'s keys, the id coming from the path.
///
/// `id` may be given (so that a zone fetched with `GET` can be sent back as it is) but must
/// then equal the path's id; [`ZoneBody::into_zone`] checks that and validates the rest.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct ZoneBody {
    /// Optional; when present it must equal the path's `{id}`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub id: Option<ZoneId>,
    /// See [`Zone::name`].
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 128,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,128}$"
        )
    )]
    pub name: String,
    /// See [`Zone::polygon`].
    #[cfg_attr(feature = "openapi", schema(min_items = 3, max_items = 1024))]
    pub polygon: Vec<[f64; 2]>,
    /// See [`Zone::z_min_m`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_min_m: Option<f64>,
    /// See [`Zone::z_max_m`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub z_max_m: Option<f64>,
    /// See [`Zone::kind`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 64,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,64}$"
        )
    )]
    pub kind: Option<String>,
    /// See [`Zone::colour`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(pattern = "^#([0-9a-fA-F]{3,4}|[0-9a-fA-F]{6}|[0-9a-fA-F]{8})$")
    )]
    pub colour: Option<String>,
    /// See [`Zone::dwell_s`].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(exclusive_minimum = 0))]
    pub dwell_s: Option<f64>,
}

impl ZoneBody {
    /// The zone `id` (the path's) with these keys, validated.
    ///
    /// # Errors
    /// [`ZoneError::IdMismatch`] when the body names another id, else whatever
    /// [`Zone::validate`] refuses.
    pub fn into_zone(self, id: ZoneId) -> Result<Zone, ZoneError> {
        if let Some(body_id) = &self.id
            && *body_id != id
        {
            return Err(ZoneError::IdMismatch {
                path: id.to_string(),
                body: body_id.to_string(),
            });
        }
        let zone = Zone {
            id,
            name: self.name,
            polygon: self.polygon,
            z_min_m: self.z_min_m,
            z_max_m: self.z_max_m,
            kind: self.kind,
            colour: self.colour,
            dwell_s: self.dwell_s,
        };
        zone.validate()?;
        Ok(zone)
    }
}

impl From<Zone> for ZoneBody {
    fn from(z: Zone) -> Self {
        ZoneBody {
            id: Some(z.id),
            name: z.name,
            polygon: z.polygon,
            z_min_m: z.z_min_m,
            z_max_m: z.z_max_m,
            kind: z.kind,
            colour: z.colour,
            dwell_s: z.dwell_s,
        }
    }
}

/// Why a zone is refused. The message names the key and is fit for a 422 body; [`field`]
/// gives the key alone (the facility file prefixes it: `zones[2].polygon`).
///
/// [`field`]: ZoneError::field
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ZoneError {
    /// The body's `id` is not the path's.
    #[error("id {body:?} in the body differs from {path:?} in the path")]
    IdMismatch {
        /// The path's id.
        path: String,
        /// The body's id.
        body: String,
    },
    /// `name` is empty (a name of spaces is not refused: the rule is the OpenAPI document's
    /// pattern, 1-128 characters without control characters).
    #[error("name must not be empty")]
    EmptyName,
    /// `name` is longer than [`MAX_ZONE_NAME_LEN`].
    #[error("name is {0} characters long, the maximum is 128")]
    NameTooLong(usize),
    /// `name` or `kind` holds a control character (they are shown as text).
    #[error("{0} must not contain control characters")]
    ControlCharacter(&'static str),
    /// `kind` is empty or longer than [`MAX_ZONE_KIND_LEN`].
    #[error("kind must be 1-64 characters, is {0}")]
    BadKind(usize),
    /// Fewer than 3 vertices.
    #[error("polygon needs at least 3 vertices, has {0}")]
    TooFewVertices(usize),
    /// More than [`MAX_ZONE_VERTICES`] vertices.
    #[error("polygon has {0} vertices, the maximum is 1024")]
    TooManyVertices(usize),
    /// A coordinate is not finite or beyond +-1e6 m.
    #[error("polygon vertex {0} must be two finite coordinates in metres, each within +-1e6")]
    BadVertex(usize),
    /// A vertex equals the one before it (also: the last repeats the first).
    #[error(
        "polygon vertex {0} repeats the vertex before it (the polygon closes itself: do not \
         repeat the first vertex at the end)"
    )]
    RepeatedVertex(usize),
    /// The area is below [`MIN_ZONE_AREA_M2`] (collinear vertices).
    #[error("polygon has an area of {0} m^2, it needs at least 0.01 m^2")]
    TooSmall(f64),
    /// Two edges cross or touch (a bow tie, a spike, an edge through a vertex).
    #[error("polygon is not simple: edge {0} (vertex {0} to the next) and edge {1} cross or touch")]
    SelfIntersecting(usize, usize),
    /// `z_min_m` or `z_max_m` is not finite.
    #[error("{0} must be a finite height in metres")]
    BadHeight(&'static str),
    /// `z_min_m > z_max_m`.
    #[error("z_min_m ({min}) must not exceed z_max_m ({max})")]
    HeightRange {
        /// `z_min_m`.
        min: f64,
        /// `z_max_m`.
        max: f64,
    },
    /// `dwell_s` is not a positive finite number.
    #[error("dwell_s must be a positive number of seconds, is {0}")]
    BadDwell(f64),
    /// `colour` is not CSS hex.
    #[error("colour {0:?} must be CSS hex: #rgb, #rgba, #rrggbb or #rrggbbaa")]
    BadColour(String),
}

impl ZoneError {
    /// The key the error is about (`polygon`, `z_max_m`, ...).
    #[must_use]
    pub fn field(&self) -> &'static str {
        match self {
            ZoneError::IdMismatch { .. } => "id",
            ZoneError::EmptyName | ZoneError::NameTooLong(_) => "name",
            ZoneError::ControlCharacter(f) | ZoneError::BadHeight(f) => f,
            ZoneError::BadKind(_) => "kind",
            ZoneError::TooFewVertices(_)
            | ZoneError::TooManyVertices(_)
            | ZoneError::BadVertex(_)
            | ZoneError::RepeatedVertex(_)
            | ZoneError::TooSmall(_)
            | ZoneError::SelfIntersecting(..) => "polygon",
            ZoneError::HeightRange { .. } => "z_min_m",
            ZoneError::BadDwell(_) => "dwell_s",
            ZoneError::BadColour(_) => "colour",
        }
    }
}

impl Zone {
    /// Checks every key: the name (1-128 characters, no control characters), the polygon
    /// ([`validate_polygon`]), the heights (finite, `z_min_m <= z_max_m`), `dwell_s` (> 0),
    /// the colour (CSS hex) and the kind (1-64 characters). The id was checked when it was
    /// parsed ([`ZoneId`]).
    ///
    /// # Errors
    /// The first [`ZoneError`] found, in that order.
    pub fn validate(&self) -> Result<(), ZoneError> {
        // The same rule as the OpenAPI document's pattern:
        // 1-128 characters, none of them a control character.
        if self.name.is_empty() {
            return Err(ZoneError::EmptyName);
        }
        let n = self.name.chars().count();
        if n > MAX_ZONE_NAME_LEN {
            return Err(ZoneError::NameTooLong(n));
        }
        if self.name.chars().any(char::is_control) {
            return Err(ZoneError::ControlCharacter("name"));
        }
        validate_polygon(&self.polygon)?;
        for (key, v) in [("z_min_m", self.z_min_m), ("z_max_m", self.z_max_m)] {
            if v.is_some_and(|v| !v.is_finite()) {
                return Err(ZoneError::BadHeight(key));
            }
        }
        if let (Some(min), Some(max)) = (self.z_min_m, self.z_max_m)
            && min > max
        {
            return Err(ZoneError::HeightRange { min, max });
        }
        if let Some(d) = self.dwell_s
            && !(d.is_finite() && d > 0.0)
        {
            return Err(ZoneError::BadDwell(d));
        }
        if let Some(c) = &self.colour
            && !is_css_hex_colour(c)
        {
            return Err(ZoneError::BadColour(c.clone()));
        }
        if let Some(k) = &self.kind {
            let n = k.chars().count();
            if k.is_empty() || n > MAX_ZONE_KIND_LEN {
                return Err(ZoneError::BadKind(n));
            }
            if k.chars().any(char::is_control) {
                return Err(ZoneError::ControlCharacter("kind"));
            }
        }
        Ok(())
    }
}

/// Whether `s` is a CSS hex colour: `#` and 3, 4, 6 or 8 hex digits.
#[must_use]
pub fn is_css_hex_colour(s: &str) -> bool {
    s.strip_prefix('#').is_some_and(|h| {
        matches!(h.len(), 3 | 4 | 6 | 8) && h.bytes().all(|b| b.is_ascii_hexdigit())
    })
}

/// The signed area of a polygon (shoelace), m^2: positive counter-clockwise.
#[must_use]
pub fn polygon_signed_area_m2(polygon: &[[f64; 2]]) -> f64 {
    let n = polygon.len();
    let mut twice = 0.0;
    for i in 0..n {
        let [x0, y0] = polygon[i];
        let [x1, y1] = polygon[(i + 1) % n];
        twice += x0 * y1 - x1 * y0;
    }
    twice / 2.0
}

/// Checks a zone's outline: 3 to [`MAX_ZONE_VERTICES`] vertices, finite coordinates within
/// +-1e6 m, no vertex repeating the one before it (cyclically), simple: no two edges cross
/// or touch, except neighbours at their shared vertex (a spike, where neighbours fold back
/// over each other, is refused too), and an area of at least [`MIN_ZONE_AREA_M2`].
///
/// # Errors
/// The first [`ZoneError`] found, in that order.
pub fn validate_polygon(polygon: &[[f64; 2]]) -> Result<(), ZoneError> {
    let n = polygon.len();
    if n < 3 {
        return Err(ZoneError::TooFewVertices(n));
    }
    if n > MAX_ZONE_VERTICES {
        return Err(ZoneError::TooManyVertices(n));
    }
    if let Some(i) = polygon.iter().position(|v| {
        v.iter()
            .any(|c| !c.is_finite() || c.abs() > MAX_ANCHOR_COORDINATE_M)
    }) {
        return Err(ZoneError::BadVertex(i));
    }
    if let Some(i) = (0..n).find(|&i| polygon[i] == polygon[(i + n - 1) % n]) {
        return Err(ZoneError::RepeatedVertex(i));
    }
    let edge = |i: usize| (polygon[i], polygon[(i + 1) % n]);
    for i in 0..n {
        let (a, b) = edge(i);
        // The next edge shares vertex b: only a fold back along the same line is wrong.
        let c = polygon[(i + 2) % n];
        if on_segment(a, b, c) || on_segment(b, c, a) {
            return Err(ZoneError::SelfIntersecting(i, (i + 1) % n));
        }
        // Every edge after the next one, except the one that comes back to vertex i.
        for j in (i + 2)..n {
            if i == 0 && j == n - 1 {
                continue;
            }
            let (p, q) = edge(j);
            if segments_touch(a, b, p, q) {
                return Err(ZoneError::SelfIntersecting(i, j));
            }
        }
    }
    // After simplicity: a bow tie's lobes cancel, and "not simple" is the better reason.
    let area = polygon_signed_area_m2(polygon).abs();
    if area < MIN_ZONE_AREA_M2 {
        return Err(ZoneError::TooSmall(area));
    }
    Ok(())
}

/// The z of the cross product `(b - a) x (c - a)`: > 0 when `c` is left of `a -> b`.
fn orient(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Whether `p` lies on the closed segment `a b`.
fn on_segment(a: [f64; 2], b: [f64; 2], p: [f64; 2]) -> bool {
    orient(a, b, p) == 0.0
        && p[0] >= a[0].min(b[0])
        && p[0] <= a[0].max(b[0])
        && p[1] >= a[1].min(b[1])
        && p[1] <= a[1].max(b[1])
}

/// Whether the closed segments `a b` and `p q` share a point.
fn segments_touch(a: [f64; 2], b: [f64; 2], p: [f64; 2], q: [f64; 2]) -> bool {
    let (o1, o2) = (orient(a, b, p), orient(a, b, q));
    let (o3, o4) = (orient(p, q, a), orient(p, q, b));
    if ((o1 > 0.0 && o2 < 0.0) || (o1 < 0.0 && o2 > 0.0))
        && ((o3 > 0.0 && o4 < 0.0) || (o3 < 0.0 && o4 > 0.0))
    {
        return true;
    }
    on_segment(a, b, p) || on_segment(a, b, q) || on_segment(p, q, a) || on_segment(p, q, b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn square() -> Vec<[f64; 2]> {
        vec![[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]]
    }

    fn zone(polygon: Vec<[f64; 2]>) -> Zone {
        Zone {
            id: ZoneId::new("Z1").unwrap(),
            name: "Dock".into(),
            polygon,
            z_min_m: None,
            z_max_m: None,
            kind: None,
            colour: None,
            dwell_s: None,
        }
    }

    #[test]
    fn shoelace_area_by_hand() {
        // 4 x 4 counter-clockwise: +16; reversed: -16.
        assert_eq!(polygon_signed_area_m2(&square()), 16.0);
        let mut cw = square();
        cw.reverse();
        assert_eq!(polygon_signed_area_m2(&cw), -16.0);
        // The L: 4 x 4 minus the 2 x 2 upper right corner = 12.
        let l = [
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 2.0],
            [2.0, 2.0],
            [2.0, 4.0],
            [0.0, 4.0],
        ];
        assert_eq!(polygon_signed_area_m2(&l), 12.0);
    }

    #[test]
    fn simple_polygons_pass_in_either_orientation() {
        assert_eq!(validate_polygon(&square()), Ok(()));
        let mut cw = square();
        cw.reverse();
        assert_eq!(validate_polygon(&cw), Ok(()));
        let l = [
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 2.0],
            [2.0, 2.0],
            [2.0, 4.0],
            [0.0, 4.0],
        ];
        assert_eq!(validate_polygon(&l), Ok(()));
        // A collinear vertex in the middle of an edge is harmless.
        let five = [[0.0, 0.0], [2.0, 0.0], [4.0, 0.0], [4.0, 4.0], [0.0, 4.0]];
        assert_eq!(validate_polygon(&five), Ok(()));
    }

    #[test]
    fn bad_polygons_are_refused_with_the_reason() {
        // The bow tie: edge 0 (0,0)-(4,4) crosses edge 2 (4,0)-(0,4).
        let bow = [[0.0, 0.0], [4.0, 4.0], [4.0, 0.0], [0.0, 4.0]];
        assert_eq!(
            validate_polygon(&bow),
            Err(ZoneError::SelfIntersecting(0, 2))
        );
        // A vertex touching a non-neighbouring edge: (2,0) lies on edge 0.
        let touch = [[0.0, 0.0], [4.0, 0.0], [4.0, 4.0], [2.0, 0.0], [0.0, 4.0]];
        assert!(matches!(
            validate_polygon(&touch),
            Err(ZoneError::SelfIntersecting(..))
        ));
        // A spike: out along y = 2 to (6, 2) and back over the same line to (5, 2).
        let spike = [
            [0.0, 0.0],
            [4.0, 0.0],
            [4.0, 2.0],
            [6.0, 2.0],
            [5.0, 2.0],
            [4.0, 3.0],
            [0.0, 4.0],
        ];
        assert!(matches!(
            validate_polygon(&spike),
            Err(ZoneError::SelfIntersecting(2, 3))
        ));
        assert_eq!(
            validate_polygon(&[[0.0, 0.0], [1.0, 1.0]]),
            Err(ZoneError::TooFewVertices(2))
        );
        // Three collinear vertices fold back over themselves.
        assert!(matches!(
            validate_polygon(&[[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]),
            Err(ZoneError::SelfIntersecting(..))
        ));
        // A sliver of 10 m x 1 mm / 2 = 0.005 m^2.
        assert_eq!(
            validate_polygon(&[[0.0, 0.0], [10.0, 0.0], [5.0, 0.001]]),
            Err(ZoneError::TooSmall(0.005))
        );
        let mut closed = square();
        closed.push([0.0, 0.0]);
        assert_eq!(validate_polygon(&closed), Err(ZoneError::RepeatedVertex(0)));
        assert_eq!(
            validate_polygon(&[[0.0, 0.0], [f64::NAN, 0.0], [0.0, 1.0]]),
            Err(ZoneError::BadVertex(1))
        );
        assert_eq!(
            validate_polygon(&[[0.0, 0.0], [2e6, 0.0], [0.0, 1.0]]),
            Err(ZoneError::BadVertex(1))
        );
        let many: Vec<[f64; 2]> = (0..1025)
            .map(|i| {
                let a = f64::from(i) * std::f64::consts::TAU / 1025.0;
                [a.cos(), a.sin()]
            })
            .collect();
        assert_eq!(
            validate_polygon(&many),
            Err(ZoneError::TooManyVertices(1025))
        );
        assert_eq!(validate_polygon(&many[..1024]), Ok(()));
    }

    #[test]
    fn every_key_is_checked() {
        let ok = zone(square());
        assert_eq!(ok.validate(), Ok(()));
        type Change = fn(&mut Zone);
        let cases: [(Change, &str); 10] = [
            (|z| z.name = String::new(), "name"),
            (|z| z.name = "x".repeat(129), "name"),
            (|z| z.name = "a\nb".into(), "name"),
            (|z| z.kind = Some(String::new()), "kind"),
            (|z| z.z_max_m = Some(f64::INFINITY), "z_max_m"),
            (
                |z| {
                    z.z_min_m = Some(2.0);
                    z.z_max_m = Some(1.0);
                },
                "z_min_m",
            ),
            (|z| z.dwell_s = Some(0.0), "dwell_s"),
            (|z| z.dwell_s = Some(f64::NAN), "dwell_s"),
            (|z| z.colour = Some("#12345".into()), "colour"),
            (|z| z.colour = Some("blue".into()), "colour"),
        ];
        for (change, field) in cases {
            let mut z = ok.clone();
            change(&mut z);
            let e = z.validate().expect_err(field);
            assert_eq!(e.field(), field, "{e}");
        }
        let mut z = ok.clone();
        z.name = "x".repeat(128);
        z.colour = Some("#3366ff".into());
        z.kind = Some("dock".into());
        z.z_min_m = Some(1.0);
        z.z_max_m = Some(1.0);
        z.dwell_s = Some(30.0);
        assert_eq!(z.validate(), Ok(()));
        for c in ["#abc", "#abcd", "#A1B2C3", "#a1b2c3d4"] {
            assert!(is_css_hex_colour(c), "{c}");
        }
        for c in ["abc", "#ab", "#abcde", "#ggg", "#", "#a1b2c3d4e"] {
            assert!(!is_css_hex_colour(c), "{c}");
        }
    }

    #[test]
    fn the_put_body_takes_its_id_from_the_path() {
        let b: ZoneBody =
            serde_json::from_str(r#"{"name":"Dock","polygon":[[0,0],[4,0],[4,4],[0,4]]}"#).unwrap();
        let id = ZoneId::new("Z1").unwrap();
        let z = b.clone().into_zone(id.clone()).unwrap();
        assert_eq!(z, zone(square()));
        // A zone from GET sent back as it is.
        let back = ZoneBody::from(z.clone());
        assert_eq!(back.clone().into_zone(id), Ok(z));
        let other = ZoneId::new("Z2").unwrap();
        assert_eq!(
            back.into_zone(other).unwrap_err().field(),
            "id",
            "the body's id must be the path's"
        );
        // Unknown keys are refused: a typo is not a silently ignored setting.
        let e = serde_json::from_str::<ZoneBody>(
            r#"{"name":"Dock","polygon":[[0,0],[4,0],[4,4]],"dwel_s":3}"#,
        )
        .unwrap_err();
        assert!(e.to_string().contains("dwel_s"), "{e}");
        let e = serde_json::from_str::<ZoneBody>(r#"{"name":"Dock","polygon":[[0,0,1]]}"#);
        assert!(e.is_err());
    }
}
