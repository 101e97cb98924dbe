//! Equipment events: a gateway that stops sending is reported `gateway_down`, and
//! `gateway_up` when it sends again.
//!
//! This module owns the decision ([`GatewayWatch`], no I/O: it is handed each gateway's last
//! authentic datagram time and the time now) and the task that polls ingest's counters once
//! a second and sends the events where the zone engines' go: to the store writer (stored
//! with the positions, once: the `t` of a `gateway_down` is the last datagram plus the
//! threshold, so a restart that decides it again adds nothing) and to the stream's and
//! MQTT's subscribers.
//!
//! Anchors are not watched yet: in two-way ranging a tag starts every exchange, so an anchor
//! with no tag near it is silent without being down; telling the two apart needs the tags'
//! expected ranging (left for the accuracy work's per-anchor statistics).

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use belfry_proto::GatewayId;
use belfry_proto::api::{Event, EventKind};
use belfry_proto::time::now_unix_s;
use tokio::sync::{broadcast, mpsc};
use tokio_util::sync::CancellationToken;

use crate::ingest::GatewayCounters;
use crate::pipeline::EventItem;
use crate::store::WriteItem;

/// What the watch knows of one gateway.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Seen {
    /// Its last authentic datagram, Unix seconds.
    last_t: f64,
    /// Reported down (and not up since).
    down: bool,
}

/// The down/up decision for every gateway.
#[derive(Debug)]
pub struct GatewayWatch {
    down_after_s: f64,
    seen: HashMap<GatewayId, Seen>,
}

impl GatewayWatch {
    /// A watch that reports a gateway down after `down_after_s` without a datagram.
    #[must_use]
    pub fn new(down_after_s: f64) -> Self {
        Self {
            down_after_s,
            seen: HashMap::new(),
        }
    }

    /// One look at `gateway`: its last datagram (`None`: never sent) at `now_t`. Appends a
    /// `gateway_down` (at the last datagram plus the threshold) once it has been silent that
    /// long, and a `gateway_up` (at its new datagram, `duration_s` the silence) when a down
    /// gateway sends again. A gateway never seen is neither.
    pub fn observe(
        &mut self,
        gateway: &GatewayId,
        last_t: Option<f64>,
        now_t: f64,
        out: &mut Vec<Event>,
    ) {
        let Some(last_t) = last_t else { return };
        let event = |t: f64, kind: EventKind, duration_s: Option<f64>| Event {
            t,
            kind,
            tag: None,
            zone: None,
            anchor: None,
            gateway: Some(gateway.clone()),
            x: None,
            y: None,
            z: None,
            duration_s,
        };
        let s = self.seen.entry(gateway.clone()).or_insert(Seen {
            last_t,
            down: false,
        });
        if s.down && last_t > s.last_t {
            out.push(event(last_t, EventKind::GatewayUp, Some(last_t - s.last_t)));
            s.down = false;
        }
        s.last_t = s.last_t.max(last_t);
        if !s.down && now_t - s.last_t >= self.down_after_s {
            out.push(event(
                s.last_t + self.down_after_s,
                EventKind::GatewayDown,
                None,
            ));
            s.down = true;
        }
    }
}

/// Polls the gateways' counters once a second (or a tenth of the threshold, if shorter) and
/// sends their down/up events to the store and to the events' subscribers, until `cancel`.
pub async fn run(
    gateways: Arc<HashMap<GatewayId, Arc<GatewayCounters>>>,
    down_after_s: f64,
    store: mpsc::Sender<WriteItem>,
    events: broadcast::Sender<Arc<EventItem>>,
    cancel: CancellationToken,
) {
    let mut watch = GatewayWatch::new(down_after_s);
    let period = Duration::from_secs_f64((down_after_s / 10.0).clamp(0.05, 1.0));
    let mut tick = tokio::time::interval(period);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut out = Vec::new();
    loop {
        tokio::select! {
            () = cancel.cancelled() => return,
            _ = tick.tick() => {}
        }
        let now = now_unix_s();
        for (id, c) in gateways.iter() {
            let ms = c.last_seen_ms.load(Ordering::Relaxed);
            let last = (ms > 0).then(|| ms as f64 / 1000.0);
            watch.observe(id, last, now, &mut out);
        }
        for ev in out.drain(..) {
            tracing::info!(gateway = ?ev.gateway, kind = %ev.kind, "gateway event");
            metrics::counter!(crate::metrics::EVENTS_TOTAL).increment(1);
            if events.receiver_count() > 0
                && let Some(item) = EventItem::new(ev.clone())
            {
                let _ = events.send(Arc::new(item));
            }
            let _ = store.send(WriteItem::Event(Arc::new(ev))).await;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Threshold 30 s. Last datagram at 100: nothing at 129.9, down at 130 (t = 130); still
    /// silent at 200: nothing more; a datagram at 250: up (t = 250, silence 150 s); silent
    /// again: down at 280. A gateway that never sent: nothing.
    #[test]
    fn down_after_the_threshold_up_at_the_next_datagram_once_each() {
        let g = GatewayId::new("G1").unwrap();
        let mut w = GatewayWatch::new(30.0);
        let mut out = Vec::new();
        w.observe(&g, Some(100.0), 129.9, &mut out);
        assert!(out.is_empty());
        w.observe(&g, Some(100.0), 130.0, &mut out);
        assert_eq!(out.len(), 1);
        assert_eq!((out[0].kind, out[0].t), (EventKind::GatewayDown, 130.0));
        assert_eq!(out[0].gateway.as_ref(), Some(&g));
        w.observe(&g, Some(100.0), 200.0, &mut out);
        assert_eq!(out.len(), 1, "down once");
        w.observe(&g, Some(250.0), 250.5, &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(
            (out[1].kind, out[1].t, out[1].duration_s),
            (EventKind::GatewayUp, 250.0, Some(150.0))
        );
        w.observe(&g, Some(250.0), 260.0, &mut out);
        assert_eq!(out.len(), 2);
        w.observe(&g, Some(250.0), 280.0, &mut out);
        assert_eq!((out[2].kind, out[2].t), (EventKind::GatewayDown, 280.0));

        let never = GatewayId::new("G2").unwrap();
        w.observe(&never, None, 1e9, &mut out);
        assert_eq!(out.len(), 3);
    }

    /// A gateway first looked at long after its last datagram (a restart) is reported down
    /// at the same `t` as a watch that saw it all along: the store keeps one of the two.
    #[test]
    fn a_late_first_look_gives_the_same_down_time() {
        let g = GatewayId::new("G1").unwrap();
        let (mut a, mut b) = (GatewayWatch::new(30.0), GatewayWatch::new(30.0));
        let (mut out_a, mut out_b) = (Vec::new(), Vec::new());
        a.observe(&g, Some(100.0), 101.0, &mut out_a);
        a.observe(&g, Some(100.0), 131.0, &mut out_a);
        b.observe(&g, Some(100.0), 500.0, &mut out_b);
        assert_eq!(out_a, out_b);
    }
}
