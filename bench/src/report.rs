//! The JSON report of a run: its field names are a contract (`scripts/bench-server.sh` and
//! `docs/performance.md` read them), so they stay as they are.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::Serialize;

/// What a run did and what the server sustained. Printed as JSON by [`run`](crate::run).
#[derive(Debug, Serialize)]
pub struct LoadReport {
    /// The facility file written (`--write-facility`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub facility_written: Option<PathBuf>,
    /// The load run; absent when only a facility file was written.
    #[serde(flatten)]
    pub run: Option<RunReport>,
}

/// The results of one load run.
#[derive(Debug, Serialize)]
pub struct RunReport {
    /// The load asked for.
    pub load: LoadSpec,
    /// What the uplink did.
    pub sender: SenderReport,
    /// Estimates the server should have produced: one per epoch sent.
    pub expected_estimates: u64,
    /// Per subscriber.
    pub subscribers: Vec<SubscriberReport>,
    /// Datagram that closes an epoch sent -> its estimate received on the WebSocket, over
    /// every subscriber: the server's delay (plus loopback and this client's reading).
    pub latency_ms: LatencyReport,
    /// The epoch's last frame sent -> its estimate received: adds the wait for the next epoch.
    pub epoch_latency_ms: LatencyReport,
    /// With --events: datagram that closes an epoch sent -> an event derived from its
    /// estimate received, over every subscriber (as `latency_ms`).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub event_latency_ms: Option<LatencyReport>,
    /// The server's `belfry_ack_latency_seconds` quantiles, scraped when the load ended,
    /// milliseconds (absent without --http). Its summary covers only the last seconds; the
    /// whole run's figure is `sender.ack_latency_ms`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_ack_latency_ms: Option<BTreeMap<String, f64>>,
    /// The server's counters, after minus before (absent without --http).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server: Option<ServerCounters>,
    /// The server process (with --server-pid).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub server_process: Option<ProcessReport>,
    /// This load generator's own CPU time over the run, seconds (it shares the machine).
    pub loadgen_cpu_s: Option<f64>,
    /// Wall time from the first frame to the end of settling, seconds.
    pub wall_s: f64,
    /// Whether every check of "without loss" passed (see `problems`).
    pub loss_free: bool,
    /// Every check that failed, in words.
    pub problems: Vec<String>,
}

/// The load asked for.
#[derive(Debug, Serialize)]
pub struct LoadSpec {
    /// Tags.
    pub tags: usize,
    /// Epochs per tag per second.
    pub rate_hz: f64,
    /// Ranges per epoch.
    pub anchors: usize,
    /// Seconds of load.
    pub duration_s: f64,
    /// Gateways.
    pub gateways: usize,
    /// WebSocket subscribers.
    pub subscribers: usize,
    /// Frames per second asked for: tags * rate * anchors.
    pub frames_per_s: f64,
    /// Positions per second asked for: tags * rate (without the burst).
    pub positions_per_s: f64,
    /// Tags added during the burst (0: no burst).
    pub burst_tags: usize,
    /// Seconds of burst from the start.
    pub burst_s: f64,
}

/// What the uplink did, summed over gateways.
#[derive(Debug, Default, Serialize)]
pub struct SenderReport {
    /// Epochs generated.
    pub epochs: u64,
    /// Frames generated.
    pub frames_generated: u64,
    /// Frames sent (first transmissions).
    pub frames_sent: u64,
    /// Frames sent per second of load.
    pub frames_per_s: f64,
    /// Datagrams sent (first transmissions).
    pub datagrams_sent: u64,
    /// Datagrams acknowledged.
    pub datagrams_acked: u64,
    /// Retransmissions.
    pub datagrams_resent: u64,
    /// Datagrams still unacknowledged (in flight or queued) when the uplink gave up.
    pub unacked_at_end: u64,
    /// Frames abandoned: dropped by the uplink's bounded buffer (the oldest first, when the
    /// in-flight window stayed full too long), or never sent when the uplink gave up.
    pub frames_abandoned: u64,
    /// Slices in which the in-flight window (`MAX_IN_FLIGHT`) held a datagram back.
    pub window_full_slices: u64,
    /// Most datagrams waiting for the window at once.
    pub max_queued_datagrams: u64,
    /// Ack latency as the gateways see it: a datagram's first transmission -> the first ack
    /// covering it, over every datagram of the run (resends included in the wait).
    pub ack_latency_ms: LatencyReport,
    /// Latest the sending loop woke after its slice was due, ms (pacing quality).
    pub max_slice_lag_ms: f64,
    /// From the last epoch generated until everything was acknowledged (or the drain
    /// timeout), seconds: how far behind the server was when the load ended.
    pub drain_s: f64,
    /// Acks that did not decode or were not for us.
    pub bad_acks: u64,
}

