//! Sending events to HTTP receivers (`[[webhooks]]`): owns the HTTP client, one delivery task
//! per webhook and what a delivery looks like on the wire (body, headers, signature).
//!
//! **The outbox is the `events` table.** Nothing is queued in memory that is not also stored:
//! each webhook has a cursor in `webhook_cursors` (the last event id it delivered), its task
//! reads the stored events after it that pass the webhook's filter and POSTs them one per
//! request, in id order, and moves the cursor only after a 2xx. A receiver that is down, slow
//! or answering errors holds its own webhook back (the same event is retried with growing
//! waits) and nothing else: the pipeline never waits for a webhook, the events stay in the
//! database, and a restart continues from the stored cursor. Delivery is at least once: an
//! event whose 2xx was lost with a crash (or a shutdown in the middle of its request) is sent
//! again, with the same `X-Belfry-Delivery` id.
//!
//! **Waking.** The pipeline broadcasts an event before the store writer commits it (up to the
//! writer's batch delay later), so the broadcast only tells a task to look soon: it polls the
//! table quickly for a few seconds after one, and once a second anyway.
//!
//! **What is retried.** Anything but a 2xx: no connection, a timeout, a redirect (not followed:
//! a POST turned into a GET would lose the body) and every 4xx and 5xx status. 4xx other than
//! 408 and 429 are client errors that retrying does not normally cure, but skipping would lose
//! the event for good because of a receiver's mistake (a deployment that briefly returns 404,
//! a proxy's 401 while its credentials rotate); the webhook stalls visibly instead
//! (`belfry_webhook_backlog`, the log, `webhook_cursors.last_error`) until the receiver is
//! fixed.
//!
//! The pure parts (the signature, the retry schedule, what a status means) are functions
//! of their inputs, the time passed in, so they are tested without a clock or a network.

use std::collections::VecDeque;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use belfry_core::config::WebhookConfig;
use belfry_proto::time::now_unix_s;
use bytes::Bytes;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use tokio::sync::broadcast;
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use crate::metrics::{
    RESULT, WEBHOOK, WEBHOOK_BACKLOG, WEBHOOK_DELIVERIES_TOTAL, WEBHOOK_LAG_SECONDS,
};
use crate::pipeline::EventItem;
use crate::store::{PendingEvent, Store, WebhookFilter};

/// The `User-Agent` of every delivery.
pub const USER_AGENT: &str = concat!("belfry/", env!("CARGO_PKG_VERSION"));
/// The event's id (`events.id`, also the `after` cursor of `GET /api/v1/events`): the same
/// on every attempt, so a receiver de-duplicates by it.
pub const HEADER_DELIVERY: &str = "x-belfry-delivery";
/// The database the delivery ids count in (random, made at its first start with webhooks):
/// a fresh database counts from 1 again, under another id.
pub const HEADER_DATABASE: &str = "x-belfry-database";
/// Unix seconds when the attempt was signed.
pub const HEADER_TIMESTAMP: &str = "x-belfry-timestamp";
/// `sha256=` and the hex HMAC-SHA256 of `{timestamp}.{body}` keyed with the secret.
pub const HEADER_SIGNATURE: &str = "x-belfry-signature";
/// The webhook's id, for a receiver that serves several.
pub const HEADER_WEBHOOK: &str = "x-belfry-webhook";
/// The event's kind (`enter`, ...), to route without parsing the body.
pub const HEADER_EVENT: &str = "x-belfry-event";
/// 1 for the first attempt at an event, then 2, 3, ... (since the server started).
pub const HEADER_ATTEMPT: &str = "x-belfry-attempt";

