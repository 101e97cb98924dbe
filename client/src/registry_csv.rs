//! The tag registry as CSV (`belfry tags import FILE.csv`): a header row naming the columns,
//! then one row per tag.
//!
//! The columns `id` (required), `name`, `kind`, `group` and `colour` (in any order, matched
//! without regard to case) are the entry's fields; every other column goes into the entry's
//! `metadata` as a string under its header's name. Cells are trimmed; an empty cell is a
//! field not set (or a metadata key left out). Every row is checked as the server checks it
//! ([`TagInfo::validate`]), and every problem is reported with its line number, so that an
//! import is sent only when all of it would be taken.

use std::collections::HashMap;

use belfry_proto::TagId;
use belfry_proto::api::{MAX_IMPORT_ROWS, RegistryRow, TagInfo};

/// The columns that are fields of an entry (everything else is metadata).
pub const FIELD_COLUMNS: [&str; 5] = ["id", "name", "kind", "group", "colour"];

/// One problem of a CSV file: its line (1 is the header) and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LineError {
    /// The line, from 1 (the header).
    pub line: u64,
    /// The row's tag, when its id is valid.
    pub tag: Option<String>,
    /// What is wrong, naming the field.
    pub message: String,
}

impl LineError {
    fn new(line: u64, message: String) -> LineError {
        LineError {
            line,
            tag: None,
            message,
        }
    }
}

impl std::fmt::Display for LineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match &self.tag {
            Some(tag) => write!(f, "line {} ({tag}): {}", self.line, self.message),
            None => write!(f, "line {}: {}", self.line, self.message),
        }
    }
}

/// What a column holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Column {
    Id,
    Name,
    Kind,
    Group,
    Colour,
    /// A metadata key: the header's text, at this index of the header.
    Meta(usize),
}

/// Parses a registry CSV file's text into import rows.
///
/// # Errors
///
/// Every problem found, each with its line: a header without an `id` column (or with a
/// column twice, an empty column name, or `color`, which is taken for a typo of `colour`),
/// a row with another number of cells than the header, an invalid id, a field breaking its
/// rule, a tag on two lines, no rows at all, or more than [`MAX_IMPORT_ROWS`] rows.
///
/// # Examples
///
/// ```
/// let rows = belfry_client::registry_csv::parse(
///     "id,name,kind,group,colour,serial\nF3,Forklift 3,robot,hall-a,#ff8800,FL-0003\n",
/// )
/// .unwrap();
/// assert_eq!(rows[0].name.as_deref(), Some("Forklift 3"));
/// assert_eq!(rows[0].metadata["serial"], "FL-0003");
///
/// let errors = belfry_client::registry_csv::parse("id,colour\nF3,red\n").unwrap_err();
/// assert_eq!(
///     errors[0].to_string(),
///     "line 2 (F3): colour: \"red\" is not #rrggbb (a # and six hex digits)"
/// );
/// ```
pub fn parse(text: &str) -> Result<Vec<RegistryRow>, Vec<LineError>> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut reader = csv::ReaderBuilder::new()
        .has_headers(true)
        .flexible(false)
        .trim(csv::Trim::All)
        .from_reader(text.as_bytes());
    let mut errors = Vec::new();
    let header = match reader.headers() {
        Ok(h) => h.clone(),
        Err(e) => {
            return Err(vec![LineError::new(1, format!("the header row: {e}"))]);
        }
    };
    let columns = columns(&header)?;
    let mut rows = Vec::new();
    let mut first_line: HashMap<String, u64> = HashMap::new();
    for record in reader.records() {
        let record = match record {
            Ok(r) => r,
            Err(e) => {
                let line = e.position().map_or(0, csv::Position::line);
                let message = match e.kind() {
                    csv::ErrorKind::UnequalLengths {
                        expected_len, len, ..
                    } => format!("{len} cells, the header has {expected_len}"),
                    _ => e.to_string(),
                };
                errors.push(LineError::new(line, message));
                continue;
            }
        };
        let line = record.position().map_or(0, csv::Position::line);
        match row(&columns, &header, &record) {
            Ok(r) => {
                if let Some(first) = first_line.insert(r.id.to_string(), line) {
                    first_line.insert(r.id.to_string(), first);
                    errors.push(LineError::new(
                        line,
                        format!("tag {} is also on line {first}", r.id),
                    ));
                }
                rows.push(r);
            }
            Err((tag, message)) => errors.push(LineError { line, tag, message }),
        }
    }
    if errors.is_empty() && rows.is_empty() {
        errors.push(LineError::new(1, "no rows after the header".into()));
    }
    if rows.len() > MAX_IMPORT_ROWS {
        errors.push(LineError::new(
            1,
            format!(
                "{} rows; at most {MAX_IMPORT_ROWS} in one import (split the file)",
                rows.len()
            ),
        ));
    }
    if errors.is_empty() {
        Ok(rows)
    } else {
        Err(errors)
    }
}

