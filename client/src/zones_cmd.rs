//! `belfry zones`, `belfry events` and `belfry report`: the zones, the events derived in
//! them and time in zone, for people (tables, RFC 3339 times) and scripts (`--json`).

use std::io::Write;
use std::path::PathBuf;

use belfry_client::Client;
use belfry_client::when::parse_when_now;
use belfry_proto::api::{
    EventKind, EventQuery, MAX_EVENT_LIMIT, ZoneBody, ZoneTimeBy, ZoneTimeQuery,
    polygon_signed_area_m2,
};
use belfry_proto::time::When;
use clap::{Args, Subcommand, ValueEnum};

use crate::Failure;

/// `belfry zones ...`.
#[derive(Debug, Subcommand)]
pub enum ZoneCommand {
    /// List the zones (what `belfry zones` alone prints).
    List,
    /// Create or replace a zone (admin token).
    Set {
        /// The zone id ([A-Za-z0-9._:-], 1-64 characters).
        id: String,
        /// Name for people.
        #[arg(long)]
        name: String,
        /// The outline, metres: `X,Y X,Y X,Y ...` (or separated by `;`), at least 3 vertices
        /// of a simple polygon, the first not repeated.
        #[arg(long, allow_hyphen_values = true)]
        polygon: String,
        /// Lowest height inside, metres.
        #[arg(long, allow_hyphen_values = true)]
        z_min: Option<f64>,
        /// Highest height inside, metres.
        #[arg(long, allow_hyphen_values = true)]
        z_max: Option<f64>,
        /// Kind (a word of your own: dock, aisle, restricted, ...).
        #[arg(long)]
        kind: Option<String>,
        /// Colour, `#rrggbb`.
        #[arg(long, visible_alias = "color")]
        colour: Option<String>,
        /// Seconds inside after which a `dwell` event comes.
        #[arg(long)]
        dwell: Option<f64>,
    },
    /// Create or replace every zone of a JSON file: an array of zones, as
    /// `belfry zones list --json` prints it (admin token).
    Import {
        /// The JSON file.
        file: PathBuf,
    },
    /// Delete a zone (admin token); its past events stay.
    Rm {
        /// The zone id.
        id: String,
    },
}

/// `belfry events`: the filters.
#[derive(Debug, Args)]
pub struct EventsArgs {
    /// Start: Unix seconds, RFC 3339 (2026-12-15T20:00:00Z), a date, `now` or a span before
    /// now (-15m, -2h, -1d); default: the beginning.
    #[arg(long, value_parser = parse_when_now, allow_hyphen_values = true)]
    from: Option<f64>,
    /// End, in the same forms; default: now.
    #[arg(long, value_parser = parse_when_now, allow_hyphen_values = true)]
    to: Option<f64>,
    /// One tag only.
    #[arg(long)]
    tag: Option<String>,
    /// One zone only.
    #[arg(long)]
    zone: Option<String>,
    /// One kind only (enter, exit, dwell, lost, found, gateway_down, gateway_up, ...).
    #[arg(long, value_parser = parse_kind)]
    kind: Option<EventKind>,
    /// Events per page requested from the server.
    #[arg(long, default_value_t = 1000)]
    page_size: u32,
}

fn parse_kind(text: &str) -> Result<EventKind, String> {
    text.parse::<EventKind>().map_err(|e| e.to_string())
}

/// `belfry report ...`.
#[derive(Debug, Subcommand)]
pub enum ReportCommand {
    /// Time in zone over a period, most time first.
    ZoneTime {
        /// Start (as `belfry events --from`); default: 24 h before --to.
        #[arg(long, value_parser = parse_when_now, allow_hyphen_values = true)]
        from: Option<f64>,
        /// End; default: now.
        #[arg(long, value_parser = parse_when_now, allow_hyphen_values = true)]
        to: Option<f64>,
        /// One tag only.
        #[arg(long)]
        tag: Option<String>,
        /// One zone only.
        #[arg(long)]
        zone: Option<String>,
        /// Rows per tag and zone, per zone or per tag.
        #[arg(long, value_enum, default_value_t = By::TagZone)]
        by: By,
        /// The server's CSV instead of a table.
        #[arg(long, conflicts_with = "json")]
        csv: bool,
    },
}

/// `--by`.
#[derive(Debug, Clone, Copy, ValueEnum)]
pub enum By {
    /// A row per tag and zone.
    TagZone,
    /// A row per zone.
    Zone,
    /// A row per tag.
    Tag,
}

impl From<By> for ZoneTimeBy {
    fn from(b: By) -> Self {
        match b {
            By::TagZone => ZoneTimeBy::TagZone,
            By::Zone => ZoneTimeBy::Zone,
            By::Tag => ZoneTimeBy::Tag,
        }
    }
}

