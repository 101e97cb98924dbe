//! belfry-gateway: the beacon gateway.
//!
//! A gateway reads measurement frames from beacon hardware and streams them to `belfryd`
//! over authenticated UDP (`docs/protocol.md`), losing nothing across a server restart or a
//! short outage. This crate owns the gateway side end to end:
//!
//! - [`parse`]: hardware lines to frames (sans-IO, fuzzed), behind the [`parse::LineParser`]
//!   trait that vendor formats implement;
//! - [`source`]: the sources — serial port, UDP, a recorded file, a simulated facility;
//! - [`uplink`]: the async shell (one UDP socket, one task) around `belfry-uplink`'s sans-IO
//!   state machine: batching, the in-flight window, acks and resends;
//! - [`spool`]: the bounded on-disk spool of what the server has not acknowledged, so that a
//!   gateway crash or power cut loses nothing it accepted (and the uplink's feed);
//! - [`stats`] and [`status`]: the gateway's own counters, a status endpoint and log line;
//! - [`config`]: the settings file.
//!
//! The binary `belfry-gateway` wires them together; `belfryd demo` embeds the simulated
//! source and the uplink to feed its own server over loopback.

pub mod config;
pub mod parse;
pub mod source;
pub mod spool;
pub mod stats;
pub mod status;
pub mod uplink;
