//! Tests of both ends: the uplink in virtual time over lossy links, outages and a full
//! buffer, against a server built from this crate's own [`ReceiveWindow`]; the window against
//! a set model.

use std::num::NonZeroU64;
use std::time::{Duration, Instant};

use belfry_proto::codec::{
    self, Ack, GatewayKey, MAX_IN_FLIGHT, RefusalReason, Refusals, decode_data, encode_ack,
};
use belfry_proto::{Body, Frame, GatewayId};
use proptest::prelude::*;

use crate::{ReceiveWindow, Uplink, UplinkConfig, Verdict};

const KEY: &str = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff";

fn key() -> GatewayKey {
    GatewayKey::from_hex(KEY).unwrap()
}

fn frame(i: u64) -> Frame {
    Frame {
        t: 1_700_000_000.0 + i as f64 * 0.001,
        tag: "T1".parse().unwrap(),
        gateway: None,
        body: Body::Range {
            anchor: "A1".parse().unwrap(),
            distance_m: (i % 1000) as f64 * 0.01,
        },
    }
}

fn uplink(config: UplinkConfig) -> Uplink {
    Uplink::new("G1".parse().unwrap(), 7, key(), config)
}

/// The server's side, built from the codec's own window: decodes, judges, acks.
struct Server {
    window: ReceiveWindow,
    frames: Vec<f64>,
}

impl Server {
    fn new() -> Self {
        Self {
            window: ReceiveWindow::new(),
            frames: Vec::new(),
        }
    }
    fn receive(&mut self, bytes: &[u8]) -> Vec<u8> {
        let d = decode_data(bytes, &key()).unwrap();
        let h = &d.header;
        if self.window.on_datagram(h.session, h.seq, h.floor) == Verdict::Accept {
            self.frames.extend(d.frames.iter().map(|f| f.t));
        }
        let ack: Ack = self.window.ack("G1".parse().unwrap()).unwrap();
        encode_ack(&ack, &key())
    }
}

fn drain(up: &mut Uplink, now: Instant) -> Vec<Vec<u8>> {
    let out = std::iter::from_fn(|| up.poll_transmit(now)).collect();
    // Every test checks the running totals on every step.
    assert_eq!(
        up.recount(),
        (up.closed_bytes, up.closed_frames, up.queued_frames)
    );
    out
}

#[test]
fn frames_wait_for_max_delay_or_a_full_datagram() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    up.push(&frame(0), t0).unwrap();
    assert!(up.poll_transmit(t0 + Duration::from_millis(9)).is_none());
    assert_eq!(up.next_deadline(), Some(t0 + Duration::from_millis(10)));
    let sent = drain(&mut up, t0 + Duration::from_millis(10));
    assert_eq!(sent.len(), 1);
    assert_eq!(decode_data(&sent[0], &key()).unwrap().frames.len(), 1);
    // A burst fills datagrams: 23 bytes per frame with these ids, 1,400 bytes at most.
    let mut up = uplink(UplinkConfig::default());
    for i in 0..200 {
        up.push(&frame(i), t0).unwrap();
    }
    let sent = drain(&mut up, t0);
    assert!(sent.len() >= 3, "full datagrams go at once");
    assert!(sent.iter().all(|d| d.len() <= codec::MAX_DATAGRAM_BYTES));
    let per = decode_data(&sent[0], &key()).unwrap().frames.len();
    // 1400 - (31 + 2 + 32) header, id and MAC = 1335 bytes; 1335 / 23 = 58.
    assert_eq!(per, 58);
}

#[test]
fn a_lossy_link_delivers_every_frame_exactly_once() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    let mut server = Server::new();
    let mut now = t0;
    let mut n = 0_u64;
    let mut drop_counter = 0_u32;
    for step in 0..4000 {
        now += Duration::from_millis(1);
        if step < 3000 {
            for _ in 0..5 {
                up.push(&frame(n), now).unwrap();
                n += 1;
            }
        }
        for d in drain(&mut up, now) {
            drop_counter += 1;
            // Every third datagram and every fifth ack is lost.
            if drop_counter.is_multiple_of(3) {
                continue;
            }
            let ack = server.receive(&d);
            if !drop_counter.is_multiple_of(5) {
                up.on_datagram(&ack, now + Duration::from_micros(200));
            }
        }
    }
    assert!(up.is_idle(), "{:?}", up.counters());
    assert_eq!(up.released_prefix(), n, "everything settled");
    let mut got = server.frames.clone();
    assert_eq!(got.len() as u64, n, "exactly once");
    got.sort_by(f64::total_cmp);
    got.dedup();
    assert_eq!(got.len() as u64, n);
    let c = up.counters();
    assert_eq!((c.frames_in, c.frames_acked, c.frames_dropped), (n, n, 0));
    assert!(c.datagrams_resent > 0);
}

