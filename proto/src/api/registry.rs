//! The tag registry (`/api/v1/tags/{id}/info`, `/api/v1/registry`): what a facility says
//! about a tag ("this is forklift 3"): its name, kind, group, colour and free metadata.
//!
//! [`TagInfo`] is the body of `PUT /api/v1/tags/{id}/info` and the content of an entry;
//! [`TagInfo::validate`] holds every rule (the server answers 422 with its [`TagInfoError`]
//! message) and the `*_PATTERN`s and limits here are what the OpenAPI document states, so the
//! two cannot disagree. A stored entry as the server answers it is a [`RegistryEntry`] (the
//! info with its tag and the time of its last change); a row of a bulk import is a
//! [`RegistryRow`] (the info with its tag).
//!
//! Request bodies refuse unknown keys (`color` for `colour` must be an error, not a colour
//! silently dropped); answers ([`RegistryEntry`], [`ImportSummary`]) ignore them like every
//! other answer of the API, so a client keeps working when the server adds fields.

use serde::{Deserialize, Serialize};

use crate::TagId;

/// Longest `name`, in characters (Unicode scalar values).
pub const MAX_TAG_NAME_CHARS: usize = 128;
/// Longest `kind` or `group`, in characters (all ASCII).
pub const MAX_TAG_WORD_CHARS: usize = 64;
/// Largest `metadata`, bytes of its compact JSON (`serde_json::to_string`).
pub const MAX_TAG_METADATA_BYTES: usize = 16 * 1024;
/// Most rows of one bulk import (`POST /api/v1/registry`).
pub const MAX_IMPORT_ROWS: usize = 10_000;

/// The pattern of `name`: 1-128 characters, none of them a control character (Unicode
/// category Cc: U+0000-U+001F, U+007F-U+009F), as an ECMA-262 regular expression.
pub const TAG_NAME_PATTERN: &str = r"^[^\u0000-\u001F\u007F-\u009F]{1,128}$";
/// The pattern of `kind` and `group`: 1-64 characters from `[A-Za-z0-9._:-]` (the id
/// characters).
pub const TAG_WORD_PATTERN: &str = "^[A-Za-z0-9._:-]{1,64}$";
/// The pattern of `colour`: `#rrggbb`, six hex digits of either case.
pub const TAG_COLOUR_PATTERN: &str = "^#[0-9A-Fa-f]{6}$";

/// What a facility says about one tag: the body of `PUT /api/v1/tags/{id}/info`. Every field
/// is optional; an absent (or `null`) field is not set. Unknown keys are refused.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct TagInfo {
    /// A name for people ("Forklift 3"): 1-128 characters, no control characters.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 128,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,128}$",
            example = "Forklift 3"
        )
    )]
    pub name: Option<String>,
    /// What the tag is on: `robot`, `cart`, `person`, `asset` or a word of the facility's own;
    /// 1-64 characters from `[A-Za-z0-9._:-]`, compared exactly (case matters). It is what
    /// a tracking profile's `kinds = [...]` names.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 64,
            pattern = "^[A-Za-z0-9._:-]{1,64}$",
            example = "robot"
        )
    )]
    pub kind: Option<String>,
    /// A group the tag belongs to (a fleet, a hall, a team): 1-64 characters from
    /// `[A-Za-z0-9._:-]`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 64,
            pattern = "^[A-Za-z0-9._:-]{1,64}$",
            example = "hall-a"
        )
    )]
    pub group: Option<String>,
    /// The colour the dashboard draws it in: `#rrggbb` (hex digits of either case).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(pattern = "^#[0-9A-Fa-f]{6}$", example = "#ff8800")
    )]
    pub colour: Option<String>,
    /// Free metadata: a JSON object of any values, at most 16 KiB (16384 bytes) as compact
    /// JSON. Default `{}`.
    #[serde(default)]
    #[cfg_attr(
        feature = "openapi",
        schema(value_type = Object, example = json!({"serial": "FL-0003"}))
    )]
    pub metadata: serde_json::Map<String, serde_json::Value>,
}

