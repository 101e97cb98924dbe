//! `belfryd replay`: runs recorded frames through the same tracker code as the server.
//!
//! Reads a facility file and a JSONL file of frames, writes one JSON object per estimate to
//! stdout, and with `--truth` prints an accuracy summary (per tag, against a CSV with columns
//! `t,x,y,z` and optionally `tag`) to stderr: the error statistics, and the consistency of
//! the reported covariance (mean x-y NEES, share of estimates whose truth lies in the 95 %
//! ellipse), from the same `belfry_core::accuracy::Tally` the accuracy table uses. Bad lines are counted, the first few reported on
//! stderr, and skipped: a recording with a corrupt line still replays.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, bail};
use belfry_core::Vector3;
use belfry_core::accuracy::{AccuracySummary, Tally, TruthTrack};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_proto::api::Estimate;
use belfry_proto::frame::FrameReader;

/// How many bad lines are reported individually before only counting.
const REPORTED_BAD_LINES: usize = 10;

/// `belfryd replay` arguments.
#[derive(clap::Args, Debug)]
pub struct ReplayArgs {
    /// Facility file (anchors and tracking settings).
    #[arg(long)]
    pub config: PathBuf,
    /// Frames, one JSON object per line ("-" for standard input).
    #[arg(long, required_unless_present = "db", conflicts_with = "db")]
    pub input: Option<PathBuf>,
    /// Re-process frames stored by a server with `storage.store_frames = true`.
    #[arg(long)]
    pub db: Option<PathBuf>,
    /// With --db: from this time (inclusive): Unix seconds, RFC 3339, a date, `now`,
    /// `today`, `yesterday` or a span before now (`-2h`).
    #[arg(long, requires = "db", value_name = "TIME", allow_hyphen_values = true, value_parser = parse_time)]
    pub from: Option<f64>,
    /// With --db: to this time (inclusive), in the forms of --from.
    #[arg(long, requires = "db", value_name = "TIME", allow_hyphen_values = true, value_parser = parse_time)]
    pub to: Option<f64>,
    /// Ground truth CSV (`t,x,y,z[,tag]`): print an accuracy summary to stderr.
    #[arg(long)]
    pub truth: Option<PathBuf>,
    /// Write the accuracy summary as JSON to this file as well: per tag the error fields
    /// (`n`, `mean_m`, `rmse_m`, `p95_m`, `max_m`) and `consistency` (`n`, `mean_nees`,
    /// `coverage_95_pct`, `not_positive_definite`).
    #[arg(long, requires = "truth")]
    pub summary_json: Option<PathBuf>,
    /// Do not write estimates (only the summary): for benchmarks of the tracker alone.
    #[arg(long)]
    pub quiet: bool,
}

/// A time flag in the forms of `belfry_proto::time::When`, resolved against the clock now.
fn parse_time(text: &str) -> Result<f64, String> {
    belfry_proto::time::When::parse(text)
        .map(|w| w.resolve(belfry_proto::time::now_unix_s()))
        .map_err(|e| e.to_string())
}

/// What a replay did.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct ReplayCounts {
    /// Frames parsed.
    pub frames: u64,
    /// Lines that were not valid frames.
    pub bad_lines: u64,
    /// Estimates written.
    pub estimates: u64,
}

/// Runs the replay, writing estimates to `out` and the report to `report`.
///
/// # Errors
/// Unreadable files, an invalid facility file, an unreadable truth file, or a write error.
pub fn run(
    args: &ReplayArgs,
    out: impl Write,
    mut report: impl Write,
) -> anyhow::Result<ReplayCounts> {
    let facility = super::load_facility(&args.config)?;
    let layout = Arc::new(Layout::new(&facility));
    let source: Box<dyn Iterator<Item = Result<belfry_proto::Frame, belfry_proto::FrameError>>> =
        match (&args.input, &args.db) {
            (_, Some(db)) => Box::new(DbFrames::open(db, args.from, args.to)?),
            (Some(p), None) if p.as_os_str() == "-" => Box::new(FrameReader::new(
                BufReader::with_capacity(1 << 20, std::io::stdin().lock()),
            )),
            (Some(p), None) => {
                let f = File::open(p).with_context(|| format!("cannot open {}", p.display()))?;
                Box::new(FrameReader::new(BufReader::with_capacity(1 << 20, f)))
            }
            (None, None) => bail!("give --input FILE or --db FILE"),
        };
    let truth = match &args.truth {
        Some(p) => Some(read_truth(p)?),
        None => None,
    };

    let mut out = BufWriter::with_capacity(1 << 20, out);
    let mut set = TrackerSet::new(layout);
    let mut batch: Vec<Estimate> = Vec::with_capacity(64);
    let mut counts = ReplayCounts::default();
    let mut errors: BTreeMap<String, Tally> = BTreeMap::new();
    let mut emit = |batch: &mut Vec<Estimate>,
                    out: &mut BufWriter<_>,
                    counts: &mut ReplayCounts|
     -> anyhow::Result<()> {
        for est in batch.drain(..) {
            counts.estimates += 1;
            if let Some(p) = truth.as_ref().and_then(|truth| {
                truth
                    .get(est.tag.as_str())
                    .or_else(|| truth.get(""))
                    .and_then(|track| track.at(est.t))
            }) {
                errors
                    .entry(est.tag.as_str().to_owned())
                    .or_default()
                    .push(&est, p);
            }
            if !args.quiet {
                serde_json::to_writer(&mut *out, &est)?;
                out.write_all(b"\n")?;
            }
        }
        Ok(())
    };
    for item in source {
        match item {
            Ok(frame) => {
                counts.frames += 1;
                set.push(frame, &mut batch);
                if !batch.is_empty() {
                    emit(&mut batch, &mut out, &mut counts)?;
                }
            }
            Err(e @ belfry_proto::FrameError::Io { .. }) => return Err(e.into()),
            Err(e) => {
                counts.bad_lines += 1;
                if counts.bad_lines <= REPORTED_BAD_LINES as u64 {
                    writeln!(report, "skipped {e}")?;
                }
            }
        }
    }
    set.flush(&mut batch);
    emit(&mut batch, &mut out, &mut counts)?;
    out.flush()?;

    let stats = set.stats();
    writeln!(
        report,
        "replay: {} frames, {} bad lines, {} estimates; late {}, unknown anchor {}, bad range {}, replaced (NLOS) {}, gated {}, re-acquired {}",
        counts.frames,
        counts.bad_lines,
        counts.estimates,
        stats.late,
        stats.unknown_anchor,
        stats.bad_range,
        stats.replaced,
        stats.gated,
        stats.reacquired
    )?;
    if truth.is_some() {
        let mut json = BTreeMap::new();
        for (tag, tally) in &errors {
            if let Some(a) = AccuracySummary::of(tally) {
                let (s, c) = (a.errors, a.consistency);
                writeln!(
                    report,
                    "accuracy {tag}: n {} mean {:.3} m, rmse {:.3} m, p95 {:.3} m, max {:.3} m, mean NEES {:.2}, in 95 % ellipse {:.1} %",
                    s.n, s.mean_m, s.rmse_m, s.p95_m, s.max_m, c.mean_nees, c.coverage_95_pct
                )?;
                json.insert(tag.clone(), a);
            }
        }
        if errors.is_empty() {
            writeln!(
                report,
                "accuracy: no estimate falls within the truth's time span"
            )?;
        }
        if let Some(path) = &args.summary_json {
            std::fs::write(path, serde_json::to_string_pretty(&json)?)
                .with_context(|| format!("cannot write {}", path.display()))?;
        }
    }
    Ok(counts)
}

