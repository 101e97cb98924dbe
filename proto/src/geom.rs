//! Points and rectangles of the facility frame in their text forms: [`Point3`] (`x,y,z`) and
//! [`Bounds`] (`xmin,ymin,xmax,ymax`), metres.
//!
//! These are the forms of the command lines (`belfryd plan --at`, `belfry plan --bounds`), of
//! the query strings (`/api/v1/geometry?at=`, `/api/v1/floorplan?bounds=`) and of the
//! `X-Belfry-Bounds` header. This module owns their one parser ([`FromStr`]) and printer
//! ([`fmt::Display`]): every number finite, parts separated by commas, blanks around a part
//! allowed. Printing uses Rust's shortest round-trip form, so `parse(display(p)) == p`.
//! The JSON bodies keep their arrays (`[x, y, z]`); these types convert from and to them.

use std::fmt;
use std::str::FromStr;

/// Text that is not a point or a rectangle.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum GeomParseError {
    /// Not the expected number of comma-separated parts.
    #[error("expected {form}, got {text:?}")]
    Count {
        /// The expected form, e.g. `X,Y,Z`.
        form: &'static str,
        /// The text given.
        text: String,
    },
    /// A part that is not a finite number.
    #[error("{part:?} is not a finite number (expected {form})")]
    NotFinite {
        /// The expected form.
        form: &'static str,
        /// The offending part.
        part: String,
    },
    /// A rectangle whose minimum exceeds its maximum.
    #[error("XMIN must not exceed XMAX, nor YMIN YMAX: {0:?}")]
    Reversed(String),
}

/// `N` comma-separated finite numbers (blanks around each allowed).
fn numbers<const N: usize>(text: &str, form: &'static str) -> Result<[f64; N], GeomParseError> {
    let mut out = [0.0; N];
    let mut parts = text.split(',');
    for o in &mut out {
        let part = parts.next().ok_or_else(|| GeomParseError::Count {
            form,
            text: text.to_owned(),
        })?;
        let part = part.trim();
        *o = part
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| GeomParseError::NotFinite {
                form,
                part: part.to_owned(),
            })?;
    }
    if parts.next().is_some() {
        return Err(GeomParseError::Count {
            form,
            text: text.to_owned(),
        });
    }
    Ok(out)
}

/// A point of the facility frame, metres.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Point3 {
    /// x, metres.
    pub x: f64,
    /// y, metres.
    pub y: f64,
    /// z, metres.
    pub z: f64,
}

impl Point3 {
    /// The text form.
    pub const FORM: &'static str = "X,Y,Z";

    /// A point.
    #[must_use]
    pub const fn new(x: f64, y: f64, z: f64) -> Self {
        Self { x, y, z }
    }

    /// `[x, y, z]`.
    #[must_use]
    pub const fn to_array(self) -> [f64; 3] {
        [self.x, self.y, self.z]
    }
}

impl From<[f64; 3]> for Point3 {
    fn from([x, y, z]: [f64; 3]) -> Self {
        Self { x, y, z }
    }
}

impl From<Point3> for [f64; 3] {
    fn from(p: Point3) -> Self {
        p.to_array()
    }
}

impl FromStr for Point3 {
    type Err = GeomParseError;

    /// `x,y,z`: three finite numbers, metres.
    fn from_str(s: &str) -> Result<Self, GeomParseError> {
        numbers::<3>(s, Self::FORM).map(Self::from)
    }
}

impl fmt::Display for Point3 {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{},{},{}", self.x, self.y, self.z)
    }
}

/// An axis-aligned rectangle of the facility's floor (x-y plane), metres, with
/// `xmin <= xmax` and `ymin <= ymax` (a line or a point is a valid grid extent; a floor
/// plan's bounds must in addition have a positive size, which its owner checks).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Bounds {
    /// Left edge, metres.
    pub xmin: f64,
    /// Bottom edge, metres.
    pub ymin: f64,
    /// Right edge, metres.
    pub xmax: f64,
    /// Top edge, metres.
    pub ymax: f64,
}

impl Bounds {
    /// The text form.
    pub const FORM: &'static str = "XMIN,YMIN,XMAX,YMAX";

