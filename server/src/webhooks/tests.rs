//! The signature against independent computations, the retry schedule's bounds, what a
//! status means, and delivery against a real HTTP receiver on a loopback port (axum, serving
//! what a receiver would: record, answer 503 while "down", then 200).

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use axum::http::{HeaderMap, StatusCode};
use belfry_core::config::WebhookConfig;
use belfry_proto::api::{Event, EventKind};
use belfry_proto::{TagId, ZoneId};
use hmac::{Hmac, Mac};
use sha2::Sha256;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;
use tokio_util::task::TaskTracker;

use super::*;
use crate::store::{WriteItem, spawn_writer};

#[test]
fn webhooks_hmac_matches_rfc_4231_test_case_2() {
    // RFC 4231, 4.3: key "Jefe", data "what do ya want for nothing?".
    assert_eq!(
        hmac_sha256_hex(b"Jefe", &[b"what do ya ", b"want for nothing?"]),
        "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
    );
}

#[test]
fn webhooks_signature_is_the_hmac_of_timestamp_dot_body() {
    let body = br#"{"kind":"enter","t":1767225600.5,"tag":"R1","type":"event","zone":"dock"}"#;
    // python3 -c 'import hmac,hashlib; print(hmac.new(b"s3cret", b"1767225601." + BODY,
    //   hashlib.sha256).hexdigest())' with BODY the bytes above.
    assert_eq!(
        signature(b"s3cret", 1_767_225_601, body),
        "sha256=9bccb8574491b168912cc5c4f85fbcee0d4f979a631ec7c32867f6420353cc48"
    );
    // Another second, another signature: a replay with a fresh timestamp does not verify.
    assert_ne!(
        signature(b"s3cret", 1_767_225_602, body),
        signature(b"s3cret", 1_767_225_601, body)
    );
}

#[test]
fn webhooks_retry_delays_double_from_one_second_up_to_the_cap_with_jitter() {
    let cap = Duration::from_secs(300);
    for failures in 1..=40u32 {
        let base = Duration::from_secs(1u64 << (failures - 1).min(20)).min(cap);
        for unit in [0.0, 0.25, 0.5, 0.999_999, 1.0, -3.0, f64::NAN] {
            let d = retry_delay(failures, cap, unit);
            assert!(
                d >= base / 2 && d <= base,
                "failure {failures}, unit {unit}: {d:?} outside [{:?}, {base:?}]",
                base / 2
            );
        }
    }
    // The schedule without jitter's top: 1, 2, 4, ... 256, then the cap.
    let top: Vec<u64> = (1..=11)
        .map(|n| retry_delay(n, cap, 1.0).as_secs())
        .collect();
    assert_eq!(top, [1, 2, 4, 8, 16, 32, 64, 128, 256, 300, 300]);
    assert_eq!(retry_delay(1, cap, 0.0), Duration::from_millis(500));
    // Zero failures counts as the first; huge counts do not overflow.
    assert_eq!(retry_delay(0, cap, 1.0), Duration::from_secs(1));
    assert_eq!(retry_delay(u32::MAX, cap, 1.0), cap);
    // The smallest cap the file takes: every wait is at most a second.
    assert!(retry_delay(30, Duration::from_secs(1), 0.99) <= Duration::from_secs(1));
}

#[test]
fn webhooks_only_a_2xx_delivers() {
    for s in [200, 201, 202, 204, 299] {
        assert_eq!(outcome_of_status(s, b""), Outcome::Delivered(s));
    }
    for s in [301, 302, 400, 401, 404, 408, 410, 429, 500, 502, 503] {
        assert!(
            matches!(outcome_of_status(s, b""), Outcome::Failed { status: Some(x), .. } if x == s),
            "{s}"
        );
    }
    let Outcome::Failed { error, .. } = outcome_of_status(400, "bad\nfield é".as_bytes()) else {
        panic!()
    };
    assert_eq!(error, "HTTP 400: bad field é");
    let Outcome::Failed { error, .. } = outcome_of_status(500, &[b'x'; 5_000]) else {
        panic!()
    };
    assert_eq!(error.len(), "HTTP 500: ".len() + 200);
}

