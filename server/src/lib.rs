//! belfry-server: the Belfry server library behind the `belfryd` binary.
//!
//! - [`app`]: building and running `belfryd serve` (sockets, tasks, shutdown).
//! - [`ingest`]: authenticated UDP datagrams in, acks out.
//! - [`metrics`]: the name, kind and help text of every metric the server emits.
//! - [`pipeline`]: per-tag trackers on N workers; latest view, stream, store queue.
//! - [`mqtt`]: publishing positions and events to an MQTT broker.
//! - [`webhooks`]: POSTing stored events to HTTP receivers, signed, retried, in order.
//! - [`floorplan`]: the dashboard's floor plan image: accepted types, limits, bounds.
//! - [`store`]: SQLite through sqlx: migrations, batched writer, queries.
//! - [`http`]: the REST and WebSocket API.
//! - [`tools`]: the offline tools (`solve`, `plan`, `replay`, `simulate`, `accuracy`).

pub mod app;
pub mod equipment;
pub mod floorplan;
pub mod http;
pub mod ingest;
pub mod journal;
pub mod metrics;
pub mod mqtt;
pub mod pipeline;
pub mod store;
pub mod tools;
pub mod webhooks;
