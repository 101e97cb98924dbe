//! `belfry`: the command-line client of a Belfry server.
//!
//! Human output by default, `--json` for scripts. Exit codes:
//!
//! | code | meaning |
//! |---|---|
//! | 0 | success |
//! | 1 | any other error (bad input refused by the server, server error, unexpected answer) |
//! | 2 | usage error (bad arguments) |
//! | 3 | the server is unreachable |
//! | 4 | authentication or authorisation failed (bad or missing token, read-only token) |
//! | 5 | not found (unknown tag or anchor) |
//! | 6 | TLS failure (the server's certificate is not trusted or invalid, or not TLS) |
//!
//! `docs/cli.md` documents every command.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::Duration;

use belfry_client::{Client, Error};
use belfry_proto::api::{
    Anchor, Estimate, GeometryGrid, GeometryQuery, GridQuery, PositionResponse, Ranging,
    TRACK_CSV_HEADER, TrackRow,
};
use belfry_proto::{Bounds, Point3, TagId};
use clap::{Parser, Subcommand, ValueEnum};
use futures_util::StreamExt;

mod tags_cmd;
mod zones_cmd;

use tags_cmd::{TagCommand, cell, tag_command};

/// Command-line client of a Belfry server.
#[derive(Debug, Parser)]
#[command(name = "belfry", version, after_help = EXIT_CODES)]
struct Cli {
    /// The server's base URL.
    #[arg(
        long,
        env = "BELFRY_URL",
        default_value = "http://127.0.0.1:8080",
        global = true
    )]
    url: String,
    /// A read token (or an admin token for `anchors add|rm|import`, `tags set|rm|import`,
    /// `zones set|rm|import`).
    #[arg(long, env = "BELFRY_TOKEN", hide_env_values = true, global = true)]
    token: Option<String>,
    /// A PEM file with the CA certificate(s) to trust for an https:// server, besides the
    /// system's roots (e.g. a reverse proxy with a private CA).
    #[arg(long, env = "BELFRY_CA_CERT", value_name = "FILE", global = true)]
    ca_cert: Option<PathBuf>,
    /// Request timeout, seconds.
    #[arg(long, default_value_t = 10.0, global = true)]
    timeout: f64,
    /// Machine-readable JSON output.
    #[arg(long, global = true)]
    json: bool,
    /// Print times in UTC (`...Z`) instead of local time with its offset.
    #[arg(long, global = true)]
    utc: bool,
    #[command(subcommand)]
    command: Command,
}

/// How times are printed for people (`--utc` or local), set once at start.
static TIME_STYLE: std::sync::OnceLock<belfry_client::when::TimeStyle> = std::sync::OnceLock::new();

/// The time of day of `t`, `HH:MM:SS.mmm` (local or `--utc`), for `watch --table`'s
/// narrow `T` column.
fn show_clock(t: f64) -> String {
    let full = show_time(t);
    full.get(11..23).map_or(full.clone(), str::to_owned)
}

/// `t` (Unix seconds) as people read it: RFC 3339 with milliseconds, local or `--utc`.
pub(crate) fn show_time(t: f64) -> String {
    TIME_STYLE
        .get_or_init(belfry_client::when::TimeStyle::utc)
        .format(t)
}

const EXIT_CODES: &str = "Exit codes: 0 ok, 1 other error, 2 usage, 3 server unreachable, \
4 bad or missing token (or not allowed), 5 not found, 6 TLS failure (untrusted certificate).";

