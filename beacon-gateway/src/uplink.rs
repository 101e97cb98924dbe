//! The uplink task: the thin async shell that drives [`belfry_uplink::Uplink`] over one UDP
//! socket.
//!
//! The state machine (batching, the in-flight window, acks, resends with Karn's rule,
//! probing, the bounded buffer) is the sans-IO crate `belfry-uplink`, shared with the load
//! generator; this module only owns the socket, the clock, the frame channel and the drain
//! at the end, and reports the counters into [`Stats`] (which depends on the counters' type,
//! never on this module). The state machine's types are re-exported so that callers need
//! only this path.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use belfry_proto::codec::GatewayKey;
use belfry_proto::{Frame, GatewayId};
pub use belfry_uplink::{
    DEFAULT_BUFFER_BYTES, DEFAULT_MAX_DELAY, Uplink, UplinkConfig, UplinkCounters, session_now,
};
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;

use crate::stats::Stats;

/// Where and how the uplink task sends.
#[derive(Debug, Clone)]
pub struct UplinkSettings {
    /// The server's UDP ingest address.
    pub server: SocketAddr,
    /// This gateway's id (selects the key on the server).
    pub gateway: GatewayId,
    /// The gateway's key.
    pub key: GatewayKey,
    /// Tunables.
    pub config: UplinkConfig,
    /// After the frame channel closes, how long to keep resending before giving up on what
    /// is still unacknowledged.
    pub drain_timeout: Duration,
}

/// How the uplink task ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct UplinkOutcome {
    /// The final counters.
    pub counters: UplinkCounters,
    /// Whether everything was acknowledged (false: the drain timed out or it was cancelled).
    pub drained: bool,
}

/// Runs the uplink until `frames` closes and everything is acknowledged (or `drain_timeout`
/// passes), or until `cancel`. Counters are published to `stats` as it goes.
///
/// # Errors
/// The socket cannot be bound.
pub async fn run(
    settings: UplinkSettings,
    mut frames: mpsc::Receiver<Frame>,
    stats: Arc<Stats>,
    cancel: tokio_util::sync::CancellationToken,
) -> std::io::Result<UplinkOutcome> {
    let bind: SocketAddr = if settings.server.is_ipv4() {
        (std::net::Ipv4Addr::UNSPECIFIED, 0).into()
    } else {
        (std::net::Ipv6Addr::UNSPECIFIED, 0).into()
    };
    let socket = UdpSocket::bind(bind).await?;
    // Connected: only the server's datagrams arrive, and `send` needs no address.
    socket.connect(settings.server).await?;
    let mut up = Uplink::new(
        settings.gateway.clone(),
        session_now(),
        settings.key.clone(),
        settings.config,
    );
    tracing::info!(gateway = %settings.gateway, server = %settings.server, session = up.session(), "uplink started");
    let mut buf = vec![0_u8; 2048];
    let mut open = true;
    let mut drain_deadline: Option<tokio::time::Instant> = None;
    loop {
        let now = Instant::now();
        while let Some(bytes) = up.poll_transmit(now) {
            // Errors (ICMP port unreachable while the server is down, a full socket buffer)
            // are a loss on the wire: the retransmission timer recovers.
            if let Err(e) = socket.send(&bytes).await {
                tracing::trace!(error = %e, "uplink send failed");
            }
        }
        stats.set_uplink(up.counters());
        if !open && up.is_idle() {
            return Ok(UplinkOutcome {
                counters: up.counters(),
                drained: true,
            });
        }
        let deadline = up.next_deadline().map(tokio::time::Instant::from_std);
        tokio::select! {
            biased;
            () = cancel.cancelled() => {
                return Ok(UplinkOutcome { counters: up.counters(), drained: up.is_idle() });
            }
            r = socket.recv(&mut buf) => {
                match r {
                    Ok(n) => up.on_datagram(&buf[..n], Instant::now()),
                    // ECONNREFUSED from an earlier send: the server is not there yet.
                    Err(e) => tracing::trace!(error = %e, "uplink recv failed"),
                }
            }
            f = frames.recv(), if open => {
                match f {
                    Some(f) => {
                        let now = Instant::now();
                        push_counted(&mut up, &f, now);
                        // Take what else is waiting without another trip round the loop.
                        for _ in 0..1024 {
                            match frames.try_recv() {
                                Ok(f) => push_counted(&mut up, &f, now),
                                Err(_) => break,
                            }
                        }
                    }
                    None => {
                        open = false;
                        up.flush();
                        drain_deadline = Some(tokio::time::Instant::now() + settings.drain_timeout);
                    }
                }
            }
            () = sleep_until_opt(deadline) => {}
            () = sleep_until_opt(drain_deadline) => {
                tracing::warn!(held = up.counters().frames_buffered, "uplink drain timed out");
                return Ok(UplinkOutcome { counters: up.counters(), drained: false });
            }
        }
    }
}

fn push_counted(up: &mut Uplink, f: &Frame, now: Instant) {
    if let Err(e) = up.push(f, now) {
        tracing::warn!(error = %e, tag = %f.tag, "frame refused by the encoder");
    }
}

async fn sleep_until_opt(t: Option<tokio::time::Instant>) {
    match t {
        Some(t) => tokio::time::sleep_until(t).await,
        None => std::future::pending().await,
    }
}
