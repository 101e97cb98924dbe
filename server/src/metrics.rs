//! Every metric the server emits, in one place: its name (one constant each, used by every
//! emitter), its kind and its help text, and [`describe`], which registers the help texts with
//! the recorder so that `/metrics` carries a `# HELP` line for each.
//!
//! `docs/operations.md` documents the same list in its metrics table; a test checks that the
//! two agree, and that every metric here is emitted somewhere in the server and every emitter
//! uses a constant from here.

/// The label that says why something was dropped (`belfry_*_dropped_total{reason}`).
pub const REASON: &str = "reason";
/// The label that names the table written (`belfry_store_rows_written_total{table}`).
pub const TABLE: &str = "table";
/// The label that names a webhook (`[[webhooks]] id`).
pub const WEBHOOK: &str = "webhook";
/// The label that says how an attempt ended (`belfry_webhook_deliveries_total{result}`).
pub const RESULT: &str = "result";

/// UDP datagrams read from the ingest socket.
pub const DATAGRAMS_RECEIVED_TOTAL: &str = "belfry_datagrams_received_total";
/// Datagrams dropped, by `reason` (`crate::ingest::DropReason::label`).
pub const DATAGRAMS_DROPPED_TOTAL: &str = "belfry_datagrams_dropped_total";
/// Frames accepted by ingest.
pub const FRAMES_RECEIVED_TOTAL: &str = "belfry_frames_received_total";
/// Frames dropped by ingest or the pipeline, by `reason`.
pub const FRAMES_DROPPED_TOTAL: &str = "belfry_frames_dropped_total";
/// Frames the trackers took in.
pub const FRAMES_TRACKED_TOTAL: &str = "belfry_frames_tracked_total";
/// Filter epochs run.
pub const EPOCHS_TOTAL: &str = "belfry_epochs_total";
/// Estimates published.
pub const ESTIMATES_TOTAL: &str = "belfry_estimates_total";
/// Ranges replaced by NLOS handling.
pub const RANGES_REPLACED_TOTAL: &str = "belfry_ranges_replaced_total";
/// Ranges gated out by NLOS handling.
pub const RANGES_GATED_TOTAL: &str = "belfry_ranges_gated_total";
/// Tracks re-acquired from a snapshot fix.
pub const REACQUISITIONS_TOTAL: &str = "belfry_reacquisitions_total";
/// Estimates withheld because a tag's filter diverged (the tag then starts afresh).
pub const ESTIMATES_DIVERGED_TOTAL: &str = "belfry_estimates_diverged_total";
/// Rows committed, by `table`.
pub const STORE_ROWS_WRITTEN_TOTAL: &str = "belfry_store_rows_written_total";
/// Rows that cannot be keyed (a non-finite `t`) and were not stored.
pub const STORE_ROWS_REJECTED_TOTAL: &str = "belfry_store_rows_rejected_total";
/// Rows given up after the last write attempt failed.
pub const STORE_ROWS_DROPPED_TOTAL: &str = "belfry_store_rows_dropped_total";
/// Rows deleted by retention.
pub const STORE_ROWS_DELETED_TOTAL: &str = "belfry_store_rows_deleted_total";
/// Rows per committed batch.
pub const STORE_BATCH_ROWS: &str = "belfry_store_batch_rows";
/// Time to commit a batch, seconds.
pub const STORE_BATCH_SECONDS: &str = "belfry_store_batch_seconds";
/// Failed write attempts.
pub const STORE_ERRORS_TOTAL: &str = "belfry_store_errors_total";
/// 1 while the last write succeeded, 0 after a failed one.
pub const STORE_HEALTHY: &str = "belfry_store_healthy";
/// WebSocket stream connections accepted.
pub const WS_CONNECTIONS_TOTAL: &str = "belfry_ws_connections_total";
/// HTTP connections closed at once because `server.max_http_connections` were open.
pub const HTTP_CONNECTIONS_REFUSED_TOTAL: &str = "belfry_http_connections_refused_total";
/// HTTP connections closed at once because their client address had
/// `server.max_http_connections_per_client` open.
pub const HTTP_PER_CLIENT_REFUSED: &str = "belfry_http_client_connections_refused_total";
/// Events the zone engines derived (enter, exit, dwell, lost, found).
pub const EVENTS_TOTAL: &str = "belfry_events_total";
/// Messages handed to the MQTT client (`[mqtt]`).
pub const MQTT_PUBLISHED_TOTAL: &str = "belfry_mqtt_published_total";
/// Messages not published, by reason (`buffer_full`: the broker away past `mqtt.buffer`;
/// `lagged`: the publisher fell behind the stream).
pub const MQTT_DROPPED_TOTAL: &str = "belfry_mqtt_dropped_total";
/// 1 while the MQTT broker is connected.
pub const MQTT_CONNECTED: &str = "belfry_mqtt_connected";
/// Webhook deliveries, by `webhook` and `result` (`ok`: a POST answered 2xx, the event
/// delivered; `error`: a POST without an answer or with another status, the event retried;
/// `skipped`: a stored row that does not decode, never sent).
pub const WEBHOOK_DELIVERIES_TOTAL: &str = "belfry_webhook_deliveries_total";
/// Stored events a webhook has still to send, by `webhook`.
pub const WEBHOOK_BACKLOG: &str = "belfry_webhook_backlog";
/// Seconds from an event's time to its delivery (the 2xx), by `webhook`.
pub const WEBHOOK_LAG_SECONDS: &str = "belfry_webhook_lag_seconds";
/// WebSocket stream subscribers now.
pub const WS_SUBSCRIBERS: &str = "belfry_ws_subscribers";
/// Stream messages a slow subscriber missed.
pub const WS_DROPPED_TOTAL: &str = "belfry_ws_dropped_total";
/// WebSocket streams closed by a timeout (`kind`: `pong`, no answer to the pings; `write`, a
/// client that stopped reading).
pub const WS_TIMEOUTS_TOTAL: &str = "belfry_ws_timeouts_total";
/// HTTP requests not answered within `server.request_timeout_s` (answered 503).
pub const HTTP_REQUEST_TIMEOUTS_TOTAL: &str = "belfry_http_request_timeouts_total";
/// Frame batches waiting for the pipeline workers.
pub const PIPELINE_QUEUE_BATCHES: &str = "belfry_pipeline_queue_batches";
/// Time from a datagram's arrival to its ack leaving (after the journal sync), seconds.
pub const ACK_LATENCY_SECONDS: &str = "belfry_ack_latency_seconds";
/// Bytes written to the frame journal.
pub const JOURNAL_BYTES_WRITTEN_TOTAL: &str = "belfry_journal_bytes_written_total";
/// Journal syncs (group commits).
pub const JOURNAL_SYNCS_TOTAL: &str = "belfry_journal_syncs_total";
/// Failed journal writes or syncs (each retried until it succeeds).
pub const JOURNAL_ERRORS_TOTAL: &str = "belfry_journal_errors_total";
/// Seconds ingest waited because the pipeline, the store or the journal was full.
pub const BACKPRESSURE_SECONDS_TOTAL: &str = "belfry_backpressure_seconds_total";
/// Items waiting in the store queue.
pub const STORE_QUEUE_ITEMS: &str = "belfry_store_queue_items";
/// Length of the last spell of backpressure, from its first wait to an empty backlog, seconds.
pub const CATCHUP_SECONDS: &str = "belfry_catchup_seconds";
/// Checkpoints of tracker state and receive windows committed.
pub const CHECKPOINTS_TOTAL: &str = "belfry_checkpoints_total";
/// Datagrams re-processed from the journal at start.
pub const JOURNAL_REPLAYED_TOTAL: &str = "belfry_journal_replayed_total";