#[derive(Debug, Subcommand)]
enum Command {
    /// Every tag with its latest position (and its registry name and kind, if any tag has
    /// one); the subcommands read and change the tag registry.
    Tags {
        #[command(subcommand)]
        command: Option<TagCommand>,
    },
    /// A tag's latest position.
    Position {
        /// The tag id.
        tag: String,
    },
    /// A tag's stored track, all pages.
    Track {
        /// The tag id.
        tag: String,
        /// Start: Unix seconds, RFC 3339 (2026-12-15T20:00:00Z), a date, `now` or a span
        /// before now (-15m, -2h, -1d).
        #[arg(long, value_parser = belfry_client::when::parse_when_now, allow_hyphen_values = true)]
        from: Option<f64>,
        /// End, in the same forms.
        #[arg(long, value_parser = belfry_client::when::parse_when_now, allow_hyphen_values = true)]
        to: Option<f64>,
        /// Output format (`--json` means jsonl).
        #[arg(long, value_enum)]
        format: Option<Format>,
        /// Rows per page requested from the server.
        #[arg(long, default_value_t = 1000)]
        page_size: u32,
    },
    /// Live estimates, one line each (or a refreshing table with --table), until
    /// interrupted.
    Watch {
        /// Tag ids (default: all).
        tags: Vec<String>,
        /// Stop after this many estimates.
        #[arg(long)]
        count: Option<u64>,
        /// One row per tag, redrawn in place on a terminal; otherwise the table is printed
        /// once per --interval in which an estimate arrived (and once at the end).
        #[arg(long)]
        table: bool,
        /// Refresh interval of --table, seconds.
        #[arg(long, default_value_t = 1.0, requires = "table")]
        interval: f64,
    },
    /// The anchor layout.
    Anchors {
        #[command(subcommand)]
        command: AnchorCommand,
    },
    /// Geometry quality of the layout at a point (--at), or over a floor grid as CSV
    /// `x,y,max_position_error_m,gdop` (without --at).
    Plan {
        /// The point, `X,Y,Z` metres.
        #[arg(long, allow_hyphen_values = true)]
        at: Option<Point3>,
        /// Worst-case range error of every anchor, metres (default: each anchor's own).
        #[arg(long)]
        range_error: Option<f64>,
        /// Estimated coordinates at the point, 2 or 3 (default: tracking.dims; --at only).
        #[arg(long, requires = "at")]
        dims: Option<u8>,
        /// Grid spacing, metres (default 0.5).
        #[arg(long, conflicts_with_all = ["at", "dims"])]
        step: Option<f64>,
        /// Height of the grid plane, metres (default: tracking.tag_height_m).
        #[arg(long, conflicts_with_all = ["at", "dims"], allow_hyphen_values = true)]
        z: Option<f64>,
        /// Grid bounds `XMIN,YMIN,XMAX,YMAX`, metres (default: the anchors' bounding box
        /// plus 1 m).
        #[arg(long, conflicts_with_all = ["at", "dims"], allow_hyphen_values = true)]
        bounds: Option<Bounds>,
    },
    /// The zones (`belfry zones` alone lists them); the subcommands change them.
    Zones {
        #[command(subcommand)]
        command: Option<zones_cmd::ZoneCommand>,
    },
    /// Stored events (enter, exit, dwell, lost, found, gateway down and up), oldest first,
    /// every page.
    Events(zones_cmd::EventsArgs),
    /// Reports over the stored events.
    Report {
        #[command(subcommand)]
        command: zones_cmd::ReportCommand,
    },
    /// Gateways and their counters.
    Gateways,
    /// The server's health.
    Health,
}

#[derive(Debug, Subcommand)]
enum AnchorCommand {
    /// List the anchors.
    List,
    /// Create or replace an anchor (admin token).
    Add {
        /// The anchor id.
        id: String,
        /// Position `X,Y,Z`, metres.
        #[arg(long, allow_hyphen_values = true)]
        at: Point3,
        /// Ranging technology.
        #[arg(long, value_enum)]
        ranging: RangingArg,
        /// Range variance, m^2.
        #[arg(long)]
        range_variance: Option<f64>,
    },
    /// Create or replace every anchor of a JSON file: an array of anchors, as
    /// `belfry anchors list --json` prints it (admin token).
    Import {
        /// The JSON file.
        file: std::path::PathBuf,
    },
    /// Delete an anchor (admin token).
    Rm {
        /// The anchor id.
        id: String,
    },
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum Format {
    Csv,
    Geojson,
    Jsonl,
}

#[derive(Debug, Clone, Copy, ValueEnum)]
enum RangingArg {
    Ultrasonic,
    Css,
    Uwb,
}

impl From<RangingArg> for Ranging {
    fn from(r: RangingArg) -> Ranging {
        match r {
            RangingArg::Ultrasonic => Ranging::Ultrasonic,
            RangingArg::Css => Ranging::Css,
            RangingArg::Uwb => Ranging::Uwb,
        }
    }
}

/// A failure of a command: a client error (mapped to its exit code) or another one.
#[derive(Debug)]
pub(crate) enum Failure {
    Client(Error),
    Usage(String),
    Other(anyhow::Error),
}

impl From<Error> for Failure {
    fn from(e: Error) -> Self {
        Failure::Client(e)
    }
}

impl From<std::io::Error> for Failure {
    fn from(e: std::io::Error) -> Self {
        Failure::Other(e.into())
    }
}

impl From<serde_json::Error> for Failure {
    fn from(e: serde_json::Error) -> Self {
        Failure::Other(e.into())
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let _ = e.print();
            return ExitCode::from(if e.use_stderr() { 2 } else { 0 });
        }
    };
    let _ = TIME_STYLE.set(if cli.utc {
        belfry_client::when::TimeStyle::utc()
    } else {
        belfry_client::when::TimeStyle::local()
    });
    let rt = match tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("belfry: {e}");
            return ExitCode::from(1);
        }
    };
    match rt.block_on(run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        // A closed pipe (`belfry track ... | head`) is not an error.
        Err(Failure::Other(e))
            if e.downcast_ref::<std::io::Error>()
                .is_some_and(|io| io.kind() == std::io::ErrorKind::BrokenPipe) =>
        {
            ExitCode::SUCCESS
        }
        Err(f) => {
            let (code, msg) = describe(&f);
            eprintln!("belfry: {msg}");
            ExitCode::from(code)
        }
    }
}

