//! End-to-end tests over the real binaries: one test binary (faster to build on two cores),
//! one module per tool or subsystem.

mod common;
mod dashboard;
mod dashboard_bench;
mod demo;
mod durability;
mod gateway;
mod logs;
mod mqtt;
mod overload;
mod registry;
mod replay;
mod server;
mod simulate;
mod solve_plan;
mod spool;
mod webhooks;
mod zones;
