//! Following the WebSocket stream (`GET /api/v1/stream`): reconnect with backoff, and resume
//! without duplicates by keeping, per tag, the time of the last estimate yielded (a high-water
//! mark); after a reconnect an estimate not newer than its tag's mark is skipped.

use std::collections::HashMap;
use std::time::Duration;

use belfry_proto::TagId;
use belfry_proto::api::{ErrorBody, Estimate, StreamMessage};
use futures_util::{SinkExt, Stream, StreamExt};
use tokio::net::TcpStream;
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::{self, Message};
use tokio_tungstenite::{MaybeTlsStream, WebSocketStream};

use crate::{Client, Error};

/// Reconnect policy of [`Client::stream`]: the first wait, doubled after each failed attempt
/// up to `max`, and reset once a connection succeeds.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Backoff {
    /// Wait before the first reconnect attempt.
    pub initial: Duration,
    /// Longest wait between attempts.
    pub max: Duration,
}

impl Default for Backoff {
    fn default() -> Self {
        Backoff {
            initial: Duration::from_millis(200),
            max: Duration::from_secs(5),
        }
    }
}

/// Per tag, the time of the last estimate yielded.
#[derive(Debug, Default)]
struct HighWater(HashMap<TagId, f64>);

impl HighWater {
    /// Whether an estimate of `tag` at `t` is new (later than every one yielded for the tag);
    /// if so it becomes the tag's mark.
    fn admit(&mut self, tag: &TagId, t: f64) -> bool {
        match self.0.get_mut(tag) {
            Some(mark) if t <= *mark => false,
            Some(mark) => {
                *mark = t;
                true
            }
            None => {
                self.0.insert(tag.clone(), t);
                true
            }
        }
    }
}

type Ws = WebSocketStream<MaybeTlsStream<TcpStream>>;

/// State of one followed stream.
struct Follow {
    /// The client (URL, token, backoff).
    client: Client,
    /// The tags subscribed to (empty: all).
    tags: Vec<TagId>,
    /// The open connection, if any.
    ws: Option<Ws>,
    /// Time of the last estimate yielded, per tag.
    high: HighWater,
    /// The next wait before reconnecting.
    wait: Duration,
    /// Whether the stream has connected at least once (the first connection's failure is
    /// retried too, but an auth failure ends the stream at once).
    done: bool,
}

pub(crate) fn follow(
    client: Client,
    tags: Vec<TagId>,
) -> impl Stream<Item = Result<Estimate, Error>> + Send + 'static {
    let wait = client.backoff_policy().initial;
    let state = Follow {
        client,
        tags,
        ws: None,
        high: HighWater::default(),
        wait,
        done: false,
    };
    futures_util::stream::unfold(state, |mut st| async move {
        if st.done {
            return None;
        }
        loop {
            let Some(ws) = st.ws.as_mut() else {
                match connect(&st.client, &st.tags).await {
                    Ok(ws) => {
                        st.ws = Some(ws);
                        st.wait = st.client.backoff_policy().initial;
                    }
                    Err(e) if e.is_transient() => {
                        tokio::time::sleep(st.wait).await;
                        st.wait = (st.wait * 2).min(st.client.backoff_policy().max);
                    }
                    Err(e) => {
                        st.done = true;
                        return Some((Err(e), st));
                    }
                }
                continue;
            };
            match ws.next().await {
                Some(Ok(Message::Text(text))) => {
                    match serde_json::from_str::<StreamMessage>(text.as_str()) {
                        Ok(StreamMessage::Position(p)) => {
                            if st.high.admit(&p.tag, p.t) {
                                return Some((Ok(p), st));
                            }
                        }
                        // A lagged notice: the estimates are lost; nothing to yield.
                        Ok(StreamMessage::Notice(_)) => {}
                        Err(e) => {
                            return Some((Err(Error::Decode(e.to_string())), st));
                        }
                    }
                }
                Some(Ok(Message::Ping(p))) => {
                    let _ = ws.send(Message::Pong(p)).await;
                }
                Some(Ok(_)) => {}
                Some(Err(_)) | None => {
                    // Dropped or closed (e.g. a server restart): reconnect after a wait.
                    st.ws = None;
                    tokio::time::sleep(st.wait).await;
                }
            }
        }
    })
}

async fn connect(client: &Client, tags: &[TagId]) -> Result<Ws, Error> {
    let url = client.ws_url(tags);
    let mut req = url
        .as_str()
        .into_client_request()
        .map_err(|e| Error::InvalidUrl(format!("{url}: {e}")))?;
    if let Some(t) = client.token_str() {
        let value = format!("Bearer {t}")
            .parse()
            .map_err(|_| Error::BadRequest("the token is not a valid header value".into()))?;
        req.headers_mut().insert("authorization", value);
    }
    let connector = client
        .tls_config()
        .map(tokio_tungstenite::Connector::Rustls);
    match tokio_tungstenite::connect_async_tls_with_config(req, None, false, connector).await {
        Ok((ws, _)) => Ok(ws),
        Err(tungstenite::Error::Http(resp)) => {
            let status = resp.status().as_u16();
            let message = resp
                .body()
                .as_deref()
                .and_then(|b| serde_json::from_slice::<ErrorBody>(b).ok())
                .map(|b| b.error)
                .unwrap_or_else(|| resp.status().to_string());
            Err(Error::from_status(status, message))
        }
        Err(e) => Err(match crate::tls::find_rustls_error(&e) {
            Some(r) => crate::tls::handshake_error(&url, r),
            None => Error::Unreachable(format!("{url}: {}", crate::error::chain(&e))),
        }),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_high_water_mark_is_per_tag_and_skips_replays() {
        let (r1, r2) = (TagId::new("R1").unwrap(), TagId::new("R2").unwrap());
        let mut h = HighWater::default();
        assert!(h.admit(&r1, 10.0));
        assert!(h.admit(&r1, 10.5));
        assert!(h.admit(&r2, 10.0), "another tag has its own mark");
        // After a reconnect the server may send again what was already yielded.
        assert!(!h.admit(&r1, 10.5));
        assert!(!h.admit(&r1, 10.0));
        assert!(h.admit(&r1, 11.0));
    }
}
