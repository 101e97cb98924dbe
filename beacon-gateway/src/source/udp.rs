//! The UDP source: beacon hardware that sends its frames as datagrams on a LAN.
//!
//! Owns the listening socket. Each datagram holds one or more lines of the line format (a
//! final line needs no newline); a datagram never continues in the next, so each is split
//! on its own and a bad one cannot corrupt the next.

use std::net::SocketAddr;
use std::sync::Arc;

use belfry_proto::Frame;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use super::{LineIngest, forward, unix_now};
use crate::parse::LineParser;
use crate::stats::{SourceCounters, Stats};

/// Receives datagrams on `socket` until `cancel` or until the uplink is gone.
pub async fn run(
    socket: UdpSocket,
    mut parser: impl FnMut() -> Box<dyn LineParser>,
    stats: Arc<Stats>,
    tx: mpsc::Sender<Frame>,
    cancel: CancellationToken,
) {
    let mut buf = vec![0_u8; 65_536];
    let mut frames = Vec::new();
    let local = socket
        .local_addr()
        .map_or_else(|_| "udp".to_string(), |a| a.to_string());
    tracing::info!(listen = %local, "UDP source listening");
    loop {
        let r: std::io::Result<(usize, SocketAddr)> = tokio::select! {
            () = cancel.cancelled() => return,
            r = socket.recv_from(&mut buf) => r,
        };
        let Ok((n, peer)) = r else {
            continue;
        };
        SourceCounters::add(&stats.source.datagrams, 1);
        let mut ingest = LineIngest::new(parser(), stats.clone(), peer.to_string());
        let now = unix_now();
        ingest.feed(&buf[..n], now, &mut frames);
        if !buf[..n].ends_with(b"\n") {
            ingest.feed(b"\n", now, &mut frames);
        }
        if !forward(&tx, &mut frames).await {
            return;
        }
    }
}
