//! Equipment events: a gateway that stops sending is reported `gateway_down`, and
//! `gateway_up` when it sends again; an anchor that tags near it stop ranging to is reported
//! `anchor_down`, and `anchor_up` at its next range.
//!
//! This module owns the decisions ([`GatewayWatch`], [`AnchorWatch`]; no I/O: they are handed
//! times and estimates) and the task that looks once a second at ingest's counters and at
//! every tag's latest estimate, and sends the events where the zone engines' go: to the
//! store writer (stored with the positions, once: the `t` of a `gateway_down` is the last
//! datagram plus the threshold, so a restart that decides it again adds nothing) and to the
//! stream's and MQTT's subscribers.
//!
//! An anchor is judged by what tags near it do, not by its silence alone: in two-way ranging
//! a tag starts every exchange, so an anchor with no tag near it is silent without being
//! down. It is *expected* while some tag's latest estimate lies within `anchor_reach_m` of
//! it, and *heard* when a latest estimate carries a range to it (used, replaced or gated:
//! it answered); it is down once it has been expected for `anchor_down_after_s` since it was
//! last heard.

use std::collections::HashMap;
use std::sync::Arc;
use std::sync::atomic::Ordering;
use std::time::Duration;

use belfry_core::tracker::Layout;
use belfry_proto::api::{Estimate, Event, EventKind, Status};
use belfry_proto::time::now_unix_s;
use belfry_proto::{AnchorId, GatewayId};
use tokio::sync::{broadcast, mpsc, watch};
use tokio_util::sync::CancellationToken;

use crate::ingest::GatewayCounters;
use crate::pipeline::{EventItem, LatestView};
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

/// What the equipment task looks at.
#[derive(Debug)]
pub struct Sources {
    /// Each gateway's counters (its last authentic datagram).
    pub gateways: Arc<HashMap<GatewayId, Arc<GatewayCounters>>>,
    /// `server.gateway_down_after_s`.
    pub gateway_down_after_s: f64,
    /// Every tag's latest estimate.
    pub latest: Arc<LatestView>,
    /// The anchors (as the API changes them).
    pub layout: watch::Receiver<Arc<Layout>>,
    /// `server.anchor_down_after_s`.
    pub anchor_down_after_s: f64,
    /// `server.anchor_reach_m`.
    pub anchor_reach_m: f64,
    /// The events' subscribers.
    pub events: broadcast::Sender<Arc<EventItem>>,
}

/// What the anchor watch knows of one anchor (times are the estimates', Unix seconds).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct AnchorSeen {
    /// The newest estimate that carried a range to it.
    heard_t: Option<f64>,
    /// Since when it has been expected without being heard (the first estimate within reach
    /// after it was last heard, or since the watch started).
    expected_since_t: Option<f64>,
    /// The newest estimate within reach.
    expected_t: Option<f64>,
    /// Reported down (and not up since).
    down: bool,
}

/// The down/up decision for every anchor, from the tags' latest estimates.
#[derive(Debug)]
pub struct AnchorWatch {
    down_after_s: f64,
    reach_m: f64,
    seen: HashMap<AnchorId, AnchorSeen>,
}

impl AnchorWatch {
    /// A watch that reports an anchor down after `down_after_s` of being expected (a tag
    /// within `reach_m`) without being heard.
    #[must_use]
    pub fn new(down_after_s: f64, reach_m: f64) -> Self {
        Self {
            down_after_s,
            reach_m,
            seen: HashMap::new(),
        }
    }

    /// One look: `anchors` (id and position) and every tag's latest estimate. Appends an
    /// `anchor_down` (at the time it had been expected `down_after_s` without a range) and
    /// an `anchor_up` (at the estimate that carried its range again, `duration_s` since the
    /// range before) to `out`, in anchor order. An anchor no longer in `anchors` is
    /// forgotten.
    pub fn observe<'a>(
        &mut self,
        anchors: &[(AnchorId, [f64; 3])],
        latest: impl IntoIterator<Item = &'a Estimate>,
        out: &mut Vec<Event>,
    ) {
        let mut heard: HashMap<&str, f64> = HashMap::new();
        let mut near: Vec<Option<f64>> = vec![None; anchors.len()];
        for e in latest {
            if e.status == Status::Lost {
                continue;
            }
            for r in &e.ranges {
                let t = heard.entry(r.anchor.as_str()).or_insert(e.t);
                *t = t.max(e.t);
            }
            for (i, (_, p)) in anchors.iter().enumerate() {
                let d2 = (e.x - p[0]).powi(2) + (e.y - p[1]).powi(2) + (e.z - p[2]).powi(2);
                if d2 <= self.reach_m * self.reach_m {
                    near[i] = Some(near[i].map_or(e.t, |t: f64| t.max(e.t)));
                }
            }
        }
        self.seen
            .retain(|id, _| anchors.iter().any(|(a, _)| a == id));
        let mut ids: Vec<usize> = (0..anchors.len()).collect();
        ids.sort_by(|&a, &b| anchors[a].0.cmp(&anchors[b].0));
        for i in ids {
            let id = &anchors[i].0;
            let s = self.seen.entry(id.clone()).or_default();
            let event = |t: f64, kind: EventKind, duration_s: Option<f64>| Event {
                t,
                kind,
                tag: None,
                zone: None,
                anchor: Some(id.clone()),
                gateway: None,
                x: Some(anchors[i].1[0]),
                y: Some(anchors[i].1[1]),
                z: Some(anchors[i].1[2]),
                duration_s,
            };
            if let Some(&h) = heard.get(id.as_str())
                && s.heard_t.is_none_or(|old| h > old)
            {
                if s.down {
                    out.push(event(h, EventKind::AnchorUp, s.heard_t.map(|old| h - old)));
                    s.down = false;
                }
                s.heard_t = Some(h);
                s.expected_since_t = None;
            }
            if let Some(t) = near[i] {
                // Expected from the first estimate within reach after the last range.
                let fresh = s.heard_t.is_none_or(|h| t > h);
                if fresh && s.expected_since_t.is_none() {
                    s.expected_since_t = Some(t);
                }
                s.expected_t = Some(s.expected_t.map_or(t, |e| e.max(t)));
            } else {
                // Expectation must be unbroken: no tag near at this look starts it afresh
                // (a tag that comes back an hour later has not been missing it for an hour).
                s.expected_since_t = None;
            }
            if !s.down
                && let (Some(since), Some(last)) = (s.expected_since_t, s.expected_t)
                && last - since >= self.down_after_s
            {
                out.push(event(
                    since + self.down_after_s,
                    EventKind::AnchorDown,
                    None,
                ));
                s.down = true;
            }
        }
    }
}

