//! `GET /api/v1/stream[?tags=a,b]`: live estimates over a WebSocket.
//!
//! Each estimate is serialised once by its pipeline worker and the bytes are shared by every
//! subscriber. A subscriber's queue is the broadcast channel's capacity: one that falls
//! behind loses its oldest messages, is told so in the stream
//! (`{"type":"lagged","dropped":N}`), and the loss is counted
//! (`belfry_ws_dropped_total`); it never slows the pipeline. The server pings every 15 s
//! and closes the socket cleanly (close frame "server shutting down") on shutdown.
//!
//! The messages are `belfry_proto::api::StreamMessage`s: an estimate (the pipeline's
//! serialised `Estimate`, schema `PositionMessage`) or a `StreamNotice`.

use std::collections::HashSet;
use std::time::Duration;

use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use belfry_proto::api::{ErrorBody, EventKind, StreamMessage, StreamNotice, StreamQuery};
use std::sync::Arc;

use tokio::sync::broadcast;
use tokio::sync::broadcast::error::{RecvError, TryRecvError};
use tokio_util::sync::CancellationToken;

use crate::pipeline::{EventItem, StreamItem};

/// Most messages fed before one flush.
const MAX_BATCH_MESSAGES: usize = 256;
/// Largest message (and frame) a client may send on the stream: it only sends pings, pongs
/// and a close, which are far smaller.
const MAX_CLIENT_MESSAGE_BYTES: usize = 4 * 1024;

/// Who may open the stream and how many at once (`[server]` `allowed_origins`,
/// `max_ws_connections`, `max_ws_connections_per_token`). The one owner of the connection
/// counts: a [`WsSlot`] is taken before the upgrade and given back when the connection ends.
#[derive(Debug)]
pub struct WsPolicy {
    allowed_origins: Vec<String>,
    max_total: usize,
    max_per_token: usize,
    /// `server.ws_ping_interval_s`, `ws_pong_timeout_s`, `ws_write_timeout_s`.
    ping_interval: Duration,
    pong_timeout: Duration,
    write_timeout: Duration,
    open: std::sync::Mutex<(usize, std::collections::HashMap<String, usize>)>,
}

/// Why a connection was not admitted.
#[derive(Debug, PartialEq, Eq)]
pub enum WsRefusal {
    /// `server.max_ws_connections` connections are open.
    Total(usize),
    /// This token has `server.max_ws_connections_per_token` open.
    PerToken(usize),
}

impl std::fmt::Display for WsRefusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WsRefusal::Total(n) => write!(
                f,
                "too many stream connections: the server takes {n} (server.max_ws_connections)"
            ),
            WsRefusal::PerToken(n) => write!(
                f,
                "too many stream connections for this token: {n} at most \
                 (server.max_ws_connections_per_token)"
            ),
        }
    }
}

impl WsPolicy {
    /// The policy of a `[server]` table.
    #[must_use]
    pub fn new(server: &belfry_core::config::ServerConfig) -> Self {
        Self {
            allowed_origins: server.allowed_origins.clone(),
            max_total: server.max_ws_connections,
            max_per_token: server.max_ws_connections_per_token,
            ping_interval: Duration::from_secs_f64(server.ws_ping_interval_s),
            pong_timeout: Duration::from_secs_f64(server.ws_pong_timeout_s),
            write_timeout: Duration::from_secs_f64(server.ws_write_timeout_s),
            open: std::sync::Mutex::new((0, std::collections::HashMap::new())),
        }
    }

    /// Whether a browser at `origin` may open the stream of a server reached as `host` (the
    /// request's `Host`): its own origin always, others when listed (or `*`).
    #[must_use]
    pub fn origin_allowed(&self, origin: &str, host: Option<&str>) -> bool {
        if self.allowed_origins.iter().any(|o| o == "*" || o == origin) {
            return true;
        }
        let authority = origin
            .strip_prefix("http://")
            .or_else(|| origin.strip_prefix("https://"));
        matches!((authority, host), (Some(a), Some(h)) if a.eq_ignore_ascii_case(h))
    }

