//! The load generator's unit tests, and one run of the whole tool against a real server in
//! this process.

use std::net::SocketAddr;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use belfry_core::config::Facility;
use belfry_proto::codec::{DatagramBuilder, GatewayKey, decode_data};
use belfry_proto::{Body, Frame, GatewayId};
use clap::Parser;

use crate::latency::Latency;
use crate::metrics::{counter_deltas, parse_metrics};
use crate::schedule::{RING, Shared};
use crate::sender::{Gateway, SenderArgs, range_frame_len, uplink_config};
use crate::subscriber::{lagged, tag_and_t};
use crate::world::{TAG_SPEED_MPS, World, gateway_ids};
use crate::{DEFAULT_KEY_HEX, LoadgenArgs, run, validate};

#[derive(Parser, Debug)]
struct Cli {
    #[command(flatten)]
    args: LoadgenArgs,
}

fn args(extra: &[&str]) -> LoadgenArgs {
    let mut argv = vec!["loadgen"];
    argv.extend_from_slice(extra);
    Cli::parse_from(argv).args
}

#[test]
fn the_written_facility_validates_and_matches_the_ranges() {
    let a = args(&["--anchors", "5", "--tags", "3", "--gateways", "2"]);
    let world = World::new(&a).unwrap();
    let ids = gateway_ids(&a).unwrap();
    let f = Facility::from_toml(&world.facility_toml(&a, &ids).unwrap()).unwrap();
    assert_eq!(f.anchors.len(), 5);
    assert_eq!(f.gateways.len(), 2);
    assert_eq!(f.gateways[1].id.as_str(), "G1-2");
    assert_eq!(f.tracking.reorder_window_s, 0.0);
    assert_eq!(
        f.auth.unwrap().read_tokens,
        vec!["belfry-loadgen".to_owned()]
    );
    for (cfg, (id, p)) in f.anchors.iter().zip(&world.anchors) {
        assert_eq!(&cfg.id, id);
        assert_eq!(cfg.position, *p);
    }
    // Tags stay inside the square and move at walking pace.
    for i in 0..3 {
        let d0 = world.distance_m(i, 0.0, 0);
        let d1 = world.distance_m(i, 0.1, 0);
        assert!(d0 > 2.0 && d0 < 30.0 * 2f64.sqrt() + 1.0, "{d0}");
        assert!((d1 - d0).abs() <= TAG_SPEED_MPS * 0.1 + 1e-9);
    }
}

/// `--zones 100` writes a 10 x 10 grid that tiles the square exactly (the server's own
/// parser accepts it); 0 writes none.
#[test]
fn the_zone_grid_tiles_the_square() {
    let a = args(&["--tags", "3", "--zones", "100", "--size-m", "30"]);
    let world = World::new(&a).unwrap();
    let ids = gateway_ids(&a).unwrap();
    let f = Facility::from_toml(&world.facility_toml(&a, &ids).unwrap()).unwrap();
    assert_eq!(f.zones.len(), 100);
    let area: f64 = f
        .zones
        .iter()
        .map(|z| belfry_proto::api::polygon_signed_area_m2(&z.polygon).abs())
        .sum();
    assert!((area - 900.0).abs() < 1e-9, "{area}");
    assert_eq!(f.zones[11].polygon[0], [3.0, 3.0]);
    let none = args(&["--tags", "3"]);
    let f = Facility::from_toml(&world.facility_toml(&none, &ids).unwrap()).unwrap();
    assert!(f.zones.is_empty());
}