/// Polls the gateways' counters once a second (or a tenth of the threshold, if shorter) and
/// sends their down/up events to the store and to the events' subscribers, until `cancel`.
pub async fn run(sources: Sources, store: mpsc::Sender<WriteItem>, cancel: CancellationToken) {
    let Sources {
        gateways,
        gateway_down_after_s: down_after_s,
        latest,
        layout,
        anchor_down_after_s,
        anchor_reach_m,
        events,
    } = sources;
    let mut watch = GatewayWatch::new(down_after_s);
    let mut anchors_watch = AnchorWatch::new(anchor_down_after_s, anchor_reach_m);
    let period =
        Duration::from_secs_f64((down_after_s.min(anchor_down_after_s) / 10.0).clamp(0.05, 1.0));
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
        let anchors: Vec<(AnchorId, [f64; 3])> = {
            let layout = layout.borrow();
            (0..layout.anchor_count())
                .map(|i| {
                    let a = layout.anchor(i);
                    (a.id.clone(), a.position)
                })
                .collect()
        };
        let estimates = latest.all();
        anchors_watch.observe(&anchors, estimates.iter().map(|e| &**e), &mut out);
        for ev in out.drain(..) {
            tracing::info!(gateway = ?ev.gateway, anchor = ?ev.anchor, kind = %ev.kind, "equipment event");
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

    fn est(tag: &str, t: f64, xy: [f64; 2], heard: &[&str]) -> Estimate {
        use belfry_proto::api::{Fate, RangeReport};
        Estimate {
            ranges: heard
                .iter()
                .map(|a| RangeReport {
                    anchor: AnchorId::new(a).unwrap(),
                    measured_m: 3.0,
                    used_m: 3.0,
                    fate: Fate::Used,
                    nlos_probability: None,
                })
                .collect(),
            tag: belfry_proto::TagId::new(tag).unwrap(),
            t,
            x: xy[0],
            y: xy[1],
            z: 1.0,
            cov: [0.01, 0.0, 0.0, 0.01, 0.0, 0.01],
            velocity: None,
            status: Status::Ok,
            scale_factor: None,
            snapshot: false,
        }
    }

    /// Reach 10 m, threshold 30 s; A1 at the origin, A2 at (100, 0). A tag at (3, 0)
    /// hears A1 at t = 10, then not: A1 is expected from the first estimate without its range
    /// (11) and down at 11 + 30 = 41; A2, never near a tag, is never down; A1's range at t = 70 is its up with
    /// the 60 s since its last range. A tag that leaves and comes back restarts the wait.
    #[test]
    fn an_anchor_is_down_when_tags_near_it_stop_ranging_to_it() {
        let anchors = vec![
            (AnchorId::new("A1").unwrap(), [0.0, 0.0, 1.0]),
            (AnchorId::new("A2").unwrap(), [100.0, 0.0, 1.0]),
        ];
        let mut w = AnchorWatch::new(30.0, 10.0);
        let mut out = Vec::new();
        w.observe(&anchors, [&est("T1", 10.0, [3.0, 0.0], &["A1"])], &mut out);
        for t in [11.0, 20.0, 39.9] {
            w.observe(&anchors, [&est("T1", t, [3.0, 0.0], &[])], &mut out);
        }
        assert!(out.is_empty(), "{out:?}");
        w.observe(&anchors, [&est("T1", 41.0, [3.0, 0.0], &[])], &mut out);
        assert_eq!(out.len(), 1, "{out:?}");
        assert_eq!(out[0].kind, EventKind::AnchorDown);
        assert_eq!(out[0].anchor.as_ref().unwrap().as_str(), "A1");
        assert_eq!(out[0].t, 41.0);
        w.observe(&anchors, [&est("T1", 60.0, [3.0, 0.0], &[])], &mut out);
        assert_eq!(out.len(), 1, "down once");
        w.observe(&anchors, [&est("T1", 70.0, [3.0, 0.0], &["A1"])], &mut out);
        assert_eq!(out.len(), 2);
        assert_eq!(
            (out[1].kind, out[1].t, out[1].duration_s),
            (EventKind::AnchorUp, 70.0, Some(60.0))
        );
        // Away (no tag near A1 at this look), back 25 s later: 25 s of waiting, not 40.
        w.observe(&anchors, [&est("T1", 80.0, [50.0, 0.0], &[])], &mut out);
        w.observe(&anchors, [&est("T1", 90.0, [3.0, 0.0], &[])], &mut out);
        w.observe(&anchors, [&est("T1", 115.0, [3.0, 0.0], &[])], &mut out);
        assert_eq!(out.len(), 2, "{out:?}");
        w.observe(&anchors, [&est("T1", 120.0, [3.0, 0.0], &[])], &mut out);
        assert_eq!((out[2].kind, out[2].t), (EventKind::AnchorDown, 120.0));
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