#[test]
fn an_outage_is_bridged_and_the_first_ack_after_it_resets_the_backoff() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    let mut now = t0;
    let mut n = 0;
    // 5 s with the server gone: everything is buffered; in flight at most 65.
    for _ in 0..5000 {
        now += Duration::from_millis(1);
        for _ in 0..3 {
            up.push(&frame(n), now).unwrap();
            n += 1;
        }
        drain(&mut up, now);
    }
    assert!(up.counters().datagrams_sent <= MAX_IN_FLIGHT);
    assert_eq!(up.counters().frames_dropped, 0);
    // The server restarts with no state; the next resend reaches it.
    let mut server = Server::new();
    let mut steps = 0;
    while !up.is_idle() {
        now += Duration::from_millis(1);
        steps += 1;
        assert!(steps < 5000, "did not recover: {:?}", up.counters());
        for d in drain(&mut up, now) {
            let ack = server.receive(&d);
            up.on_datagram(&ack, now);
        }
    }
    assert_eq!(server.frames.len() as u64, n);
    // Recovery: at most one backed-off timer (1 s) and one base timeout, then the window
    // streams at the loop's pace.
    assert!(steps < 1400, "recovered after {steps} ms");
}

#[test]
fn after_an_outage_the_server_sees_the_oldest_data_first() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    let mut now = t0;
    let mut n = 0;
    // The server goes away while datagrams trickle out one every 30 ms, so the in-flight
    // ones have different timers (older ones backed off further).
    for _ in 0..2000 {
        now += Duration::from_millis(1);
        up.push(&frame(n), now).unwrap();
        n += 1;
        drain(&mut up, now);
    }
    let mut server = Server::new();
    let mut first_seqs = Vec::new();
    while !up.is_idle() {
        now += Duration::from_millis(1);
        assert!(now - t0 < Duration::from_secs(10));
        for d in drain(&mut up, now) {
            let h = decode_data(&d, &key()).unwrap().header;
            first_seqs.push(h.seq.get());
            let ack = server.receive(&d);
            up.on_datagram(&ack, now);
        }
    }
    // Every datagram the new server got arrived in sequence order.
    let mut sorted = first_seqs.clone();
    sorted.sort_unstable();
    sorted.dedup();
    assert_eq!(first_seqs, sorted);
    let mut got = server.frames.clone();
    let mut want = got.clone();
    want.sort_by(f64::total_cmp);
    assert_eq!(got.len() as u64, n);
    got.dedup();
    assert_eq!(got, want, "frames in time order");
}

#[test]
fn a_full_buffer_drops_the_oldest_and_the_server_skips_them() {
    let t0 = Instant::now();
    let config = UplinkConfig {
        buffer_bytes: 20 * codec::MAX_DATAGRAM_BYTES,
        ..UplinkConfig::default()
    };
    let mut up = uplink(config);
    let mut now = t0;
    let mut n = 0;
    for _ in 0..3000 {
        now += Duration::from_millis(1);
        up.push(&frame(n), now).unwrap();
        n += 1;
        drain(&mut up, now);
    }
    let c = up.counters();
    assert!(c.frames_dropped > 0);
    assert!(c.bytes_buffered as usize <= config.buffer_bytes);
    assert_eq!(c.frames_buffered + c.frames_dropped, n);
    let mut server = Server::new();
    for _ in 0..3000 {
        now += Duration::from_millis(1);
        for d in drain(&mut up, now) {
            let ack = server.receive(&d);
            up.on_datagram(&ack, now);
        }
        if up.is_idle() {
            break;
        }
    }
    assert!(up.is_idle());
    // What the server got is exactly the newest frames: the dropped ones were the oldest.
    let kept = server.frames.len() as u64;
    assert_eq!(kept + c.frames_dropped, n);
    let oldest_kept = server.frames.iter().copied().fold(f64::INFINITY, f64::min);
    assert_eq!(oldest_kept, frame(c.frames_dropped).t);
}

