//! The WebSocket subscribers: each reads `/api/v1/stream` as a dashboard would, counts every
//! estimate and times it against the send times in `Shared`.
//!
//! The client is `tokio-tungstenite`. Estimates are matched without a JSON parser (see
//! `tag_and_t`): at full load ten subscribers read 500,000 messages a second on the same two
//! cores as the server, so the reading must cost as little as it can.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, bail};
use futures_util::StreamExt;
use tokio::net::TcpStream;
use tokio::sync::{mpsc, watch};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::http::HeaderValue;
use tokio_tungstenite::tungstenite::http::header::AUTHORIZATION;
use tokio_tungstenite::tungstenite::protocol::WebSocketConfig;
use tokio_tungstenite::tungstenite::protocol::frame::CloseFrame;
use tokio_tungstenite::tungstenite::protocol::frame::coding::CloseCode;
use tokio_tungstenite::tungstenite::{Message, Utf8Bytes};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use crate::IO_TIMEOUT;
use crate::latency::Latency;
use crate::report::SubscriberReport;
use crate::schedule::Shared;

/// Largest WebSocket message accepted (an estimate is well under 1 KB).
const WS_MAX_MESSAGE: usize = 1 << 20;
/// tungstenite's read buffer. Small on purpose: tungstenite zero-fills the free part of its
/// read buffer before every read (`docs/performance.md`: `memset` was 7.6 % of the server's
/// CPU with the 128 KiB default), and a subscriber that keeps up reads a few messages per
/// wake-up; 16 KiB still holds about 60 estimates.
const WS_READ_BUFFER: usize = 16 * 1024;

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// One subscriber's counts and histograms.
#[derive(Debug)]
pub(crate) struct SubscriberResult {
    pub(crate) report: SubscriberReport,
    pub(crate) latency: Latency,
    pub(crate) epoch_latency: Latency,
    pub(crate) event_latency: Latency,
}

/// The `tag` and `t` of an event message (rare next to estimates: parsed with serde_json;
/// its keys come sorted, `t` before `tag`, so `tag_and_t` does not apply).
pub(crate) fn event_tag_and_t(msg: &[u8]) -> Option<(String, f64)> {
    #[derive(serde::Deserialize)]
    struct Ev {
        t: f64,
        tag: Option<String>,
    }
    let e: Ev = serde_json::from_slice(msg).ok()?;
    Some((e.tag?, e.t))
}

/// Finds `needle` in `hay`.
fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// The `tag` and `t` of an estimate: the first two fields the server writes, read without a
/// JSON parser (hundreds of thousands of messages a second share a core with the server).
pub(crate) fn tag_and_t(msg: &[u8]) -> Option<(&[u8], f64)> {
    const TAG: &[u8] = b"\"tag\":\"";
    const T: &[u8] = b"\"t\":";
    let head = &msg[..msg.len().min(256)];
    let a = find(head, TAG)? + TAG.len();
    let len = head[a..].iter().position(|&c| c == b'"')?;
    let tag = &head[a..a + len];
    let rest = &head[a + len..];
    let b = find(rest, T)? + T.len();
    let end = rest[b..].iter().position(|&c| c == b',' || c == b'}')?;
    let t: f64 = std::str::from_utf8(&rest[b..b + end]).ok()?.parse().ok()?;
    Some((tag, t))
}

/// `{"type":"lagged","dropped":N}`: the server's note that it dropped N messages.
pub(crate) fn lagged(msg: &[u8]) -> Option<u64> {
    const DROPPED: &[u8] = b"\"dropped\":";
    find(msg, b"\"type\":\"lagged\"")?;
    let rest = &msg[find(msg, DROPPED)? + DROPPED.len()..];
    let end = rest.iter().position(|&c| c == b',' || c == b'}')?;
    std::str::from_utf8(&rest[..end]).ok()?.trim().parse().ok()
}