/// The exit code and message of a failure.
fn describe(f: &Failure) -> (u8, String) {
    match f {
        Failure::Usage(m) => (2, m.clone()),
        Failure::Other(e) => (1, format!("{e:#}")),
        Failure::Client(e) => match e {
            Error::InvalidUrl(_) => (2, e.to_string()),
            Error::Unreachable(m) => (3, format!("cannot reach the server ({m})")),
            Error::Unauthorized(m) => (
                4,
                format!("the server refused the token: {m} (set --token or BELFRY_TOKEN)"),
            ),
            Error::Forbidden(m) => (4, format!("not allowed: {m} (an admin token is needed)")),
            Error::NotFound(m) => (5, m.clone()),
            Error::Tls(m) if m.contains("UnknownIssuer") => (
                6,
                format!(
                    "TLS failure: {} (the server's certificate is not signed by a trusted \
                     CA: pass that CA with --ca-cert FILE or BELFRY_CA_CERT)",
                    m.split(" (").next().unwrap_or(m)
                ),
            ),
            Error::Tls(m) => (6, format!("TLS failure: {m}")),
            _ => (1, e.to_string()),
        },
    }
}

async fn run(cli: Cli) -> Result<(), Failure> {
    if !(cli.timeout.is_finite() && cli.timeout > 0.0) {
        return Err(Failure::Usage("--timeout must be a positive number".into()));
    }
    let mut b = Client::builder(&cli.url).timeout(Duration::from_secs_f64(cli.timeout));
    if let Some(t) = &cli.token {
        b = b.token(t);
    }
    if let Some(path) = &cli.ca_cert {
        let pem = std::fs::read(path).map_err(|e| {
            Failure::Usage(format!("--ca-cert: cannot read {}: {e}", path.display()))
        })?;
        b = b.ca_cert_pem(pem);
    }
    let client = b.build().map_err(|e| match (e, &cli.ca_cert) {
        // An unusable CA file is the caller's input, not a failed handshake.
        (Error::Tls(m), Some(path)) => Failure::Usage(format!("--ca-cert {}: {m}", path.display())),
        (e, _) => Failure::Client(e),
    })?;
    let json = cli.json;
    let stdout = std::io::stdout();
    let mut out = std::io::BufWriter::new(stdout.lock());
    match cli.command {
        Command::Tags { command } => {
            tag_command(&client, command.unwrap_or(TagCommand::List), json, &mut out).await?;
        }
        Command::Position { tag } => {
            let p = client.position(&tag).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&p)?)?;
            } else {
                let (t, x, y, z, status) = match &p {
                    PositionResponse::Estimate(e) => (e.t, e.x, e.y, e.z, e.status),
                    PositionResponse::Stored(s) => (s.t, s.x, s.y, s.z, s.status),
                };
                writeln!(
                    out,
                    "{tag} t={} x={x:.3} y={y:.3} z={z:.3} status={status}",
                    show_time(t)
                )?;
            }
        }
        Command::Track {
            tag,
            from,
            to,
            format,
            page_size,
        } => {
            let format = format.unwrap_or(if json { Format::Jsonl } else { Format::Csv });
            let rows = client.track_all(&tag, from, to, page_size);
            let mut rows = std::pin::pin!(rows);
            let mut points: Vec<[f64; 3]> = Vec::new();
            let mut features: Vec<serde_json::Value> = Vec::new();
            if matches!(format, Format::Csv) {
                writeln!(out, "{TRACK_CSV_HEADER}")?;
            }
            while let Some(row) = rows.next().await {
                let row = row?;
                match format {
                    Format::Csv => writeln!(out, "{}", csv_line(&row))?,
                    Format::Jsonl => writeln!(out, "{}", serde_json::to_string(&row)?)?,
                    Format::Geojson => {
                        points.push([row.x, row.y, row.z]);
                        features.push(serde_json::json!({
                            "type": "Feature",
                            "geometry": {"type": "Point", "coordinates": [row.x, row.y, row.z]},
                            "properties": {"t": row.t, "status": row.status},
                        }));
                    }
                }
            }
            if matches!(format, Format::Geojson) {
                let mut all = vec![serde_json::json!({
                    "type": "Feature",
                    "geometry": {"type": "LineString", "coordinates": points},
                    "properties": {"tag": tag},
                })];
                all.extend(features);
                let fc = serde_json::json!({"type": "FeatureCollection", "features": all});
                writeln!(out, "{fc}")?;
            }
        }
        Command::Watch {
            tags,
            count,
            table,
            interval,
        } => {
            let ids = tags
                .iter()
                .map(|t| TagId::new(t).map_err(|e| Failure::Usage(format!("tag {t:?}: {e}"))))
                .collect::<Result<Vec<_>, _>>()?;
            if table {
                if !(interval.is_finite() && interval > 0.0) {
                    return Err(Failure::Usage(
                        "--interval must be a positive number".into(),
                    ));
                }
                let tty = std::io::stdout().is_terminal();
                let interval = Duration::from_secs_f64(interval);
                return watch_table(&client, &ids, count, interval, json, tty, &mut out).await;
            }
            let mut s = std::pin::pin!(client.stream(&ids));
            let mut n = 0u64;
            while count.is_none_or(|c| n < c) {
                let Some(est) = s.next().await else { break };
                let est = est?;
                if json {
                    writeln!(out, "{}", serde_json::to_string(&est)?)?;
                } else {
                    writeln!(
                        out,
                        "{} t={} x={:.3} y={:.3} z={:.3} status={}",
                        est.tag,
                        show_time(est.t),
                        est.x,
                        est.y,
                        est.z,
                        est.status
                    )?;
                }
                out.flush()?;
                n += 1;
            }
        }
        Command::Anchors { command } => match command {
            AnchorCommand::List => {
                let anchors = client.anchors().await?;
                if json {
                    writeln!(out, "{}", serde_json::to_string(&anchors)?)?;
                } else {
                    writeln!(out, "{:<16} {:>28} RANGING", "ID", "POSITION (m)")?;
                    for a in &anchors {
                        let ranging = serde_json::to_value(a.ranging)?;
                        writeln!(
                            out,
                            "{:<16} {:>28} {}",
                            a.id.as_str(),
                            format!(
                                "({:.3}, {:.3}, {:.3})",
                                a.position[0], a.position[1], a.position[2]
                            ),
                            ranging.as_str().unwrap_or("?")
                        )?;
                    }
                }
            }
            AnchorCommand::Add {
                id,
                at,
                ranging,
                range_variance,
            } => {
                let mut body = serde_json::json!({
                    "id": id,
                    "position": at.to_array(),
                    "ranging": Ranging::from(ranging),
                });
                if let Some(v) = range_variance {
                    body["range_variance"] = v.into();
                }
                let body: Anchor = serde_json::from_value(body)
                    .map_err(|e| Failure::Usage(format!("anchor {id:?}: {e}")))?;
                let stored = client.put_anchor(&body).await?;
                if json {
                    writeln!(out, "{}", serde_json::to_string(&stored)?)?;
                } else {
                    writeln!(out, "anchor {} stored", stored.id)?;
                }
            }
            AnchorCommand::Import { file } => {
                let text = std::fs::read_to_string(&file)
                    .map_err(|e| Failure::Usage(format!("cannot read {}: {e}", file.display())))?;
                let anchors: Vec<Anchor> = serde_json::from_str(&text).map_err(|e| {
                    Failure::Usage(format!(
                        "{}: not a JSON array of anchors: {e}",
                        file.display()
                    ))
                })?;
                let mut stored = Vec::with_capacity(anchors.len());
                for a in &anchors {
                    stored.push(client.put_anchor(a).await?);
                }
                if json {
                    writeln!(out, "{}", serde_json::to_string(&stored)?)?;
                } else {
                    writeln!(out, "{} anchors stored", stored.len())?;
                }
            }
            AnchorCommand::Rm { id } => {
                client.delete_anchor(&id).await?;
                if json {
                    writeln!(out, "{}", serde_json::json!({"deleted": id}))?;
                } else {
                    writeln!(out, "anchor {id} deleted")?;
                }
            }
        },
        Command::Plan {
            at: None,
            range_error,
            step,
            z,
            bounds,
            ..
        } => {
            let q = GridQuery {
                step,
                z,
                bounds: bounds.map(|b| b.to_string()),
                range_error,
            };
            let g = client.geometry_grid(&q).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&g)?)?;
            } else {
                write_grid_csv(&g, &mut out)?;
            }
        }
        Command::Plan {
            at: Some(at),
            range_error,
            dims,
            ..
        } => {
            let q = GeometryQuery {
                at: at.to_string(),
                range_error,
                dims,
            };
            let g = client.geometry(&q).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&g)?)?;
            } else {
                writeln!(
                    out,
                    "at ({}, {}, {}): {} anchors, {}-D",
                    g.at[0], g.at[1], g.at[2], g.anchors, g.dims
                )?;
                writeln!(out, "max position error  {:.3} m", g.max_position_error_m)?;
                writeln!(out, "gdop                {:.3}", g.gdop)?;
                writeln!(out, "crlb rms            {:.3} m", g.crlb_rms_m)?;
                writeln!(
                    out,
                    "range error         {:.3} m (largest)",
                    g.range_error_m
                )?;
                for a in &g.anchor_errors {
                    writeln!(
                        out,
                        "  {:<16} range error {:.3} m, sigma {:.3} m",
                        a.anchor.as_str(),
                        a.range_error_m,
                        a.sigma_m
                    )?;
                }
            }
        }
        Command::Zones { command } => {
            zones_cmd::zones(
                &client,
                command.unwrap_or(zones_cmd::ZoneCommand::List),
                json,
                &mut out,
            )
            .await?;
        }
        Command::Events(args) => zones_cmd::events(&client, args, json, &mut out).await?,
        Command::Report { command } => {
            zones_cmd::report(&client, command, json, &mut out).await?;
        }
        Command::Gateways => {
            let gws = client.gateways().await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&gws)?)?;
            } else {
                writeln!(
                    out,
                    "{:<16} {:<29} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
                    "ID",
                    "LAST SEEN",
                    "DATAGRAMS",
                    "FRAMES",
                    "DUPS",
                    "REFUSED",
                    "ACKED",
                    "FR REFUSED"
                )?;
                for g in &gws {
                    let seen = g.last_seen_t.map_or_else(|| "never".to_owned(), show_time);
                    writeln!(
                        out,
                        "{:<16} {:<29} {:>9} {:>9} {:>9} {:>9} {:>9} {:>10}",
                        g.id.as_str(),
                        seen,
                        g.datagrams,
                        g.frames,
                        g.duplicates,
                        g.refused,
                        g.acked,
                        g.frames_refused
                    )?;
                }
            }
        }
        Command::Health => {
            let h = client.health().await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&h)?)?;
            } else {
                let status = serde_json::to_value(h.status)?;
                writeln!(
                    out,
                    "{} tags={} queue_depth={} store_healthy={}",
                    status.as_str().unwrap_or("?"),
                    h.tags,
                    h.queue_depth,
                    h.store.healthy
                )?;
            }
        }
    }
    out.flush()?;
    Ok(())
}

