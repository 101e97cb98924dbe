//! The facility's floor plan: the image the dashboard draws under its map, with the rectangle
//! of the facility frame (metres) that it covers.
//!
//! This module owns what a floor plan may be: one of three image types, recognised by their
//! content (never by a name or a header alone), at most [`MAX_BYTES`] long, with finite bounds
//! of positive extent. It comes from the facility file's `[floorplan]` table (read once at
//! start-up) or from `PUT /api/v1/floorplan` (stored in SQLite, see
//! `migrations/0002_floorplan.sql`); the uploaded one wins, so an operator can replace the
//! configured plan without editing the file, and deleting the upload brings the file's back.

use std::path::Path;

use belfry_core::config::{FloorplanConfig, validate_floorplan_bounds};
use belfry_proto::Bounds;
use bytes::Bytes;

/// Largest floor plan image accepted, bytes. A floor plan is drawn as one image in a browser
/// and kept in one SQLite row: 4 MiB holds a detailed PNG of a large hall while keeping the
/// page's first load and the row small.
pub const MAX_BYTES: usize = 4 * 1024 * 1024;

/// The image types a floor plan may have.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageType {
    /// `image/png`.
    Png,
    /// `image/jpeg`.
    Jpeg,
    /// `image/svg+xml`.
    Svg,
}

impl ImageType {
    /// The media type.
    #[must_use]
    pub fn mime(self) -> &'static str {
        match self {
            ImageType::Png => "image/png",
            ImageType::Jpeg => "image/jpeg",
            ImageType::Svg => "image/svg+xml",
        }
    }

    /// The type of a media type (parameters such as `; charset=utf-8` ignored).
    #[must_use]
    pub fn from_mime(mime: &str) -> Option<Self> {
        let essence = mime.split(';').next().unwrap_or("").trim();
        match essence.to_ascii_lowercase().as_str() {
            "image/png" => Some(ImageType::Png),
            "image/jpeg" | "image/jpg" => Some(ImageType::Jpeg),
            "image/svg+xml" => Some(ImageType::Svg),
            _ => None,
        }
    }

    /// The type of an image by its content: the PNG signature, the JPEG start-of-image
    /// marker, or UTF-8 text whose first element is `<svg` (after an optional XML declaration,
    /// comments and a doctype).
    #[must_use]
    pub fn sniff(bytes: &[u8]) -> Option<Self> {
        const PNG: &[u8] = b"\x89PNG\r\n\x1a\n";
        if bytes.starts_with(PNG) {
            return Some(ImageType::Png);
        }
        if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
            return Some(ImageType::Jpeg);
        }
        let text = std::str::from_utf8(bytes).ok()?;
        let mut rest = text.trim_start_matches('\u{feff}').trim_start();
        // Skip the prolog: `<?xml ...?>`, `<!-- ... -->`, `<!DOCTYPE ...>`.
        loop {
            if let Some(r) = rest.strip_prefix("<?") {
                rest = r.split_once("?>")?.1.trim_start();
            } else if let Some(r) = rest.strip_prefix("<!--") {
                rest = r.split_once("-->")?.1.trim_start();
            } else if let Some(r) = rest.strip_prefix("<!") {
                rest = r.split_once('>')?.1.trim_start();
            } else {
                break;
            }
        }
        let r = rest.strip_prefix("<svg")?;
        r.starts_with(|c: char| c.is_whitespace() || c == '>' || c == '/')
            .then_some(ImageType::Svg)
    }
}

/// Where the floor plan being served came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Source {
    /// The facility file's `[floorplan]`.
    Config,
    /// Uploaded through the API (stored in the database).
    Api,
}

impl Source {
    /// The name in the `X-Belfry-Floorplan-Source` header.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Source::Config => "config",
            Source::Api => "api",
        }
    }
}

/// A checked floor plan.
#[derive(Debug, Clone, PartialEq)]
pub struct Floorplan {
    /// The image's type, as sniffed from its content.
    pub image_type: ImageType,
    /// The image file.
    pub image: Bytes,
    /// `[xmin, ymin, xmax, ymax]`, metres.
    pub bounds_m: [f64; 4],
    /// When it was set, Unix seconds.
    pub updated_t: f64,
}

