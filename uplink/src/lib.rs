//! belfry-uplink: the reliable link between a gateway and the server, without I/O.
//!
//! Both ends of the delivery rules of `docs/protocol.md` as sans-IO state machines, after
//! quinn-proto: time is an argument (`now`), datagrams in and out are bytes, and there is no
//! socket, no runtime and no clock inside.
//!
//! - [`Uplink`] (gateway side): batching frames into datagrams, the in-flight window, acks,
//!   retransmission with Karn's rule and probing after a silence, and the bounded buffer.
//!   Driven by the gateway's tokio shell (`belfry_gateway::uplink::run`) and by the load
//!   generator's paced thread (`belfry-loadgen`), so the benchmark measures the uplink the
//!   gateways run.
//! - [`ReceiveWindow`] (server side): which datagrams of a gateway session arrived, what to
//!   do with each ([`Verdict`]), and the ack to send. Driven by the server's ingest.
//!
//! The byte format itself (datagrams, acks, keys) is `belfry_proto::codec`.

mod uplink;
mod window;

pub use uplink::{
    DEFAULT_BUFFER_BYTES, DEFAULT_MAX_DELAY, Uplink, UplinkConfig, UplinkCounters, session_now,
};
pub use window::{ReceiveWindow, Verdict};

#[cfg(test)]
mod tests;