#[test]
fn foreign_and_forged_acks_are_ignored() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    up.push(&frame(0), t0).unwrap();
    up.flush();
    drain(&mut up, t0);
    let ack = Ack {
        gateway: "G1".parse().unwrap(),
        session: 6,
        cumulative: 1,
        selective: 0,
        refusals: None,
    };
    up.on_datagram(&encode_ack(&ack, &key()), t0);
    let other_key = GatewayKey::from_hex(&"ab".repeat(32)).unwrap();
    let ack7 = Ack { session: 7, ..ack };
    up.on_datagram(&encode_ack(&ack7, &other_key), t0);
    up.on_datagram(b"garbage", t0);
    assert_eq!(up.counters().bad_acks, 3);
    assert!(!up.is_idle());
    up.on_datagram(&encode_ack(&ack7, &key()), t0);
    assert!(up.is_idle());
}

#[test]
fn unsent_frames_and_the_open_datagram_are_reported() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    assert_eq!((up.open_len(), up.unsent_frames()), (None, 0));
    up.push(&frame(0), t0).unwrap();
    // Header 31 + "G1" 2 + one 23-byte frame + MAC 32.
    assert_eq!(up.open_len(), Some(31 + 2 + 23 + 32));
    assert_eq!(up.unsent_frames(), 1);
    for i in 1..100 {
        up.push(&frame(i), t0).unwrap();
    }
    // 58 frames fill a datagram: one sealed, 42 open.
    assert_eq!((up.queued_datagrams(), up.unsent_frames()), (1, 100));
    up.flush();
    assert_eq!(up.open_len(), None);
    let sent = drain(&mut up, t0);
    assert_eq!(sent.len(), 2);
    assert_eq!(up.unsent_frames(), 0);
    assert_eq!((up.queued_datagrams(), up.in_flight_datagrams()), (0, 2));
}

#[test]
fn the_released_prefix_follows_cumulative_acks_not_selective_ones() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    assert_eq!((up.pushed(), up.released_prefix()), (0, 0));
    // 58 frames fill a datagram: pushes 0..58, 58..116, 116..150 in three datagrams.
    for i in 0..150 {
        up.push(&frame(i), t0).unwrap();
    }
    up.flush();
    assert_eq!((up.pushed(), up.released_prefix()), (150, 0));
    let sent = drain(&mut up, t0);
    assert_eq!(sent.len(), 3);
    let ack = |cumulative, selective| {
        let a = Ack {
            gateway: "G1".parse().unwrap(),
            session: 7,
            cumulative,
            selective,
            refusals: None,
        };
        encode_ack(&a, &key())
    };
    // Datagram 3 alone (seq 3 = cumulative 0 + 2 + bit 1): nothing below it is settled.
    up.on_datagram(&ack(0, 0b10), t0);
    assert_eq!(up.released_prefix(), 0);
    // Datagram 1: the prefix moves to the first frame of datagram 2.
    up.on_datagram(&ack(1, 0b1), t0);
    assert_eq!(up.released_prefix(), 58);
    // Datagram 2: everything pushed is settled.
    up.on_datagram(&ack(3, 0), t0);
    assert_eq!(up.released_prefix(), 150);
    assert!(up.is_idle());
    // The open datagram holds the prefix at its first frame; queued ones the same.
    up.push(&frame(150), t0).unwrap();
    assert_eq!(up.released_prefix(), 150);
    // A refused frame is settled at once: with nothing else held the prefix passes it.
    let mut bad = frame(151);
    bad.body = Body::Range {
        anchor: "A1".parse().unwrap(),
        distance_m: f64::NAN,
    };
    assert!(up.push(&bad, t0).is_err());
    assert_eq!((up.pushed(), up.released_prefix()), (152, 150));
    up.flush();
    let sent = drain(&mut up, t0);
    assert_eq!(sent.len(), 1);
    up.on_datagram(&ack(4, 0), t0);
    assert_eq!(up.released_prefix(), 152);
    assert!(up.push(&bad, t0).is_err());
    assert_eq!(up.released_prefix(), 153);
}

#[test]
fn abandoned_datagrams_count_as_released() {
    let t0 = Instant::now();
    let config = UplinkConfig {
        buffer_bytes: 4 * codec::MAX_DATAGRAM_BYTES,
        ..UplinkConfig::default()
    };
    let mut up = uplink(config);
    for i in 0..58 * 10 {
        up.push(&frame(i), t0).unwrap();
    }
    let c = up.counters();
    assert!(c.frames_dropped > 0);
    // The oldest held frame comes right after the abandoned ones.
    assert_eq!(up.released_prefix(), c.frames_dropped);
    drain(&mut up, t0);
    assert_eq!(up.released_prefix(), c.frames_dropped);
}

