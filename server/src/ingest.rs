//! UDP ingest: authenticated datagrams in, frames to the pipeline, acks out.
//!
//! This task owns the UDP socket and each gateway's receive window (sequence bookkeeping and
//! duplicate detection, `belfry_proto::codec::ReceiveWindow`). Every datagram is checked in
//! the codec's order (size, header, gateway, MAC, then frames); anything refused is counted
//! by reason in `belfry_datagrams_dropped_total{reason=..}` and logged at most once per
//! second per reason, so a flood of garbage cannot flood the log either. Authentic datagrams
//! are acknowledged (also when their frames were refused, so the gateway does not resend the
//! same bad bytes forever). Frames whose time is far from the server's clock are dropped and
//! counted: a gateway with a broken clock must not write tracks into another day.

use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use belfry_proto::codec::{self, DecodeError, GatewayKey};
use belfry_proto::{Frame, GatewayId};
use belfry_uplink::{ReceiveWindow, Verdict};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use crate::pipeline::Pipeline;

/// Receive buffer asked of the kernel: measured here, the default 208 KB lost ~5 % of
/// datagrams under a blast, 4 MB lost none.
pub const RECV_BUFFER_BYTES: usize = 4 << 20;

/// Binds the ingest socket with a large receive buffer.
///
/// # Errors
/// The address cannot be bound.
pub fn bind(addr: SocketAddr) -> std::io::Result<UdpSocket> {
    let domain = if addr.is_ipv4() {
        socket2::Domain::IPV4
    } else {
        socket2::Domain::IPV6
    };
    let sock = socket2::Socket::new(domain, socket2::Type::DGRAM, Some(socket2::Protocol::UDP))?;
    if let Err(e) = sock.set_recv_buffer_size(RECV_BUFFER_BYTES) {
        tracing::warn!(error = %e, "could not enlarge the UDP receive buffer");
    }
    sock.set_nonblocking(true)?;
    sock.bind(&addr.into())?;
    let got = sock.recv_buffer_size().unwrap_or(0);
    if got < RECV_BUFFER_BYTES {
        tracing::warn!(
            asked = RECV_BUFFER_BYTES,
            got,
            "UDP receive buffer is smaller than asked (raise net.core.rmem_max)"
        );
    }
    UdpSocket::from_std(sock.into())
}

/// What the server knows about one gateway.
#[derive(Debug)]
pub struct GatewayState {
    key: GatewayKey,
    window: ReceiveWindow,
    /// Counters shared with the HTTP status endpoint.
    pub counters: Arc<GatewayCounters>,
}

/// Per-gateway counters, readable by the HTTP layer.
#[derive(Debug, Default)]
pub struct GatewayCounters {
    /// Authentic datagrams accepted.
    pub datagrams: AtomicU64,
    /// Frames accepted from it.
    pub frames: AtomicU64,
    /// Duplicate datagrams.
    pub duplicates: AtomicU64,
    /// Datagrams refused after authentication (stale session, out of window, bad frames).
    pub refused: AtomicU64,
    /// Unix time of the last authentic datagram, in milliseconds (0: never).
    pub last_seen_ms: AtomicU64,
    /// The gateway's current session.
    pub session: AtomicU64,
    /// Highest sequence acknowledged.
    pub acked: AtomicU64,
}

/// Ingest settings.
#[derive(Debug, Clone, Copy)]
pub struct IngestOptions {
    /// Frames more than this far in the future of the server's clock are dropped, s.
    pub max_future_s: f64,
    /// Frames older than this are dropped, s.
    pub max_age_s: f64,
}

impl Default for IngestOptions {
    fn default() -> Self {
        Self {
            max_future_s: 60.0,
            max_age_s: 3600.0,
        }
    }
}

/// Builds the gateway table from the facility's `[[gateways]]`.
///
/// # Errors
/// A key that is not valid hex of an acceptable length (validated config never has one).
pub fn gateways(
    list: &[belfry_core::config::GatewayConfig],
) -> anyhow::Result<HashMap<GatewayId, GatewayState>> {
    list.iter()
        .map(|g| {
            let key = GatewayKey::from_hex(&g.key_hex)
                .map_err(|e| anyhow::anyhow!("gateway {}: key_hex: {e}", g.id))?;
            Ok((
                g.id.clone(),
                GatewayState {
                    key,
                    window: ReceiveWindow::default(),
                    counters: Arc::new(GatewayCounters::default()),
                },
            ))
        })
        .collect()
}

/// Rate limit for drop logs: one line per reason per second.
#[derive(Default)]
struct LogLimiter {
    last: HashMap<&'static str, Instant>,
}

impl LogLimiter {
    fn allow(&mut self, reason: &'static str) -> bool {
        let now = Instant::now();
        match self.last.get(reason) {
            Some(t) if now.duration_since(*t) < Duration::from_secs(1) => false,
            _ => {
                self.last.insert(reason, now);
                true
            }
        }
    }
}

fn unix_now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

