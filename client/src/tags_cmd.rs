//! `belfry tags ...`: the tag table and the tag registry (show, set, rm, import, registry).

use std::io::Write;
use std::path::PathBuf;

use belfry_client::{Client, Error};
use belfry_proto::api::{RegistryEntry, TagInfo, TagSummary};
use clap::Subcommand;

use crate::Failure;

#[derive(Debug, Subcommand)]
pub enum TagCommand {
    /// Every tag with its latest position (what `belfry tags` alone prints).
    List,
    /// A tag's registry entry.
    Show {
        /// The tag id.
        id: String,
    },
    /// Create or change a tag's registry entry (admin token). The options given change the
    /// entry; the others keep their values (unless --replace). An empty value removes a
    /// field (`--name ''`), `--meta KEY=` a metadata key.
    Set {
        /// The tag id.
        id: String,
        /// Name for people, 1-128 characters.
        #[arg(long)]
        name: Option<String>,
        /// Kind: robot, cart, person, asset or a word of your own ([A-Za-z0-9._:-]).
        #[arg(long)]
        kind: Option<String>,
        /// Group ([A-Za-z0-9._:-]).
        #[arg(long)]
        group: Option<String>,
        /// Colour, `#rrggbb` (the `#` may be left out: quote it in a shell).
        #[arg(long, visible_alias = "color")]
        colour: Option<String>,
        /// Metadata `KEY=VALUE` (a string), repeatable; `KEY=` removes the key.
        #[arg(long = "meta", value_name = "KEY=VALUE")]
        meta: Vec<String>,
        /// Start from an empty entry instead of the stored one.
        #[arg(long)]
        replace: bool,
    },
    /// Delete a tag's registry entry (admin token); its track stays.
    Rm {
        /// The tag id.
        id: String,
    },
    /// Import a CSV file into the registry, all or nothing (admin token): a header row
    /// `id,name,kind,group,colour` (only `id` is needed), other columns go into the
    /// metadata as strings. Every problem is reported with its line; then nothing is sent.
    Import {
        /// The CSV file.
        file: PathBuf,
    },
    /// Every registry entry, also of tags never seen.
    Registry,
}

/// Widest NAME column of the tag table, characters; longer names are cut with `…`.
const MAX_NAME_COLUMN: usize = 24;

/// `text` padded (or cut with `…`) to `width` characters.
pub(crate) fn cell(text: &str, width: usize) -> String {
    let n = text.chars().count();
    if n <= width {
        format!("{text}{}", " ".repeat(width - n))
    } else {
        let cut: String = text.chars().take(width.saturating_sub(1)).collect();
        format!("{cut}…")
    }
}

/// The tag table of `belfry tags`: `ID LAST SEEN POSITION STATUS`, with `NAME` and `KIND`
/// after the id when any tag has a name or a kind (otherwise exactly as before the
/// registry).
pub(crate) fn write_tags_table(tags: &[TagSummary], out: &mut impl Write) -> std::io::Result<()> {
    let named = tags.iter().any(|t| t.name.is_some() || t.kind.is_some());
    let width = |f: fn(&TagSummary) -> Option<&str>, max: usize| {
        tags.iter()
            .filter_map(f)
            .map(|v| v.chars().count())
            .max()
            .unwrap_or(0)
            .clamp(4, max)
    };
    let name_w = width(|t| t.name.as_deref(), MAX_NAME_COLUMN);
    let kind_w = width(|t| t.kind.as_deref(), 16);
    let registry = |name: &str, kind: &str| {
        if named {
            format!("{} {} ", cell(name, name_w), cell(kind, kind_w))
        } else {
            String::new()
        }
    };
    writeln!(
        out,
        "{:<16} {}{:<29} {:>28} STATUS",
        "ID",
        registry("NAME", "KIND"),
        "LAST SEEN",
        "POSITION (m)"
    )?;
    for t in tags {
        writeln!(
            out,
            "{:<16} {}{:<29} {:>28} {}",
            t.id.as_str(),
            registry(
                t.name.as_deref().unwrap_or("-"),
                t.kind.as_deref().unwrap_or("-")
            ),
            crate::show_time(t.t),
            format!("({:.3}, {:.3}, {:.3})", t.x, t.y, t.z),
            t.status
        )?;
    }
    Ok(())
}

