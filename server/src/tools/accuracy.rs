//! `belfryd accuracy`: the accuracy table of `docs/accuracy.md`.
//!
//! For each scenario file it simulates the facility (seeded), runs the tracker in several
//! configurations over the very same frames, also solves each epoch alone (snapshot NLLS), and
//! compares everything with the ground truth. Beside them it prints the Cramér-Rao figure: the
//! mean over epochs of `sqrt(trace(CRLB))` at the true position, with the range noise sigma of
//! each technology measured from the simulated line-of-sight ranges (bias removed) rather than
//! taken from the configuration. The CRLB is a per-epoch (snapshot) bound: a filter with a
//! motion model averages over epochs and can go below it.
//!
//! Where the scenario has NLOS, two fairer bounds follow, told which links were NLOS by the
//! simulator ([`sim::Simulator::link_truth`]): the Fisher information of the LOS links only
//! (epochs whose LOS links do not bound the position are counted and named in the row, not
//! averaged in), and that of all links with each NLOS link's variance inflated by the
//! variance of its excess (`s^2 = sigma^2 + sigma_e^2`). Tracker rows also carry the
//! consistency of their covariance (mean x-y NEES, share of epochs whose truth lies in the
//! 95 % ellipse), overall and, for the configured tracker, per tag class.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use belfry_core::accuracy::{
    BoundLink, ConsistencySummary, ErrorSummary, NlosTreatment, Tally, TruthTrack, epoch_crlb_m,
};
use belfry_core::config::{EtoaWindow, Facility, NlosMethod};
use belfry_core::geometry;
use belfry_core::ranging;
use belfry_core::sim::{self, LinkTruth};
use belfry_core::solve::{self, Side};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_core::{HasPosition, Vector3};
use belfry_proto::api::Ranging;
use belfry_proto::{Frame, TagId};

/// `belfryd accuracy` arguments.
#[derive(clap::Args, Debug)]
pub struct AccuracyArgs {
    /// Scenario files (facility files with a `[simulation]` table).
    #[arg(long = "scenario", required = true)]
    pub scenarios: Vec<PathBuf>,
    /// Override the scenarios' seeds.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Write the results as JSON to this file as well.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Simulate only this many seconds of each scenario (a quicker, partial table), as
    /// `belfryd simulate --duration`.
    #[arg(long = "duration", value_name = "S")]
    pub duration_s: Option<f64>,
    /// Only the tracker rows whose method contains one of these strings (no snapshot or
    /// bound rows): e.g. `--only configured` while tuning.
    #[arg(long)]
    pub only: Vec<String>,
    /// A TOML file whose `[tracking]` table replaces each scenario's (to try settings against
    /// the scenarios without editing them).
    #[arg(long)]
    pub tracking: Option<PathBuf>,
}

/// What `scenario_rows` computes.
#[derive(Debug, Clone, Default)]
pub struct RowFilter {
    /// Substrings of the tracker methods to keep; empty: all rows, bounds included.
    pub only: Vec<String>,
}

impl RowFilter {
    fn keeps(&self, method: &str) -> bool {
        self.only.is_empty() || self.only.iter().any(|s| method.contains(s.as_str()))
    }
}

/// One row of the table.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Row {
    /// Scenario file name.
    pub scenario: String,
    /// Method.
    pub method: String,
    /// Error statistics against truth.
    pub errors: Option<ErrorSummary>,
    /// Consistency of the reported covariances (NEES, 95 % ellipse coverage); only for rows
    /// with a covariance (the trackers), not for snapshot solves or bounds.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub consistency: Option<ConsistencySummary>,
    /// For a bound: epochs whose links do not bound the position, left out of `errors`.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub unbounded_epochs: Option<usize>,
}

impl Row {
    fn new(scenario: &str, method: impl Into<String>, errors: Option<ErrorSummary>) -> Self {
        Self {
            scenario: scenario.to_owned(),
            method: method.into(),
            errors,
            consistency: None,
            unbounded_epochs: None,
        }
    }

    fn tracked(scenario: &str, method: impl Into<String>, tally: &Tally) -> Self {
        Self {
            consistency: tally.consistency(),
            ..Self::new(scenario, method, tally.errors())
        }
    }
}