/// Events read from the table at a time.
const PAGE: u32 = 100;
/// How often an idle task looks for new events.
const POLL: Duration = Duration::from_secs(1);
/// How often it looks right after the pipeline announced an event (which the writer commits
/// within its batch delay, a second by default) ...
const FAST_POLL: Duration = Duration::from_millis(100);
/// ... and for how long.
const FAST_FOR: Duration = Duration::from_secs(3);
/// How long a request in flight at shutdown may still take: a receiver that answers at once
/// gets its delivery recorded instead of a repeat after the restart.
const SHUTDOWN_GRACE: Duration = Duration::from_secs(2);
/// Most bytes of a response read (into `last_error`, and so the connection can be reused).
const MAX_RESPONSE_BYTES: usize = 4_096;
/// The first wait after a failure; each further failure doubles it up to `max_backoff_s`.
const FIRST_BACKOFF: Duration = Duration::from_secs(1);
/// A cursor moved over events the filter refuses is stored at most this often (and at
/// exit): losing such a move only costs a re-scan of events that are not sent anyway.
const PASS_PERSIST_EVERY: Duration = Duration::from_secs(10);

/// The hex HMAC-SHA256 of the concatenated `parts` keyed with `key`.
fn hmac_sha256_hex(key: &[u8], parts: &[&[u8]]) -> String {
    // HMAC takes a key of any length (hashed when longer than the block): never an error.
    let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(key).expect("HMAC takes any key length");
    for p in parts {
        mac.update(p);
    }
    hex::encode(mac.finalize().into_bytes())
}

/// The `X-Belfry-Signature` value of `body` sent at `timestamp` (Unix seconds):
/// `sha256=` and the hex HMAC-SHA256, keyed with `secret`, of `"{timestamp}.{body}"`. The
/// timestamp is inside the MAC so that a recorded request cannot be replayed later with a
/// fresh `X-Belfry-Timestamp`.
#[must_use]
pub fn signature(secret: &[u8], timestamp: u64, body: &[u8]) -> String {
    let ts = timestamp.to_string();
    format!(
        "sha256={}",
        hmac_sha256_hex(secret, &[ts.as_bytes(), b".", body])
    )
}

/// The wait before the next attempt after `failures` failures in a row (at least 1):
/// `1 s * 2^(failures - 1)` capped at `max_backoff`, times a jitter factor in `[0.5, 1)`
/// taken from `unit` (uniform in `[0, 1)`), so that the webhooks of many servers that lost a
/// receiver together do not retry in step. Never more than `max_backoff`.
#[must_use]
pub fn retry_delay(failures: u32, max_backoff: Duration, unit: f64) -> Duration {
    let doublings = failures.saturating_sub(1).min(30);
    let base = FIRST_BACKOFF
        .saturating_mul(1u32 << doublings)
        .min(max_backoff);
    let unit = if unit.is_finite() {
        unit.clamp(0.0, 1.0)
    } else {
        0.0
    };
    base.mul_f64(0.5 + 0.5 * unit).min(max_backoff)
}

/// How an attempt ended.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Outcome {
    /// A 2xx: the event is delivered.
    Delivered(u16),
    /// Anything else: the same event is tried again after [`retry_delay`].
    Failed {
        /// The receiver's status, if it answered.
        status: Option<u16>,
        /// Why, for the log and `webhook_cursors.last_error`.
        error: String,
    },
}

/// What a receiver's status means (see the module docs for why every non-2xx is retried).
#[must_use]
pub fn outcome_of_status(status: u16, body: &[u8]) -> Outcome {
    if (200..300).contains(&status) {
        return Outcome::Delivered(status);
    }
    let text = String::from_utf8_lossy(body);
    let text = text.trim();
    let error = if text.is_empty() {
        format!("HTTP {status}")
    } else {
        // One line of the receiver's words, cut on a character boundary.
        let line: String = text
            .chars()
            .map(|c| if c.is_control() { ' ' } else { c })
            .take(200)
            .collect();
        format!("HTTP {status}: {line}")
    };
    Outcome::Failed {
        status: Some(status),
        error,
    }
}

/// One webhook, its URL parsed and its cursor read.
#[derive(Debug)]
struct Webhook {
    config: WebhookConfig,
    url: reqwest::Url,
    filter: WebhookFilter,
    timeout: Duration,
    max_backoff: Duration,
    /// The stored cursor when the server started.
    cursor: i64,
    /// `X-Belfry-Database`.
    database: Arc<str>,
}