/// `belfry tags show|set|rm|import|registry`.
pub(crate) async fn tag_command(
    client: &Client,
    command: TagCommand,
    json: bool,
    out: &mut impl Write,
) -> Result<(), Failure> {
    match command {
        TagCommand::List => {
            let tags = client.tags().await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&tags)?)?;
            } else {
                write_tags_table(&tags, out)?;
            }
        }
        TagCommand::Show { id } => {
            let e = client.tag_info(&id).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&e)?)?;
            } else {
                write_entry(&e, out)?;
            }
        }
        TagCommand::Set {
            id,
            name,
            kind,
            group,
            colour,
            meta,
            replace,
        } => {
            let mut info = if replace {
                TagInfo::default()
            } else {
                match client.tag_info(&id).await {
                    Ok(e) => e.info(),
                    Err(Error::NotFound(_)) => TagInfo::default(),
                    Err(e) => return Err(e.into()),
                }
            };
            // An empty value removes the field.
            let set = |slot: &mut Option<String>, v: Option<String>| {
                if let Some(v) = v {
                    *slot = (!v.is_empty()).then_some(v);
                }
            };
            set(&mut info.name, name);
            set(&mut info.kind, kind);
            set(&mut info.group, group);
            // `#` starts a comment in a shell: six hex digits alone are taken too.
            let colour = colour.map(|c| {
                if c.len() == 6 && c.bytes().all(|b| b.is_ascii_hexdigit()) {
                    format!("#{c}")
                } else {
                    c
                }
            });
            set(&mut info.colour, colour);
            for kv in &meta {
                let Some((k, v)) = kv.split_once('=') else {
                    return Err(Failure::Usage(format!(
                        "--meta {kv:?}: expected KEY=VALUE (KEY= removes the key)"
                    )));
                };
                if k.is_empty() {
                    return Err(Failure::Usage(format!("--meta {kv:?}: the key is empty")));
                }
                if v.is_empty() {
                    info.metadata.remove(k);
                } else {
                    info.metadata
                        .insert(k.to_owned(), serde_json::Value::String(v.to_owned()));
                }
            }
            let (e, created) = client.put_tag_info(&id, &info).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&e)?)?;
            } else {
                let what = if created { "created" } else { "replaced" };
                writeln!(out, "tag {} registry entry {what}", e.id)?;
            }
        }
        TagCommand::Rm { id } => {
            client.delete_tag_info(&id).await?;
            if json {
                writeln!(out, "{}", serde_json::json!({"deleted": id}))?;
            } else {
                writeln!(out, "tag {id} registry entry deleted")?;
            }
        }
        TagCommand::Import { file } => {
            let text = std::fs::read_to_string(&file)
                .map_err(|e| Failure::Usage(format!("cannot read {}: {e}", file.display())))?;
            let rows = belfry_client::registry_csv::parse(&text).map_err(|errors| {
                let lines: Vec<String> = errors
                    .iter()
                    .map(|e| {
                        let tag = e.tag.as_ref().map(|t| format!("{t}: ")).unwrap_or_default();
                        format!("{}:{}: {tag}{}", file.display(), e.line, e.message)
                    })
                    .collect();
                Failure::Usage(format!(
                    "{}: {} problem(s), nothing imported:\n{}",
                    file.display(),
                    errors.len(),
                    lines.join("\n")
                ))
            })?;
            let s = client.import_registry(&rows).await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&s)?)?;
            } else {
                writeln!(
                    out,
                    "{} entries imported ({} created, {} replaced)",
                    rows.len(),
                    s.created,
                    s.replaced
                )?;
            }
        }
        TagCommand::Registry => {
            let all = client.registry().await?;
            if json {
                writeln!(out, "{}", serde_json::to_string(&all)?)?;
            } else {
                writeln!(
                    out,
                    "{:<16} {} {:<16} {:<16} COLOUR",
                    "ID",
                    cell("NAME", MAX_NAME_COLUMN),
                    "KIND",
                    "GROUP"
                )?;
                for e in &all {
                    writeln!(
                        out,
                        "{:<16} {} {:<16} {:<16} {}",
                        e.id.as_str(),
                        cell(e.name.as_deref().unwrap_or("-"), MAX_NAME_COLUMN),
                        e.kind.as_deref().unwrap_or("-"),
                        e.group.as_deref().unwrap_or("-"),
                        e.colour.as_deref().unwrap_or("-")
                    )?;
                }
            }
        }
    }
    Ok(())
}

/// A registry entry as `field value` lines, metadata as `metadata.KEY value` (strings as
/// they are, other values as JSON).
fn write_entry(e: &RegistryEntry, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(out, "id        {}", e.id)?;
    for (field, value) in [
        ("name", &e.name),
        ("kind", &e.kind),
        ("group", &e.group),
        ("colour", &e.colour),
    ] {
        if let Some(v) = value {
            writeln!(out, "{field:<9} {v}")?;
        }
    }
    writeln!(out, "updated   {}", crate::show_time(e.updated_t))?;
    for (k, v) in &e.metadata {
        match v {
            serde_json::Value::String(s) => writeln!(out, "metadata.{k} {s}")?,
            other => writeln!(out, "metadata.{k} {other}")?,
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(id: &str, name: Option<&str>, kind: Option<&str>) -> TagSummary {
        serde_json::from_value(serde_json::json!({
            "id": id, "t": 1797155190.7147055, "x": 7.2, "y": 5.9, "z": 0.0, "status": "ok",
            "name": name, "kind": kind,
        }))
        .unwrap()
    }

    fn table(tags: &[TagSummary]) -> String {
        let mut out = Vec::new();
        write_tags_table(tags, &mut out).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn the_tag_table_is_unchanged_without_names_and_gains_name_and_kind_with_them() {
        // Exactly the table from before the registry (its format strings, copied).
        // Times as RFC 3339 (tests run without a style set: UTC). By hand: 1797155190.715 is
        // 137,609.285 s before 2026-12-15T00:00Z (1,797,292,800), i.e. 2026-12-13 plus
        // 35,190.715 s = 09:46:30.715.
        let before = format!(
            "{:<16} {:<29} {:>28} STATUS\n{:<16} {:<29} {:>28} {}\n",
            "ID",
            "LAST SEEN",
            "POSITION (m)",
            "R1",
            "2026-12-13T09:46:30.715Z",
            "(7.200, 5.900, 0.000)",
            "ok"
        );
        assert_eq!(table(&[summary("R1", None, None)]), before);
        let long = "A very long name for a forklift";
        assert_eq!(
            table(&[
                summary("F3", Some("Forklift 3"), Some("robot")),
                summary("P1", Some(long), None),
                summary("R1", None, None),
            ]),
            "ID               NAME                     KIND  LAST SEEN                                     POSITION (m) STATUS\n\
             F3               Forklift 3               robot 2026-12-13T09:46:30.715Z             (7.200, 5.900, 0.000) ok\n\
             P1               A very long name for a … -     2026-12-13T09:46:30.715Z             (7.200, 5.900, 0.000) ok\n\
             R1               -                        -     2026-12-13T09:46:30.715Z             (7.200, 5.900, 0.000) ok\n"
        );
    }
}
