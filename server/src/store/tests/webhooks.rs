//! The webhook cursors (`webhook_cursors`) and the outbox query over `events`: a new cursor
//! starts at the head, the filters, the page's `more` and `head`, a cursor that never moves
//! back, the backlog, and a row that does not decode.

use std::sync::Arc;

use belfry_proto::api::{Estimate, Event, EventKind};
use belfry_proto::{TagId, ZoneId};

use super::super::{Store, WebhookFilter};
use super::{T0, TempDir};

fn event(i: usize) -> Event {
    let tag = ["R1", "C2", "P3"][i % 3];
    let kind = [
        EventKind::Enter,
        EventKind::Exit,
        EventKind::Enter,
        EventKind::Lost,
    ][i % 4];
    Event {
        zone: (kind != EventKind::Lost).then(|| ZoneId::new(["dock", "aisle"][i / 3 % 2]).unwrap()),
        ..Event::tag(T0 + i as f64, kind, TagId::new(tag).unwrap(), [0.0; 3])
    }
}

async fn put(store: &Store, events: &[Event]) {
    let events: Vec<Arc<Event>> = events.iter().cloned().map(Arc::new).collect();
    store
        .write_batch::<Estimate>(&[], &[], &events, None)
        .await
        .unwrap();
}

fn ids(p: &super::super::PendingEvents) -> Vec<i64> {
    p.events.iter().map(|e| e.id).collect()
}

#[tokio::test]
async fn webhooks_cursors_start_at_the_head_and_never_move_back() {
    let dir = TempDir::new("webhook-cursors");
    let store = Store::open(&dir.db()).await.unwrap();
    // An empty table: the cursor is 0.
    let c = store.init_webhook_cursors(&["a"], T0).await.unwrap();
    assert_eq!(c[0].last_event_id, 0);
    put(&store, &(0..6).map(event).collect::<Vec<_>>()).await;
    // "a" exists: unchanged; "b" is new: at the head (event 6).
    let c = store.init_webhook_cursors(&["a", "b"], T0).await.unwrap();
    assert_eq!((c[0].last_event_id, c[1].last_event_id), (0, 6));
    assert_eq!(c[1].webhook, "b");

    store
        .webhook_failed("a", 1, None, "connection refused", T0)
        .await
        .unwrap();
    store
        .webhook_failed("a", 2, Some(503), "HTTP 503", T0 + 1.0)
        .await
        .unwrap();
    let c = store.webhook_cursor("a").await.unwrap().unwrap();
    assert_eq!(
        (
            c.last_event_id,
            c.attempts,
            c.last_status,
            c.last_error.as_deref()
        ),
        (0, 2, Some(503), Some("HTTP 503"))
    );
    assert_eq!((c.last_attempt_t, c.last_success_t), (Some(T0 + 1.0), None));
    store
        .webhook_delivered("a", 3, 204, T0 + 2.0)
        .await
        .unwrap();
    let c = store.webhook_cursor("a").await.unwrap().unwrap();
    assert_eq!(
        (
            c.last_event_id,
            c.delivered,
            c.attempts,
            c.last_status,
            c.last_error
        ),
        (3, 1, 0, Some(204), None)
    );
    assert_eq!(c.last_success_t, Some(T0 + 2.0));
    // Never back: neither a pass nor a (late) delivery below the cursor.
    store.webhook_pass("a", 5).await.unwrap();
    store.webhook_pass("a", 2).await.unwrap();
    store
        .webhook_delivered("a", 4, 200, T0 + 3.0)
        .await
        .unwrap();
    let c = store.webhook_cursor("a").await.unwrap().unwrap();
    assert_eq!((c.last_event_id, c.delivered), (5, 2));
    assert!(store.webhook_cursor("nobody").await.unwrap().is_none());

    // A restart keeps them.
    store.close().await;
    let store = Store::open(&dir.db()).await.unwrap();
    let c = store.init_webhook_cursors(&["b", "a"], T0).await.unwrap();
    assert_eq!((c[0].last_event_id, c[1].last_event_id), (6, 5));
    store.close().await;
}