/// The refusal count is the highest an ack of this session reported: a reordered older ack,
/// the short form sent beside every extended one, and another session's ack change nothing.
#[test]
fn the_highest_refusal_count_of_the_session_is_kept() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    for i in 0..3 {
        up.push(&frame(i), t0).unwrap();
        up.flush();
    }
    assert_eq!(drain(&mut up, t0).len(), 3);
    let ack = |session, cumulative, refused: Option<(u64, RefusalReason)>| {
        let a = Ack {
            gateway: "G1".parse().unwrap(),
            session,
            cumulative,
            selective: 0,
            refusals: refused.map(|(frames, r)| Refusals {
                frames,
                last: Some(r),
            }),
        };
        encode_ack(&a, &key())
    };
    let c = up.counters();
    assert_eq!((c.frames_refused, c.refused_reason), (0, None));
    up.on_datagram(&ack(7, 1, None), t0);
    assert_eq!(up.counters().frames_refused, 0);
    up.on_datagram(&ack(7, 2, Some((5, RefusalReason::TimeFuture))), t0);
    up.on_datagram(&ack(7, 2, None), t0);
    up.on_datagram(&ack(7, 1, Some((3, RefusalReason::TimePast))), t0);
    up.on_datagram(&ack(6, 3, Some((90, RefusalReason::BadFrame))), t0);
    let c = up.counters();
    assert_eq!(
        (c.frames_refused, c.refused_reason),
        (5, Some(RefusalReason::TimeFuture))
    );
    assert_eq!((c.acks, c.bad_acks), (4, 1));
    up.on_datagram(&ack(7, 3, Some((6, RefusalReason::TimePast))), t0);
    let c = up.counters();
    assert_eq!(
        (c.frames_refused, c.refused_reason),
        (6, Some(RefusalReason::TimePast))
    );
    assert!(up.is_idle());
}

/// The uplink against a server that refuses every frame of every second datagram: the
/// uplink's count is exactly what the server refused, and everything is still acknowledged.
#[test]
fn refused_frames_reported_by_the_window_reach_the_uplink() {
    let t0 = Instant::now();
    let mut up = uplink(UplinkConfig::default());
    let mut server = Server::new();
    let mut refused = 0;
    for i in 0..500 {
        up.push(&frame(i), t0).unwrap();
    }
    up.flush();
    let mut n = 0;
    for d in drain(&mut up, t0) {
        let h = decode_data(&d, &key()).unwrap();
        n += 1;
        let ack = server.receive(&d);
        if n % 2 == 0 {
            // Refused after the ack above was made: the next ack reports it.
            server
                .window
                .on_refused(h.frames.len() as u64, RefusalReason::TimeFuture);
            refused += h.frames.len() as u64;
        }
        up.on_datagram(&ack, t0);
    }
    assert!(refused > 0);
    // One more ack of what is known carries the final count.
    let last = server.window.ack("G1".parse().unwrap()).unwrap();
    up.on_datagram(&encode_ack(&last, &key()), t0);
    let c = up.counters();
    assert_eq!(c.frames_refused, refused);
    assert_eq!(c.frames_acked, 500);
    assert!(up.is_idle());
}

// ---------------------------------------------------------------------------------------------
// The receive window (moved from `belfry_proto::codec` with the window)

/// A session as a gateway picks it: its start time in Unix microseconds.
const SESSION: u64 = 1_700_000_000_000_000;

fn gw(s: &str) -> GatewayId {
    GatewayId::new(s).unwrap()
}

fn nz(n: u64) -> NonZeroU64 {
    NonZeroU64::new(n).unwrap()
}