/// The class of a tag, for per-class rows: the letters its id starts with (the simulated
/// tags have no kind; the shipped scenarios name them `R01` robots, `C01` carts, `P01`
/// people).
fn tag_class(id: &str) -> &str {
    let end = id
        .find(|c: char| !c.is_ascii_alphabetic())
        .unwrap_or(id.len());
    &id[..end]
}

/// How a class reads in the table.
fn class_label(class: &str) -> String {
    match class {
        "R" => "robots (R*)".to_owned(),
        "C" => "carts (C*)".to_owned(),
        "P" => "people (P*)".to_owned(),
        other => format!("tags {other}*"),
    }
}

/// The tracker configurations compared; each is the scenario's own settings with one change.
fn variants(base: &Facility) -> Vec<(&'static str, Facility)> {
    let mut out = Vec::new();
    let has_css = base.anchors.iter().any(|a| a.ranging == Ranging::Css);
    let mut plain = base.clone();
    without_profile_overrides(&mut plain);
    plain.tracking.scale_correction = false;
    // The published per-epoch factor in the scale-correction row; the smoothed one after it.
    plain.tracking.scale_smoothing_s = 0.0;
    plain.tracking.nlos.method = NlosMethod::None;
    plain.tracking.gate.enabled = false;
    out.push(("EKF, plain", plain.clone()));
    if has_css {
        let mut v = plain.clone();
        v.tracking.scale_correction = true;
        out.push(("EKF + scale correction", v.clone()));
        let mut smooth = v;
        smooth.tracking.scale_smoothing_s = 30.0;
        out.push(("EKF + scale correction, factor smoothed over 30 s", smooth));
    }
    let mut etoa = plain.clone();
    etoa.tracking.nlos.method = NlosMethod::Etoa;
    let mut published = etoa.clone();
    out.push(("EKF + ETOA", etoa));
    published.tracking.nlos.etoa_window = EtoaWindow::Published;
    out.push(("EKF + ETOA (published window)", published));
    let mut gate = plain.clone();
    gate.tracking.gate.enabled = true;
    out.push(("EKF + chi-square gate", gate));
    // The NLOS hypotheses on the scenario's own settings otherwise (profiles included).
    let mut hyp = base.clone();
    without_profile_overrides(&mut hyp);
    hyp.tracking.nlos.method = NlosMethod::Hypotheses;
    hyp.tracking.gate.enabled = false;
    out.push(("EKF + NLOS hypotheses", hyp));
    if !base.obstacles.is_empty() {
        // What the obstacle map (`[[obstacles]]`) adds to the file as shipped.
        let mut blind = base.clone();
        blind.obstacles.clear();
        out.push(("EKF, as configured, without the obstacle map", blind));
    }
    out.push((AS_CONFIGURED, base.clone()));
    out
}

/// Removes from the profiles the settings the variants vary (NLOS method and ETOA window,
/// gate, scale correction), so a variant's one change applies to every tag; the profiles'
/// models and noises stay.
fn without_profile_overrides(f: &mut Facility) {
    for p in &mut f.tracking.profiles {
        for key in ["gate", "scale_correction", "scale_smoothing_s"] {
            p.settings.remove(key);
        }
        if let Some(n) = p.settings.get_mut("nlos").and_then(|v| v.as_table_mut()) {
            n.remove("method");
            n.remove("etoa_window");
        }
    }
}

/// The variant that gets per-class rows.
const AS_CONFIGURED: &str = "EKF, as configured";

