//! The serial source: beacon hardware on a serial port (USB CDC, RS-232, RS-485 adapters).
//!
//! Owns the port. It reads whatever chunks the driver delivers, cuts them into lines and
//! parses them ([`super::LineIngest`]). A port that goes away (a USB re-plug: read errors or
//! end of file, or the device node vanishing) is closed and reopened with backoff (100 ms
//! doubling to 2 s); the time without a port is counted (`gap_ms`) and each successful
//! reopen (`reconnects`). Opening by a stable path (`/dev/serial/by-id/...`, a symlink that
//! udev re-points at the new device node) is what makes a re-plug transparent.
//!
//! Behind the crate's default feature `serial` (the only user of `tokio-serial`).

use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use belfry_proto::Frame;
use tokio::io::AsyncReadExt;
use tokio::sync::mpsc;
use tokio_serial::SerialPortBuilderExt;
use tokio_util::sync::CancellationToken;

use belfry_proto::time::now_unix_s;

use super::{LineIngest, forward};
use crate::parse::LineParser;
use crate::stats::{SourceCounters, Stats};

/// Where to read.
#[derive(Debug, Clone)]
pub struct SerialSettings {
    /// Device path.
    pub port: PathBuf,
    /// Baud rate.
    pub baud: u32,
}

const BACKOFF_MIN: Duration = Duration::from_millis(100);
const BACKOFF_MAX: Duration = Duration::from_secs(2);

/// Reads the port until `cancel` or until the uplink is gone.
pub async fn run(
    settings: SerialSettings,
    parser: Box<dyn LineParser>,
    stats: Arc<Stats>,
    tx: mpsc::Sender<Frame>,
    cancel: CancellationToken,
) {
    let origin = settings.port.display().to_string();
    let mut ingest = LineIngest::new(parser, stats.clone(), origin.clone());
    let mut backoff = BACKOFF_MIN;
    // When the port went away (None: it is open, or was never opened).
    let mut gone_since: Option<Instant> = None;
    let mut ever_opened = false;
    let mut buf = vec![0_u8; 4096];
    let mut frames = Vec::new();
    loop {
        let port = tokio_serial::new(origin.clone(), settings.baud).open_native_async();
        let mut port = match port {
            Ok(p) => p,
            Err(e) => {
                if backoff == BACKOFF_MIN {
                    tracing::warn!(port = %origin, error = %e, "cannot open the serial port; retrying");
                }
                tokio::select! {
                    () = cancel.cancelled() => return,
                    () = tokio::time::sleep(backoff) => {}
                }
                backoff = (backoff * 2).min(BACKOFF_MAX);
                continue;
            }
        };
        backoff = BACKOFF_MIN;
        SourceCounters::add(&stats.source.opens, 1);
        if let Some(since) = gone_since.take() {
            SourceCounters::add(&stats.source.gap_ms, since.elapsed().as_millis() as u64);
            SourceCounters::add(&stats.source.reconnects, 1);
            tracing::info!(port = %origin, gap_ms = since.elapsed().as_millis() as u64, "serial port back");
        } else if !ever_opened {
            tracing::info!(port = %origin, baud = settings.baud, "serial port open");
        }
        ever_opened = true;
        loop {
            let n = tokio::select! {
                () = cancel.cancelled() => return,
                r = port.read(&mut buf) => r,
            };
            match n {
                Ok(0) | Err(_) => {
                    // Gone (EOF, EIO after a hang-up, ENXIO after an unplug).
                    tracing::warn!(port = %origin, "serial port went away; reopening");
                    gone_since = Some(Instant::now());
                    ingest.reset();
                    break;
                }
                Ok(n) => {
                    ingest.feed(&buf[..n], now_unix_s(), &mut frames);
                    if !forward(&tx, &mut frames).await {
                        return;
                    }
                }
            }
        }
        drop(port);
        tokio::select! {
            () = cancel.cancelled() => return,
            () = tokio::time::sleep(BACKOFF_MIN) => {}
        }
    }
}