/// Runs the ingest loop until `cancel`.
#[tracing::instrument(name = "ingest", skip_all, fields(addr = ?socket.local_addr().ok()))]
pub async fn run(
    socket: UdpSocket,
    mut gateways: HashMap<GatewayId, GatewayState>,
    pipeline: Pipeline,
    opts: IngestOptions,
    raw_frames: Option<tokio::sync::mpsc::Sender<crate::store::WriteItem>>,
    cancel: CancellationToken,
) {
    let mut buf = vec![0u8; 65_536];
    let mut limiter = LogLimiter::default();
    loop {
        let (len, peer) = tokio::select! {
            r = socket.recv_from(&mut buf) => match r {
                Ok(x) => x,
                Err(e) => {
                    // ICMP port-unreachable from an earlier ack shows up here on some OSes.
                    tracing::debug!(error = %e, "recv_from");
                    continue;
                }
            },
            () = cancel.cancelled() => break,
        };
        metrics::counter!("belfry_datagrams_received_total").increment(1);
        let bytes = &buf[..len];
        match handle(bytes, &mut gateways, &opts) {
            Ok(Handled { frames, ack }) => {
                if !frames.is_empty() {
                    metrics::counter!("belfry_frames_received_total")
                        .increment(frames.len() as u64);
                    // `store_frames = true`: keep the raw frames for re-processing.
                    if let Some(tx) = &raw_frames {
                        for f in &frames {
                            if tx
                                .try_send(crate::store::WriteItem::Frame(f.clone()))
                                .is_err()
                            {
                                metrics::counter!("belfry_store_dropped_total", "reason" => "queue_full")
                                    .increment(1);
                            }
                        }
                    }
                    pipeline.route(frames);
                }
                if let Some(ack) = ack
                    && let Err(e) = socket.send_to(&ack, peer).await
                {
                    tracing::debug!(error = %e, %peer, "ack not sent");
                }
            }
            Err(reason) => {
                metrics::counter!("belfry_datagrams_dropped_total", "reason" => reason)
                    .increment(1);
                if limiter.allow(reason) {
                    tracing::warn!(%peer, reason, "datagram dropped");
                }
            }
        }
    }
}

struct Handled {
    frames: Vec<Frame>,
    ack: Option<Vec<u8>>,
}

/// Verifies and decodes one datagram; `Err` is the drop reason.
fn handle(
    bytes: &[u8],
    gateways: &mut HashMap<GatewayId, GatewayState>,
    opts: &IngestOptions,
) -> Result<Handled, &'static str> {
    let header = codec::peek_gateway(bytes).map_err(|e| e.reason())?;
    let Some(gw) = gateways.get_mut(&header.gateway) else {
        return Err("unknown_gateway");
    };
    let (frames, bad_frames) = match codec::decode_data(bytes, &gw.key) {
        Ok(d) => (d.frames, false),
        // The MAC was good (the header is authentic) but a frame is not: acknowledge the
        // datagram so it is not resent, drop its frames.
        Err(e @ DecodeError::BadFrame { .. }) if e.is_authentic() => (Vec::new(), true),
        Err(e) => return Err(e.reason()),
    };
    let c = &gw.counters;
    let verdict = gw
        .window
        .on_datagram(header.session, header.seq, header.floor);
    let now = unix_now();
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    c.last_seen_ms
        .store((now * 1000.0) as u64, Ordering::Relaxed);
    c.session
        .store(gw.window.session().unwrap_or(0), Ordering::Relaxed);
    let ack = gw.window.ack(header.gateway.clone()).map(|a| {
        c.acked.store(a.cumulative, Ordering::Relaxed);
        codec::encode_ack(&a, &gw.key)
    });
    match verdict {
        Verdict::Accept => {}
        Verdict::Duplicate => {
            c.duplicates.fetch_add(1, Ordering::Relaxed);
            metrics::counter!("belfry_datagrams_dropped_total", "reason" => "duplicate")
                .increment(1);
            return Ok(Handled {
                frames: Vec::new(),
                ack,
            });
        }
        Verdict::StaleSession => {
            c.refused.fetch_add(1, Ordering::Relaxed);
            return Err("stale_session");
        }
        Verdict::OutOfWindow => {
            c.refused.fetch_add(1, Ordering::Relaxed);
            return Err("out_of_window");
        }
    }
    c.datagrams.fetch_add(1, Ordering::Relaxed);
    if bad_frames {
        c.refused.fetch_add(1, Ordering::Relaxed);
        metrics::counter!("belfry_datagrams_dropped_total", "reason" => "bad_frame").increment(1);
        return Ok(Handled {
            frames: Vec::new(),
            ack,
        });
    }
    let frames: Vec<Frame> = frames
        .into_iter()
        .filter(|f| {
            if f.t > now + opts.max_future_s {
                metrics::counter!("belfry_frames_dropped_total", "reason" => "time_future")
                    .increment(1);
                false
            } else if f.t < now - opts.max_age_s {
                metrics::counter!("belfry_frames_dropped_total", "reason" => "time_past")
                    .increment(1);
                false
            } else {
                true
            }
        })
        .collect();
    c.frames.fetch_add(frames.len() as u64, Ordering::Relaxed);
    Ok(Handled { frames, ack })
}