/// Frames stored in a server's database, in time order, read a page at a time.
struct DbFrames {
    rt: tokio::runtime::Runtime,
    store: crate::store::Store,
    from: f64,
    to: f64,
    cursor: Option<crate::store::FrameCursor>,
    page: std::collections::VecDeque<belfry_proto::Frame>,
    done: bool,
}

impl DbFrames {
    const PAGE: u32 = 10_000;

    fn open(path: &Path, from: Option<f64>, to: Option<f64>) -> anyhow::Result<Self> {
        anyhow::ensure!(path.exists(), "no database at {}", path.display());
        let rt = tokio::runtime::Builder::new_current_thread()
            .enable_all()
            .build()?;
        let store = rt.block_on(crate::store::Store::open(path))?;
        Ok(Self {
            rt,
            store,
            from: from.unwrap_or(0.0),
            to: to.unwrap_or(f64::MAX),
            cursor: None,
            page: std::collections::VecDeque::new(),
            done: false,
        })
    }
}

impl Iterator for DbFrames {
    type Item = Result<belfry_proto::Frame, belfry_proto::FrameError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.page.is_empty() && !self.done {
            let got = self.rt.block_on(self.store.frames(
                self.from,
                self.to,
                Self::PAGE,
                self.cursor.as_ref(),
            ));
            match got {
                Ok(page) => {
                    self.done = page.next.is_none();
                    self.cursor = page.next;
                    self.page.extend(page.frames);
                }
                Err(e) => {
                    self.done = true;
                    return Some(Err(belfry_proto::FrameError::Io {
                        line: 0,
                        source: std::io::Error::other(e),
                    }));
                }
            }
        }
        self.page.pop_front().map(Ok)
    }
}

/// Reads a truth CSV with a header naming `t`, `x`, `y`, `z` and optionally `tag`; without a
/// `tag` column the track is stored under "" and applies to every tag.
///
/// # Errors
/// Unreadable file, missing columns, or a row that is not numbers (naming the row).
pub fn read_truth(path: &Path) -> anyhow::Result<BTreeMap<String, TruthTrack>> {
    let mut rdr = csv::Reader::from_path(path)
        .with_context(|| format!("cannot read truth file {}", path.display()))?;
    let headers = rdr.headers()?.clone();
    let col = |name: &str| headers.iter().position(|h| h.trim() == name);
    let (Some(ct), Some(cx), Some(cy), Some(cz)) = (col("t"), col("x"), col("y"), col("z")) else {
        bail!(
            "{}: the header must name columns t, x, y and z",
            path.display()
        );
    };
    let ctag = col("tag");
    let mut tracks: BTreeMap<String, Vec<(f64, Vector3<f64>)>> = BTreeMap::new();
    for (i, rec) in rdr.records().enumerate() {
        let rec = rec.with_context(|| format!("{}: row {}", path.display(), i + 2))?;
        let num = |c: usize| -> anyhow::Result<f64> {
            let v: f64 = rec.get(c).unwrap_or("").trim().parse().with_context(|| {
                format!(
                    "{}: row {}: column {} is not a number",
                    path.display(),
                    i + 2,
                    c + 1
                )
            })?;
            Ok(v)
        };
        let tag = ctag
            .and_then(|c| rec.get(c))
            .unwrap_or("")
            .trim()
            .to_owned();
        let sample = (num(ct)?, Vector3::new(num(cx)?, num(cy)?, num(cz)?));
        tracks.entry(tag).or_default().push(sample);
    }
    Ok(tracks
        .into_iter()
        .map(|(k, v)| (k, TruthTrack::new(v)))
        .collect())
}