#[test]
fn epochs_never_straddle_two_datagrams() {
    let a = args(&["--tags", "10"]);
    let world = World::new(&a).unwrap();
    let key = GatewayKey::from_hex(DEFAULT_KEY_HEX).unwrap();
    // The discard port: nothing answers, which is all this test needs.
    let server: SocketAddr = "127.0.0.1:9".parse().unwrap();
    let config = uplink_config(&SenderArgs::from(&a), &world, 1);
    let epoch = |k: u64| -> Vec<Frame> {
        (0..4)
            .map(|j| Frame {
                t: 1.0 + k as f64,
                tag: world.tags[0].clone(),
                gateway: None,
                body: Body::Range {
                    anchor: world.anchors[j].0.clone(),
                    distance_m: 1.0,
                },
            })
            .collect()
    };
    let t0 = Instant::now();
    let mut u = Gateway::new(GatewayId::new("G1").unwrap(), key.clone(), server, config).unwrap();
    for k in 0..40u64 {
        let frames = epoch(k);
        let mut b = DatagramBuilder::new(GatewayId::new("G1").unwrap(), 1);
        let empty = b.encoded_len();
        b.try_push(&frames[0]).unwrap();
        assert_eq!(b.encoded_len() - empty, range_frame_len(&frames[0]));
        u.push_epoch(&frames, 0, k, t0).unwrap();
    }
    u.up.flush();
    let sent: Vec<Vec<u8>> = std::iter::from_fn(|| u.up.poll_transmit(t0)).collect();
    assert!(sent.len() >= 3);
    let mut seen = 0;
    for d in &sent {
        let frames = decode_data(d, &key).unwrap().frames;
        assert_eq!(frames.len() % 4, 0, "whole epochs only");
        for e in frames.chunks(4) {
            assert!(
                e.iter().all(|f| f.t == e[0].t),
                "one epoch per group of four"
            );
        }
        seen += frames.len();
    }
    assert_eq!(seen, 40 * 4);

    // Through the socket: every epoch's send time is recorded once its datagram is out.
    let shared = Shared::new(1, 10.0, 0.0);
    let mut u = Gateway::new(GatewayId::new("G1").unwrap(), key, server, config).unwrap();
    for k in 0..40u64 {
        u.push_epoch(&epoch(k), 0, k, t0).unwrap();
    }
    assert_eq!(u.pending_epochs(), 40);
    u.up.flush();
    u.transmit(&shared, Instant::now());
    assert_eq!(u.pending_epochs(), 0);
    assert_eq!(u.up.unsent_frames(), 0);
    for k in 40 - RING as u64..40 {
        assert!(shared.sent_us(0, k).is_some(), "epoch {k}");
    }
}

#[test]
fn schedule_times_map_back_to_their_epochs() {
    let s = Shared::new(5_000, 10.0, 0.0);
    assert_eq!(s.closing_offset, 1);
    for (i, k) in [(0usize, 0u64), (4_999, 0), (1_234, 77), (17, 20_000_000)] {
        let t = s.t0_unix + s.epoch_offset_s(i, k);
        assert_eq!(s.epoch_of(i, t), Some(k), "tag {i} epoch {k}");
        s.record(i, k, 123_456);
        assert_eq!(s.sent_us(i, k), Some(123_456));
        assert_eq!(
            s.sent_us(i, k + RING as u64),
            None,
            "another epoch, same slot"
        );
    }
    assert_eq!(s.epoch_of(3, s.t0_unix + 0.05), None, "between two epochs");
    let tag = format!("T{:05}", 42);
    assert_eq!(s.tag_index(tag.as_bytes()), Some(42));
    assert_eq!(s.tag_index(b"T5000"), None);
    assert_eq!(s.tag_index(b"T99999"), None);
    assert_eq!(s.tag_index(b"X00001"), None);
    // A 0.2 s reorder window at 10 Hz: epoch k is closed by epoch k + 3.
    assert_eq!(Shared::new(1, 10.0, 0.2).closing_offset, 3);
    assert_eq!(Shared::new(1, 10.0, 0.15).closing_offset, 3);
}

