//! The simulated source: a facility from a scenario file (`belfry_core::sim`), as hardware.
//!
//! Two uses of one simulator: [`write_files`] writes the frames (JSONL) and the ground truth
//! (CSV) as fast as it can (what `belfryd simulate` and `belfry-gateway simulate --out` do),
//! and [`stream`] paces the frames in real time, scaled by `speed` (or as fast as the uplink
//! takes them), into the uplink, optionally writing the truth as it goes. Output is
//! deterministic for a scenario and seed; streamed frames start at "now" unless the
//! scenario's own start time is kept.

use std::io::Write;
use std::sync::Arc;
use std::time::Duration;

use belfry_core::sim::{Simulator, TruthSample};
use belfry_proto::Frame;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;

use crate::stats::{SourceCounters, Stats};

/// Counts of one run.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct SimCounts {
    /// Frames produced.
    pub frames: u64,
    /// Truth samples produced.
    pub truth: u64,
}

/// The CSV header of truth files.
pub const TRUTH_HEADER: &str = "t,x,y,z,tag";

/// One CSV row. Numbers in Rust's shortest round-trip form (exact, deterministic); ids need
/// no quoting (`[A-Za-z0-9._:-]`).
///
/// # Errors
/// The writer fails.
pub fn write_truth(w: &mut impl Write, s: &TruthSample) -> std::io::Result<()> {
    let [x, y, z] = s.position;
    writeln!(w, "{},{x},{y},{z},{}", s.t, s.tag)
}

/// Runs the simulator to its end, writing frames (one JSON object per line) and truth
/// (CSV with [`TRUTH_HEADER`]).
///
/// # Errors
/// A writer fails; the error says which one.
pub fn write_files(
    sim: Simulator,
    frames_out: &mut impl Write,
    truth_out: &mut impl Write,
) -> Result<SimCounts, (&'static str, std::io::Error)> {
    writeln!(truth_out, "{TRUTH_HEADER}").map_err(|e| ("truth", e))?;
    let mut counts = SimCounts::default();
    for event in sim {
        match event {
            belfry_core::sim::Event::Frame(frame) => {
                // The same serialisation as `Frame::to_json`, without a String per frame.
                serde_json::to_writer(&mut *frames_out, &frame)
                    .map_err(std::io::Error::from)
                    .and_then(|()| frames_out.write_all(b"\n"))
                    .map_err(|e| ("frames", e))?;
                counts.frames += 1;
            }
            belfry_core::sim::Event::Truth(sample) => {
                write_truth(truth_out, &sample).map_err(|e| ("truth", e))?;
                counts.truth += 1;
            }
        }
    }
    Ok(counts)
}

/// Pacing of [`stream`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Pace {
    /// Simulated seconds per wall-clock second (1.0: real time).
    Speed(f64),
    /// As fast as the uplink takes the frames.
    Fast,
}

/// Length of a paced slice: frames wait at most this long past their `t` before they go.
const SLICE_S: f64 = 0.01;

/// Streams the simulator into the uplink until it ends, `cancel`, or the uplink is gone.
/// Truth samples go to `truth` (flushed after each slice) when given.
///
/// # Errors
/// Writing the truth fails.
pub async fn stream(
    mut sim: Simulator,
    pace: Pace,
    stats: Arc<Stats>,
    tx: mpsc::Sender<Frame>,
    mut truth: Option<Box<dyn Write + Send>>,
    cancel: CancellationToken,
) -> std::io::Result<SimCounts> {
    if let Some(w) = truth.as_mut() {
        writeln!(w, "{TRUTH_HEADER}")?;
    }
    sim.set_batch_s(SLICE_S);
    let t0 = sim.start_t();
    let wall0 = tokio::time::Instant::now();
    let mut counts = SimCounts::default();
    while let Some(batch) = sim.next_batch() {
        if let Pace::Speed(speed) = pace {
            let offset = (batch.until_t - t0).max(0.0) / speed;
            if offset.is_finite() {
                let at = wall0 + Duration::from_secs_f64(offset);
                tokio::select! {
                    () = cancel.cancelled() => return Ok(counts),
                    () = tokio::time::sleep_until(at) => {}
                }
            }
        }
        if let Some(w) = truth.as_mut() {
            for s in &batch.truth {
                write_truth(w, s)?;
            }
            w.flush()?;
        }
        counts.truth += batch.truth.len() as u64;
        for f in batch.frames {
            tokio::select! {
                () = cancel.cancelled() => return Ok(counts),
                r = tx.send(f) => if r.is_err() { return Ok(counts) },
            }
            counts.frames += 1;
            SourceCounters::add(&stats.source.frames, 1);
        }
    }
    Ok(counts)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn truth_rows_are_t_x_y_z_tag() {
        let mut out = Vec::new();
        let s = TruthSample {
            tag: "R1".parse().unwrap(),
            t: 1_767_225_600.25,
            position: [1.5, -2.0, 0.3],
        };
        write_truth(&mut out, &s).unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "1767225600.25,1.5,-2,0.3,R1\n"
        );
    }
}