/// `X,Y X,Y ...` (or `;`-separated) as vertices.
///
/// # Errors
/// A usage message naming the bad vertex.
pub fn parse_polygon(text: &str) -> Result<Vec<[f64; 2]>, String> {
    text.split(|c: char| c == ';' || c.is_whitespace())
        .filter(|p| !p.is_empty())
        .map(|p| {
            let (x, y) = p
                .split_once(',')
                .ok_or_else(|| format!("vertex {p:?} is not X,Y"))?;
            let num = |v: &str| {
                v.trim()
                    .parse::<f64>()
                    .ok()
                    .filter(|v| v.is_finite())
                    .ok_or_else(|| format!("vertex {p:?}: {v:?} is not a number"))
            };
            Ok([num(x)?, num(y)?])
        })
        .collect()
}

pub async fn zones(
    client: &Client,
    command: ZoneCommand,
    json: bool,
    out: &mut impl Write,
) -> Result<(), Failure> {
    match command {
        ZoneCommand::List => {
            let zones = client.zones().await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&zones)?)?;
                return Ok(());
            }
            writeln!(
                out,
                "{:<16} {:<24} {:<12} {:>8} {:>10} {:>8}",
                "ID", "NAME", "KIND", "VERTICES", "AREA M2", "DWELL S"
            )?;
            for z in &zones {
                writeln!(
                    out,
                    "{:<16} {:<24} {:<12} {:>8} {:>10.2} {:>8}",
                    z.id.as_str(),
                    crate::cell(&z.name, 24),
                    z.kind.as_deref().unwrap_or("-"),
                    z.polygon.len(),
                    polygon_signed_area_m2(&z.polygon).abs(),
                    z.dwell_s.map_or_else(|| "-".to_owned(), |d| format!("{d}")),
                )?;
            }
        }
        ZoneCommand::Set {
            id,
            name,
            polygon,
            z_min,
            z_max,
            kind,
            colour,
            dwell,
        } => {
            let polygon =
                parse_polygon(&polygon).map_err(|e| Failure::Usage(format!("--polygon: {e}")))?;
            let colour = colour.map(|c| {
                if c.starts_with('#') {
                    c
                } else {
                    format!("#{c}")
                }
            });
            let body: ZoneBody = serde_json::from_value(serde_json::json!({
                "name": name,
                "polygon": polygon,
                "z_min_m": z_min,
                "z_max_m": z_max,
                "kind": kind,
                "colour": colour,
                "dwell_s": dwell,
            }))
            .map_err(|e| Failure::Usage(e.to_string()))?;
            let (zone, created) = client.put_zone(&id, &body).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&zone)?)?;
            } else {
                let what = if created { "created" } else { "replaced" };
                writeln!(out, "zone {} {what}", zone.id.as_str())?;
            }
        }
        ZoneCommand::Import { file } => {
            let text = std::fs::read_to_string(&file)
                .map_err(|e| Failure::Usage(format!("{}: {e}", file.display())))?;
            let list: Vec<serde_json::Value> = serde_json::from_str(&text).map_err(|e| {
                Failure::Usage(format!(
                    "{}: not a JSON array of zones: {e}",
                    file.display()
                ))
            })?;
            // Every zone checked before any is sent: a bad one names its place in the file.
            let mut zones = Vec::with_capacity(list.len());
            for (i, v) in list.into_iter().enumerate() {
                let id = v
                    .get("id")
                    .and_then(serde_json::Value::as_str)
                    .map(str::to_owned)
                    .ok_or_else(|| Failure::Usage(format!("zone {}: no \"id\"", i + 1)))?;
                let body: ZoneBody = serde_json::from_value(v)
                    .map_err(|e| Failure::Usage(format!("zone {} ({id}): {e}", i + 1)))?;
                zones.push((id, body));
            }
            let (mut created, mut replaced) = (0, 0);
            for (id, body) in &zones {
                if client.put_zone(id, body).await?.1 {
                    created += 1;
                } else {
                    replaced += 1;
                }
            }
            if json {
                writeln!(
                    out,
                    "{}",
                    serde_json::json!({"created": created, "replaced": replaced})
                )?;
            } else {
                writeln!(out, "{created} zones created, {replaced} replaced")?;
            }
        }
        ZoneCommand::Rm { id } => {
            client.delete_zone(&id).await?;
            if !json {
                writeln!(out, "zone {id} deleted")?;
            }
        }
    }
    Ok(())
}