/// Computes the rows for one scenario.
///
/// # Errors
/// The scenario cannot be simulated.
#[allow(clippy::too_many_lines)]
pub fn scenario_rows(
    name: &str,
    scenario: &sim::Scenario,
    seed: Option<u64>,
    filter: &RowFilter,
) -> anyhow::Result<Vec<Row>> {
    let (frames, truth) = sim::run_all(scenario, seed).context("simulation")?;
    let facility = &scenario.facility;
    let mut samples: BTreeMap<String, Vec<(f64, Vector3<f64>)>> = BTreeMap::new();
    for s in &truth {
        samples
            .entry(s.tag.as_str().to_owned())
            .or_default()
            .push((s.t, Vector3::from(s.position)));
    }
    let tracks: BTreeMap<String, TruthTrack> = samples
        .iter()
        .map(|(k, v)| (k.clone(), TruthTrack::new(v.clone())))
        .collect();

    let mut rows = Vec::new();
    for (method, f) in variants(facility) {
        if !filter.keeps(method) {
            continue;
        }
        let mut set = TrackerSet::new(Arc::new(Layout::new(&f)));
        let mut ests = Vec::new();
        for fr in &frames {
            set.push(fr.clone(), &mut ests);
        }
        set.flush(&mut ests);
        let mut all = Tally::new();
        let mut by_class: BTreeMap<&str, Tally> = BTreeMap::new();
        for e in &ests {
            let Some(p) = tracks.get(e.tag.as_str()).and_then(|t| t.at(e.t)) else {
                continue;
            };
            all.push(e, p);
            if method == AS_CONFIGURED {
                by_class
                    .entry(tag_class(e.tag.as_str()))
                    .or_default()
                    .push(e, p);
            }
        }
        rows.push(Row::tracked(name, method, &all));
        if by_class.len() > 1 {
            for (class, tally) in &by_class {
                rows.push(Row::tracked(
                    name,
                    format!("{method}: {}", class_label(class)),
                    tally,
                ));
            }
        }
    }

    if !filter.only.is_empty() {
        return Ok(rows);
    }
    // Snapshot solves and the CRLB, epoch by epoch.
    let epochs = group_epochs(facility, &frames);
    let sigmas = measured_sigmas(facility, &frames, &tracks);
    let dims = facility.tracking.dims();
    // The simulator as an oracle of which links were NLOS (it draws nothing when asked).
    let oracle = sim::Simulator::new(scenario, seed).context("simulation")?;
    let tag_index: HashMap<&str, usize> = oracle
        .tag_ids()
        .enumerate()
        .map(|(i, t)| (t.as_str(), i))
        .collect();
    let mut snap_err = Vec::new();
    let mut crlb = Vec::new();
    let (mut los_only, mut inflated) = (Vec::new(), Vec::new());
    let (mut los_unbounded, mut inflated_unbounded) = (0usize, 0usize);
    let (mut links_total, mut links_nlos) = (0usize, 0usize);
    for ep in &epochs {
        let anchors: Vec<Vector3<f64>> = ep
            .ranges
            .iter()
            .map(|(i, _)| facility.anchors[*i].position())
            .collect();
        let ranges: Vec<f64> = ep.ranges.iter().map(|(_, r)| *r).collect();
        let Some(truth_p) = tracks.get(ep.tag.as_str()).and_then(|t| t.at(ep.t)) else {
            continue;
        };
        if let Ok(fit) = solve::snapshot(&anchors, &ranges, None, dims, Side::Below) {
            snap_err.push((fit.position - truth_p).norm());
        }
        let s: Vec<f64> = ep
            .ranges
            .iter()
            .map(|(i, _)| {
                sigmas
                    .get(&facility.anchors[*i].ranging)
                    .copied()
                    .unwrap_or(0.0)
                    .max(1e-6)
            })
            .collect();
        if let Ok(b) = geometry::crlb_rms_m(&anchors, truth_p, dims, &s) {
            crlb.push(b);
        }

        // The fair bounds, at the epoch's own truth sample: the instant (and place) the
        // simulator measured every range of the epoch.
        let (Some(&tag), Some((t_s, p))) = (
            tag_index.get(ep.tag.as_str()),
            samples
                .get(ep.tag.as_str())
                .and_then(|v| epoch_sample(v, ep.t)),
        ) else {
            continue;
        };
        let mut links = Vec::with_capacity(ep.ranges.len());
        for ((i, _), sigma_m) in ep.ranges.iter().zip(&s) {
            let nlos_excess_variance_m2 = match oracle.link_truth(*i, tag, t_s, p.into()) {
                Some(LinkTruth::Nlos {
                    excess_variance_m2, ..
                }) => Some(excess_variance_m2),
                // A frame arrived, so the link was not lost when measured.
                _ => None,
            };
            links_total += 1;
            links_nlos += usize::from(nlos_excess_variance_m2.is_some());
            links.push(BoundLink {
                anchor_m: facility.anchors[*i].position(),
                sigma_m: *sigma_m,
                nlos_excess_variance_m2,
            });
        }
        match epoch_crlb_m(&links, p, dims, NlosTreatment::Drop) {
            Ok(b) => los_only.push(b),
            Err(_) => los_unbounded += 1,
        }
        match epoch_crlb_m(&links, p, dims, NlosTreatment::Inflate) {
            Ok(b) => inflated.push(b),
            Err(_) => inflated_unbounded += 1,
        }
    }
    rows.push(Row::new(
        name,
        "snapshot NLLS (each epoch alone)",
        ErrorSummary::of(&snap_err),
    ));
    rows.push(Row::new(
        name,
        format!(
            "Cramér-Rao bound, per epoch (sigma {})",
            sigmas
                .iter()
                .map(|(k, v)| format!("{k:?} {v:.4} m"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        ErrorSummary::of(&crlb),
    ));
    if links_nlos > 0 {
        let epochs_n = los_only.len() + los_unbounded;
        let pct = |k: usize| {
            #[allow(clippy::cast_precision_loss)]
            let v = 100.0 * k as f64 / epochs_n.max(1) as f64;
            v
        };
        #[allow(clippy::cast_precision_loss)]
        let nlos_pct = 100.0 * links_nlos as f64 / links_total as f64;
        rows.push(Row {
            unbounded_epochs: Some(los_unbounded),
            ..Row::new(
                name,
                format!(
                    "Cramér-Rao bound, LOS links only ({nlos_pct:.1} % of ranges NLOS left \
                     out; {los_unbounded} epochs, {:.1} %, unbounded, not in n)",
                    pct(los_unbounded)
                ),
                ErrorSummary::of(&los_only),
            )
        });
        rows.push(Row {
            unbounded_epochs: Some(inflated_unbounded),
            ..Row::new(
                name,
                format!(
                    "Cramér-Rao bound, NLOS links inflated by their excess spread \
                     ({inflated_unbounded} epochs, {:.1} %, unbounded, not in n)",
                    pct(inflated_unbounded)
                ),
                ErrorSummary::of(&inflated),
            )
        });
    }
    Ok(rows)
}

/// The truth sample of the epoch that starts at `t` (the latest sample at or before it: the
/// epoch's first frame may be a later slot when the first anchors gave no frame), with its
/// time.
fn epoch_sample(samples: &[(f64, Vector3<f64>)], t: f64) -> Option<(f64, Vector3<f64>)> {
    let i = samples.partition_point(|(ts, _)| *ts <= t + 1e-9);
    i.checked_sub(1).map(|i| samples[i])
}

struct SnapEpoch {
    tag: TagId,
    t: f64,
    ranges: Vec<(usize, f64)>,
}

/// Groups ranging frames into epochs per tag, as the tracker does (frames are in time order).
fn group_epochs(facility: &Facility, frames: &[Frame]) -> Vec<SnapEpoch> {
    let window = facility.tracking.epoch_window_s;
    let index: HashMap<&str, usize> = facility
        .anchors
        .iter()
        .enumerate()
        .map(|(i, a)| (a.id.as_str(), i))
        .collect();
    let mut open: HashMap<TagId, SnapEpoch> = HashMap::new();
    let mut done = Vec::new();
    for f in frames {
        let Some(a) = f.anchor() else { continue };
        let Some(&i) = index.get(a.as_str()) else {
            continue;
        };
        let Ok(r) = ranging::range_m(&f.body, &facility.anchors[i]) else {
            continue;
        };
        match open.get_mut(&f.tag) {
            Some(ep) if f.t - ep.t <= window => ep.ranges.push((i, r)),
            _ => {
                if let Some(ep) = open.insert(
                    f.tag.clone(),
                    SnapEpoch {
                        tag: f.tag.clone(),
                        t: f.t,
                        ranges: vec![(i, r)],
                    },
                ) {
                    done.push(ep);
                }
            }
        }
    }
    done.extend(open.into_values());
    done
}

/// Range noise sigma per technology, measured from the simulated frames against the truth: a
/// proportional bias `r = (1 + b) d` is fitted by least squares and removed, then the standard
/// deviation of the residuals within 3 robust sigmas of their median (which leaves out NLOS
/// excess) is taken.
fn measured_sigmas(
    facility: &Facility,
    frames: &[Frame],
    tracks: &BTreeMap<String, TruthTrack>,
) -> BTreeMap<Ranging, f64> {
    let mut pairs: BTreeMap<Ranging, Vec<(f64, f64)>> = BTreeMap::new();
    for f in frames {
        let Some(a) = f.anchor() else { continue };
        let Some(anchor) = facility.anchor(a.as_str()) else {
            continue;
        };
        let Ok(r) = ranging::range_m(&f.body, anchor) else {
            continue;
        };
        let Some(p) = tracks.get(f.tag.as_str()).and_then(|t| t.at(f.t)) else {
            continue;
        };
        pairs
            .entry(anchor.ranging)
            .or_default()
            .push((r, (p - anchor.position()).norm()));
    }
    pairs
        .into_iter()
        .filter_map(|(k, v)| {
            if v.len() < 3 {
                return None;
            }
            // The median ratio, not least squares: NLOS excess must not bend the fit.
            let mut ratios: Vec<f64> = v
                .iter()
                .filter(|(_, d)| *d > 1e-6)
                .map(|(r, d)| r / d)
                .collect();
            ratios.sort_by(f64::total_cmp);
            let gain = ratios.get(ratios.len() / 2).copied().unwrap_or(1.0);
            let mut e: Vec<f64> = v.iter().map(|(r, d)| r - gain * d).collect();
            e.sort_by(f64::total_cmp);
            let med = e[e.len() / 2];
            let mut dev: Vec<f64> = e.iter().map(|x| (x - med).abs()).collect();
            dev.sort_by(f64::total_cmp);
            let robust = dev[dev.len() / 2] * 1.4826;
            let keep: Vec<f64> = e
                .into_iter()
                .filter(|x| (x - med).abs() <= 3.0 * robust.max(1e-9))
                .collect();
            #[allow(clippy::cast_precision_loss)]
            let n = keep.len() as f64;
            let mean = keep.iter().sum::<f64>() / n;
            let var = keep.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
            Some((k, var.sqrt()))
        })
        .collect()
}

/// Runs the tool: a Markdown table to `out`.
///
/// # Errors
/// Unreadable or invalid scenario files; a scenario that cannot be simulated.
pub fn run(args: &AccuracyArgs, mut out: impl Write) -> anyhow::Result<()> {
    let filter = RowFilter {
        only: args.only.clone(),
    };
    let tracking = match &args.tracking {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read {}", p.display()))?;
            let f = Facility::from_toml(&text)
                .with_context(|| format!("{}: not a valid [tracking] table", p.display()))?;
            Some(f.tracking)
        }
        None => None,
    };
    let mut all = Vec::new();
    writeln!(
        out,
        "| scenario | method | n | mean (m) | RMSE (m) | p95 (m) | max (m) | mean NEES | in 95 % ellipse (%) |"
    )?;
    writeln!(out, "|---|---|---:|---:|---:|---:|---:|---:|---:|")?;
    for path in &args.scenarios {
        let mut scenario = super::load_scenario(path)?;
        if let (Some(d), Some(sim)) = (args.duration_s, scenario.simulation.as_mut()) {
            sim.duration_s = sim.duration_s.min(d);
        }
        if let Some(t) = &tracking {
            scenario.facility.tracking = t.clone();
        }
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let rows = scenario_rows(&name, &scenario, args.seed, &filter)?;
        for r in &rows {
            let consistency = r.consistency.map_or_else(
                || "- | -".to_owned(),
                |c| format!("{:.2} | {:.1}", c.mean_nees, c.coverage_95_pct),
            );
            match &r.errors {
                Some(s) => writeln!(
                    out,
                    "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {consistency} |",
                    r.scenario, r.method, s.n, s.mean_m, s.rmse_m, s.p95_m, s.max_m
                )?,
                None => writeln!(
                    out,
                    "| {} | {} | 0 | - | - | - | - | {consistency} |",
                    r.scenario, r.method
                )?,
            }
        }
        all.extend(rows);
    }
    if let Some(p) = &args.json {
        std::fs::write(p, serde_json::to_string_pretty(&all)?)
            .with_context(|| format!("cannot write {}", p.display()))?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn classes_from_ids() {
        assert_eq!(tag_class("R01"), "R");
        assert_eq!(tag_class("P12"), "P");
        assert_eq!(tag_class("cart-3"), "cart");
        assert_eq!(tag_class("7"), "");
        assert_eq!(class_label("R"), "robots (R*)");
        assert_eq!(class_label("AB"), "tags AB*");
    }

    #[test]
    fn epoch_sample_is_the_latest_at_or_before() {
        let v = vec![
            (1.0, Vector3::new(1.0, 0.0, 0.0)),
            (2.0, Vector3::new(2.0, 0.0, 0.0)),
        ];
        assert!(epoch_sample(&v, 0.5).is_none());
        assert_eq!(epoch_sample(&v, 1.0).unwrap().0, 1.0);
        assert_eq!(epoch_sample(&v, 1.004).unwrap().0, 1.0);
        assert_eq!(epoch_sample(&v, 2.5).unwrap().0, 2.0);
    }

    /// Four UWB anchors and a box in front of A4 that both tags' links to it cross: the table
    /// gets per-class rows with consistency, and both fair bounds with their unbounded
    /// epochs counted, not dropped.
    #[test]
    fn rows_of_a_small_nlos_floor() {
        let text = r#"
[[anchors]]
id = "A1"
position = [0.0, 0.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "A2"
position = [10.0, 0.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "A3"
position = [0.0, 10.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "A4"
position = [10.0, 10.0, 2.0]
ranging = "uwb"
[tracking]
tag_height_m = 1.0
process_noise = 0.05
range_variance = 0.01
initial_position = [5.0, 5.0]
[simulation]
duration_s = 20.0
rf_frames = "range"
[[simulation.obstacles]]
min = [8.0, 8.0, 0.0]
max = [9.0, 9.0, 3.0]
excess_m = [0.3, 2.0]
[[simulation.tags]]
id = "R1"
rate_hz = 5.0
path = { kind = "stationary", position = [4.0, 4.0] }
[[simulation.tags]]
id = "P1"
rate_hz = 5.0
path = { kind = "stationary", position = [6.0, 5.0] }
"#;
        let sc = sim::Scenario::from_toml(text).unwrap();
        let rows = scenario_rows("t.toml", &sc, Some(3), &RowFilter::default()).unwrap();
        let find = |m: &str| {
            rows.iter()
                .find(|r| r.method.starts_with(m))
                .unwrap_or_else(|| panic!("no row {m}: {rows:#?}"))
        };
        let all = find("EKF, as configured");
        let c = all.consistency.unwrap();
        assert_eq!(c.n, all.errors.unwrap().n);
        let robots = find("EKF, as configured: robots");
        let people = find("EKF, as configured: people");
        assert_eq!(
            robots.errors.unwrap().n + people.errors.unwrap().n,
            all.errors.unwrap().n
        );
        assert!(robots.consistency.is_some());
        assert!(find("EKF, plain").consistency.is_some());
        assert!(find("snapshot").consistency.is_none());
        // Both tags see A4 behind the box: one NLOS link of four each epoch; three LOS links
        // bound the position, so nothing is unbounded.
        let los = find("Cramér-Rao bound, LOS links only");
        let inflated = find("Cramér-Rao bound, NLOS links inflated");
        assert!(los.consistency.is_none() && inflated.consistency.is_none());
        assert!(
            los.method.contains("25.0 % of ranges NLOS"),
            "{}",
            los.method
        );
        assert_eq!(los.unbounded_epochs, Some(0));
        assert_eq!(inflated.unbounded_epochs, Some(0));
        let (l, i) = (los.errors.unwrap(), inflated.errors.unwrap());
        assert_eq!(l.n, 200);
        assert_eq!(i.n, 200);
        // More information, a lower bound; the all-links row treats NLOS as LOS, lower still.
        let today = find("Cramér-Rao bound, per epoch").errors.unwrap();
        assert!(
            today.mean_m < i.mean_m && i.mean_m < l.mean_m,
            "{today:?} {i:?} {l:?}"
        );
    }
}
