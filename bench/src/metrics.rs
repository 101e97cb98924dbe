//! The server's `/metrics`, scraped before and after a run: the Prometheus text format parsed
//! into series -> value, and the counters' deltas that judge "without loss".
//!
//! HTTP is `reqwest`. The parser is ours, small on purpose: the report keys its maps by the
//! series exactly as the server wrote it (`belfry_store_batch_rows{quantile="0.5"}`), which the
//! Prometheus parser crates (`prometheus-parse` keeps labels in a `HashMap` and folds
//! summaries into one value) do not give back.

use std::collections::BTreeMap;
use std::net::SocketAddr;

use anyhow::Context;

use crate::IO_TIMEOUT;
use crate::report::ServerCounters;

/// Scrapes one server's `/metrics`.
#[derive(Debug, Clone)]
pub(crate) struct Scraper {
    client: reqwest::Client,
    url: String,
}

impl Scraper {
    /// A scraper of `http://HTTP_ADDR/metrics`.
    ///
    /// # Errors
    /// The HTTP client cannot be built.
    pub(crate) fn new(http: SocketAddr) -> anyhow::Result<Self> {
        let client = reqwest::Client::builder()
            .timeout(IO_TIMEOUT)
            // Loopback only: an `HTTP_PROXY` in the environment must not reroute it.
            .no_proxy()
            .build()
            .context("HTTP client")?;
        Ok(Self {
            client,
            url: format!("http://{http}/metrics"),
        })
    }

    /// Every series and its value now.
    ///
    /// # Errors
    /// The request fails, times out, or its status is not 2xx.
    pub(crate) async fn scrape(&self) -> anyhow::Result<BTreeMap<String, f64>> {
        let text = self
            .client
            .get(&self.url)
            .send()
            .await
            .and_then(reqwest::Response::error_for_status)
            .with_context(|| format!("GET {}", self.url))?
            .text()
            .await
            .with_context(|| format!("GET {}: the body", self.url))?;
        Ok(parse_metrics(&text))
    }
}

/// Prometheus text format (0.0.4) -> series (the name with its label set, verbatim) -> value.
///
/// Comments (`# HELP`, `# TYPE`) and blank lines are skipped, so is a line that does not
/// parse; a timestamp after the value is ignored. Label values may contain spaces, braces and
/// escaped quotes: the series ends at the first whitespace outside the braces.
pub(crate) fn parse_metrics(text: &str) -> BTreeMap<String, f64> {
    text.lines().filter_map(parse_line).collect()
}

fn parse_line(line: &str) -> Option<(String, f64)> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return None;
    }
    let end = series_end(line)?;
    let (series, rest) = line.split_at(end);
    // `Inf`, `+Inf`, `-Inf` and `NaN` are what Rust's parser reads too.
    let value = rest.split_whitespace().next()?.parse().ok()?;
    Some((series.to_owned(), value))
}

/// The byte length of the series at the start of `line`: the name, and the label set if one
/// follows (up to its closing brace, skipping quoted values).
fn series_end(line: &str) -> Option<usize> {
    let b = line.as_bytes();
    let name = b
        .iter()
        .position(|&c| c == b'{' || c.is_ascii_whitespace())
        .unwrap_or(b.len());
    if name == 0 {
        return None;
    }
    if b.get(name) != Some(&b'{') {
        return Some(name);
    }
    let (mut quoted, mut escaped) = (false, false);
    for (i, &c) in b.iter().enumerate().skip(name + 1) {
        if quoted {
            if escaped {
                escaped = false;
            } else if c == b'\\' {
                escaped = true;
            } else if c == b'"' {
                quoted = false;
            }
        } else if c == b'"' {
            quoted = true;
        } else if c == b'}' {
            return Some(i + 1);
        }
    }
    None
}

/// The value of the `reason` label of a series.
fn reason_label(series: &str) -> String {
    series
        .split_once("reason=\"")
        .and_then(|(_, r)| r.split_once('"'))
        .map_or_else(|| "unlabelled".to_owned(), |(r, _)| r.to_owned())
}

pub(crate) fn counter_deltas(
    before: &BTreeMap<String, f64>,
    after: &BTreeMap<String, f64>,
) -> ServerCounters {
    let mut c = ServerCounters::default();
    for (series, &v) in after {
        let name = series.split('{').next().unwrap_or(series);
        if !name.starts_with("belfry_") {
            continue;
        }
        if !name.ends_with("_total") {
            c.after.insert(series.clone(), v);
            continue;
        }
        let df = (v - before.get(series).copied().unwrap_or(0.0)).max(0.0);
        let d = df.round() as u64;
        match name {
            "belfry_backpressure_seconds_total" => c.backpressure_s += df,
            "belfry_datagrams_received_total" => c.datagrams_received += d,
            "belfry_frames_received_total" => c.frames_received += d,
            "belfry_estimates_total" => c.estimates += d,
            "belfry_ws_dropped_total" => c.ws_dropped += d,
            "belfry_store_dropped_total" | "belfry_store_rows_dropped_total" => {
                c.store_dropped += d;
            }
            "belfry_store_rows_written_total" if series.contains("table=\"positions\"") => {
                c.store_rows_written += d;
            }
            "belfry_datagrams_dropped_total" if d > 0 => {
                *c.datagrams_dropped.entry(reason_label(series)).or_default() += d;
            }
            "belfry_frames_dropped_total" if d > 0 => {
                *c.frames_dropped.entry(reason_label(series)).or_default() += d;
            }
            _ if d > 0 => {
                c.other.insert(series.clone(), d);
            }
            _ => {}
        }
    }
    c
}