/// Why a [`TagInfo`] is refused (the server's 422); the message names the field.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum TagInfoError {
    /// `name` is the empty string.
    #[error("name: empty (leave it out instead)")]
    NameEmpty,
    /// `name` is longer than [`MAX_TAG_NAME_CHARS`].
    #[error("name: {0} characters, at most 128")]
    NameTooLong(usize),
    /// `name` holds a control character.
    #[error("name: contains the control character {0:?}")]
    NameControl(char),
    /// `kind` or `group` (the field) breaks the word rules.
    #[error("{field}: {problem}")]
    Word {
        /// `kind` or `group`.
        field: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// `colour` is not `#rrggbb`.
    #[error("colour: {0:?} is not #rrggbb (a # and six hex digits)")]
    Colour(String),
    /// `metadata` is over [`MAX_TAG_METADATA_BYTES`] as compact JSON.
    #[error("metadata: {0} bytes as JSON, at most 16384")]
    MetadataTooLarge(usize),
}

impl TagInfo {
    /// Checks every rule of the fields (the ones the OpenAPI document states, plus the
    /// metadata's size, which JSON Schema cannot say).
    ///
    /// # Errors
    /// The first rule broken, in the order name, kind, group, colour, metadata.
    ///
    /// # Examples
    /// ```
    /// use belfry_proto::api::TagInfo;
    /// let mut info = TagInfo { name: Some("Forklift 3".into()), ..TagInfo::default() };
    /// assert!(info.validate().is_ok());
    /// info.colour = Some("red".into());
    /// assert_eq!(
    ///     info.validate().unwrap_err().to_string(),
    ///     "colour: \"red\" is not #rrggbb (a # and six hex digits)"
    /// );
    /// ```
    pub fn validate(&self) -> Result<(), TagInfoError> {
        if let Some(name) = &self.name {
            validate_name(name)?;
        }
        if let Some(kind) = &self.kind {
            validate_word("kind", kind)?;
        }
        if let Some(group) = &self.group {
            validate_word("group", group)?;
        }
        if let Some(colour) = &self.colour {
            validate_colour(colour)?;
        }
        let bytes = self.metadata_json().len();
        if bytes > MAX_TAG_METADATA_BYTES {
            return Err(TagInfoError::MetadataTooLarge(bytes));
        }
        Ok(())
    }

    /// `metadata` as compact JSON (what is stored, and what its size limit counts).
    #[must_use]
    pub fn metadata_json(&self) -> String {
        serde_json::Value::Object(self.metadata.clone()).to_string()
    }

    /// Whether nothing is set.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.name.is_none()
            && self.kind.is_none()
            && self.group.is_none()
            && self.colour.is_none()
            && self.metadata.is_empty()
    }
}

/// Checks a `name` (see [`TAG_NAME_PATTERN`]).
fn validate_name(name: &str) -> Result<(), TagInfoError> {
    if name.is_empty() {
        return Err(TagInfoError::NameEmpty);
    }
    let chars = name.chars().count();
    if chars > MAX_TAG_NAME_CHARS {
        return Err(TagInfoError::NameTooLong(chars));
    }
    // `char::is_control` is exactly Unicode's Cc, the pattern's excluded ranges.
    if let Some(c) = name.chars().find(|c| c.is_control()) {
        return Err(TagInfoError::NameControl(c));
    }
    Ok(())
}

/// Checks a `kind` or `group` (see [`TAG_WORD_PATTERN`]).
fn validate_word(field: &'static str, word: &str) -> Result<(), TagInfoError> {
    let problem = if word.is_empty() {
        "empty (leave it out instead)".to_owned()
    } else if word.chars().count() > MAX_TAG_WORD_CHARS {
        format!("{} characters, at most 64", word.chars().count())
    } else if let Some(c) = word
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | ':' | '-')))
    {
        format!("{word:?} contains {c:?}, allowed are A-Z a-z 0-9 . _ : -")
    } else {
        return Ok(());
    };
    Err(TagInfoError::Word { field, problem })
}

/// Checks a `colour` (see [`TAG_COLOUR_PATTERN`]).
fn validate_colour(colour: &str) -> Result<(), TagInfoError> {
    let b = colour.as_bytes();
    if b.len() == 7 && b[0] == b'#' && b[1..].iter().all(u8::is_ascii_hexdigit) {
        Ok(())
    } else {
        Err(TagInfoError::Colour(colour.to_owned()))
    }
}