/// What each column of the header holds.
fn columns(header: &csv::StringRecord) -> Result<Vec<Column>, Vec<LineError>> {
    let mut errors = Vec::new();
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = Vec::with_capacity(header.len());
    for (i, name) in header.iter().enumerate() {
        let lower = name.to_ascii_lowercase();
        let err = |m: String| LineError::new(1, m);
        if name.is_empty() {
            errors.push(err(format!("column {}: no name", i + 1)));
        } else if lower == "color" {
            errors.push(err(
                "column `color`: did you mean `colour`? (rename it; other columns are metadata)"
                    .into(),
            ));
        }
        let key = if FIELD_COLUMNS.contains(&lower.as_str()) {
            lower.clone()
        } else {
            name.to_owned()
        };
        if let Some(j) = seen.insert(key.clone(), i) {
            errors.push(err(format!(
                "column {:?} twice (columns {} and {})",
                name,
                j + 1,
                i + 1
            )));
        }
        out.push(match lower.as_str() {
            "id" => Column::Id,
            "name" => Column::Name,
            "kind" => Column::Kind,
            "group" => Column::Group,
            "colour" => Column::Colour,
            _ => Column::Meta(i),
        });
    }
    if !out.contains(&Column::Id) {
        errors.push(LineError::new(
            1,
            format!(
                "no `id` column; the header names the columns: {} and any metadata",
                FIELD_COLUMNS.join(",")
            ),
        ));
    }
    if errors.is_empty() {
        Ok(out)
    } else {
        Err(errors)
    }
}

/// One data row as an import row, or why not (and its tag, when its id is valid).
fn row(
    columns: &[Column],
    header: &csv::StringRecord,
    record: &csv::StringRecord,
) -> Result<RegistryRow, (Option<String>, String)> {
    let mut id = None;
    let mut info = TagInfo::default();
    for (column, cell) in columns.iter().zip(record.iter()) {
        let value = (!cell.is_empty()).then(|| cell.to_owned());
        match column {
            Column::Id => id = value,
            Column::Name => info.name = value,
            Column::Kind => info.kind = value,
            Column::Group => info.group = value,
            Column::Colour => info.colour = value,
            Column::Meta(i) => {
                if let Some(v) = value {
                    info.metadata
                        .insert(header[*i].to_owned(), serde_json::Value::String(v));
                }
            }
        }
    }
    let Some(id) = id else {
        return Err((None, "id: empty".into()));
    };
    let id = TagId::new(&id).map_err(|e| (None, format!("id {id:?}: {e}")))?;
    info.validate()
        .map_err(|e| (Some(id.to_string()), e.to_string()))?;
    Ok(RegistryRow::new(id, info))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn messages(text: &str) -> Vec<String> {
        parse(text)
            .unwrap_err()
            .iter()
            .map(ToString::to_string)
            .collect()
    }

    #[test]
    fn fields_and_metadata_come_from_their_columns() {
        let rows = parse(
            "\u{feff}ID, Name ,kind,group,colour,serial,Owner\n\
             F3, Forklift 3 ,robot,hall-a,#FF8800,FL-0003,\n\
             \n\
             C1,,cart,,,,\"Smith, J.\"\n\
             P7,\"Anna \"\"the boss\"\"\",person,,,,\n",
        )
        .unwrap();
        assert_eq!(rows.len(), 3);
        assert_eq!(rows[0].id.as_str(), "F3");
        assert_eq!(rows[0].name.as_deref(), Some("Forklift 3"));
        assert_eq!(rows[0].colour.as_deref(), Some("#FF8800"));
        assert_eq!(
            serde_json::Value::Object(rows[0].metadata.clone()),
            serde_json::json!({"serial": "FL-0003"})
        );
        assert_eq!(rows[1].name, None);
        assert_eq!(rows[1].kind.as_deref(), Some("cart"));
        assert_eq!(rows[1].metadata["Owner"], "Smith, J.");
        assert_eq!(rows[2].name.as_deref(), Some("Anna \"the boss\""));
        // Only the id column is needed.
        assert_eq!(parse("id\nR1\n").unwrap()[0].name, None);
    }

    #[test]
    fn every_problem_is_reported_with_its_line() {
        assert_eq!(
            messages(
                "id,name,kind,group,colour\n\
                 R1,Robot 1,robot,,#ff0000\n\
                 R2,,fork lift,,\n\
                 bad id,,,,\n\
                 R3,,,,red\n\
                 R1,again,,,\n\
                 R4,,,\n\
                 ,,,,\n"
            ),
            [
                "line 3 (R2): kind: \"fork lift\" contains ' ', allowed are A-Z a-z 0-9 . _ : -",
                "line 4: id \"bad id\": id contains ' ', allowed are A-Z a-z 0-9 . _ : -",
                "line 5 (R3): colour: \"red\" is not #rrggbb (a # and six hex digits)",
                "line 6: tag R1 is also on line 2",
                "line 7: 4 cells, the header has 5",
                "line 8: id: empty",
            ]
        );
    }

    #[test]
    fn the_header_must_name_an_id_column_once() {
        assert_eq!(
            messages("name,kind\nx,robot\n"),
            [
                "line 1: no `id` column; the header names the columns: id,name,kind,group,colour and any metadata"
            ]
        );
        assert_eq!(
            messages("id,Name,name\nR1,a,b\n"),
            ["line 1: column \"name\" twice (columns 2 and 3)"]
        );
        assert_eq!(
            messages("id,color\nR1,#ff0000\n"),
            [
                "line 1: column `color`: did you mean `colour`? (rename it; other columns are metadata)"
            ]
        );
        assert_eq!(messages("id,,x\nR1,,\n"), ["line 1: column 2: no name"]);
        assert_eq!(messages("id,name\n"), ["line 1: no rows after the header"]);
        assert_eq!(
            messages(""),
            [
                "line 1: no `id` column; the header names the columns: id,name,kind,group,colour and any metadata"
            ]
        );
    }

    #[test]
    fn more_rows_than_one_import_takes_are_refused() {
        let mut text = "id\n".to_owned();
        for i in 0..=MAX_IMPORT_ROWS {
            text.push_str(&format!("T{i}\n"));
        }
        assert_eq!(
            messages(&text),
            ["line 1: 10001 rows; at most 10000 in one import (split the file)"]
        );
    }
}
