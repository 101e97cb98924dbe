//! `utoipa` schemas of the id newtypes: strings of 1-64 characters from `[A-Za-z0-9._:-]`.

use std::borrow::Cow;

use utoipa::openapi::RefOr;
use utoipa::openapi::schema::{ObjectBuilder, Schema, Type};

use crate::ids::MAX_ID_LEN;
use crate::{AnchorId, GatewayId, TagId, ZoneId};

/// The id pattern, as an ECMA-262 regular expression.
pub const ID_PATTERN: &str = "^[A-Za-z0-9._:-]{1,64}$";

fn id_schema(what: &str, example: &str) -> RefOr<Schema> {
    ObjectBuilder::new()
        .schema_type(Type::String)
        .description(Some(format!(
            "A {what} id: 1-64 characters from `[A-Za-z0-9._:-]`."
        )))
        .min_length(Some(1))
        .max_length(Some(MAX_ID_LEN))
        .pattern(Some(ID_PATTERN))
        .examples([example])
        .into()
}

macro_rules! id_schema {
    ($ty:ty, $name:literal, $what:literal, $example:literal) => {
        impl utoipa::PartialSchema for $ty {
            fn schema() -> RefOr<Schema> {
                id_schema($what, $example)
            }
        }

        impl utoipa::ToSchema for $ty {
            fn name() -> Cow<'static, str> {
                Cow::Borrowed($name)
            }
        }
    };
}

id_schema!(TagId, "TagId", "tag", "R1");
id_schema!(AnchorId, "AnchorId", "anchor", "A1");
id_schema!(GatewayId, "GatewayId", "gateway", "G1");
id_schema!(ZoneId, "ZoneId", "zone", "dock-1");
