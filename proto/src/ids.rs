//! Validated identifiers for tags, anchors, gateways and zones.
//!
//! An id is 1-64 characters from `[A-Za-z0-9._:-]` (see `design.md`). The newtypes make it
//! impossible to pass an anchor id where a tag id is expected, and the validation happens once,
//! where the id enters the system. Ids are stored inline (no heap allocation) up to 24 bytes,
//! which covers practically every real id, so parsing a frame does not allocate for its ids.

use std::fmt;

use compact_str::CompactString;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Longest id accepted, in characters (all allowed characters are ASCII, so also bytes).
pub const MAX_ID_LEN: usize = 64;

/// Why a string is not a valid id.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum IdError {
    /// The string is empty.
    #[error("id is empty")]
    Empty,
    /// The string is longer than [`MAX_ID_LEN`].
    #[error("id is {0} characters long, the maximum is 64")]
    TooLong(usize),
    /// The string contains a character outside `[A-Za-z0-9._:-]`.
    #[error("id contains {0:?}, allowed are A-Z a-z 0-9 . _ : -")]
    BadChar(char),
}

/// Checks `s` against the id rules.
///
/// # Errors
/// [`IdError`] says which rule `s` breaks.
pub fn validate_id(s: &str) -> Result<(), IdError> {
    if s.is_empty() {
        return Err(IdError::Empty);
    }
    if s.len() > MAX_ID_LEN {
        return Err(IdError::TooLong(s.chars().count()));
    }
    match s
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-')))
    {
        Some(c) => Err(IdError::BadChar(c)),
        None => Ok(()),
    }
}

macro_rules! id_type {
    ($(#[$doc:meta])* $name:ident) => {
        $(#[$doc])*
        #[derive(Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
        pub struct $name(CompactString);

        impl $name {
            /// Validates `s` and wraps it.
            ///
            /// # Errors
            /// [`IdError`] when `s` breaks the id rules.
            pub fn new(s: &str) -> Result<Self, IdError> {
                validate_id(s)?;
                Ok(Self(CompactString::new(s)))
            }

            /// The id as a string slice.
            #[must_use]
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }

        impl fmt::Debug for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                write!(f, "{}({:?})", stringify!($name), self.0.as_str())
            }
        }

        impl std::str::FromStr for $name {
            type Err = IdError;
            fn from_str(s: &str) -> Result<Self, IdError> {
                Self::new(s)
            }
        }

        impl AsRef<str> for $name {
            fn as_ref(&self) -> &str {
                &self.0
            }
        }

        impl std::borrow::Borrow<str> for $name {
            fn borrow(&self) -> &str {
                &self.0
            }
        }

        impl Serialize for $name {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                s.serialize_str(&self.0)
            }
        }

        impl<'de> Deserialize<'de> for $name {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
                let s = <std::borrow::Cow<'de, str>>::deserialize(d)?;
                Self::new(&s).map_err(serde::de::Error::custom)
            }
        }
    };
}

id_type!(
    /// A tag (the mobile receiver being located).
    TagId
);
id_type!(
    /// An anchor (beacon) at a known position.
    AnchorId
);
id_type!(
    /// A beacon gateway that forwards frames to the server.
    GatewayId
);
id_type!(
    /// A zone of the facility (a named polygon on the floor), as `/api/v1/zones/{id}` and
    /// events name it; the same rules as the other ids, since it is a URL path segment.
    ZoneId
);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_the_full_alphabet() {
        assert!(TagId::new("Az09._:-").is_ok());
        assert!(TagId::new(&"x".repeat(64)).is_ok());
    }

    #[test]
    fn rejects_each_rule() {
        assert_eq!(TagId::new(""), Err(IdError::Empty));
        assert_eq!(TagId::new(&"x".repeat(65)), Err(IdError::TooLong(65)));
        assert_eq!(TagId::new("a b"), Err(IdError::BadChar(' ')));
        assert_eq!(TagId::new("tag/1"), Err(IdError::BadChar('/')));
        assert_eq!(TagId::new("é"), Err(IdError::BadChar('é')));
    }

    #[test]
    fn serde_validates() {
        let ok: AnchorId = serde_json::from_str("\"A1\"").unwrap();
        assert_eq!(ok.as_str(), "A1");
        assert!(serde_json::from_str::<AnchorId>("\"A 1\"").is_err());
    }
}