/// The grid as CSV `x,y,max_position_error_m,gdop`, row-major from (xmin, ymin); a singular
/// cell has empty error and GDOP fields.
fn write_grid_csv(g: &GeometryGrid, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(out, "x,y,max_position_error_m,gdop")?;
    let field = |v: Option<f64>| v.map(|v| v.to_string()).unwrap_or_default();
    for (i, (err, gdop)) in g.max_position_error_m.iter().zip(&g.gdop).enumerate() {
        let i = i as u64;
        let x = g.xmin + (i % g.nx.max(1)) as f64 * g.step;
        let y = g.ymin + (i / g.nx.max(1)) as f64 * g.step;
        writeln!(out, "{x},{y},{},{}", field(*err), field(*gdop))?;
    }
    Ok(())
}

/// The latest estimate of each tag and how many arrived, for `watch --table`.
#[derive(Debug, Default)]
struct WatchTable {
    /// Per tag (sorted by id): the latest estimate and the number received.
    rows: BTreeMap<TagId, (Estimate, u64)>,
    /// Whether an estimate arrived since the table was last printed.
    dirty: bool,
    /// Lines drawn last time on the terminal (to move the cursor back over them).
    drawn: usize,
}

impl WatchTable {
    fn update(&mut self, est: Estimate) {
        let n = self.rows.get(&est.tag).map_or(0, |(_, n)| *n) + 1;
        self.rows.insert(est.tag.clone(), (est, n));
        self.dirty = true;
    }