#[tokio::test]
async fn webhooks_pending_events_follow_the_filter_in_id_order_with_the_head() {
    let dir = TempDir::new("webhook-pending");
    let store = Store::open(&dir.db()).await.unwrap();
    let all: Vec<Event> = (0..12).map(event).collect();
    put(&store, &all).await;
    let every = WebhookFilter::default();
    let p = store.webhook_pending(&every, 0, 5).await.unwrap();
    assert_eq!((ids(&p), p.more, p.head), (vec![1, 2, 3, 4, 5], true, 12));
    assert_eq!(p.events[0].event.as_ref().unwrap(), &all[0]);
    let p = store.webhook_pending(&every, 5, 100).await.unwrap();
    assert_eq!((ids(&p), p.more), ((6..=12).collect::<Vec<_>>(), false));
    let p = store.webhook_pending(&every, 12, 100).await.unwrap();
    assert!(p.events.is_empty() && !p.more && p.head == 12);
    assert_eq!(store.webhook_backlog(&every, 4).await.unwrap(), 8);

    // Each list, and all three together (AND), each list an OR of its values.
    let by = |kinds: &[EventKind], tags: &[&str], zones: &[&str]| WebhookFilter {
        kinds: kinds.to_vec(),
        tags: tags.iter().map(|s| (*s).to_owned()).collect(),
        zones: zones.iter().map(|s| (*s).to_owned()).collect(),
    };
    let want = |f: &dyn Fn(&Event) -> bool| -> Vec<i64> {
        (1..=12).filter(|i| f(&all[*i as usize - 1])).collect()
    };
    let cases: Vec<(WebhookFilter, Vec<i64>)> = vec![
        (
            by(&[EventKind::Exit], &[], &[]),
            want(&|e| e.kind == EventKind::Exit),
        ),
        (
            by(&[EventKind::Enter, EventKind::Lost], &[], &[]),
            want(&|e| e.kind != EventKind::Exit),
        ),
        (
            by(&[], &["R1", "P3"], &[]),
            want(&|e| e.tag.as_ref().unwrap().as_str() != "C2"),
        ),
        (
            by(&[], &[], &["aisle"]),
            want(&|e| e.zone.as_ref().is_some_and(|z| z.as_str() == "aisle")),
        ),
        (
            by(&[EventKind::Enter], &["R1"], &["dock"]),
            want(&|e| {
                e.kind == EventKind::Enter
                    && e.tag.as_ref().unwrap().as_str() == "R1"
                    && e.zone.as_ref().is_some_and(|z| z.as_str() == "dock")
            }),
        ),
    ];
    for (f, expected) in cases {
        assert!(!expected.is_empty(), "{f:?} selects nothing");
        let p = store.webhook_pending(&f, 0, 100).await.unwrap();
        assert_eq!(ids(&p), expected, "{f:?}");
        assert_eq!(p.head, 12);
        assert_eq!(
            store.webhook_backlog(&f, 0).await.unwrap(),
            expected.len() as u64
        );
    }
    store.close().await;
}

#[tokio::test]
async fn webhooks_a_row_that_does_not_decode_is_returned_as_such() {
    let dir = TempDir::new("webhook-decode");
    let store = Store::open(&dir.db()).await.unwrap();
    put(&store, &[event(0)]).await;
    // JSON (an index may look into the body) but no event: a kind this server does not know.
    sqlx::query("INSERT INTO events (t, kind, tag, zone, body) VALUES (1.0, 'teleport', 'R1', NULL, '{\"t\":1.0,\"kind\":\"teleport\"}')")
        .execute(&store.pool)
        .await
        .unwrap();
    put(&store, &[event(1)]).await;
    let p = store
        .webhook_pending(&WebhookFilter::default(), 0, 10)
        .await
        .unwrap();
    assert_eq!(ids(&p), [1, 2, 3]);
    assert!(p.events[0].event.is_ok() && p.events[2].event.is_ok());
    let e = p.events[1].event.as_ref().unwrap_err().to_string();
    assert!(e.contains("event") && e.contains('2'), "{e}");
    store.close().await;
}