/// A fresh directory, removed when dropped.
struct TempDir(PathBuf);

impl TempDir {
    fn new(name: &str) -> Self {
        use std::sync::atomic::{AtomicUsize, Ordering};
        static N: AtomicUsize = AtomicUsize::new(0);
        let dir = std::env::temp_dir().join(format!(
            "belfry-webhooks-{name}-{}-{}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        Self(dir)
    }
}

impl Drop for TempDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// One request the receiver got.
#[derive(Debug, Clone)]
struct Got {
    path: String,
    headers: HeaderMap,
    body: Vec<u8>,
}

impl Got {
    fn header(&self, name: &str) -> &str {
        self.headers
            .get(name)
            .unwrap_or_else(|| panic!("{name} missing"))
            .to_str()
            .unwrap()
    }
    fn delivery(&self) -> i64 {
        self.header(HEADER_DELIVERY).parse().unwrap()
    }
}

#[derive(Clone, Default)]
struct Receiver {
    got: Arc<Mutex<Vec<Got>>>,
    /// Requests still to refuse with 503.
    refuse: Arc<Mutex<usize>>,
}

/// A receiver on 127.0.0.1 (an ephemeral port) that records every request and answers 503
/// to the first `refuse` of path `/all`, then 200.
async fn start_receiver(refuse: usize) -> (String, Receiver) {
    async fn take(
        axum::extract::State(r): axum::extract::State<Receiver>,
        uri: axum::http::Uri,
        headers: HeaderMap,
        body: axum::body::Bytes,
    ) -> (StatusCode, &'static str) {
        let path = uri.path().to_owned();
        let refusing = path == "/all";
        r.got.lock().unwrap().push(Got {
            path,
            headers,
            body: body.to_vec(),
        });
        let mut refuse = r.refuse.lock().unwrap();
        if refusing && *refuse > 0 {
            *refuse -= 1;
            (StatusCode::SERVICE_UNAVAILABLE, "down for maintenance")
        } else {
            (StatusCode::OK, "")
        }
    }
    let r = Receiver {
        refuse: Arc::new(Mutex::new(refuse)),
        ..Receiver::default()
    };
    let app = axum::Router::new().fallback(take).with_state(r.clone());
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await });
    (format!("http://{addr}"), r)
}

fn hook(id: &str, url: &str) -> WebhookConfig {
    WebhookConfig {
        id: id.into(),
        url: url.into(),
        secret: format!("k-{id}"),
        kinds: None,
        tags: None,
        zones: None,
        timeout_s: 5.0,
        max_backoff_s: 1.0,
    }
}

/// Stores `events` through the store writer (as the pipeline does), waiting for the commit.
async fn store_events(store: &Store, events: &[Event]) {
    let (tx, rx) = mpsc::channel(1_024);
    let writer = spawn_writer(
        store.clone(),
        rx,
        CancellationToken::new(),
        1_000,
        Duration::from_millis(10),
    );
    for e in events {
        tx.send(WriteItem::Event(Arc::new(e.clone())))
            .await
            .unwrap();
    }
    drop(tx);
    writer.await.unwrap();
}

fn events(n: usize, t0: f64) -> Vec<Event> {
    (0..n)
        .map(|i| {
            let tag = TagId::new(if i % 3 == 0 { "R1" } else { "C2" }).unwrap();
            let kind = if i % 2 == 0 {
                EventKind::Enter
            } else {
                EventKind::Exit
            };
            Event {
                zone: Some(ZoneId::new("dock").unwrap()),
                duration_s: (kind == EventKind::Exit).then_some(i as f64),
                ..Event::tag(t0 + i as f64, kind, tag, [1.0, 2.0, 0.0])
            }
        })
        .collect()
}

/// Every stored event with its id, in id order.
async fn stored(store: &Store) -> Vec<(i64, Event)> {
    let page = store
        .webhook_pending(&WebhookFilter::default(), 0, 10_000)
        .await
        .unwrap();
    page.events
        .into_iter()
        .map(|p| (p.id, p.event.unwrap()))
        .collect()
}