    /// Takes a connection slot for `token` (`None`: the API is open; only the total counts).
    ///
    /// # Errors
    /// The cap that is reached.
    pub fn admit(self: &Arc<Self>, token: Option<&str>) -> Result<WsSlot, WsRefusal> {
        let mut open = self
            .open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        if open.0 >= self.max_total {
            return Err(WsRefusal::Total(self.max_total));
        }
        if let Some(t) = token {
            let n = open.1.entry(t.to_owned()).or_default();
            if *n >= self.max_per_token {
                return Err(WsRefusal::PerToken(self.max_per_token));
            }
            *n += 1;
        }
        open.0 += 1;
        Ok(WsSlot {
            policy: Arc::clone(self),
            token: token.map(str::to_owned),
        })
    }
}

/// One admitted stream connection; dropping it gives the slot back.
#[derive(Debug)]
pub struct WsSlot {
    policy: Arc<WsPolicy>,
    token: Option<String>,
}

impl Drop for WsSlot {
    fn drop(&mut self) {
        let mut open = self
            .policy
            .open
            .lock()
            .unwrap_or_else(std::sync::PoisonError::into_inner);
        open.0 = open.0.saturating_sub(1);
        if let Some(t) = &self.token
            && let Some(n) = open.1.get_mut(t)
        {
            *n -= 1;
            if *n == 0 {
                open.1.remove(t);
            }
        }
    }
}

use super::{ApiContext, ApiError, Query};
use utoipa_axum::router::OpenApiRouter;
use utoipa_axum::routes;

/// The router of this resource.
pub fn router() -> OpenApiRouter<ApiContext> {
    OpenApiRouter::default().routes(routes!(upgrade))
}

/// Live estimates (WebSocket).
///
/// Upgrades to a WebSocket that sends one JSON text message per estimate of the selected tags
/// (the same JSON as `/api/v1/tags/{id}/position`), and `{"type":"lagged","dropped":N}` when
/// this subscriber fell behind and lost its N oldest messages. The server pings every 15 s and
/// closes with code 1001 on shutdown. Messages from the client are ignored. Browsers, which
/// cannot set headers on a WebSocket, pass the token as `?token=`.
#[utoipa::path(
    get,
    path = "/api/v1/stream",
    operation_id = "stream",
    tag = "stream",
    security(("bearer" = []), ("token" = [])),
    params(StreamQuery),
    responses(
        (status = 101, description = "Switched to the WebSocket protocol; every text message \
            is a StreamMessage: an estimate (no `type` field) or a notice (`type`)",
            body = StreamMessage),
        (status = 400, description = "Not a WebSocket upgrade request, or an invalid tag id \
            in `tags`", body = ErrorBody),
        (status = 401, description = "Missing or invalid token", body = ErrorBody),
        (status = 403, description = "An `Origin` other than the server's own and not in \
            `server.allowed_origins`", body = ErrorBody),
    )
)]
async fn upgrade(
    State(ctx): State<ApiContext>,
    Query(q): Query<StreamQuery>,
    headers: axum::http::HeaderMap,
    uri: axum::http::Uri,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|e| ApiError::BadRequest(e.body_text()))?;
    // A page of another site must not read the stream with a visitor's credentials
    // (cross-site WebSocket hijacking): browsers always send `Origin`, other clients need not.
    if let Some(origin) = headers.get(axum::http::header::ORIGIN) {
        let origin = origin.to_str().unwrap_or("");
        let host = headers
            .get(axum::http::header::HOST)
            .and_then(|h| h.to_str().ok());
        if !ctx.ws_policy.origin_allowed(origin, host) {
            return Err(ApiError::Forbidden(
                "this origin may not open the stream (server.allowed_origins)",
            ));
        }
    }
    let token = ctx
        .auth
        .is_some()
        .then(|| super::request_token(&headers, &uri))
        .flatten();
    let slot = ctx.ws_policy.admit(token.as_deref());
    let filter: Option<HashSet<String>> = match q.tags.as_deref() {
        None | Some("") => None,
        Some(list) => {
            let set: HashSet<String> = list.split(',').map(str::trim).map(str::to_owned).collect();
            if let Some(bad) = set
                .iter()
                .find(|t| belfry_proto::ids::validate_id(t).is_err())
            {
                return Err(ApiError::BadRequest(format!(
                    "tags: {bad:?} is not a valid tag id"
                )));
            }
            Some(set)
        }
    };
    let kinds: Option<HashSet<EventKind>> = match q.events.as_deref() {
        None => None,
        Some("all") => Some(EventKind::ALL.into_iter().collect()),
        Some(list) => Some(
            list.split(',')
                .map(|k| k.trim().parse::<EventKind>())
                .collect::<Result<_, _>>()
                .map_err(|e| ApiError::BadRequest(format!("events: {e}")))?,
        ),
    };
    // Subscribe before the 101 goes out: a client that starts sending frames as soon as its
    // handshake completes must not miss the first estimates.
    let rx = ctx.pipeline.stream.subscribe();
    let events = kinds.map(|k| (k, ctx.pipeline.events.subscribe()));
    // The stream only sends: a client's messages are read and ignored, so they are kept
    // small (the library's defaults, 64 MiB a message and 16 MiB a frame, let a few
    // connections take hundreds of megabytes).
    Ok(ws
        .max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(MAX_CLIENT_MESSAGE_BYTES)
        .on_upgrade(move |mut socket| async move {
            match slot {
                // Refused after the upgrade, so that a browser sees why (the close reason;
                // a failed handshake only gives it an error event).
                Err(refusal) => {
                    let _ = socket
                        .send(Message::Close(Some(CloseFrame {
                            code: 1013,
                            reason: refusal.to_string().into(),
                        })))
                        .await;
                }
                Ok(slot) => {
                    serve(socket, ctx, filter, rx, events).await;
                    drop(slot);
                }
            }
        }))
}