#[test]
fn window_accepts_once_in_any_order() {
    let mut w = ReceiveWindow::new();
    assert_eq!(w.ack(gw("G1")), None);
    let one = nz(1);
    assert_eq!(w.on_datagram(SESSION, nz(1), one), Verdict::Accept);
    assert_eq!(w.on_datagram(SESSION, nz(3), one), Verdict::Accept);
    assert_eq!(w.on_datagram(SESSION, nz(3), one), Verdict::Duplicate);
    assert_eq!(w.on_datagram(SESSION, nz(1), one), Verdict::Duplicate);
    assert_eq!(w.cumulative(), 1);
    assert_eq!(w.ack(gw("G1")).unwrap().selective, 0b1);
    assert_eq!(w.on_datagram(SESSION, nz(2), one), Verdict::Accept);
    assert_eq!(w.cumulative(), 3);
    assert_eq!(w.on_datagram(SESSION, nz(69), one), Verdict::OutOfWindow);
    assert_eq!(w.on_datagram(SESSION, nz(68), one), Verdict::Accept);
    // The gateway gave up on 4..=9: the window moves past them.
    assert_eq!(w.on_datagram(SESSION, nz(11), nz(10)), Verdict::Accept);
    assert_eq!(w.cumulative(), 9);
    assert_eq!(w.ack(gw("G1")).unwrap().selective, 1 | 1 << 57);
    // A restart starts over; the old session is refused from then on.
    assert_eq!(w.on_datagram(SESSION + 1, nz(1), one), Verdict::Accept);
    assert_eq!(w.cumulative(), 1);
    assert_eq!(w.on_datagram(SESSION, nz(12), one), Verdict::StaleSession);
    // A server that starts late begins at the gateway's floor.
    let mut late = ReceiveWindow::new();
    assert_eq!(late.on_datagram(SESSION, nz(500), nz(490)), Verdict::Accept);
    assert_eq!(late.cumulative(), 489);
    assert_eq!(late.session(), Some(SESSION));
}

/// The refusal count belongs to the session: it adds up over accepted datagrams, starts over
/// with a new session, and survives serialisation (the server's checkpoint); a checkpoint
/// written before the count existed restores with 0.
#[test]
fn window_counts_refusals_per_session_across_a_checkpoint() {
    let mut w = ReceiveWindow::new();
    assert_eq!(w.on_datagram(SESSION, nz(1), nz(1)), Verdict::Accept);
    assert_eq!(w.ack(gw("G1")).unwrap().refusals, None, "the short form");
    w.on_refused(0, RefusalReason::BadFrame);
    assert_eq!(w.ack(gw("G1")).unwrap().refusals, None, "0 frames: nothing");
    w.on_refused(4, RefusalReason::TimeFuture);
    assert_eq!(w.on_datagram(SESSION, nz(2), nz(1)), Verdict::Accept);
    w.on_refused(2, RefusalReason::TimePast);
    let want = Some(Refusals {
        frames: 6,
        last: Some(RefusalReason::TimePast),
    });
    assert_eq!(w.ack(gw("G1")).unwrap().refusals, want);

    let saved = serde_json::to_string(&w).unwrap();
    let back: ReceiveWindow = serde_json::from_str(&saved).unwrap();
    assert_eq!(back, w);
    assert_eq!(back.ack(gw("G1")).unwrap().refusals, want);

    let old: ReceiveWindow =
        serde_json::from_str(r#"{"session":7,"cumulative":3,"selective":0}"#).unwrap();
    assert_eq!((old.session(), old.cumulative()), (Some(7), 3));
    assert_eq!(old.refusals().frames, 0);
    assert_eq!(old.ack(gw("G1")).unwrap().refusals, None);

    // The gateway restarted: a new session, nothing refused yet.
    assert_eq!(w.on_datagram(SESSION + 1, nz(1), nz(1)), Verdict::Accept);
    assert_eq!(w.refusals().frames, 0);
    assert_eq!(w.ack(gw("G1")).unwrap().refusals, None);
}

proptest! {
    #[test]
    fn window_matches_a_set_model(
        events in prop::collection::vec((1..150u64, 0..150u64), 1..300),
    ) {
        let mut w = ReceiveWindow::new();
        let mut done = std::collections::BTreeSet::new();
        let contiguous = |done: &std::collections::BTreeSet<u64>| {
            (1..).take_while(|s| done.contains(s)).last().unwrap_or(0)
        };
        for (seq, back) in events {
            // Floors mostly stay at 1 and sometimes jump, as when a gateway sheds data.
            let floor = if back < 140 { 1 } else { seq - back % seq };
            done.extend(1..floor);
            let cum = contiguous(&done);
            let want = if done.contains(&seq) {
                Verdict::Duplicate
            } else if seq > cum + MAX_IN_FLIGHT {
                Verdict::OutOfWindow
            } else {
                done.insert(seq);
                Verdict::Accept
            };
            prop_assert_eq!(w.on_datagram(SESSION, nz(seq), nz(floor)), want);
            let cum = contiguous(&done);
            prop_assert_eq!(w.cumulative(), cum);
            let ack = w.ack(gw("G1")).unwrap();
            for s in 1..cum + 80 {
                prop_assert_eq!(ack.covers(s), done.contains(&s), "seq {}", s);
            }
        }
    }
}