#[test]
fn estimates_are_read_without_a_json_parser() {
    let msg = br#"{"tag":"T00042","t":1700000000.125,"x":1.0,"y":2.0,"z":1.0,"cov":[1,0,0,1,0,1]}"#;
    let (tag, t) = tag_and_t(msg).unwrap();
    assert_eq!(tag, b"T00042");
    assert_eq!(t, 1_700_000_000.125);
    assert_eq!(tag_and_t(b"{\"tag\":\"T1\"}"), None);
    assert_eq!(tag_and_t(b"garbage"), None);
    assert_eq!(lagged(br#"{"type":"lagged","dropped":17}"#), Some(17));
    assert_eq!(lagged(br#"{"type":"lagged","dropped": 5 }"#), Some(5));
    assert_eq!(lagged(msg), None);
    // An event's keys come sorted (`t` before `tag`): read with a parser.
    let ev = br#"{"kind":"enter","t":1700000000.5,"tag":"T00042","type":"event","zone":"Z1-2"}"#;
    assert_eq!(
        crate::subscriber::event_tag_and_t(ev),
        Some(("T00042".to_owned(), 1_700_000_000.5))
    );
    assert_eq!(
        crate::subscriber::event_tag_and_t(br#"{"kind":"gateway_down","t":1.0,"type":"event"}"#),
        None
    );
}

#[test]
fn latency_quantiles_are_within_a_tenth_of_a_percent() {
    let mut h = Latency::new();
    for us in 1..=1_000 {
        h.add(us);
    }
    let r = h.report();
    assert_eq!(r.count, 1_000);
    // Below 2,048 µs three significant digits are exact to the microsecond.
    assert_eq!(r.p50, 0.5);
    assert_eq!(r.p90, 0.9);
    assert_eq!(r.max, 1.0);
    assert_eq!(r.mean, 0.5005);
    let mut g = Latency::new();
    g.add(25_500);
    g.add(2_000_000);
    h.merge(&g);
    // The largest sample is exact, whatever its bucket.
    assert_eq!(h.quantile_ms(1.0), 2_000.0);
    // The 1,001st of 1,002 samples: the upper edge of 25.5 ms's bucket, within 0.1 %.
    let p = h.quantile_ms(0.999);
    assert!((25.5..=25.5 * 1.001).contains(&p), "{p}");
    let r = h.report();
    assert_eq!(r.share_over_10ms, 2.0 / 1_002.0);
    assert_eq!(r.mean, (500_500.0 + 25_500.0 + 2_000_000.0) / 1_002.0 / 1e3);
    assert_eq!(Latency::new().report().p99, 0.0);
}

#[test]
fn metrics_text_and_counter_deltas() {
    let before = parse_metrics(
        "# TYPE belfry_frames_received_total counter\nbelfry_frames_received_total 10\n",
    );
    let after = parse_metrics(
        "belfry_frames_received_total 110\n\
         belfry_frames_dropped_total{reason=\"late\"} 3\n\
         belfry_datagrams_dropped_total{reason=\"duplicate\"} 2\n\
         belfry_store_rows_written_total{table=\"positions\"} 25\n\
         belfry_store_rows_written_total{table=\"frames\"} 99\n\
         belfry_estimates_total 25\n\
         belfry_store_batch_rows{quantile=\"0.5\"} 12.5\n",
    );
    let c = counter_deltas(&before, &after);
    assert_eq!(c.frames_received, 100);
    assert_eq!(c.frames_dropped.get("late"), Some(&3));
    assert_eq!(c.datagrams_dropped.get("duplicate"), Some(&2));
    assert_eq!(c.store_rows_written, 25);
    assert_eq!(c.estimates, 25);
    assert_eq!(
        c.after.get("belfry_store_batch_rows{quantile=\"0.5\"}"),
        Some(&12.5)
    );
    // Label values with spaces, braces and escaped quotes; timestamps; special values.
    let m = parse_metrics(
        "x_total{path=\"/a b}\",q=\"say \\\"hi\\\"\"} 7 1700000000000\n\
         up +Inf\n  \n#comment 1\nbroken{a=\"1\" 2\nnovalue\n",
    );
    assert_eq!(
        m.get("x_total{path=\"/a b}\",q=\"say \\\"hi\\\"\"}"),
        Some(&7.0)
    );
    assert_eq!(m.get("up"), Some(&f64::INFINITY));
    assert_eq!(m.len(), 2, "{m:?}");
}

#[test]
fn arguments_are_bounded() {
    assert!(validate(&args(&["--duration", "601"])).is_err());
    assert!(validate(&args(&["--anchors", "2"])).is_err());
    assert!(validate(&args(&["--rate-hz", "0"])).is_err());
    assert!(
        validate(&args(&["--subscribers", "2"])).is_err(),
        "needs --http"
    );
    assert!(validate(&args(&[])).is_ok());
}

/// A `belfryd serve` in this process (on a thread), stopped by the returned closure. One at a
/// time: the metrics recorder the runs read their counters from is process-wide.
fn in_process_server(extra: &[&str]) -> (String, String, impl FnOnce()) {
    static ONE_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let guard = ONE_AT_A_TIME
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    let dir = std::env::temp_dir().join(format!(
        "belfry-loadgen-test-{}-{}",
        std::process::id(),
        SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos())
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let db = dir.join("t.db").display().to_string();
    let mut fa = vec!["--db", &db];
    fa.extend_from_slice(extra);
    let facility_args = args(&fa);
    let world = World::new(&facility_args).unwrap();
    let ids = gateway_ids(&facility_args).unwrap();
    let facility =
        Facility::from_toml(&world.facility_toml(&facility_args, &ids).unwrap()).unwrap();

    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = std::thread::spawn(move || {
        let rt = tokio::runtime::Runtime::new().unwrap();
        rt.block_on(async move {
            let opts = belfry_server::app::ServeOptions {
                workers: 2,
                ..Default::default()
            };
            let app = belfry_server::app::App::build(facility, opts)
                .await
                .unwrap();
            addr_tx
                .send((app.http_addr().unwrap(), app.udp_addr().unwrap()))
                .unwrap();
            app.run_until_stopped(async {
                let _ = stop_rx.await;
            })
            .await
            .unwrap();
        });
    });
    let (http, udp) = addr_rx.recv_timeout(Duration::from_secs(20)).unwrap();
    let stop = move || {
        let _ = stop_tx.send(());
        server.join().unwrap();
        let _ = std::fs::remove_dir_all(&dir);
        drop(guard);
    };
    (http.to_string(), udp.to_string(), stop)
}

/// The whole tool against a real server in this process: every epoch is acknowledged,
/// counted, and streamed to every subscriber. (The store's row count is not asserted:
/// the metrics recorder is process-wide and other tests may write rows meanwhile.)
#[test]
fn a_short_run_against_a_real_server_loses_nothing() {
    let (http, udp, stop) = in_process_server(&[]);
    let a = args(&[
        "--server",
        &udp,
        "--http",
        &http,
        "--tags",
        "20",
        "--rate-hz",
        "10",
        "--duration",
        "1",
        "--subscribers",
        "2",
        "--settle-s",
        "10",
    ]);
    let report = run(&a).unwrap();
    stop();

    let r = report.run.unwrap();
    assert_eq!(
        r.sender.epochs,
        20 * 10 + 1,
        "1 s at 10 Hz, both ends included"
    );
    assert_eq!(r.sender.frames_sent, r.sender.epochs * 4);
    assert_eq!(r.sender.datagrams_acked, r.sender.datagrams_sent);
    assert_eq!(r.sender.unacked_at_end, 0);
    let s = r.server.unwrap();
    assert_eq!(s.frames_received, r.sender.frames_sent);
    assert!(s.frames_dropped.is_empty(), "{:?}", s.frames_dropped);
    assert_eq!(s.estimates, r.expected_estimates);
    for sub in &r.subscribers {
        assert_eq!(sub.estimates, r.expected_estimates, "{sub:?}");
        assert_eq!(sub.unmatched, 0);
        // Each tag's last epoch is closed by the server's silence timer.
        assert_eq!(sub.closed_by_timer, 20);
    }
    assert_eq!(r.latency_ms.count, 2 * (r.expected_estimates - 20));
    assert!(
        r.epoch_latency_ms.p50 >= 90.0,
        "the next epoch is 100 ms later"
    );
}

/// A burst adds tags for its first seconds only: the epochs sent are counted by hand from the
/// schedule (tag i of M at (k + i/M)/R), and the burst tags' last epochs are closed too.
#[test]
fn a_burst_sends_its_extra_tags_only_during_the_burst() {
    let (http, udp, stop) = in_process_server(&["--burst-tags", "10", "--burst-s", "0.5"]);
    let a = args(&[
        "--server",
        &udp,
        "--http",
        &http,
        "--tags",
        "10",
        "--burst-tags",
        "10",
        "--burst-s",
        "0.5",
        "--rate-hz",
        "10",
        "--duration",
        "1",
        "--subscribers",
        "1",
        "--settle-s",
        "10",
    ]);
    let report = run(&a).unwrap();
    stop();
    let r = report.run.unwrap();
    // Steady tags 0..10 at (k + i/20)/10 <= 1 s: tag 0 has k = 0..=10 (11), tags 1..9 k = 0..=9
    // (10 each): 101. Burst tags 10..20 at (k + 0.5..0.95)/10 <= 0.5 s: k = 0..=4 (5 each): 50.
    assert_eq!(r.sender.epochs, 101 + 50);
    assert_eq!(r.expected_estimates, 151);
    let s = r.server.unwrap();
    assert_eq!(s.estimates, 151);
    assert_eq!(r.subscribers[0].estimates, 151);
    assert!(r.loss_free, "{:?}", r.problems);
    assert_eq!(r.load.burst_tags, 10);
    assert!(
        r.server_ack_latency_ms
            .is_some_and(|q| q.contains_key("p99"))
    );
    // Every datagram sent was acknowledged, and each has its latency.
    assert_eq!(r.sender.ack_latency_ms.count, r.sender.datagrams_sent);
    assert!(r.sender.ack_latency_ms.p50 > 0.0);
}

#[test]
fn burst_arguments_are_bounded() {
    assert!(
        validate(&args(&["--burst-tags", "10"])).is_err(),
        "needs --burst-s"
    );
    assert!(
        validate(&args(&["--burst-s", "1"])).is_err(),
        "needs --burst-tags"
    );
    assert!(
        validate(&args(&["--burst-tags", "1", "--burst-s", "11"])).is_err(),
        "longer than --duration"
    );
    assert!(validate(&args(&["--burst-tags", "1", "--burst-s", "5"])).is_ok());
}

#[test]
fn ack_latency_quantiles_are_read_from_the_summary() {
    let m = parse_metrics(
        "belfry_ack_latency_seconds{quantile=\"0.5\"} 0.002\n\
         belfry_ack_latency_seconds{quantile=\"0.99\"} 0.0125\n\
         belfry_ack_latency_seconds{quantile=\"0.999\"} 0.02\n\
         belfry_ack_latency_seconds{quantile=\"1\"} 0.04\n\
         belfry_ack_latency_seconds_sum 1.5\n",
    );
    let q = crate::drive::ack_quantiles_ms(&m);
    assert_eq!(q.len(), 4, "{q:?}");
    assert!((q["p50"] - 2.0).abs() < 1e-9);
    assert!((q["p99"] - 12.5).abs() < 1e-9);
    assert!((q["p99.9"] - 20.0).abs() < 1e-9);
    assert!((q["max"] - 40.0).abs() < 1e-9);
}
