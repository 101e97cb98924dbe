//! belfry-proto: the wire format shared by every Belfry binary.
//!
//! This crate owns the *shape* of the data that crosses process boundaries: validated ids
//! ([`ids`]), timestamps ([`time`]), measurement frames with their fixed JSON form
//! ([`frame`]), points and rectangles in their text forms ([`geom`]) and the types of the
//! HTTP API, which are also the vocabulary of `belfry-core` and the server ([`api`]). It
//! has no I/O beyond reading lines from a caller-supplied reader and reading the clock
//! ([`time::now_unix_s`]), no async runtime and no linear algebra, so every binary (server,
//! gateway, client) can depend on it without pulling in the others' stacks.

pub mod api;
pub mod codec;
pub mod frame;
pub mod geom;
pub mod ids;
#[cfg(any(test, feature = "testing"))]
pub mod testing;
pub mod time;

pub use frame::{Body, Frame, FrameError, Odometry};
pub use geom::{Bounds, GeomParseError, Point3};
pub use ids::{AnchorId, GatewayId, IdError, TagId, ZoneId};