#[tracing::instrument(name = "ws", skip_all)]
async fn serve(
    socket: WebSocket,
    ctx: ApiContext,
    filter: Option<HashSet<String>>,
    mut rx: broadcast::Receiver<Arc<StreamItem>>,
    mut events: Option<(HashSet<EventKind>, broadcast::Receiver<Arc<EventItem>>)>,
) {
    use futures_util::{SinkExt, StreamExt};
    let (ping_every, pong_timeout, write_timeout) = (
        ctx.ws_policy.ping_interval,
        ctx.ws_policy.pong_timeout,
        ctx.ws_policy.write_timeout,
    );
    let mut ping = tokio::time::interval(ping_every);
    ping.tick().await;
    // When the client last sent anything (a pong, a message), in milliseconds since `born`.
    let born = tokio::time::Instant::now();
    let heard_ms = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let reader_heard = Arc::clone(&heard_ms);
    metrics::counter!(crate::metrics::WS_CONNECTIONS_TOTAL).increment(1);
    // The client's side is read by its own task: polling the read half in the send loop
    // zero-filled tungstenite's read buffer on every message (7.6 % of the server's CPU under
    // load, measured).
    let (mut sink, mut stream) = socket.split();
    let closed = CancellationToken::new();
    let reader_closed = closed.clone();
    // Why the client's side ended: `Some` when the server must say why it closes.
    let (why_tx, mut why_rx) = tokio::sync::oneshot::channel::<CloseFrame>();
    let reader = tokio::spawn(async move {
        while let Some(msg) = stream.next().await {
            #[allow(clippy::cast_possible_truncation)]
            let ms = born.elapsed().as_millis() as u64;
            reader_heard.store(ms, std::sync::atomic::Ordering::Relaxed);
            match msg {
                Ok(Message::Close(_)) => break,
                Ok(_) => {}
                Err(e) => {
                    // tungstenite's capacity error ("Space limit exceeded: Message too
                    // long"), boxed inside axum's error: matched by its text, the one thing
                    // axum exposes of it.
                    if e.to_string().contains("too long") {
                        let _ = why_tx.send(CloseFrame {
                            code: 1009,
                            reason: format!(
                                "client messages are limited to {MAX_CLIENT_MESSAGE_BYTES} bytes"
                            )
                            .into(),
                        });
                    }
                    break;
                }
            }
        }
        reader_closed.cancel();
    });
    loop {
        tokio::select! {
            first = rx.recv() => {
                // Everything already queued goes out with one flush (one write syscall)
                // instead of one per message.
                let mut next = Some(first);
                let mut fed = 0;
                while let Some(item) = next.take() {
                    let msg = match item {
                        Ok(it) if filter.as_ref().is_none_or(|f| f.contains(it.tag.as_str())) => {
                            Utf8Bytes::try_from(it.json.clone()).ok().map(Message::Text)
                        }
                        Ok(_) => None,
                        Err(RecvError::Lagged(k)) => {
                            metrics::counter!(crate::metrics::WS_DROPPED_TOTAL).increment(k);
                            serde_json::to_string(&StreamNotice::Lagged { dropped: k })
                                .ok()
                                .map(|n| Message::Text(n.into()))
                        }
                        Err(RecvError::Closed) => {
                            reader.abort();
                            return;
                        }
                    };
                    if let Some(m) = msg {
                        // A client that stopped reading fills its TCP window and the write
                        // waits: bounded, then the client is given up.
                        if !matches!(tokio::time::timeout(write_timeout, sink.feed(m)).await, Ok(Ok(()))) {
                            metrics::counter!(crate::metrics::WS_TIMEOUTS_TOTAL, "kind" => "write").increment(1);
                            reader.abort();
                            return;
                        }
                        fed += 1;
                    }
                    if fed < MAX_BATCH_MESSAGES {
                        next = match rx.try_recv() {
                            Ok(it) => Some(Ok(it)),
                            Err(TryRecvError::Lagged(k)) => Some(Err(RecvError::Lagged(k))),
                            Err(TryRecvError::Closed) => Some(Err(RecvError::Closed)),
                            Err(TryRecvError::Empty) => None,
                        };
                    }
                }
                if !matches!(tokio::time::timeout(write_timeout, sink.flush()).await, Ok(Ok(()))) {
                    metrics::counter!(crate::metrics::WS_TIMEOUTS_TOTAL, "kind" => "write").increment(1);
                    break;
                }
            },
            ev = next_event(&mut events) => {
                let msg = match ev {
                    Ok(ev) => {
                        let tag_ok = match (&filter, &ev.event.tag) {
                            (Some(f), Some(t)) => f.contains(t.as_str()),
                            _ => true,
                        };
                        let kind_ok = events.as_ref().is_some_and(|(k, _)| k.contains(&ev.kind()));
                        (tag_ok && kind_ok)
                            .then(|| Utf8Bytes::try_from(ev.json.clone()).ok().map(Message::Text))
                            .flatten()
                    }
                    Err(RecvError::Lagged(k)) => {
                        metrics::counter!(crate::metrics::WS_DROPPED_TOTAL).increment(k);
                        serde_json::to_string(&StreamNotice::Lagged { dropped: k })
                            .ok()
                            .map(|n| Message::Text(n.into()))
                    }
                    Err(RecvError::Closed) => {
                        events = None;
                        None
                    }
                };
                if let Some(m) = msg
                    && !matches!(tokio::time::timeout(write_timeout, sink.send(m)).await, Ok(Ok(())))
                {
                    metrics::counter!(crate::metrics::WS_TIMEOUTS_TOTAL, "kind" => "write").increment(1);
                    break;
                }
            }
            () = closed.cancelled() => {
                if let Ok(frame) = why_rx.try_recv() {
                    let _ = sink.send(Message::Close(Some(frame))).await;
                }
                break;
            }
            _ = ping.tick() => {
                let heard = Duration::from_millis(heard_ms.load(std::sync::atomic::Ordering::Relaxed));
                if born.elapsed().saturating_sub(heard) > pong_timeout {
                    // The peer answers no ping: gone without closing (a laptop closed, a
                    // network cut), or a client that reads nothing.
                    metrics::counter!(crate::metrics::WS_TIMEOUTS_TOTAL, "kind" => "pong").increment(1);
                    let close = Message::Close(Some(CloseFrame {
                        code: 1011,
                        reason: format!("no pong for {} s (server.ws_pong_timeout_s)", pong_timeout.as_secs_f64()).into(),
                    }));
                    let _ = tokio::time::timeout(write_timeout, sink.send(close)).await;
                    break;
                }
                if !matches!(tokio::time::timeout(write_timeout, sink.send(Message::Ping(Default::default()))).await, Ok(Ok(()))) {
                    break;
                }
            }
            () = ctx.cancel.cancelled() => {
                let _ = sink
                    .send(Message::Close(Some(CloseFrame { code: 1001, reason: "server shutting down".into() })))
                    .await;
                break;
            }
        }
    }
    reader.abort();
}