/// One stored registry entry, as the server answers it (`GET /api/v1/tags/{id}/info`, an
/// element of `GET /api/v1/registry`): the tag, its `TagInfo` fields and when it last
/// changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct RegistryEntry {
    /// The tag.
    pub id: TagId,
    /// A name for people, 1-128 characters (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// What the tag is on, 1-64 characters from `[A-Za-z0-9._:-]` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub kind: Option<String>,
    /// A group, 1-64 characters from `[A-Za-z0-9._:-]` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub group: Option<String>,
    /// The colour, `#rrggbb` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour: Option<String>,
    /// Free metadata, a JSON object; always present, `{}` when empty.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub metadata: serde_json::Map<String, serde_json::Value>,
    /// When the entry was last created or replaced, Unix seconds.
    pub updated_t: f64,
}

impl RegistryEntry {
    /// The entry of `id` with `info`, changed at `updated_t`.
    #[must_use]
    pub fn new(id: TagId, info: TagInfo, updated_t: f64) -> RegistryEntry {
        RegistryEntry {
            id,
            name: info.name,
            kind: info.kind,
            group: info.group,
            colour: info.colour,
            metadata: info.metadata,
            updated_t,
        }
    }

    /// The entry's info (what a `PUT` would set again).
    #[must_use]
    pub fn info(&self) -> TagInfo {
        TagInfo {
            name: self.name.clone(),
            kind: self.kind.clone(),
            group: self.group.clone(),
            colour: self.colour.clone(),
            metadata: self.metadata.clone(),
        }
    }
}

/// One row of a bulk import (an element of the body of `POST /api/v1/registry`): a tag and
/// its `TagInfo` fields. Unknown keys are refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(deny_unknown_fields)]
pub struct RegistryRow {
    /// The tag.
    pub id: TagId,
    /// A name for people, 1-128 characters (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(
            min_length = 1,
            max_length = 128,
            pattern = r"^[^\u0000-\u001F\u007F-\u009F]{1,128}$"
        )
    )]
    pub name: Option<String>,
    /// What the tag is on, 1-64 characters from `[A-Za-z0-9._:-]` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(min_length = 1, max_length = 64, pattern = "^[A-Za-z0-9._:-]{1,64}$")
    )]
    pub kind: Option<String>,
    /// A group, 1-64 characters from `[A-Za-z0-9._:-]` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(
        feature = "openapi",
        schema(min_length = 1, max_length = 64, pattern = "^[A-Za-z0-9._:-]{1,64}$")
    )]
    pub group: Option<String>,
    /// The colour, `#rrggbb` (see `TagInfo`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[cfg_attr(feature = "openapi", schema(pattern = "^#[0-9A-Fa-f]{6}$"))]
    pub colour: Option<String>,
    /// Free metadata, a JSON object of at most 16 KiB (16384 bytes) as compact JSON.
    #[serde(default)]
    #[cfg_attr(feature = "openapi", schema(value_type = Object))]
    pub metadata: serde_json::Map<String, serde_json::Value>,
}

impl RegistryRow {
    /// The row of `id` with `info`.
    #[must_use]
    pub fn new(id: TagId, info: TagInfo) -> RegistryRow {
        RegistryRow {
            id,
            name: info.name,
            kind: info.kind,
            group: info.group,
            colour: info.colour,
            metadata: info.metadata,
        }
    }

    /// The row's tag and info.
    #[must_use]
    pub fn into_parts(self) -> (TagId, TagInfo) {
        (
            self.id,
            TagInfo {
                name: self.name,
                kind: self.kind,
                group: self.group,
                colour: self.colour,
                metadata: self.metadata,
            },
        )
    }
}

/// The answer of a bulk import (`POST /api/v1/registry`): how many entries it created and
/// how many it replaced.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct ImportSummary {
    /// Entries that did not exist before.
    pub created: u64,
    /// Entries that existed and were replaced.
    pub replaced: u64,
}

/// The body of a bulk import (`POST /api/v1/registry`): at most 10,000 rows
/// (`MAX_IMPORT_ROWS`), each tag at most once. Stored all together or, when any row is
/// refused, not at all.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[cfg_attr(feature = "openapi", schema(max_items = 10000))]
#[serde(transparent)]
pub struct RegistryImport(pub Vec<RegistryRow>);
