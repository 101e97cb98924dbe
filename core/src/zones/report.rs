//! Time in zone: visits (enter to exit) clipped to a period and summed per tag and zone, per
//! zone or per tag. Pure arithmetic over spans the store read from the events; the server's
//! `GET /api/v1/reports/zone-time` and its tests share it.

use std::collections::{BTreeMap, BTreeSet};

use belfry_proto::api::{ZoneTimeBy, ZoneTimeRow};
use belfry_proto::{TagId, ZoneId};

/// One visit of a tag to a zone: from its `enter` to its `exit`, or still open.
#[derive(Debug, Clone, PartialEq)]
pub struct VisitSpan {
    /// The tag.
    pub tag: TagId,
    /// The zone.
    pub zone: ZoneId,
    /// The enter's time, Unix seconds.
    pub start_t: f64,
    /// The exit's time; `None` while the tag is inside.
    pub end_t: Option<f64>,
}

/// The rows of a report over `[from, to]`: each visit counts with its overlap with the
/// period (an open one until `open_until`, normally `min(to, now)`); a visit that does not
/// overlap the period is not counted, nor is one that only touches it at an instant. Rows
/// are sorted by time inside, most first, then by tag and zone id. `fraction` is the time
/// over `to - from` (0 for an empty period).
#[must_use]
pub fn zone_time(
    visits: &[VisitSpan],
    from: f64,
    to: f64,
    open_until: f64,
    by: ZoneTimeBy,
) -> Vec<ZoneTimeRow> {
    #[derive(Default)]
    struct Acc {
        visits: u64,
        seconds: f64,
        tags: BTreeSet<TagId>,
        zones: BTreeSet<ZoneId>,
    }
    let mut acc: BTreeMap<(Option<TagId>, Option<ZoneId>), Acc> = BTreeMap::new();
    for v in visits {
        let end = v.end_t.unwrap_or(open_until);
        let overlap = end.min(to) - v.start_t.max(from);
        if overlap.is_nan() || overlap <= 0.0 {
            continue;
        }
        let key = match by {
            ZoneTimeBy::TagZone => (Some(v.tag.clone()), Some(v.zone.clone())),
            ZoneTimeBy::Zone => (None, Some(v.zone.clone())),
            ZoneTimeBy::Tag => (Some(v.tag.clone()), None),
        };
        let a = acc.entry(key).or_default();
        a.visits += 1;
        a.seconds += overlap;
        a.tags.insert(v.tag.clone());
        a.zones.insert(v.zone.clone());
    }
    let period = to - from;
    let mut rows: Vec<ZoneTimeRow> = acc
        .into_iter()
        .map(|((tag, zone), a)| ZoneTimeRow {
            tags: (by == ZoneTimeBy::Zone).then_some(a.tags.len() as u64),
            zones: (by == ZoneTimeBy::Tag).then_some(a.zones.len() as u64),
            tag,
            zone,
            visits: a.visits,
            fraction: if period > 0.0 {
                a.seconds / period
            } else {
                0.0
            },
            seconds: a.seconds,
        })
        .collect();
    // Stable: equal times keep the map's (tag, zone) order.
    rows.sort_by(|a, b| b.seconds.total_cmp(&a.seconds));
    rows
}