/// Why an image is not accepted as a floor plan. Each maps to a 4xx in the API.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FloorplanError {
    /// Larger than [`MAX_BYTES`].
    #[error("the floor plan is {len} bytes, more than the limit of {max} bytes")]
    TooLarge {
        /// Its length.
        len: usize,
        /// The limit.
        max: usize,
    },
    /// The declared type is none of the accepted ones.
    #[error("unsupported floor plan type {0:?}: use image/png, image/jpeg or image/svg+xml")]
    UnsupportedType(String),
    /// The content is not an image of the declared (or any accepted) type.
    #[error("{0}")]
    BadContent(String),
    /// The bounds are not a rectangle of positive size.
    #[error("{0}")]
    BadBounds(String),
    /// The configured file cannot be read.
    #[error("cannot read the floor plan {path}: {reason}")]
    Read {
        /// The file.
        path: String,
        /// Why.
        reason: String,
    },
}

impl Floorplan {
    /// Checks an image and its bounds. `declared` is the media type the uploader named (the
    /// `Content-Type`); the content must be of that type. Without one the content decides.
    ///
    /// # Errors
    /// [`FloorplanError`] saying what is wrong.
    pub fn check(
        image: Bytes,
        declared: Option<&str>,
        bounds_m: [f64; 4],
        updated_t: f64,
    ) -> Result<Self, FloorplanError> {
        if image.len() > MAX_BYTES {
            return Err(FloorplanError::TooLarge {
                len: image.len(),
                max: MAX_BYTES,
            });
        }
        let declared_type = match declared {
            Some(m) => Some(
                ImageType::from_mime(m)
                    .ok_or_else(|| FloorplanError::UnsupportedType(m.to_owned()))?,
            ),
            None => None,
        };
        if image.is_empty() {
            return Err(FloorplanError::BadContent(
                "the floor plan image is empty".into(),
            ));
        }
        let sniffed = ImageType::sniff(&image).ok_or_else(|| {
            FloorplanError::BadContent(
                "the body is not a PNG, JPEG or SVG image (by its content)".into(),
            )
        })?;
        if let Some(d) = declared_type
            && d != sniffed
        {
            return Err(FloorplanError::BadContent(format!(
                "the body is {} but was declared as {}",
                sniffed.mime(),
                d.mime()
            )));
        }
        validate_floorplan_bounds("bounds", bounds_m)
            .map_err(|e| FloorplanError::BadBounds(e.to_string()))?;
        Ok(Floorplan {
            image_type: sniffed,
            image,
            bounds_m,
            updated_t,
        })
    }

    /// Reads the facility file's floor plan; a relative `image` path is taken relative to
    /// `base` (the facility file's directory).
    ///
    /// # Errors
    /// [`FloorplanError`] for a file that cannot be read or is not an accepted image.
    pub fn load(cfg: &FloorplanConfig, base: &Path, now_s: f64) -> Result<Self, FloorplanError> {
        let path = base.join(&cfg.image);
        let read_err = |reason: String| FloorplanError::Read {
            path: path.display().to_string(),
            reason,
        };
        let len = std::fs::metadata(&path)
            .map_err(|e| read_err(e.to_string()))?
            .len();
        if len > MAX_BYTES as u64 {
            return Err(read_err(format!(
                "{len} bytes, more than the limit of {MAX_BYTES} bytes"
            )));
        }
        let bytes = std::fs::read(&path).map_err(|e| read_err(e.to_string()))?;
        Self::check(Bytes::from(bytes), None, cfg.bounds_m, now_s)
            .map_err(|e| read_err(e.to_string()))
    }