impl SubscriberResult {
    pub(crate) fn on_message(&mut self, msg: &[u8], recv_us: u64, shared: &Shared) {
        let r = &mut self.report;
        r.messages += 1;
        r.bytes += msg.len() as u64;
        // Estimates start with their tag; events and notices have a `type`
        // (`belfry_proto::api::StreamMessage`).
        if !msg.starts_with(b"{\"tag\":") && find(msg, b"\"type\":\"event\"").is_some() {
            r.events += 1;
            let closed = event_tag_and_t(msg)
                .and_then(|(tag, t)| shared.tag_index(tag.as_bytes()).map(|i| (i, t)))
                .and_then(|(i, t)| shared.epoch_of(i, t).map(|k| (i, k)))
                .and_then(|(i, k)| shared.sent_us(i, k + shared.closing_offset));
            if let Some(closed_at) = closed.filter(|&c| c <= recv_us) {
                self.event_latency.add(recv_us - closed_at);
            }
            return;
        }
        if msg.starts_with(b"{\"type\":") {
            r.lagged_dropped += lagged(msg).unwrap_or(0);
            r.notices += 1;
            return;
        }
        let Some((i, k)) = tag_and_t(msg)
            .and_then(|(tag, t)| shared.tag_index(tag).map(|i| (i, t)))
            .and_then(|(i, t)| shared.epoch_of(i, t).map(|k| (i, k)))
        else {
            r.unmatched += 1;
            return;
        };
        r.estimates += 1;
        match shared.sent_us(i, k + shared.closing_offset) {
            Some(closed_at) if closed_at <= recv_us => {
                self.latency.add(recv_us - closed_at);
                match shared.sent_us(i, k) {
                    Some(sent) if sent <= recv_us => self.epoch_latency.add(recv_us - sent),
                    _ => r.unmatched += 1,
                }
            }
            // The closing epoch was not sent yet (or is out of the ring): the server's
            // silence timer closed this one (every tag's last epoch), or we are too late.
            _ => r.closed_by_timer += 1,
        }
    }
}

/// Connects and upgrades, with the read token as a bearer token.
async fn ws_connect(http: SocketAddr, token: &str, events: bool) -> anyhow::Result<Ws> {
    let query = if events { "?events=all" } else { "" };
    let mut req = format!("ws://{http}/api/v1/stream{query}").into_client_request()?;
    req.headers_mut().insert(
        AUTHORIZATION,
        HeaderValue::from_str(&format!("Bearer {token}")).context("--token in a header")?,
    );
    let config = WebSocketConfig::default()
        .read_buffer_size(WS_READ_BUFFER)
        .max_message_size(Some(WS_MAX_MESSAGE))
        .max_frame_size(Some(WS_MAX_MESSAGE));
    // Nagle off: the client's pongs and close should not wait for an ack.
    let (ws, _) = tokio::time::timeout(
        IO_TIMEOUT,
        tokio_tungstenite::connect_async_with_config(req, Some(config), true),
    )
    .await
    .context("WebSocket connect timed out")?
    .with_context(|| format!("WebSocket upgrade at {http}"))?;
    Ok(ws)
}

/// Reads the stream until `stop`, the server's close, or an error.
pub(crate) async fn subscriber(
    http: SocketAddr,
    token: String,
    events: bool,
    shared: Arc<Shared>,
    mut stop: watch::Receiver<bool>,
    ready: mpsc::Sender<anyhow::Result<()>>,
) -> SubscriberResult {
    let mut res = SubscriberResult {
        report: SubscriberReport::default(),
        latency: Latency::new(),
        epoch_latency: Latency::new(),
        event_latency: Latency::new(),
    };
    let mut ws = match ws_connect(http, &token, events).await {
        Ok(ws) => {
            let _ = ready.send(Ok(())).await;
            ws
        }
        Err(e) => {
            res.report.error = Some(format!("{e:#}"));
            let _ = ready.send(Err(e)).await;
            return res;
        }
    };
    drop(ready);
    if let Err(e) = read_stream(&mut ws, &shared, &mut stop, &mut res).await {
        res.report.error = Some(format!("{e:#}"));
    }
    let close = CloseFrame {
        code: CloseCode::Normal,
        reason: Utf8Bytes::default(),
    };
    let _ = tokio::time::timeout(Duration::from_millis(200), ws.close(Some(close))).await;
    res
}

async fn read_stream(
    ws: &mut Ws,
    shared: &Shared,
    stop: &mut watch::Receiver<bool>,
    res: &mut SubscriberResult,
) -> anyhow::Result<()> {
    loop {
        tokio::select! {
            m = ws.next() => {
                let Some(m) = m else {
                    bail!("the server closed the connection without a close frame");
                };
                // Stamped as soon as the message is out of the buffer: this client's reading
                // is part of the measured latency, an upper bound of the server's.
                let recv_us = shared.now_us();
                match m.context("WebSocket read")? {
                    Message::Text(text) => res.on_message(text.as_bytes(), recv_us, shared),
                    Message::Binary(bytes) => res.on_message(&bytes, recv_us, shared),
                    Message::Close(_) => return Ok(()),
                    // Pings are answered by tungstenite itself.
                    _ => {}
                }
            }
            _ = stop.changed() => return Ok(()),
        }
    }
}