    /// The table's lines: a header, then one row per tag. At most 76 characters with ids of
    /// up to 12 characters, so that a row does not wrap on an 80-column terminal (a wrapped
    /// row would throw the in-place redraw off by a line).
    fn lines(&self) -> Vec<String> {
        let mut lines = vec![format!(
            "{:<12} {:>14} {:>8} {:>8} {:>7} {:<14} {:>6}",
            "TAG", "T", "X", "Y", "Z", "STATUS", "N"
        )];
        for (e, n) in self.rows.values() {
            lines.push(format!(
                "{:<12} {:>14} {:>8.3} {:>8.3} {:>7.3} {:<14} {:>6}",
                e.tag.as_str(),
                show_clock(e.t),
                e.x,
                e.y,
                e.z,
                e.status.as_str(),
                n
            ));
        }
        lines
    }

    /// Prints the table if an estimate arrived since the last time: on a terminal redrawn in
    /// place (cursor up over the previous drawing, each line cleared), otherwise appended as a
    /// snapshot; with `json` one JSON array of the latest estimates per snapshot.
    fn print(&mut self, json: bool, tty: bool, out: &mut impl Write) -> Result<(), Failure> {
        if !self.dirty {
            return Ok(());
        }
        self.dirty = false;
        if json {
            let latest: Vec<&Estimate> = self.rows.values().map(|(e, _)| e).collect();
            writeln!(out, "{}", serde_json::to_string(&latest)?)?;
        } else {
            let lines = self.lines();
            if tty && self.drawn > 0 {
                // Cursor up to the first line drawn last time, at column 1.
                write!(out, "\x1b[{}A\r", self.drawn)?;
            }
            for l in &lines {
                if tty {
                    // Clear the old line before writing the new one.
                    write!(out, "\x1b[2K")?;
                }
                writeln!(out, "{l}")?;
            }
            if tty {
                // Clear anything left below.
                write!(out, "\x1b[J")?;
            }
            self.drawn = lines.len();
        }
        out.flush()?;
        Ok(())
    }
}