/// The configured webhooks, ready to run: built (URLs parsed, cursors created, TLS roots
/// loaded) before the server listens, started with the other tasks.
#[derive(Debug, Default)]
pub struct Webhooks {
    client: Option<reqwest::Client>,
    hooks: Vec<Webhook>,
}

impl Webhooks {
    /// Parses the URLs, creates the cursors of webhooks seen for the first time (at the last
    /// stored event) and builds the HTTP client.
    ///
    /// # Errors
    /// A URL that does not parse, the system's TLS roots that cannot be used, or the store.
    pub async fn prepare(configs: &[WebhookConfig], store: &Store) -> anyhow::Result<Self> {
        if configs.is_empty() {
            return Ok(Self::default());
        }
        let mut parsed = Vec::with_capacity(configs.len());
        for (i, c) in configs.iter().enumerate() {
            let url = reqwest::Url::parse(&c.url)
                .with_context(|| format!("webhooks[{i}].url ({}) does not parse", c.id))?;
            parsed.push(url);
        }
        let fresh = hex::encode(
            getrandom::u64()
                .context("random database id")?
                .to_be_bytes(),
        );
        let database: Arc<str> = store
            .webhook_database_id(&fresh)
            .await
            .context("webhook database id")?
            .into();
        let ids: Vec<&str> = configs.iter().map(|c| c.id.as_str()).collect();
        let cursors = store
            .init_webhook_cursors(&ids, now_unix_s())
            .await
            .context("webhook cursors")?;
        let mut client = reqwest::Client::builder()
            .user_agent(USER_AGENT)
            // A redirected POST may become a GET without its body: a 3xx is a failure to
            // fix at the receiver, not something to follow.
            .redirect(reqwest::redirect::Policy::none())
            .pool_max_idle_per_host(1);
        if parsed.iter().any(|u| u.scheme() == "https") {
            client = client.use_preconfigured_tls(crate::mqtt::tls_config(None)?);
        }
        let client = client.build().context("webhook HTTP client")?;
        let mut hooks = Vec::with_capacity(configs.len());
        for ((config, url), cursor) in configs.iter().zip(parsed).zip(cursors) {
            let filter = WebhookFilter {
                kinds: config.kinds.clone().unwrap_or_default(),
                tags: config.tags.clone().unwrap_or_default(),
                zones: config.zones.clone().unwrap_or_default(),
            };
            let backlog = store
                .webhook_backlog(&filter, cursor.last_event_id)
                .await
                .unwrap_or(0);
            tracing::info!(
                webhook = %config.id,
                after_event = cursor.last_event_id,
                backlog,
                delivered = cursor.delivered,
                "webhook ready"
            );
            hooks.push(Webhook {
                timeout: Duration::from_secs_f64(config.timeout_s),
                max_backoff: Duration::from_secs_f64(config.max_backoff_s),
                config: config.clone(),
                url,
                filter,
                cursor: cursor.last_event_id,
                database: Arc::clone(&database),
            });
        }
        Ok(Self {
            client: Some(client),
            hooks,
        })
    }

    /// Starts one delivery task per webhook on `tasks`, each woken by `events` and stopped by
    /// `cancel`.
    pub fn spawn(
        self,
        store: &Store,
        events: &broadcast::Sender<Arc<EventItem>>,
        tasks: &TaskTracker,
        cancel: &CancellationToken,
    ) {
        let Some(client) = self.client else { return };
        for hook in self.hooks {
            tasks.spawn(run(
                hook,
                client.clone(),
                store.clone(),
                events.subscribe(),
                cancel.clone(),
            ));
        }
    }
}

/// A uniform number in `[0, 1)` for the jitter (from the OS; 0 if it has none to give).
fn unit_random() -> f64 {
    f64::from(getrandom::u32().unwrap_or(0)) / (f64::from(u32::MAX) + 1.0)
}