/// What kind of metric a name is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Kind {
    /// Only goes up.
    Counter,
    /// Set to a value.
    Gauge,
    /// A distribution of observations.
    Histogram,
}

/// One metric: its name, kind and help text.
#[derive(Debug, Clone, Copy)]
pub struct Metric {
    /// The name, one of the constants of this module.
    pub name: &'static str,
    /// Its kind.
    pub kind: Kind,
    /// The help text of its `# HELP` line.
    pub help: &'static str,
}

const fn counter(name: &'static str, help: &'static str) -> Metric {
    Metric {
        name,
        kind: Kind::Counter,
        help,
    }
}

const fn gauge(name: &'static str, help: &'static str) -> Metric {
    Metric {
        name,
        kind: Kind::Gauge,
        help,
    }
}

const fn histogram(name: &'static str, help: &'static str) -> Metric {
    Metric {
        name,
        kind: Kind::Histogram,
        help,
    }
}

/// Every metric the server emits.
pub const ALL: &[Metric] = &[
    counter(DATAGRAMS_RECEIVED_TOTAL, "UDP datagrams read."),
    counter(
        DATAGRAMS_DROPPED_TOTAL,
        "UDP datagrams dropped, by reason (decoding, authentication, sequence).",
    ),
    counter(FRAMES_RECEIVED_TOTAL, "Frames accepted by ingest."),
    counter(
        FRAMES_DROPPED_TOTAL,
        "Frames dropped by ingest or the pipeline, by reason.",
    ),
    counter(FRAMES_TRACKED_TOTAL, "Frames the trackers took in."),
    counter(EPOCHS_TOTAL, "Filter epochs run."),
    counter(ESTIMATES_TOTAL, "Position estimates published."),
    counter(RANGES_REPLACED_TOTAL, "Ranges replaced by NLOS handling."),
    counter(RANGES_GATED_TOTAL, "Ranges gated out by NLOS handling."),
    counter(
        REACQUISITIONS_TOTAL,
        "Tracks re-acquired from a snapshot fix.",
    ),
    counter(
        ESTIMATES_DIVERGED_TOTAL,
        "Estimates withheld because a tag's filter diverged; the tag starts afresh.",
    ),
    counter(STORE_ROWS_WRITTEN_TOTAL, "Rows committed, by table."),
    counter(
        STORE_ROWS_REJECTED_TOTAL,
        "Rows not stored because their time is not finite.",
    ),
    counter(
        STORE_ROWS_DROPPED_TOTAL,
        "Rows given up after the last write attempt failed.",
    ),
    counter(STORE_ROWS_DELETED_TOTAL, "Rows deleted by retention."),
    histogram(STORE_BATCH_ROWS, "Rows per committed write batch."),
    histogram(
        STORE_BATCH_SECONDS,
        "Time to commit a write batch, seconds.",
    ),
    counter(STORE_ERRORS_TOTAL, "Failed store write attempts."),
    gauge(
        STORE_HEALTHY,
        "1 while the last store write succeeded, 0 after a failed one.",
    ),
    counter(
        WS_CONNECTIONS_TOTAL,
        "WebSocket stream connections accepted.",
    ),
    gauge(WS_SUBSCRIBERS, "WebSocket stream subscribers now."),
    counter(
        HTTP_CONNECTIONS_REFUSED_TOTAL,
        "HTTP connections closed at once: server.max_http_connections were open.",
    ),
    counter(
        HTTP_PER_CLIENT_REFUSED,
        "HTTP connections closed at once: their client address had server.max_http_connections_per_client open.",
    ),
    counter(
        EVENTS_TOTAL,
        "Events the zone engines derived (enter, exit, dwell, lost, found).",
    ),
    counter(
        MQTT_PUBLISHED_TOTAL,
        "Messages handed to the MQTT client ([mqtt]).",
    ),
    counter(
        MQTT_DROPPED_TOTAL,
        "MQTT messages not published, by reason: buffer_full (the broker away past mqtt.buffer), lagged (the publisher behind the stream).",
    ),
    gauge(MQTT_CONNECTED, "1 while the MQTT broker is connected."),
    counter(
        WEBHOOK_DELIVERIES_TOTAL,
        "Webhook attempts, by webhook and result: ok (a POST answered 2xx), error (a failed POST, retried), skipped (a stored row that does not decode, never sent).",
    ),
    gauge(
        WEBHOOK_BACKLOG,
        "Stored events a webhook has still to send, by webhook.",
    ),
    histogram(
        WEBHOOK_LAG_SECONDS,
        "Seconds from an event's time to its delivery to a webhook, by webhook.",
    ),
    counter(
        WS_DROPPED_TOTAL,
        "Stream messages slow WebSocket subscribers missed.",
    ),
    counter(
        WS_TIMEOUTS_TOTAL,
        "WebSocket streams closed by a timeout (kind: pong, write).",
    ),
    counter(
        HTTP_REQUEST_TIMEOUTS_TOTAL,
        "HTTP requests not answered within server.request_timeout_s (503).",
    ),
    gauge(
        PIPELINE_QUEUE_BATCHES,
        "Frame batches waiting for the pipeline workers.",
    ),
    histogram(
        ACK_LATENCY_SECONDS,
        "Time from a datagram's arrival to its ack, after the journal sync, seconds.",
    ),
    counter(
        JOURNAL_BYTES_WRITTEN_TOTAL,
        "Bytes written to the frame journal.",
    ),
    counter(JOURNAL_SYNCS_TOTAL, "Frame journal syncs (group commits)."),
    counter(
        JOURNAL_ERRORS_TOTAL,
        "Failed frame journal writes or syncs (retried until they succeed).",
    ),
    counter(
        BACKPRESSURE_SECONDS_TOTAL,
        "Seconds ingest waited for the pipeline, the store or the journal.",
    ),
    gauge(STORE_QUEUE_ITEMS, "Items waiting in the store queue."),
    gauge(
        CATCHUP_SECONDS,
        "Length of the last backpressure spell, until the backlog was empty, seconds.",
    ),
    counter(
        CHECKPOINTS_TOTAL,
        "Checkpoints of tracker state and receive windows committed.",
    ),
    counter(
        JOURNAL_REPLAYED_TOTAL,
        "Datagrams re-processed from the frame journal at start.",
    ),
];

