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
use belfry_proto::api::{ErrorBody, StreamMessage, StreamNotice, StreamQuery};
use std::sync::Arc;

use tokio::sync::broadcast;
use tokio::sync::broadcast::error::{RecvError, TryRecvError};
use tokio_util::sync::CancellationToken;

use crate::pipeline::StreamItem;

/// Most messages fed before one flush.
const MAX_BATCH_MESSAGES: usize = 256;
/// Largest message (and frame) a client may send on the stream: it only sends pings, pongs
/// and a close, which are far smaller.
const MAX_CLIENT_MESSAGE_BYTES: usize = 4 * 1024;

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
    )
)]
async fn upgrade(
    State(ctx): State<ApiContext>,
    Query(q): Query<StreamQuery>,
    ws: Result<WebSocketUpgrade, axum::extract::ws::rejection::WebSocketUpgradeRejection>,
) -> Result<Response, ApiError> {
    let ws = ws.map_err(|e| ApiError::BadRequest(e.body_text()))?;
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
    // Subscribe before the 101 goes out: a client that starts sending frames as soon as its
    // handshake completes must not miss the first estimates.
    let rx = ctx.pipeline.stream.subscribe();
    // The stream only sends: a client's messages are read and ignored, so they are kept
    // small (the library's defaults, 64 MiB a message and 16 MiB a frame, let a few
    // connections take hundreds of megabytes).
    Ok(ws
        .max_message_size(MAX_CLIENT_MESSAGE_BYTES)
        .max_frame_size(MAX_CLIENT_MESSAGE_BYTES)
        .on_upgrade(move |socket| serve(socket, ctx, filter, rx)))
}

#[tracing::instrument(name = "ws", skip_all)]
async fn serve(
    socket: WebSocket,
    ctx: ApiContext,
    filter: Option<HashSet<String>>,
    mut rx: broadcast::Receiver<Arc<StreamItem>>,
) {
    use futures_util::{SinkExt, StreamExt};
    let mut ping = tokio::time::interval(Duration::from_secs(15));
    ping.tick().await;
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
                        if sink.feed(m).await.is_err() {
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
                if sink.flush().await.is_err() {
                    break;
                }
            },
            () = closed.cancelled() => {
                if let Ok(frame) = why_rx.try_recv() {
                    let _ = sink.send(Message::Close(Some(frame))).await;
                }
                break;
            }
            _ = ping.tick() => {
                if sink.send(Message::Ping(Default::default())).await.is_err() {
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