/// What one attempt's request returned, or why it did not.
async fn attempt(
    client: &reqwest::Client,
    hook: &Webhook,
    id: i64,
    kind: &str,
    attempt: u32,
    body: &Bytes,
) -> Outcome {
    // Whole seconds, as receivers compare it with their clock; a clock before 1970 signs 0.
    #[allow(clippy::cast_possible_truncation, clippy::cast_sign_loss)]
    let ts = now_unix_s().max(0.0) as u64;
    let request = client
        .post(hook.url.clone())
        .timeout(hook.timeout)
        .header(reqwest::header::CONTENT_TYPE, "application/json")
        .header(HEADER_DELIVERY, id.to_string())
        .header(HEADER_DATABASE, &*hook.database)
        .header(HEADER_TIMESTAMP, ts.to_string())
        .header(
            HEADER_SIGNATURE,
            signature(hook.config.secret.as_bytes(), ts, body),
        )
        .header(HEADER_WEBHOOK, hook.config.id.as_str())
        .header(HEADER_EVENT, kind)
        .header(HEADER_ATTEMPT, attempt.to_string())
        .body(body.clone());
    let mut response = match request.send().await {
        Ok(r) => r,
        Err(e) => {
            // Without the URL: it may carry credentials, and the webhook's id says which.
            return Outcome::Failed {
                status: None,
                error: error_chain(&e.without_url()),
            };
        }
    };
    let status = response.status().as_u16();
    // Read (a little of) the body: the receiver's reason, and a connection left reusable.
    let mut head = Vec::new();
    while head.len() < MAX_RESPONSE_BYTES {
        match response.chunk().await {
            Ok(Some(c)) => head.extend_from_slice(&c),
            Ok(None) | Err(_) => break,
        }
    }
    head.truncate(MAX_RESPONSE_BYTES);
    outcome_of_status(status, &head)
}

/// An error and its sources on one line (reqwest's own message is only "error sending
/// request"; the cause, such as "Connection refused", is in the chain).
fn error_chain(e: &(dyn std::error::Error + 'static)) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        let text = s.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
        source = s.source();
    }
    out
}

/// The stream's message of a stored event (the bytes a WebSocket subscriber got for it).
fn body_of(p: &PendingEvent) -> Result<(Bytes, &'static str), String> {
    match &p.event {
        Ok(e) => EventItem::new(e.clone())
            .map(|item| (item.json, e.kind.as_str()))
            .ok_or_else(|| format!("event {} does not serialise", p.id)),
        Err(e) => Err(e.to_string()),
    }
}

/// The metrics of one webhook, their labels resolved once.
struct Meters {
    backlog: metrics::Gauge,
    ok: metrics::Counter,
    failed: metrics::Counter,
    skipped: metrics::Counter,
    lag: metrics::Histogram,
}

impl Meters {
    fn new(id: &str) -> Self {
        let id = id.to_owned();
        Self {
            backlog: metrics::gauge!(WEBHOOK_BACKLOG, WEBHOOK => id.clone()),
            ok: metrics::counter!(WEBHOOK_DELIVERIES_TOTAL, WEBHOOK => id.clone(), RESULT => "ok"),
            failed: metrics::counter!(WEBHOOK_DELIVERIES_TOTAL, WEBHOOK => id.clone(), RESULT => "error"),
            skipped: metrics::counter!(WEBHOOK_DELIVERIES_TOTAL, WEBHOOK => id.clone(), RESULT => "skipped"),
            lag: metrics::histogram!(WEBHOOK_LAG_SECONDS, WEBHOOK => id),
        }
    }
}

/// One webhook's delivery task. Every log line names the webhook in a field of its own (a
/// span would vanish with `BELFRY_LOG=warn`, which turns off the info-level spans, exactly
/// when the warnings matter).
struct Task {
    hook: Webhook,
    client: reqwest::Client,
    store: Store,
    cancel: CancellationToken,
    meters: Meters,
    /// The last event delivered or passed over: the stored cursor, or ahead of it by events
    /// the filter refused whose pass is not stored yet (see [`PASS_PERSIST_EVERY`]).
    cursor: i64,
    /// What `webhook_cursors` holds, as far as this task knows.
    stored_cursor: i64,
    last_pass_store: Instant,
    /// Events read and not yet delivered, in id order.
    queue: VecDeque<PendingEvent>,
    /// Events waiting (`belfry_webhook_backlog`).
    backlog: u64,
    /// Polling fast (an event was announced) until then.
    fast_until: Option<Instant>,
    /// Failed reads of the table in a row.
    read_failures: u64,
}