/// The next event of a subscriber that asked for events; never for one that did not.
async fn next_event(
    events: &mut Option<(HashSet<EventKind>, broadcast::Receiver<Arc<EventItem>>)>,
) -> Result<Arc<EventItem>, RecvError> {
    match events {
        Some((_, rx)) => rx.recv().await,
        None => std::future::pending().await,
    }
}

#[cfg(test)]
mod policy_tests {
    use std::sync::Arc;

    use belfry_core::config::ServerConfig;

    use super::{WsPolicy, WsRefusal};

    fn policy(origins: &[&str], total: usize, per_token: usize) -> Arc<WsPolicy> {
        Arc::new(WsPolicy::new(&ServerConfig {
            allowed_origins: origins.iter().map(|s| (*s).to_owned()).collect(),
            max_ws_connections: total,
            max_ws_connections_per_token: per_token,
            ..ServerConfig::default()
        }))
    }

    #[test]
    fn the_servers_own_origin_and_the_listed_ones_are_allowed() {
        let p = policy(&["https://ops.example.com"], 10, 10);
        let host = Some("127.0.0.1:8080");
        assert!(p.origin_allowed("http://127.0.0.1:8080", host));
        assert!(p.origin_allowed("https://127.0.0.1:8080", host));
        assert!(p.origin_allowed("https://ops.example.com", host));
        assert!(
            !p.origin_allowed("http://127.0.0.1:9999", host),
            "another port"
        );
        assert!(!p.origin_allowed("http://evil.example", host));
        assert!(!p.origin_allowed("null", host), "a sandboxed page");
        assert!(!p.origin_allowed("http://127.0.0.1:8080", None), "no Host");
        assert!(policy(&["*"], 1, 1).origin_allowed("http://evil.example", host));
    }

    #[test]
    fn caps_count_open_connections_and_give_slots_back() {
        let p = policy(&[], 3, 2);
        let a1 = p.admit(Some("a")).unwrap();
        let a2 = p.admit(Some("a")).unwrap();
        assert_eq!(p.admit(Some("a")).unwrap_err(), WsRefusal::PerToken(2));
        let b1 = p.admit(Some("b")).unwrap();
        assert_eq!(p.admit(Some("c")).unwrap_err(), WsRefusal::Total(3));
        assert_eq!(p.admit(None).unwrap_err(), WsRefusal::Total(3));
        drop(a1);
        let a3 = p.admit(Some("a")).unwrap();
        drop((a2, a3, b1));
        // Everything given back: the whole capacity again.
        let all: Vec<_> = (0..3).map(|_| p.admit(None).unwrap()).collect();
        assert_eq!(all.len(), 3);
        assert!(p.open.lock().unwrap().1.is_empty());
    }
}