/// Registers the help text of every metric with the installed recorder; call it once, after
/// the recorder is installed (descriptions given to no recorder are lost).
pub fn describe() {
    for m in ALL {
        match m.kind {
            Kind::Counter => ::metrics::describe_counter!(m.name, m.help),
            Kind::Gauge => ::metrics::describe_gauge!(m.name, m.help),
            Kind::Histogram => ::metrics::describe_histogram!(m.name, m.help),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeSet;
    use std::path::{Path, PathBuf};

    use super::*;

    fn names() -> BTreeSet<&'static str> {
        ALL.iter().map(|m| m.name).collect()
    }

    /// The `belfry_*` metric names written in backticks in `text` (`belfry_x_total` and
    /// `belfry_x_total{reason="y"}` alike; not crate paths such as `belfry_proto::api`).
    fn backticked_metrics(text: &str) -> BTreeSet<String> {
        text.split('`')
            .skip(1)
            .step_by(2)
            .filter(|code| code.starts_with("belfry_"))
            .filter_map(|code| {
                let end = code
                    .find(|c: char| !(c.is_ascii_alphanumeric() || c == '_'))
                    .unwrap_or(code.len());
                let (name, rest) = code.split_at(end);
                (rest.is_empty() || rest.starts_with('{')).then(|| name.to_owned())
            })
            .collect()
    }

    fn manifest_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR"))
    }

    fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                rust_files(&path, out);
            } else if path.extension().is_some_and(|e| e == "rs") {
                out.push(path);
            }
        }
    }

    /// Every source file of the server but this one, with its text.
    fn emitter_sources() -> Vec<(PathBuf, String)> {
        let mut files = Vec::new();
        rust_files(&manifest_dir().join("src"), &mut files);
        files
            .into_iter()
            .filter(|p| !p.ends_with("src/metrics.rs"))
            .map(|p| {
                let text = std::fs::read_to_string(&p).unwrap();
                (p, text)
            })
            .collect()
    }

    #[test]
    fn names_are_unique_and_follow_the_prometheus_conventions() {
        assert_eq!(names().len(), ALL.len(), "a name is listed twice");
        for m in ALL {
            assert!(m.name.starts_with("belfry_"), "{}", m.name);
            assert_eq!(
                m.kind == Kind::Counter,
                m.name.ends_with("_total"),
                "{}: counters and only counters end in _total",
                m.name
            );
            assert!(!m.help.is_empty(), "{}", m.name);
        }
    }

    /// The table in `docs/operations.md` lists exactly the metrics of [`ALL`], and no doc
    /// names a metric the server does not have.
    #[test]
    fn the_operations_docs_list_exactly_these_metrics() {
        let doc = std::fs::read_to_string(manifest_dir().join("../docs/operations.md")).unwrap();
        let table: String = doc
            .split("## Health and metrics")
            .nth(1)
            .expect("the metrics section")
            .lines()
            .skip_while(|l| !l.starts_with("| metric"))
            .take_while(|l| l.starts_with('|'))
            .filter_map(|l| l.split('|').nth(1))
            .collect::<Vec<_>>()
            .join(" ");
        let documented = backticked_metrics(&table);
        let ours: BTreeSet<String> = names().into_iter().map(str::to_owned).collect();
        assert_eq!(
            documented.difference(&ours).collect::<Vec<_>>(),
            Vec::<&String>::new(),
            "documented in docs/operations.md but not in metrics::ALL"
        );
        assert_eq!(
            ours.difference(&documented).collect::<Vec<_>>(),
            Vec::<&String>::new(),
            "in metrics::ALL but missing from the table of docs/operations.md"
        );

        for entry in std::fs::read_dir(manifest_dir().join("../docs")).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "md") {
                let text = std::fs::read_to_string(&path).unwrap();
                for name in backticked_metrics(&text) {
                    assert!(ours.contains(&name), "{}: `{name}`", path.display());
                }
            }
        }
    }

    /// Every constant of this module is in [`ALL`] and used by an emitter, and no emitter
    /// spells a name out: what is described is what is emitted.
    #[test]
    fn every_metric_is_emitted_through_its_constant() {
        let ours = names();
        let sources = emitter_sources();
        let mut constants = 0;
        for line in include_str!("metrics.rs").lines() {
            let Some(rest) = line.strip_prefix("pub const ") else {
                continue;
            };
            let Some((ident, value)) = rest.split_once(": &str = \"") else {
                continue;
            };
            let value = value.trim_end_matches("\";");
            if !value.starts_with("belfry_") {
                continue; // a label name
            }
            constants += 1;
            assert!(ours.contains(value), "{ident} is not in ALL");
            let used = sources.iter().any(|(_, text)| {
                text.match_indices(ident).any(|(i, _)| {
                    let before = text[..i].chars().next_back();
                    let after = text[i + ident.len()..].chars().next();
                    let word = |c: Option<char>| c.is_some_and(|c| c.is_alphanumeric() || c == '_');
                    !word(before) && !word(after)
                })
            });
            assert!(used, "{ident} ({value}) is emitted by nothing");
        }
        assert_eq!(constants, ALL.len());

        for (path, text) in &sources {
            for mac in ["counter!(", "gauge!(", "histogram!("] {
                for (i, _) in text.match_indices(mac) {
                    let arg = text[i + mac.len()..].trim_start();
                    assert!(
                        !arg.starts_with('"'),
                        "{}: a metric name spelled out instead of a crate::metrics constant: {}",
                        path.display(),
                        &arg[..arg.len().min(60)]
                    );
                }
            }
        }
    }

    /// With the Prometheus recorder, every metric gets its `# HELP` line and its type.
    #[test]
    fn describe_gives_every_metric_its_help_and_type() {
        let recorder = metrics_exporter_prometheus::PrometheusBuilder::new().build_recorder();
        let handle = recorder.handle();
        ::metrics::with_local_recorder(&recorder, || {
            describe();
            for m in ALL {
                match m.kind {
                    Kind::Counter => ::metrics::counter!(m.name).increment(1),
                    Kind::Gauge => ::metrics::gauge!(m.name).set(1.0),
                    Kind::Histogram => ::metrics::histogram!(m.name).record(1.0),
                }
            }
        });
        let text = handle.render();
        for m in ALL {
            assert!(
                text.contains(&format!("# HELP {} {}\n", m.name, m.help)),
                "{}: {text}",
                m.name
            );
            let kind = match m.kind {
                Kind::Counter => "counter",
                Kind::Gauge => "gauge",
                Kind::Histogram => "summary",
            };
            assert!(
                text.contains(&format!("# TYPE {} {kind}\n", m.name)),
                "{}: {text}",
                m.name
            );
        }
    }
}
