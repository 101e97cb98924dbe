//! belfry-server: the Belfry server library behind the `belfryd` binary.
//!
//! For now it holds the offline tools ([`tools`]); ingest, pipeline, storage and HTTP follow.

pub mod tools;