/// One subscriber's view of the stream.
#[derive(Debug, Default, Clone, Serialize)]
pub struct SubscriberReport {
    /// Text messages received.
    pub messages: u64,
    /// Of which estimates of this run's tags.
    pub estimates: u64,
    /// Notices (messages with a `type`, such as `lagged`).
    pub notices: u64,
    /// Events (`{"type":"event"}`; only with --events), of which the timed ones are in
    /// `event_latency_ms`.
    pub events: u64,
    /// Messages the server reported dropped for this subscriber (`lagged`).
    pub lagged_dropped: u64,
    /// Estimates closed by the server's silence timer rather than a later epoch (each tag's
    /// last epoch at the end of the run; more means a tag went silent mid-run).
    pub closed_by_timer: u64,
    /// Estimates whose epoch could not be matched (unknown tag or time, or too late).
    pub unmatched: u64,
    /// Payload bytes received.
    pub bytes: u64,
    /// Why the subscriber stopped early.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// Latency percentiles, milliseconds (`hdrhistogram` bucket upper edges at three significant
/// digits: within 0.1 % of the sample; mean, max and the share over 10 ms are exact).
#[derive(Debug, Default, Serialize)]
pub struct LatencyReport {
    /// Samples.
    pub count: u64,
    /// Mean.
    pub mean: f64,
    /// Median.
    pub p50: f64,
    /// 90th percentile.
    pub p90: f64,
    /// 99th percentile.
    pub p99: f64,
    /// 99.9th percentile.
    pub p999: f64,
    /// Largest sample (exact).
    pub max: f64,
    /// Share of the samples at or above 10 ms (exact: a bucket boundary).
    pub share_over_10ms: f64,
}

/// The server's counters over the run (after minus before).
#[derive(Debug, Default, Serialize)]
pub struct ServerCounters {
    /// `belfry_datagrams_received_total`.
    pub datagrams_received: u64,
    /// `belfry_datagrams_dropped_total` by reason (`duplicate` is a resend, not a loss).
    pub datagrams_dropped: BTreeMap<String, u64>,
    /// `belfry_frames_received_total`.
    pub frames_received: u64,
    /// `belfry_frames_dropped_total` by reason.
    pub frames_dropped: BTreeMap<String, u64>,
    /// `belfry_estimates_total`.
    pub estimates: u64,
    /// `belfry_store_rows_written_total{table="positions"}`.
    pub store_rows_written: u64,
    /// `belfry_store_dropped_total` + `belfry_store_rows_dropped_total`.
    pub store_dropped: u64,
    /// `belfry_ws_dropped_total`.
    pub ws_dropped: u64,
    /// `belfry_backpressure_seconds_total`: how long ingest waited for a full queue (the
    /// server stopped acknowledging meanwhile).
    pub backpressure_s: f64,
    /// Every other `belfry_*_total` series that changed.
    pub other: BTreeMap<String, u64>,
    /// Summaries and gauges after the run (store batch sizes and times, queue depths).
    pub after: BTreeMap<String, f64>,
}

/// The server process over the run, from `/proc`.
#[derive(Debug, Default, Serialize)]
pub struct ProcessReport {
    /// The process id.
    pub pid: u32,
    /// CPU time (user + system) from the first frame to the end of settling, seconds.
    pub cpu_s: f64,
    /// `cpu_s` over the wall time: cores used on average.
    pub cores: f64,
    /// Cores used on average while the uplink was sending (before settling).
    pub load_cores: f64,
    /// CPU per 1,000 positions (estimates the server counted), milliseconds.
    pub cpu_ms_per_1000_positions: Option<f64>,
    /// Largest resident set sampled during the run (every 200 ms), MB.
    pub rss_max_mb: f64,
    /// The kernel's high-water mark of the resident set (`VmHWM`, whole lifetime), MB.
    pub rss_hwm_mb: f64,
}