/// One webhook's delivery loop, until `cancel`. Never returns an error: a receiver or a
/// database that fails is logged, counted and retried, and the server runs on.
async fn run(
    hook: Webhook,
    client: reqwest::Client,
    store: Store,
    wake: broadcast::Receiver<Arc<EventItem>>,
    cancel: CancellationToken,
) {
    let mut task = Task {
        meters: Meters::new(&hook.config.id),
        cursor: hook.cursor,
        stored_cursor: hook.cursor,
        hook,
        client,
        store,
        cancel,
        last_pass_store: Instant::now(),
        queue: VecDeque::new(),
        backlog: 0,
        fast_until: None,
        read_failures: 0,
    };
    let mut wake = Some(wake);
    loop {
        if task.queue.is_empty() {
            task.fill().await;
        }
        task.store_pass(false).await;
        let more = match task.queue.pop_front() {
            Some(next) => task.deliver(next).await,
            None => task.idle(&mut wake).await,
        };
        if !more {
            break;
        }
    }
    task.store_pass(true).await;
}

impl Task {
    fn id(&self) -> &str {
        &self.hook.config.id
    }

    fn set_backlog(&mut self, n: u64) {
        self.backlog = n;
        #[allow(clippy::cast_precision_loss)]
        self.meters.backlog.set(n as f64);
    }

    /// Reads the next page of events to send (or passes over what the filter refuses).
    async fn fill(&mut self) {
        let page = match self
            .store
            .webhook_pending(&self.hook.filter, self.cursor, PAGE)
            .await
        {
            Ok(p) => p,
            Err(e) => {
                self.read_failures += 1;
                if self.read_failures.is_power_of_two() {
                    tracing::error!(webhook = %self.id(), error = %e, failures = self.read_failures, "cannot read the events to send; retrying");
                }
                return;
            }
        };
        self.read_failures = 0;
        let backlog = if page.more {
            self.store
                .webhook_backlog(&self.hook.filter, self.cursor)
                .await
                .unwrap_or(u64::from(PAGE))
        } else {
            page.events.len() as u64
        };
        self.set_backlog(backlog);
        if page.events.is_empty() {
            // Nothing the filter takes up to the head: pass over the rest.
            self.cursor = self.cursor.max(page.head);
        } else {
            self.fast_until = None;
        }
        self.queue.extend(page.events);
    }

    /// Stores a cursor that moved past refused events: at most every
    /// [`PASS_PERSIST_EVERY`] while nothing is queued, or now with `force`.
    async fn store_pass(&mut self, force: bool) {
        let due = self.queue.is_empty() && self.last_pass_store.elapsed() >= PASS_PERSIST_EVERY;
        if self.cursor > self.stored_cursor && (force || due) {
            if self
                .store
                .webhook_pass(self.id(), self.cursor)
                .await
                .is_ok()
            {
                self.stored_cursor = self.cursor;
            }
            self.last_pass_store = Instant::now();
        }
    }

