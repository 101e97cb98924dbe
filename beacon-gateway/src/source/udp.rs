//! The UDP source: beacon hardware that sends its frames as datagrams on a LAN.
//!
//! Owns the listening socket. Each datagram holds one or more lines of the line format (a
//! final line needs no newline); a datagram never continues in the next, so each is split
//! on its own and a bad one cannot corrupt the next. The lines carry no authentication (the
//! hardware sends plain text), so an allow list of sender addresses keeps other hosts on the
//! LAN from injecting frames; datagrams from anyone else are counted (`refused_peers`) and
//! dropped.

use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;

use belfry_proto::Frame;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use belfry_proto::time::now_unix_s;

use super::{LineIngest, forward};
use crate::parse::LineParser;
use crate::stats::{SourceCounters, Stats};

/// Receives datagrams on `socket` until `cancel` or until the uplink is gone.
pub async fn run(
    socket: UdpSocket,
    allow: Vec<IpAddr>,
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
        if !allowed(&allow, peer.ip()) {
            let refused = stats
                .source
                .refused_peers
                .fetch_add(1, std::sync::atomic::Ordering::Relaxed)
                + 1;
            if refused.is_power_of_two() {
                tracing::warn!(%peer, refused_total = refused, "datagram from a sender not in --allow-from dropped");
            }
            continue;
        }
        SourceCounters::add(&stats.source.datagrams, 1);
        let mut ingest = LineIngest::new(parser(), stats.clone(), peer.to_string());
        let now = now_unix_s();
        ingest.feed(&buf[..n], now, &mut frames);
        if !buf[..n].ends_with(b"\n") {
            ingest.feed(b"\n", now, &mut frames);
        }
        if !forward(&tx, &mut frames).await {
            return;
        }
    }
}

/// Whether `ip` may send (an empty list allows everyone). An IPv4 address arriving on an IPv6
/// socket as `::ffff:a.b.c.d` matches its IPv4 form.
fn allowed(allow: &[IpAddr], ip: IpAddr) -> bool {
    let ip = match ip {
        IpAddr::V6(v6) => v6.to_ipv4_mapped().map_or(ip, IpAddr::V4),
        v4 => v4,
    };
    allow.is_empty() || allow.contains(&ip)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_allow_list_matches_exact_addresses_and_mapped_ipv4() {
        let a: IpAddr = "10.0.0.7".parse().unwrap();
        assert!(allowed(&[], a));
        assert!(allowed(&[a], a));
        assert!(!allowed(&[a], "10.0.0.8".parse().unwrap()));
        assert!(allowed(&[a], "::ffff:10.0.0.7".parse().unwrap()));
        assert!(!allowed(&[a], "::1".parse().unwrap()));
    }
}