    /// `[xmin, ymin, xmax, ymax]`, the order of the text form and of the facility file's
    /// `bounds_m`.
    #[must_use]
    pub const fn to_array(self) -> [f64; 4] {
        [self.xmin, self.ymin, self.xmax, self.ymax]
    }

    /// Width, metres.
    #[must_use]
    pub fn width_m(&self) -> f64 {
        self.xmax - self.xmin
    }

    /// Height (extent in y), metres.
    #[must_use]
    pub fn height_m(&self) -> f64 {
        self.ymax - self.ymin
    }
}

impl From<[f64; 4]> for Bounds {
    /// The array in `[xmin, ymin, xmax, ymax]` order, unchecked.
    fn from([xmin, ymin, xmax, ymax]: [f64; 4]) -> Self {
        Self {
            xmin,
            ymin,
            xmax,
            ymax,
        }
    }
}

impl From<Bounds> for [f64; 4] {
    fn from(b: Bounds) -> Self {
        b.to_array()
    }
}

impl Bounds {
    /// Four finite numbers `xmin,ymin,xmax,ymax` in any order of size: for a caller whose own
    /// check of the order says more (a floor plan's names the facility key).
    ///
    /// # Errors
    /// [`GeomParseError::Count`] or [`GeomParseError::NotFinite`].
    pub fn parse_unordered(s: &str) -> Result<Self, GeomParseError> {
        numbers::<4>(s, Self::FORM).map(Self::from)
    }
}

impl FromStr for Bounds {
    type Err = GeomParseError;

    /// `xmin,ymin,xmax,ymax`: four finite numbers, metres, the minima not above the maxima.
    fn from_str(s: &str) -> Result<Self, GeomParseError> {
        let b = Self::parse_unordered(s)?;
        if b.xmin > b.xmax || b.ymin > b.ymax {
            return Err(GeomParseError::Reversed(s.to_owned()));
        }
        Ok(b)
    }
}

impl fmt::Display for Bounds {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{},{},{},{}", self.xmin, self.ymin, self.xmax, self.ymax)
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::*;

    #[test]
    fn points_parse_with_blanks_and_refuse_the_rest() {
        assert_eq!(" 4.5, -1 ,0".parse(), Ok(Point3::new(4.5, -1.0, 0.0)));
        for bad in [
            "", "1,2", "1,2,3,4", "1,,3", "a,b,c", "1,2,nan", "1,2,inf", "1;2;3",
        ] {
            assert!(bad.parse::<Point3>().is_err(), "{bad}");
        }
        assert_eq!(
            "1,2".parse::<Point3>().unwrap_err().to_string(),
            "expected X,Y,Z, got \"1,2\""
        );
        assert_eq!(
            "1,x,3".parse::<Point3>().unwrap_err().to_string(),
            "\"x\" is not a finite number (expected X,Y,Z)"
        );
    }

    #[test]
    fn bounds_parse_in_order_and_refuse_reversed_rectangles() {
        let b: Bounds = "-1, 0.5,9,9.25".parse().unwrap();
        assert_eq!(b.to_array(), [-1.0, 0.5, 9.0, 9.25]);
        assert_eq!((b.width_m(), b.height_m()), (10.0, 8.75));
        // A degenerate rectangle is a valid extent (a line of grid points).
        assert!("0,0,0,9".parse::<Bounds>().is_ok());
        for bad in [
            "",
            "1,2,3",
            "1,2,3,4,5",
            "0,0,nan,9",
            "0,0,inf,9",
            "a,b,c,d",
        ] {
            assert!(bad.parse::<Bounds>().is_err(), "{bad}");
        }
        assert_eq!(
            "9,0,0,9".parse::<Bounds>(),
            Err(GeomParseError::Reversed("9,0,0,9".into()))
        );
    }

    proptest! {
        #[test]
        fn display_parses_back_exactly(
            x in -1e6..1e6f64, y in -1e6..1e6f64, z in -1e6..1e6f64, w in 0.0..1e6f64, h in 0.0..1e6f64,
        ) {
            let p = Point3::new(x, y, z);
            prop_assert_eq!(p.to_string().parse::<Point3>(), Ok(p));
            let b = Bounds::from([x, y, x + w, y + h]);
            prop_assert_eq!(b.to_string().parse::<Bounds>(), Ok(b));
        }
    }
}