    /// Sends `next` until a receiver takes it; `false` if the task was cancelled meanwhile.
    async fn deliver(&mut self, next: PendingEvent) -> bool {
        let event_id = next.id;
        let (body, kind) = match body_of(&next) {
            Ok(b) => b,
            Err(why) => {
                // Not the receiver's fault and never sendable: stopping here would stall
                // the webhook for good, so the row is passed over, loudly.
                tracing::error!(webhook = %self.id(), event = event_id, error = %why, "stored event does not decode: not sent");
                self.meters.skipped.increment(1);
                self.cursor = event_id;
                if self.store.webhook_pass(self.id(), event_id).await.is_ok() {
                    self.stored_cursor = event_id;
                }
                self.set_backlog(self.backlog.saturating_sub(1));
                return true;
            }
        };
        let event_t = next.event.as_ref().map_or(f64::NAN, |e| e.t);
        let mut failures: u32 = 0;
        loop {
            let outcome = {
                let send = attempt(
                    &self.client,
                    &self.hook,
                    event_id,
                    kind,
                    failures + 1,
                    &body,
                );
                tokio::pin!(send);
                tokio::select! {
                    o = &mut send => o,
                    () = self.cancel.cancelled() => match tokio::time::timeout(SHUTDOWN_GRACE, &mut send).await {
                        Ok(o) => o,
                        // Sent again after the restart: at least once.
                        Err(_) => return false,
                    },
                }
            };
            let now = now_unix_s();
            match outcome {
                Outcome::Delivered(status) => {
                    self.meters.ok.increment(1);
                    if event_t.is_finite() {
                        self.meters.lag.record((now - event_t).max(0.0));
                    }
                    if failures > 0 {
                        tracing::info!(webhook = %self.id(), event = event_id, failures, "webhook receiver takes events again");
                    }
                    self.cursor = event_id;
                    match self
                        .store
                        .webhook_delivered(self.id(), event_id, status, now)
                        .await
                    {
                        Ok(()) => self.stored_cursor = event_id,
                        // Delivered all the same; a restart before the next success sends
                        // it again.
                        Err(e) => {
                            tracing::error!(webhook = %self.id(), event = event_id, error = %e, "cannot store the webhook cursor");
                        }
                    }
                    self.set_backlog(self.backlog.saturating_sub(1));
                    return !self.cancel.is_cancelled();
                }
                Outcome::Failed { status, error } => {
                    self.meters.failed.increment(1);
                    failures = failures.saturating_add(1);
                    // The 1st, 2nd, 4th, ... failure in a row: a receiver down for a day must
                    // not flood the log.
                    if failures.is_power_of_two() {
                        tracing::warn!(webhook = %self.id(), event = event_id, failures, status, %error, "webhook delivery failed; retrying");
                    }
                    if let Err(e) = self
                        .store
                        .webhook_failed(self.id(), failures, status, &error, now)
                        .await
                    {
                        tracing::error!(webhook = %self.id(), error = %e, "cannot store the webhook's failure");
                    }
                    // The backlog grows behind a receiver that is down: counted again at
                    // each attempt (at most twice a second).
                    if let Ok(n) = self
                        .store
                        .webhook_backlog(&self.hook.filter, self.cursor)
                        .await
                    {
                        self.set_backlog(n);
                    }
                    let wait = retry_delay(failures, self.hook.max_backoff, unit_random());
                    tokio::select! {
                        () = tokio::time::sleep(wait) => {}
                        () = self.cancel.cancelled() => return false,
                    }
                }
            }
        }
    }

    /// Nothing to send: waits for an announced event, the next poll, or the end (`false`).
    async fn idle(&mut self, wake: &mut Option<broadcast::Receiver<Arc<EventItem>>>) -> bool {
        let poll = if self.fast_until.is_some_and(|t| Instant::now() < t) {
            FAST_POLL
        } else {
            POLL
        };
        tokio::select! {
            () = self.cancel.cancelled() => return false,
            () = tokio::time::sleep(poll) => {}
            announced = next_announcement(wake) => {
                if announced {
                    self.fast_until = Some(Instant::now() + FAST_FOR);
                } else {
                    *wake = None;
                }
            }
        }
        true
    }
}

/// Waits for the pipeline to announce events and takes every announcement already queued
/// (one look at the table serves them all); `false` once the pipeline is gone. Never
/// resolves without a receiver.
async fn next_announcement(wake: &mut Option<broadcast::Receiver<Arc<EventItem>>>) -> bool {
    let Some(rx) = wake else {
        return std::future::pending().await;
    };
    match rx.recv().await {
        Ok(_) | Err(broadcast::error::RecvError::Lagged(_)) => {
            while let Ok(_) | Err(broadcast::error::TryRecvError::Lagged(_)) = rx.try_recv() {}
            true
        }
        Err(broadcast::error::RecvError::Closed) => false,
    }
}

#[cfg(test)]
mod tests;
