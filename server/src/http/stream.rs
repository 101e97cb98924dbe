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
//! serialised `Estimate`, whose mirror is `PositionMessage`) or a `StreamNotice`.

use std::collections::HashSet;
use std::time::Duration;

use axum::extract::State;
use axum::extract::ws::{CloseFrame, Message, Utf8Bytes, WebSocket, WebSocketUpgrade};
use axum::response::Response;
use belfry_proto::api::{ErrorBody, StreamMessage, StreamNotice, StreamQuery};
use tokio::sync::broadcast::error::RecvError;

use super::openapi::Routes;
use super::{ApiContext, ApiError, Query};

/// The router of this resource.
pub fn router() -> Routes {
    Routes::new().route(__path_upgrade, upgrade)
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
    Ok(ws.on_upgrade(move |socket| serve(socket, ctx, filter, rx)))
}

#[tracing::instrument(name = "ws", skip_all)]
async fn serve(
    mut socket: WebSocket,
    ctx: ApiContext,
    filter: Option<HashSet<String>>,
    mut rx: tokio::sync::broadcast::Receiver<std::sync::Arc<crate::pipeline::StreamItem>>,
) {
    let mut ping = tokio::time::interval(Duration::from_secs(15));
    ping.tick().await;
    metrics::counter!("belfry_ws_connections_total").increment(1);
    loop {
        tokio::select! {
            item = rx.recv() => match item {
                Ok(item) => {
                    if filter.as_ref().is_some_and(|f| !f.contains(item.tag.as_str())) {
                        continue;
                    }
                    // The JSON is valid UTF-8 (serde_json wrote it); Bytes clones share it.
                    let Ok(text) = Utf8Bytes::try_from(item.json.clone()) else { continue };
                    if socket.send(Message::Text(text)).await.is_err() {
                        break;
                    }
                }
                Err(RecvError::Lagged(n)) => {
                    metrics::counter!("belfry_ws_dropped_total").increment(n);
                    let notice = StreamNotice::Lagged { dropped: n };
                    let Ok(note) = serde_json::to_string(&notice) else { continue };
                    if socket.send(Message::Text(note.into())).await.is_err() {
                        break;
                    }
                }
                Err(RecvError::Closed) => break,
            },
            msg = socket.recv() => match msg {
                Some(Ok(Message::Close(_))) | None | Some(Err(_)) => break,
                Some(Ok(_)) => {}
            },
            _ = ping.tick() => {
                if socket.send(Message::Ping(Default::default())).await.is_err() {
                    break;
                }
            }
            () = ctx.cancel.cancelled() => {
                let _ = socket
                    .send(Message::Close(Some(CloseFrame { code: 1001, reason: "server shutting down".into() })))
                    .await;
                break;
            }
        }
    }
}