/// `watch --table`: follows the stream and prints the table every `interval` (if anything
/// changed) and once more at the end (after `count` estimates, or when the stream ends).
async fn watch_table(
    client: &Client,
    ids: &[TagId],
    count: Option<u64>,
    interval: Duration,
    json: bool,
    tty: bool,
    out: &mut impl Write,
) -> Result<(), Failure> {
    let mut s = std::pin::pin!(client.stream(ids));
    let mut table = WatchTable::default();
    let mut tick = tokio::time::interval(interval);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    let mut n = 0u64;
    let result = loop {
        if count.is_some_and(|c| n >= c) {
            break Ok(());
        }
        tokio::select! {
            est = s.next() => match est {
                Some(Ok(est)) => {
                    table.update(est);
                    n += 1;
                }
                Some(Err(e)) => break Err(Failure::Client(e)),
                None => break Ok(()),
            },
            _ = tick.tick() => table.print(json, tty, out)?,
        }
    };
    table.print(json, tty, out)?;
    result
}

/// One CSV line, in the column order of the server's `format=csv`.
fn csv_line(r: &TrackRow) -> String {
    let c = r.cov;
    let sf = r.scale_factor.map(|s| s.to_string()).unwrap_or_default();
    format!(
        "{},{},{},{},{},{},{},{},{},{},{},{}",
        r.t, r.x, r.y, r.z, r.status, c[0], c[1], c[2], c[3], c[4], c[5], sf
    )
}