/// A row as a CSV line (`belfry_proto::api::ZONE_TIME_CSV_HEADER`), without the line end.
/// Ids need no quoting: their alphabet has no comma, quote or line end.
#[must_use]
pub fn zone_time_csv_line(r: &ZoneTimeRow) -> String {
    let opt = |v: Option<u64>| v.map(|n| n.to_string()).unwrap_or_default();
    format!(
        "{},{},{},{},{},{},{}",
        r.tag.as_ref().map_or("", TagId::as_str),
        r.zone.as_ref().map_or("", ZoneId::as_str),
        r.visits,
        r.seconds,
        r.fraction,
        opt(r.tags),
        opt(r.zones),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn span(tag: &str, zone: &str, start: f64, end: Option<f64>) -> VisitSpan {
        VisitSpan {
            tag: TagId::new(tag).unwrap(),
            zone: ZoneId::new(zone).unwrap(),
            start_t: start,
            end_t: end,
        }
    }

    /// Period [100, 200]. By hand:
    /// - T1 in a: [50, 120] -> 20 s, [150, 160] -> 10 s, [190, open] -> 10 s (open until
    ///   250, clipped at 200): 3 visits, 40 s.
    /// - T1 in b: [10, 90] -> outside the period, not counted; [200, 210] touches it at an
    ///   instant -> not counted.
    /// - T2 in a: [80, 300] -> 100 s, 1 visit.
    /// - T2 in b: [120, 125] -> 5 s.
    #[test]
    fn visits_are_clipped_to_the_period_and_summed_by_hand() {
        let v = [
            span("T1", "a", 50.0, Some(120.0)),
            span("T1", "a", 150.0, Some(160.0)),
            span("T1", "a", 190.0, None),
            span("T1", "b", 10.0, Some(90.0)),
            span("T1", "b", 200.0, Some(210.0)),
            span("T2", "a", 80.0, Some(300.0)),
            span("T2", "b", 120.0, Some(125.0)),
        ];
        let rows = zone_time(&v, 100.0, 200.0, 250.0, ZoneTimeBy::TagZone);
        let got: Vec<(&str, &str, u64, f64)> = rows
            .iter()
            .map(|r| {
                (
                    r.tag.as_ref().unwrap().as_str(),
                    r.zone.as_ref().unwrap().as_str(),
                    r.visits,
                    r.seconds,
                )
            })
            .collect();
        assert_eq!(
            got,
            [
                ("T2", "a", 1, 100.0),
                ("T1", "a", 3, 40.0),
                ("T2", "b", 1, 5.0)
            ]
        );
        assert!((rows[1].fraction - 0.4).abs() < 1e-12);
        assert_eq!(rows[0].tags, None);

        // By zone: a = 140 tag-seconds by 2 tags in 4 visits, b = 5 s by 1 tag.
        let z = zone_time(&v, 100.0, 200.0, 250.0, ZoneTimeBy::Zone);
        assert_eq!(z.len(), 2);
        assert_eq!(z[0].zone.as_ref().unwrap().as_str(), "a");
        assert_eq!((z[0].visits, z[0].seconds, z[0].tags), (4, 140.0, Some(2)));
        assert!((z[0].fraction - 1.4).abs() < 1e-12, "two tags at once");
        assert_eq!((z[1].visits, z[1].seconds, z[1].tags), (1, 5.0, Some(1)));
        assert!(z[0].tag.is_none());

        // By tag: T2 = 105 s in 2 zones, T1 = 40 s in 1 zone (b's visits were outside).
        let t = zone_time(&v, 100.0, 200.0, 250.0, ZoneTimeBy::Tag);
        assert_eq!(t[0].tag.as_ref().unwrap().as_str(), "T2");
        assert_eq!((t[0].visits, t[0].seconds, t[0].zones), (2, 105.0, Some(2)));
        assert_eq!((t[1].visits, t[1].seconds, t[1].zones), (3, 40.0, Some(1)));
    }

    /// An open visit ends at `open_until` when that is before the period's end (a report up
    /// to tomorrow does not count time that has not happened).
    #[test]
    fn an_open_visit_stops_at_now() {
        let v = [span("T1", "a", 150.0, None)];
        let rows = zone_time(&v, 100.0, 200.0, 170.0, ZoneTimeBy::TagZone);
        assert_eq!(rows[0].seconds, 20.0);
        assert!(zone_time(&v, 100.0, 200.0, 140.0, ZoneTimeBy::TagZone).is_empty());
        assert!(zone_time(&v, 100.0, 100.0, 170.0, ZoneTimeBy::TagZone).is_empty());
    }

    #[test]
    fn csv_lines_leave_absent_columns_empty() {
        let v = [span("T1", "a", 0.0, Some(30.0))];
        let r = &zone_time(&v, 0.0, 60.0, 60.0, ZoneTimeBy::Zone)[0];
        assert_eq!(zone_time_csv_line(r), ",a,1,30,0.5,1,");
        let r = &zone_time(&v, 0.0, 60.0, 60.0, ZoneTimeBy::TagZone)[0];
        assert_eq!(zone_time_csv_line(r), "T1,a,1,30,0.5,,");
    }
}
