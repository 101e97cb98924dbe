//! The replay source: a recorded JSONL file streamed into a live server.
//!
//! Owns the file. Frames keep their order and their spacing in time, scaled by `speed`
//! (`fast`: as fast as the uplink takes them). Times are shifted so the first frame is now,
//! unless `keep_time` (a server's trackers judge frames by `t`: an hour-old recording would
//! otherwise be a tag lost an hour ago) or `end_now` (the last frame is now: a first pass
//! over the file finds it; faster than real time the frames then stay in the server's past,
//! which accepts an hour of it, rather than run more than 60 s into its future). Bad lines are counted, logged with their line
//! number and skipped, as on a serial port.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use belfry_proto::Frame;
use tokio::io::AsyncReadExt;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use belfry_proto::time::now_unix_s;

use super::{LineIngest, forward};
use crate::parse::JsonLines;
use crate::stats::Stats;

/// How to replay.
#[derive(Debug, Clone)]
pub struct ReplaySettings {
    /// The recording.
    pub input: PathBuf,
    /// Time scale: 2.0 plays twice as fast. Ignored with `fast`.
    pub speed: f64,
    /// No pacing.
    pub fast: bool,
    /// Keep the recorded `t` instead of shifting the first frame to now.
    pub keep_time: bool,
    /// Shift so that the *last* frame is now (a backfill): replayed faster than real time,
    /// frames then stay in the server's past instead of running into its future.
    pub end_now: bool,
}

/// The latest `t` of the valid frames in the file (a first pass for `end_now`).
async fn last_t(path: &std::path::Path) -> std::io::Result<Option<f64>> {
    let mut file = tokio::fs::File::open(path).await?;
    let mut splitter = crate::parse::LineSplitter::new();
    let mut buf = vec![0_u8; 1 << 16];
    let mut best: Option<f64> = None;
    loop {
        let n = file.read(&mut buf).await?;
        let chunk: &[u8] = if n == 0 { b"\n" } else { &buf[..n] };
        splitter.feed(chunk, |line| {
            if let crate::parse::Line::Complete(l) = line
                && let Ok(text) = std::str::from_utf8(l)
                && let Ok(f) = Frame::from_json(text.trim())
            {
                best = Some(best.map_or(f.t, |b: f64| b.max(f.t)));
            }
        });
        if n == 0 {
            return Ok(best);
        }
    }
}

/// Streams the file, then returns (dropping the sender tells the uplink to drain).
///
/// # Errors
/// The file cannot be opened or read.
pub async fn run(
    settings: ReplaySettings,
    stats: Arc<Stats>,
    tx: mpsc::Sender<Frame>,
    cancel: CancellationToken,
) -> std::io::Result<()> {
    let end_shift = if settings.end_now && !settings.keep_time {
        last_t(&settings.input).await?.map(|t| now_unix_s() - t)
    } else {
        None
    };
    let mut file = tokio::fs::File::open(&settings.input).await?;
    let mut ingest = LineIngest::new(
        Box::new(JsonLines),
        stats,
        settings.input.display().to_string(),
    );
    let mut buf = vec![0_u8; 1 << 16];
    let mut frames = Vec::new();
    // (first recorded t, wall clock at the first frame): the pacing and shifting origin.
    let mut origin: Option<(f64, tokio::time::Instant, f64)> = None;
    loop {
        let n = tokio::select! {
            () = cancel.cancelled() => return Ok(()),
            r = file.read(&mut buf) => r?,
        };
        if n == 0 {
            ingest.feed(b"\n", now_unix_s(), &mut frames);
        } else {
            ingest.feed(&buf[..n], now_unix_s(), &mut frames);
        }
        for mut f in std::mem::take(&mut frames) {
            let (t0, wall0, now0) =
                *origin.get_or_insert_with(|| (f.t, tokio::time::Instant::now(), now_unix_s()));
            let offset = f.t - t0;
            if !settings.fast && offset > 0.0 {
                let at = wall0 + Duration::from_secs_f64(offset / settings.speed);
                tokio::select! {
                    () = cancel.cancelled() => return Ok(()),
                    () = tokio::time::sleep_until(at) => {}
                }
            }
            if let Some(shift) = end_shift {
                f.t += shift;
            } else if !settings.keep_time {
                f.t = now0 + offset;
            }
            let mut one = vec![f];
            if !forward(&tx, &mut one).await {
                return Ok(());
            }
        }
        if n == 0 {
            return Ok(());
        }
    }
}