/// The requests of `path`, waiting until `n` distinct deliveries have come.
async fn wait_for(r: &Receiver, path: &str, n: usize) -> Vec<Got> {
    let deadline = Instant::now() + Duration::from_secs(30);
    loop {
        let got: Vec<Got> = r
            .got
            .lock()
            .unwrap()
            .iter()
            .filter(|g| g.path == path)
            .cloned()
            .collect();
        let distinct: std::collections::BTreeSet<i64> = got.iter().map(Got::delivery).collect();
        if distinct.len() >= n {
            return got;
        }
        assert!(
            Instant::now() < deadline,
            "{path}: {} of {n} deliveries",
            distinct.len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

fn verify(g: &Got, secret: &str) {
    let ts = g.header(HEADER_TIMESTAMP);
    let mut mac = <Hmac<Sha256> as Mac>::new_from_slice(secret.as_bytes()).unwrap();
    mac.update(ts.as_bytes());
    mac.update(b".");
    mac.update(&g.body);
    let want = format!("sha256={}", hex::encode(mac.finalize().into_bytes()));
    assert_eq!(
        g.header(HEADER_SIGNATURE),
        want,
        "signature of {}",
        g.delivery()
    );
    let age = now_unix_s() - ts.parse::<f64>().unwrap();
    assert!((-1.0..60.0).contains(&age), "timestamp {ts}");
}

/// Events stored before a webhook exists are not sent; those after are, each once, in
/// order, through a receiver that refuses the first attempts; a filtered webhook gets only
/// its events and its cursor passes over the rest; a restart sends nothing twice.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn webhooks_deliver_every_event_in_order_through_refusals_and_restarts() {
    let dir = TempDir::new("deliver");
    let store = Store::open(&dir.0.join("belfry.db")).await.unwrap();
    let t0 = now_unix_s() - 100.0;
    // History: not for a webhook that starts now.
    store_events(&store, &events(5, t0)).await;
    let (url, rx) = start_receiver(3).await;
    let configs = vec![
        hook("all", &format!("{url}/all")),
        WebhookConfig {
            kinds: Some(vec![EventKind::Exit]),
            tags: Some(vec!["R1".into()]),
            ..hook("r1-exits", &format!("{url}/r1"))
        },
    ];
    let hooks = Webhooks::prepare(&configs, &store).await.unwrap();
    let history = stored(&store).await;
    assert_eq!(history.len(), 5);
    let cursor = store.webhook_cursor("all").await.unwrap().unwrap();
    assert_eq!(cursor.last_event_id, history[4].0, "starts at the head");

    let (announce, _) = broadcast::channel(16);
    let tasks = TaskTracker::new();
    let cancel = CancellationToken::new();
    hooks.spawn(&store, &announce, &tasks, &cancel);
    store_events(&store, &events(30, t0 + 10.0)).await;
    let all = stored(&store).await;
    let fresh: Vec<&(i64, Event)> = all.iter().skip(5).collect();
    let got = wait_for(&rx, "/all", fresh.len()).await;
    let r1_exits: Vec<&(i64, Event)> = fresh
        .iter()
        .copied()
        .filter(|(_, e)| {
            e.kind == EventKind::Exit && e.tag.as_ref().is_some_and(|t| t.as_str() == "R1")
        })
        .collect();
    assert!(r1_exits.len() >= 4, "{}", r1_exits.len());
    let got_r1 = wait_for(&rx, "/r1", r1_exits.len()).await;
    cancel.cancel();
    tasks.close();
    tasks.wait().await;

    // In order, each once after its 2xx: the refused attempts are repeats of the first event.
    let ids: Vec<i64> = got.iter().map(Got::delivery).collect();
    let mut deduped = ids.clone();
    deduped.dedup();
    let want: Vec<i64> = fresh.iter().map(|(id, _)| *id).collect();
    assert_eq!(deduped, want, "deliveries in id order");
    assert_eq!(ids.len(), want.len() + 3, "requests with 3 refusals");
    for g in &got {
        let (_, e) = fresh.iter().find(|(id, _)| *id == g.delivery()).unwrap();
        let item = EventItem::new(e.clone()).unwrap();
        assert_eq!(g.body, item.json.to_vec(), "the stream's message");
        assert_eq!(g.header("content-type"), "application/json");
        assert_eq!(g.header("user-agent"), USER_AGENT);
        assert_eq!(g.header(HEADER_WEBHOOK), "all");
        assert_eq!(g.header(HEADER_EVENT), e.kind.as_str());
        verify(g, "k-all");
    }
    let attempts: Vec<u32> = got
        .iter()
        .take_while(|g| g.delivery() == want[0])
        .map(|g| g.header(HEADER_ATTEMPT).parse().unwrap())
        .collect();
    assert_eq!(attempts[..3], [1, 2, 3], "attempts at the first event");

    // The filtered webhook: its events only, in order, signed with its own key.
    let mut r1_ids: Vec<i64> = got_r1.iter().map(Got::delivery).collect();
    r1_ids.dedup();
    assert_eq!(
        r1_ids,
        r1_exits.iter().map(|(id, _)| *id).collect::<Vec<_>>()
    );
    for g in &got_r1 {
        verify(g, "k-r1-exits");
    }

    // The cursors: the last event delivered, and for the filtered webhook the head (passed
    // over at exit), nothing failing any more.
    let head = all.last().unwrap().0;
    let c = store.webhook_cursor("all").await.unwrap().unwrap();
    assert_eq!(
        (c.last_event_id, c.delivered, c.attempts, c.last_status),
        (head, want.len() as i64, 0, Some(200))
    );
    assert!(c.last_error.is_none() && c.last_success_t.is_some());
    let c = store.webhook_cursor("r1-exits").await.unwrap().unwrap();
    assert_eq!(c.last_event_id, head);
    assert_eq!(c.delivered, r1_exits.len() as i64);

    // A restart on the same database: only what is new is sent.
    let before = rx.got.lock().unwrap().len();
    let hooks = Webhooks::prepare(&configs, &store).await.unwrap();
    let tasks = TaskTracker::new();
    let cancel = CancellationToken::new();
    hooks.spawn(&store, &announce, &tasks, &cancel);
    store_events(&store, &events(3, t0 + 50.0)).await;
    let all = stored(&store).await;
    let newest: Vec<i64> = all.iter().skip(35).map(|(id, _)| *id).collect();
    let got = wait_for(&rx, "/all", want.len() + newest.len()).await;
    // Give a repeat, were there one, time to arrive.
    tokio::time::sleep(Duration::from_millis(1_500)).await;
    cancel.cancel();
    tasks.close();
    tasks.wait().await;
    let after: Vec<i64> = rx.got.lock().unwrap()[before..]
        .iter()
        .filter(|g| g.path == "/all")
        .map(Got::delivery)
        .collect();
    assert_eq!(after, newest, "after the restart");
    // One database id for all of them, kept across the restart.
    let databases: std::collections::BTreeSet<String> = rx
        .got
        .lock()
        .unwrap()
        .iter()
        .map(|g| g.header(HEADER_DATABASE).to_owned())
        .collect();
    assert_eq!(databases.len(), 1, "{databases:?}");
    let database = databases.into_iter().next().unwrap();
    assert!(
        database.len() == 16 && database.bytes().all(|b| b.is_ascii_hexdigit()),
        "{database}"
    );
    drop(got);
    store.close().await;
}

/// A receiver that is not there (a reserved port nobody listens on): the attempts fail, are
/// recorded in the cursor row, and the event waits; the receiver coming up gets it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn webhooks_wait_for_a_receiver_that_is_down_and_record_why() {
    let dir = TempDir::new("down");
    let store = Store::open(&dir.0.join("belfry.db")).await.unwrap();
    // A port that was free a moment ago: nothing listens on it.
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let configs = vec![hook("down", &format!("http://127.0.0.1:{port}/in"))];
    let hooks = Webhooks::prepare(&configs, &store).await.unwrap();
    let (announce, _) = broadcast::channel(16);
    let tasks = TaskTracker::new();
    let cancel = CancellationToken::new();
    hooks.spawn(&store, &announce, &tasks, &cancel);
    store_events(&store, &events(4, now_unix_s())).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    let failing = loop {
        let c = store.webhook_cursor("down").await.unwrap().unwrap();
        if c.attempts >= 2 {
            break c;
        }
        assert!(Instant::now() < deadline, "no failures recorded: {c:?}");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(failing.last_event_id, 0, "nothing delivered");
    assert_eq!(failing.last_status, None, "no answer");
    let why = failing.last_error.unwrap();
    assert!(why.to_lowercase().contains("connect"), "{why}");

    // The receiver comes up on that port.
    let got = Arc::new(Mutex::new(BTreeMap::new()));
    let sink = Arc::clone(&got);
    let app = axum::Router::new().fallback(move |headers: HeaderMap, body: axum::body::Bytes| {
        let sink = Arc::clone(&sink);
        async move {
            let id: i64 = headers[HEADER_DELIVERY].to_str().unwrap().parse().unwrap();
            sink.lock().unwrap().insert(id, body.to_vec());
            StatusCode::NO_CONTENT
        }
    });
    let listener = tokio::net::TcpListener::bind(("127.0.0.1", port))
        .await
        .unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await });
    let all = stored(&store).await;
    let deadline = Instant::now() + Duration::from_secs(20);
    while got.lock().unwrap().len() < all.len() {
        assert!(
            Instant::now() < deadline,
            "{:?}",
            got.lock().unwrap().keys()
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    cancel.cancel();
    tasks.close();
    tasks.wait().await;
    let ids: Vec<i64> = got.lock().unwrap().keys().copied().collect();
    assert_eq!(ids, all.iter().map(|(id, _)| *id).collect::<Vec<_>>());
    let c = store.webhook_cursor("down").await.unwrap().unwrap();
    assert_eq!(
        (c.last_event_id, c.attempts, c.last_status),
        (all[3].0, 0, Some(204))
    );
    store.close().await;
}

/// A stored row that does not decode (written by other software, or corrupt) is passed over
/// and the events after it are delivered: it must not stall the webhook for good.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn webhooks_pass_over_a_row_that_does_not_decode() {
    let dir = TempDir::new("corrupt");
    let path = dir.0.join("belfry.db");
    let store = Store::open(&path).await.unwrap();
    let (url, rx) = start_receiver(0).await;
    let hooks = Webhooks::prepare(&[hook("all", &format!("{url}/all"))], &store)
        .await
        .unwrap();
    let (announce, _) = broadcast::channel(16);
    let tasks = TaskTracker::new();
    let cancel = CancellationToken::new();
    hooks.spawn(&store, &announce, &tasks, &cancel);
    let t0 = now_unix_s();
    store_events(&store, &events(1, t0)).await;
    let other = sqlx::SqlitePool::connect(&format!("sqlite://{}", path.display()))
        .await
        .unwrap();
    // JSON (an index may look into the body) but no event: a kind this server does not know.
    sqlx::query(
        "INSERT INTO events (t, kind, tag, body) VALUES (?, 'teleport', 'R1', '{\"kind\":\"teleport\"}')",
    )
        .bind(t0)
        .execute(&other)
        .await
        .unwrap();
    other.close().await;
    store_events(&store, &events(2, t0 + 1.0)).await;
    let got = wait_for(&rx, "/all", 3).await;
    cancel.cancel();
    tasks.close();
    tasks.wait().await;
    let ids: Vec<i64> = got.iter().map(Got::delivery).collect();
    assert_eq!(ids, [1, 3, 4], "the undecodable row 2 is not sent");
    let c = store.webhook_cursor("all").await.unwrap().unwrap();
    assert_eq!((c.last_event_id, c.delivered), (4, 3));
    // Another database, another id beside the same event ids.
    let mine = store.webhook_database_id("unused").await.unwrap();
    assert_eq!(got[0].header(HEADER_DATABASE), mine);
    let dir2 = TempDir::new("corrupt-other");
    let other = Store::open(&dir2.0.join("belfry.db")).await.unwrap();
    let theirs = other.webhook_database_id("fresh").await.unwrap();
    assert_eq!(theirs, "fresh");
    assert_ne!(theirs, mine);
    other.close().await;
    store.close().await;
}