    /// Parses `xmin,ymin,xmax,ymax` (the query parameter and the header form).
    ///
    /// # Errors
    /// [`FloorplanError::BadBounds`] for anything but 4 comma-separated finite numbers of a
    /// rectangle of positive size.
    pub fn parse_bounds(text: &str) -> Result<[f64; 4], FloorplanError> {
        let bad = || {
            FloorplanError::BadBounds(
                "`bounds` must be 4 comma-separated numbers xmin,ymin,xmax,ymax (metres)".into(),
            )
        };
        // In any order: the check below names what is wrong with a reversed rectangle.
        let b = Bounds::parse_unordered(text).map_err(|_| bad())?.to_array();
        validate_floorplan_bounds("bounds", b)
            .map_err(|e| FloorplanError::BadBounds(e.to_string()))?;
        Ok(b)
    }

    /// `xmin,ymin,xmax,ymax`, the form of the `X-Belfry-Bounds` header.
    #[must_use]
    pub fn bounds_text(&self) -> String {
        Bounds::from(self.bounds_m).to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const PNG_1X1: &[u8] = b"\x89PNG\r\n\x1a\n\0\0\0\rIHDR";

    #[test]
    fn images_are_recognised_by_content() {
        assert_eq!(ImageType::sniff(PNG_1X1), Some(ImageType::Png));
        assert_eq!(
            ImageType::sniff(&[0xFF, 0xD8, 0xFF, 0xE0, 0, 0x10]),
            Some(ImageType::Jpeg)
        );
        for svg in [
            "<svg xmlns=\"http://www.w3.org/2000/svg\"/>",
            "\u{feff}<?xml version=\"1.0\"?>\n<!-- plan -->\n<!DOCTYPE svg>\n<svg>\n</svg>",
        ] {
            assert_eq!(
                ImageType::sniff(svg.as_bytes()),
                Some(ImageType::Svg),
                "{svg}"
            );
        }
        for not in [
            &b"GIF89a"[..],
            b"<svgx>",
            b"<html><svg></svg></html>",
            b"<?xml version=\"1.0\"",
            b"\xff\xfe<svg>",
            b"",
        ] {
            assert_eq!(ImageType::sniff(not), None, "{not:?}");
        }
    }

    #[test]
    fn check_refuses_what_is_not_a_floor_plan() {
        let ok = |b: &[u8], m: Option<&str>| {
            Floorplan::check(Bytes::copy_from_slice(b), m, [0.0, 0.0, 9.0, 9.0], 1.0)
        };
        assert_eq!(
            ok(PNG_1X1, Some("image/png")).unwrap().image_type,
            ImageType::Png
        );
        assert_eq!(ok(PNG_1X1, None).unwrap().image_type, ImageType::Png);
        assert!(matches!(
            ok(PNG_1X1, Some("image/svg+xml")),
            Err(FloorplanError::BadContent(_))
        ));
        assert!(matches!(
            ok(PNG_1X1, Some("image/gif")),
            Err(FloorplanError::UnsupportedType(_))
        ));
        assert!(matches!(
            ok(b"", Some("image/png")),
            Err(FloorplanError::BadContent(_))
        ));
        let big = vec![0u8; MAX_BYTES + 1];
        assert!(matches!(
            ok(&big, Some("image/png")),
            Err(FloorplanError::TooLarge { .. })
        ));
        assert!(matches!(
            Floorplan::check(Bytes::from_static(PNG_1X1), None, [0.0, 0.0, 0.0, 9.0], 1.0),
            Err(FloorplanError::BadBounds(_))
        ));
    }

    #[test]
    fn bounds_parse_and_print() {
        let b = Floorplan::parse_bounds("-1, 0.5,9,9.25").unwrap();
        assert_eq!(b, [-1.0, 0.5, 9.0, 9.25]);
        let fp = Floorplan::check(Bytes::from_static(PNG_1X1), None, b, 0.0).unwrap();
        assert_eq!(Floorplan::parse_bounds(&fp.bounds_text()).unwrap(), b);
        for bad in [
            "",
            "1,2,3",
            "1,2,3,4,5",
            "0,0,nan,9",
            "0,0,inf,9",
            "9,0,0,9",
            "a,b,c,d",
        ] {
            assert!(Floorplan::parse_bounds(bad).is_err(), "{bad}");
        }
    }
}