pub async fn events(
    client: &Client,
    args: EventsArgs,
    json: bool,
    out: &mut impl Write,
) -> Result<(), Failure> {
    if !(1..=MAX_EVENT_LIMIT).contains(&args.page_size) {
        return Err(Failure::Usage(format!(
            "--page-size must be within 1..={MAX_EVENT_LIMIT}"
        )));
    }
    let mut query = EventQuery {
        from: args.from.map(When::At),
        to: args.to.map(When::At),
        tag: args.tag,
        zone: args.zone,
        kind: args.kind,
        limit: Some(args.page_size),
        after: None,
    };
    if !json {
        writeln!(
            out,
            "{:<29} {:<12} {:<12} {:<16} {:>8} {:>8} {:>10}",
            "TIME", "KIND", "TAG", "ZONE / GATEWAY", "X", "Y", "DURATION S"
        )?;
    }
    loop {
        let page = client.events(&query).await?;
        for e in &page.events {
            if json {
                writeln!(out, "{}", serde_json::to_string(e)?)?;
                continue;
            }
            let num =
                |v: Option<f64>, p: usize| v.map_or_else(|| "-".to_owned(), |v| format!("{v:.p$}"));
            let place = e
                .zone
                .as_ref()
                .map(|z| z.as_str().to_owned())
                .or_else(|| e.gateway.as_ref().map(|g| g.as_str().to_owned()))
                .or_else(|| e.anchor.as_ref().map(|a| a.as_str().to_owned()))
                .unwrap_or_else(|| "-".to_owned());
            writeln!(
                out,
                "{:<29} {:<12} {:<12} {:<16} {:>8} {:>8} {:>10}",
                crate::show_time(e.t),
                e.kind.as_str(),
                e.tag.as_ref().map_or("-", |t| t.as_str()),
                place,
                num(e.x, 2),
                num(e.y, 2),
                num(e.duration_s, 1),
            )?;
        }
        match page.next {
            Some(n) => query.after = Some(n),
            None => return Ok(()),
        }
    }
}

pub async fn report(
    client: &Client,
    command: ReportCommand,
    json: bool,
    out: &mut impl Write,
) -> Result<(), Failure> {
    let ReportCommand::ZoneTime {
        from,
        to,
        tag,
        zone,
        by,
        csv,
    } = command;
    let query = ZoneTimeQuery {
        from: from.map(When::At),
        to: to.map(When::At),
        tag,
        zone,
        by: Some(by.into()),
        format: None,
    };
    if csv {
        write!(out, "{}", client.zone_time_csv(&query).await?)?;
        return Ok(());
    }
    let r = client.zone_time(&query).await?;
    if json {
        writeln!(out, "{}", serde_json::to_string(&r)?)?;
        return Ok(());
    }
    writeln!(
        out,
        "from {} to {}",
        crate::show_time(r.from),
        crate::show_time(r.to)
    )?;
    let extra = match r.by {
        ZoneTimeBy::Zone => "TAGS",
        ZoneTimeBy::Tag => "ZONES",
        ZoneTimeBy::TagZone => "",
    };
    writeln!(
        out,
        "{:<12} {:<16} {:>7} {:>12} {:>9} {:>6}",
        "TAG", "ZONE", "VISITS", "TIME", "SHARE %", extra
    )?;
    for row in &r.rows {
        let count = row
            .tags
            .or(row.zones)
            .map_or_else(String::new, |n| n.to_string());
        writeln!(
            out,
            "{:<12} {:<16} {:>7} {:>12} {:>9.1} {:>6}",
            row.tag.as_ref().map_or("*", |t| t.as_str()),
            row.zone.as_ref().map_or("*", |z| z.as_str()),
            row.visits,
            hms(row.seconds),
            row.fraction * 100.0,
            count,
        )?;
    }
    Ok(())
}

/// Seconds as `H:MM:SS` (hours unbounded).
fn hms(s: f64) -> String {
    let total = s.max(0.0).round() as u64;
    format!("{}:{:02}:{:02}", total / 3600, total / 60 % 60, total % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygons_parse_in_both_spellings_and_bad_vertices_are_named() {
        let want = vec![[0.0, 0.0], [4.0, 0.0], [4.0, -3.5], [0.0, -3.5]];
        assert_eq!(parse_polygon("0,0 4,0 4,-3.5 0,-3.5"), Ok(want.clone()));
        assert_eq!(parse_polygon("0,0;4,0; 4,-3.5 ;0,-3.5"), Ok(want));
        assert!(parse_polygon("0,0 4 4,3").unwrap_err().contains("\"4\""));
        assert!(parse_polygon("0,0 4,x").unwrap_err().contains("\"x\""));
        assert!(parse_polygon("0,0 4,inf").is_err());
    }

    #[test]
    fn durations_print_as_hours_minutes_seconds() {
        assert_eq!(hms(0.0), "0:00:00");
        assert_eq!(hms(59.6), "0:01:00");
        assert_eq!(hms(3_725.0), "1:02:05");
        assert_eq!(hms(90_000.0), "25:00:00");
    }
}
