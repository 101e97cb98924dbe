//! `belfryd accuracy`: the accuracy table of `docs/accuracy.md`.
//!
//! For each scenario file it simulates the facility (seeded), runs the tracker in several
//! configurations over the very same frames, also solves each epoch alone (snapshot NLLS), and
//! compares everything with the ground truth. Beside them it prints the Cramér-Rao figure: the
//! mean over epochs of `sqrt(trace(CRLB))` at the true position, with the range noise sigma of
//! each technology measured from the simulated line-of-sight ranges (bias removed) rather than
//! taken from the configuration. The CRLB is a per-epoch (snapshot) bound: a filter with a
//! motion model averages over epochs and can go below it.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::PathBuf;
use std::sync::Arc;

use anyhow::Context;
use belfry_core::accuracy::{ErrorSummary, TruthTrack};
use belfry_core::config::{Facility, NlosMethod};
use belfry_core::geometry;
use belfry_core::ranging;
use belfry_core::sim;
use belfry_core::solve::{self, Side};
use belfry_core::tracker::{Layout, TrackerSet};
use belfry_core::{HasPosition, Vector3};
use belfry_proto::api::{Estimate, Ranging};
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
}

/// The tracker configurations compared; each is the scenario's own settings with one change.
fn variants(base: &Facility) -> Vec<(&'static str, Facility)> {
    let mut out = Vec::new();
    let has_css = base.anchors.iter().any(|a| a.ranging == Ranging::Css);
    let mut plain = base.clone();
    plain.tracking.scale_correction = false;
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
    out.push(("EKF + ETOA", etoa));
    let mut gate = plain.clone();
    gate.tracking.gate.enabled = true;
    out.push(("EKF + chi-square gate", gate));
    out.push(("EKF, as configured", base.clone()));
    out
}

/// Computes the rows for one scenario.
///
/// # Errors
/// The scenario cannot be simulated.
pub fn scenario_rows(
    name: &str,
    scenario: &sim::Scenario,
    seed: Option<u64>,
) -> anyhow::Result<Vec<Row>> {
    let (frames, truth) = sim::run_all(scenario, seed).context("simulation")?;
    let facility = &scenario.facility;
    let mut tracks: BTreeMap<String, Vec<(f64, Vector3<f64>)>> = BTreeMap::new();
    for s in &truth {
        tracks
            .entry(s.tag.as_str().to_owned())
            .or_default()
            .push((s.t, Vector3::from(s.position)));
    }
    let tracks: BTreeMap<String, TruthTrack> = tracks
        .into_iter()
        .map(|(k, v)| (k, TruthTrack::new(v)))
        .collect();
    let errors_of = |ests: &[Estimate]| -> Vec<f64> {
        ests.iter()
            .filter_map(|e| {
                let p = tracks.get(e.tag.as_str())?.at(e.t)?;
                Some((e.position() - p).norm())
            })
            .collect()
    };

    let mut rows = Vec::new();
    for (method, f) in variants(facility) {
        let mut set = TrackerSet::new(Arc::new(Layout::new(&f)));
        let mut ests = Vec::new();
        for fr in &frames {
            set.push(fr.clone(), &mut ests);
        }
        set.flush(&mut ests);
        rows.push(Row {
            scenario: name.to_owned(),
            method: method.to_owned(),
            errors: ErrorSummary::of(&errors_of(&ests)),
        });
    }

    // Snapshot solves and the CRLB, epoch by epoch.
    let epochs = group_epochs(facility, &frames);
    let sigmas = measured_sigmas(facility, &frames, &tracks);
    let dims = facility.tracking.dims();
    let mut snap_err = Vec::new();
    let mut crlb = Vec::new();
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
    }
    rows.push(Row {
        scenario: name.to_owned(),
        method: "snapshot NLLS (each epoch alone)".into(),
        errors: ErrorSummary::of(&snap_err),
    });
    rows.push(Row {
        scenario: name.to_owned(),
        method: format!(
            "Cramér-Rao bound, per epoch (sigma {})",
            sigmas
                .iter()
                .map(|(k, v)| format!("{k:?} {v:.4} m"))
                .collect::<Vec<_>>()
                .join(", ")
        ),
        errors: ErrorSummary::of(&crlb),
    });
    Ok(rows)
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
    let mut all = Vec::new();
    writeln!(
        out,
        "| scenario | method | n | mean (m) | RMSE (m) | p95 (m) | max (m) |"
    )?;
    writeln!(out, "|---|---|---:|---:|---:|---:|---:|")?;
    for path in &args.scenarios {
        let scenario = super::load_scenario(path)?;
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        let rows = scenario_rows(&name, &scenario, args.seed)?;
        for r in &rows {
            match &r.errors {
                Some(s) => writeln!(
                    out,
                    "| {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} |",
                    r.scenario, r.method, s.n, s.mean_m, s.rmse_m, s.p95_m, s.max_m
                )?,
                None => writeln!(out, "| {} | {} | 0 | - | - | - | - |", r.scenario, r.method)?,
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
