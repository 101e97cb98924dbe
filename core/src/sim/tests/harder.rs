//! The harder simulator's effects, each against an independent computation: the field's
//! correlation, a still tag's fixed bias, the tail's share, the moments the link truth
//! reports, survey errors, outages, body shadowing, detection loss, soft obstacles, dwells
//! and the validation of their keys. Shares are checked within about four binomial standard
//! deviations, so a correct simulator passes and a wrong rate fails.

use super::excess::{ExcessDist, Field, Tail, max_moments};
use super::streams::{Purpose, stream};
use super::*;

/// Two UWB anchors 10 m apart at 2 m height, `range` frames (the default 60 s; a test may
/// add `[simulation]` keys right after it).
const PAIR: &str = r#"
[[anchors]]
id = "A"
position = [0.0, 0.0, 2.0]
ranging = "uwb"
[[anchors]]
id = "B"
position = [10.0, 0.0, 2.0]
ranging = "uwb"
[tracking]
tag_height_m = 1.0
[simulation]
rf_frames = "range"
"#;

/// A box across the link from A to a tag near x = 5 (and not B's).
const WALL: &str = "[[simulation.obstacles]]\nmin = [2.0, -1.0, 0.0]\nmax = [3.0, 1.0, 3.0]\n";

fn still_tag(x: f64, y: f64, rate_hz: f64) -> String {
    format!(
        "[[simulation.tags]]\nid = \"T1\"\nrate_hz = {rate_hz}\nphase_s = 0.0\n\
         path = {{ kind = \"stationary\", position = [{x}, {y}] }}\n"
    )
}

/// Excess (measured minus true range, from the true anchor position) of every frame, per
/// anchor id, with the epoch time since the start.
fn excesses(f: &Scenario) -> HashMap<String, Vec<(f64, f64)>> {
    let sim = Simulator::new(f, None).unwrap();
    let start = sim.start_t();
    let truth_anchor: Vec<[f64; 3]> = (0..f.facility.anchors.len())
        .map(|i| sim.true_anchor_position(i).unwrap())
        .collect();
    let mut last = [0.0; 3];
    let mut last_t = 0.0;
    let mut out: HashMap<String, Vec<(f64, f64)>> = HashMap::new();
    for e in sim {
        match e {
            Event::Truth(s) => {
                last = s.position;
                last_t = s.t - start;
            }
            Event::Frame(fr) => {
                let Body::Range {
                    anchor, distance_m, ..
                } = &fr.body
                else {
                    continue;
                };
                let i = f
                    .facility
                    .anchors
                    .iter()
                    .position(|a| &a.id == anchor)
                    .unwrap();
                out.entry(anchor.as_str().to_owned())
                    .or_default()
                    .push((last_t, distance_m - dist(truth_anchor[i], last)));
            }
        }
    }
    out
}

fn corr(xs: &[(f64, f64)]) -> f64 {
    let n = xs.len() as f64;
    let (ma, mb) = xs
        .iter()
        .fold((0.0, 0.0), |(a, b), x| (a + x.0 / n, b + x.1 / n));
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for &(a, b) in xs {
        sab += (a - ma) * (b - mb);
        saa += (a - ma) * (a - ma);
        sbb += (b - mb) * (b - mb);
    }
    sab / (saa * sbb).sqrt()
}

/// Over many independent fields, the value at two points 0.1 m apart is nearly the same,
/// at one correlation length it has the Gaussian kernel's correlation exp(-1/2) = 0.61, and
/// 10 m apart none (each correlation from 3000 pairs: standard error at most 0.018).
#[test]
fn the_field_is_smooth_and_decorrelates_over_distance() {
    let fields: Vec<Field> = (0..3000)
        .map(|i| {
            Field::new(
                1.5,
                24,
                &mut stream(7, "field", &i.to_string(), Purpose::Field),
            )
        })
        .collect();
    let at = |dx: f64| -> f64 {
        let pairs: Vec<(f64, f64)> = fields
            .iter()
            .map(|f| (f.value(3.0, 4.0), f.value(3.0 + dx, 4.0)))
            .collect();
        corr(&pairs)
    };
    let (near, one, far) = (at(0.1), at(1.5), at(10.0));
    assert!(near > 0.99, "0.1 m: {near}");
    assert!((one - (-0.5f64).exp()).abs() < 0.06, "1.5 m: {one}");
    assert!(far.abs() < 0.07, "10 m: {far}");
    // The marginal is standard normal: the mean and variance over the fields.
    let v: Vec<f64> = fields.iter().map(|f| f.value(3.0, 4.0)).collect();
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / v.len() as f64;
    assert!(mean.abs() < 0.08 && (var - 1.0).abs() < 0.1, "{mean} {var}");
}

fn field_scenario(extra: &str, tags: &str) -> Scenario {
    noiseless(&format!(
        "{PAIR}[simulation.excess]\nfield = true\n{extra}\n{WALL}excess_m = [0.3, 2.0]\n{tags}"
    ))
}

/// A still tag keeps its bias epoch after epoch (the field), where the plain model redraws
/// it; the link truth reports that fixed value and the marginal moments.
#[test]
fn a_still_tag_keeps_its_bias() {
    let f = field_scenario("", &still_tag(5.0, 0.0, 10.0));
    let ex = excesses(&f);
    let a = &ex["A"];
    assert_eq!(a.len(), 600);
    let first = a[0].1;
    assert!((0.3..=2.0).contains(&first), "{first}");
    assert!(a.iter().all(|x| (x.1 - first).abs() < 1e-9), "{first}");
    assert!(ex["B"].iter().all(|x| x.1.abs() < 1e-9));
    let sim = Simulator::new(&f, None).unwrap();
    let t = sim.start_t();
    let Some(LinkTruth::Nlos {
        excess_mean_m,
        excess_variance_m2,
        fixed_excess_m: Some(fixed),
    }) = sim.link_truth(0, 0, t, [5.0, 0.0, 1.0])
    else {
        panic!("NLOS with a fixed excess expected");
    };
    assert!((fixed - first).abs() < 1e-9, "{fixed} {first}");
    assert!((excess_mean_m - 1.15).abs() < 1e-12);
    assert!((excess_variance_m2 - 1.7 * 1.7 / 12.0).abs() < 1e-12);

    // Without the field the same link redraws its excess every epoch.
    let plain = noiseless(&format!(
        "{PAIR}{WALL}excess_m = [0.3, 2.0]\n{}",
        still_tag(5.0, 0.0, 10.0)
    ));
    let a = &excesses(&plain)["A"];
    let spread = a.iter().map(|x| (x.1 - a[0].1).abs()).fold(0.0, f64::max);
    assert!(spread > 1.0, "{spread}");
}

/// A tag walking at 0.1 m/s sees the field's excess change smoothly: 1 cm per epoch moves it
/// by a small fraction of its range, while per-epoch draws jump by about a third of it.
#[test]
fn a_moving_tag_sees_a_smooth_excess() {
    let tag = "[[simulation.tags]]\nid = \"T1\"\nrate_hz = 10.0\nspeed_mps = 0.1\n\
               path = { kind = \"line\", from = [5.0, -0.8], to = [5.0, 0.8] }\n";
    let f = field_scenario("", tag);
    let a = &excesses(&f)["A"];
    assert!(a.len() > 300);
    let max_step = a
        .windows(2)
        .map(|w| (w[1].1 - w[0].1).abs())
        .fold(0.0, f64::max);
    assert!(max_step < 0.05, "{max_step}");
    let total = a.iter().map(|x| x.1).fold(f64::MIN, f64::max)
        - a.iter().map(|x| x.1).fold(f64::MAX, f64::min);
    assert!(total > 0.05, "the excess changes along 1.6 m: {total}");
}

/// The tail's share above 3 m is `tail_share`, per epoch (20000 draws: standard deviation
/// 0.0015) and over the field (6000 independent points, one per anchor field: 0.0028).
#[test]
fn the_log_normal_tail_has_its_share() {
    let tail = "tail_share = 0.05\ntail_from_m = 3.0\ntail_median_m = 1.0\ntail_sigma = 0.7\n";
    let f = noiseless(&format!(
        "{PAIR}duration_s = 2000.0\n[simulation.excess]\n{tail}\n{WALL}excess_m = [0.3, 2.0]\n{}",
        still_tag(5.0, 0.0, 10.0)
    ));
    let a = &excesses(&f)["A"];
    assert_eq!(a.len(), 20_000);
    let share = a.iter().filter(|x| x.1 > 3.0).count() as f64 / a.len() as f64;
    assert!((share - 0.05).abs() < 0.006, "per epoch: {share}");
    assert!(a.iter().all(|x| x.1 <= 2.0 + 1e-9 || x.1 > 3.0));
    // Mean and variance of the draws against the link truth's numeric moments (standard
    // errors: mean 0.006 m, variance about 3 %).
    let n = a.len() as f64;
    let mean = a.iter().map(|x| x.1).sum::<f64>() / n;
    let var = a.iter().map(|x| (x.1 - mean).powi(2)).sum::<f64>() / n;
    let sim = Simulator::new(&f, None).unwrap();
    let Some(LinkTruth::Nlos {
        excess_mean_m,
        excess_variance_m2,
        fixed_excess_m: None,
    }) = sim.link_truth(0, 0, sim.start_t(), [5.0, 0.0, 1.0])
    else {
        panic!("NLOS drawn per epoch expected");
    };
    assert!(
        (mean - excess_mean_m).abs() < 0.03,
        "{mean} {excess_mean_m}"
    );
    assert!(
        (var / excess_variance_m2 - 1.0).abs() < 0.15,
        "{var} {excess_variance_m2}"
    );

    // Over the field: the quantile at Phi(g) of independent fields.
    let dist = ExcessDist {
        lo_m: 0.3,
        hi_m: 2.0,
        tail: Some(Tail {
            share: 0.05,
            from_m: 3.0,
            median_m: 1.0,
            sigma: 0.7,
        }),
    };
    let n = 6000;
    let above = (0..n)
        .filter(|i| {
            let field = Field::new(1.5, 24, &mut stream(3, "f", &i.to_string(), Purpose::Field));
            dist.quantile(field.uniform(1.0, 2.0)) > 3.0
        })
        .count();
    let share = above as f64 / f64::from(n);
    assert!((share - 0.05).abs() < 0.012, "field: {share}");
}

/// The numeric moments agree with closed forms: the uniform cases of
/// `max_uniform_moments`, and one mixture (`E[L] = m e^(s^2/2)`, `E[L^2] = m^2 e^(2 s^2)`).
#[test]
fn excess_moments_with_a_tail_by_hand() {
    let (m, v) = max_moments(&[ExcessDist::uniform(0.0, 1.0), ExcessDist::uniform(0.0, 1.0)]);
    assert!((m - 2.0 / 3.0).abs() < 1e-9 && (v - 1.0 / 18.0).abs() < 1e-9);
    let (p, lo, hi, from, med, s) = (0.05, 0.3, 2.0, 3.0, 1.0, 0.7_f64);
    let d = ExcessDist {
        lo_m: lo,
        hi_m: hi,
        tail: Some(Tail {
            share: p,
            from_m: from,
            median_m: med,
            sigma: s,
        }),
    };
    let el = med * (s * s / 2.0).exp();
    let el2 = med * med * (2.0 * s * s).exp();
    let mean = (1.0 - p) * (lo + hi) / 2.0 + p * (from + el);
    let e2 =
        (1.0 - p) * (lo * lo + lo * hi + hi * hi) / 3.0 + p * (from * from + 2.0 * from * el + el2);
    let (m, v) = max_moments(&[d]);
    assert!((m - mean).abs() < 1e-4, "{m} {mean}");
    assert!(
        (v - (e2 - mean * mean)).abs() < 1e-3,
        "{v} {}",
        e2 - mean * mean
    );
}

/// Survey errors: the RMS length of 400 anchors' drawn errors is the configured 7 cm (its
/// relative standard error is about 2 %), ranges follow the true positions, and a
/// per-anchor override is exact.
#[test]
fn survey_errors_have_the_configured_rms() {
    let mut text = String::new();
    for i in 0..400 {
        text.push_str(&format!(
            "[[anchors]]\nid = \"A{i}\"\nposition = [{}.0, {}.0, 3.0]\nranging = \"uwb\"\n",
            i % 20,
            i / 20
        ));
    }
    text.push_str(
        "[simulation]\nduration_s = 1.0\nanchor_stagger_s = 0.0\nanchor_survey_error_m = 0.07\n\
         [[simulation.tags]]\nid = \"T1\"\nrate_hz = 1.0\n\
         path = { kind = \"stationary\", position = [1.0, 1.0] }\n\
         [[simulation.anchors]]\nid = \"A5\"\nsurvey_error_m = [0.1, -0.05, 0.02]\n",
    );
    let f = facility(&text);
    let sim = Simulator::new(&f, None).unwrap();
    let mut sum2 = 0.0;
    let mut n = 0.0;
    for (i, a) in f.facility.anchors.iter().enumerate() {
        let t = sim.true_anchor_position(i).unwrap();
        let e: Vec<f64> = (0..3).map(|k| t[k] - a.position[k]).collect();
        if i == 5 {
            for (x, y) in e.iter().zip([0.1, -0.05, 0.02]) {
                assert!((x - y).abs() < 1e-12, "{e:?}");
            }
            continue;
        }
        sum2 += e.iter().map(|x| x * x).sum::<f64>();
        n += 1.0;
    }
    let rms = (sum2 / n).sqrt();
    assert!((rms - 0.07).abs() < 0.007, "{rms}");
    // Without the key the anchors are where the file says.
    let f = facility(&text.replace("anchor_survey_error_m = 0.07", ""));
    let sim = Simulator::new(&f, None).unwrap();
    assert_eq!(
        sim.true_anchor_position(7),
        Some(f.facility.anchors[7].position)
    );
}

/// A listed outage silences its anchor (frames and link truth) within its window only; the
/// random outages are as frequent and as long as configured.
#[test]
fn an_outage_silences_its_anchor() {
    let f = noiseless(&format!(
        "{PAIR}[[simulation.outages]]\nanchor = \"A\"\nfrom_s = 10.0\nto_s = 20.0\n{}",
        still_tag(5.0, 0.0, 10.0)
    ));
    let ex = excesses(&f);
    assert_eq!(ex["A"].len(), 500);
    assert!(ex["A"].iter().all(|x| !(10.0..20.0).contains(&x.0)));
    assert_eq!(ex["B"].len(), 600);
    let sim = Simulator::new(&f, None).unwrap();
    let t = sim.start_t();
    let p = [5.0, 0.0, 1.0];
    assert_eq!(sim.link_truth(0, 0, t + 15.0, p), Some(LinkTruth::Lost));
    assert_eq!(sim.link_truth(0, 0, t + 25.0, p), Some(LinkTruth::Los));
    assert_eq!(sim.link_truth(1, 0, t + 15.0, p), Some(LinkTruth::Los));
    assert_eq!(
        sim.outages(0).collect::<Vec<_>>(),
        vec![(t + 10.0, t + 20.0)]
    );

    // Random outages: one per 10 minutes of uptime, 60-120 s long, over 100 hours: a cycle
    // of uptime and outage lasts 690 s on average (standard deviation 600 s), so about 522
    // outages (standard deviation 20) per anchor, silent 90 / 690 = 13 % of the time.
    let f = facility(&format!(
        "{PAIR}outage_rate_per_h = 6.0\noutage_duration_s = [60.0, 120.0]\n{}",
        still_tag(5.0, 0.0, 1.0)
    ));
    let sim = Simulator::with_options(
        &f,
        &SimOptions {
            duration_s: Some(360_000.0),
            ..SimOptions::default()
        },
    )
    .unwrap();
    for anchor in 0..2 {
        let w: Vec<(f64, f64)> = sim.outages(anchor).collect();
        assert!((440..610).contains(&w.len()), "{}", w.len());
        assert!(w.iter().all(|(a, b)| (59.999..=120.001).contains(&(b - a))));
        let silent = w.iter().map(|(a, b)| b - a).sum::<f64>() / 360_000.0;
        assert!((silent - 0.1304).abs() < 0.02, "{silent}");
    }
}

/// Body shadowing hits only the anchors behind the walking direction: walking east, A (west)
/// carries 0.1-0.8 m and loses about 20 % of its frames while B is clean; walking back the
/// roles swap. The link truth agrees epoch by epoch.
#[test]
fn body_shadowing_hits_only_the_anchors_behind() {
    let tag = "[[simulation.tags]]\nid = \"P1\"\nrate_hz = 10.0\nphase_s = 0.0\nspeed_mps = 1.0\n\
               body_shadowing = { excess_m = [0.1, 0.8], loss = 0.2, half_angle_deg = 60.0 }\n\
               path = { kind = \"line\", from = [3.0, 0.5], to = [7.0, 0.5], start_m = 0.5 }\n";
    let f = noiseless(&format!("{PAIR}duration_s = 600.0\n{tag}"));
    let sim = Simulator::new(&f, None).unwrap();
    let start = sim.start_t();
    let oracle = Simulator::new(&f, None).unwrap();
    // Per direction (east: true) and anchor: frames, shadowed excess range, truth agreement.
    let mut epochs: HashMap<(bool, usize), (usize, usize)> = HashMap::new();
    let mut last: Option<TruthSample> = None;
    let mut prev_x = 0.0;
    let mut east = true;
    let mut seen: [bool; 2] = [false; 2];
    let at_end =
        |s: &TruthSample| (s.position[0] - 3.0).abs() < 1e-9 || (s.position[0] - 7.0).abs() < 1e-9;
    let mut flush = |s: &TruthSample, east: bool, seen: [bool; 2]| {
        for (ai, got) in seen.iter().enumerate() {
            let e = epochs.entry((east, ai)).or_default();
            e.0 += 1;
            e.1 += usize::from(*got);
            let truth = oracle.link_truth(ai, 0, s.t, s.position).unwrap();
            let behind = (ai == 0) == east;
            assert_eq!(
                matches!(truth, LinkTruth::Nlos { .. }),
                behind,
                "{ai} at {} east {east}: {truth:?}",
                s.t - start
            );
        }
    };
    for e in sim {
        match e {
            Event::Truth(s) => {
                // At the line's ends the tag turns: which way it faces there is a matter of
                // the last instant, not of the positions the test compares.
                if let Some(l) = last.take().filter(|l| !at_end(l)) {
                    flush(&l, east, seen);
                }
                // The tag reverses at the line's ends; skip the epochs at the ends, where
                // the direction of the last move is what counts.
                if (s.position[0] - prev_x).abs() > 1e-9 {
                    east = s.position[0] > prev_x;
                }
                prev_x = s.position[0];
                seen = [false; 2];
                last = Some(s);
            }
            Event::Frame(fr) => {
                let Body::Range {
                    anchor, distance_m, ..
                } = &fr.body
                else {
                    continue;
                };
                let ai = usize::from(anchor.as_str() == "B");
                let s = last.as_ref().unwrap();
                if at_end(s) {
                    continue;
                }
                let a = f.facility.anchors[ai].position;
                let excess = distance_m - dist(a, s.position);
                let behind = (ai == 0) == east;
                if behind {
                    assert!(
                        (0.1 - 1e-9..=0.8 + 1e-9).contains(&excess),
                        "{excess} at {} east {east} {s:?}",
                        s.t - start
                    );
                } else {
                    assert!(excess.abs() < 1e-9, "{excess}");
                }
                seen[ai] = true;
            }
        }
    }
    for east in [true, false] {
        let behind = if east { 0 } else { 1 };
        let (n, got) = epochs[&(east, behind)];
        let lost = 1.0 - got as f64 / n as f64;
        // n about 3000: standard deviation 0.0073.
        assert!((lost - 0.2).abs() < 0.03, "east {east}: lost {lost} of {n}");
        let (n, got) = epochs[&(east, 1 - behind)];
        assert_eq!(n, got, "the anchor ahead keeps every frame");
    }
}

/// Detection loss: an obstacle's own `loss`, and `loss_per_m` on a fixed field excess `e`
/// (lost with probability `1 - (1 - loss) exp(-loss_per_m e)`), each within four binomial
/// standard deviations over 6000 epochs.
#[test]
fn detection_loss_has_the_configured_rate() {
    let tags = still_tag(5.0, 0.0, 10.0);
    let f = noiseless(&format!(
        "{PAIR}duration_s = 600.0\n{WALL}excess_m = [0.3, 2.0]\nloss = 0.3\n{tags}"
    ));
    let ex = excesses(&f);
    let lost = 1.0 - ex["A"].len() as f64 / 6000.0;
    assert!((lost - 0.3).abs() < 0.024, "{lost}");
    assert_eq!(ex["B"].len(), 6000);

    let f = field_scenario("loss_per_m = 0.2", &tags);
    let f = {
        let mut f = f;
        f.simulation.as_mut().unwrap().duration_s = 600.0;
        f
    };
    let ex = excesses(&f);
    let e = ex["A"][0].1;
    let expected = 1.0 - (-0.2 * e).exp();
    let lost = 1.0 - ex["A"].len() as f64 / 6000.0;
    let sd = (expected * (1.0 - expected) / 6000.0).sqrt();
    assert!(
        (lost - expected).abs() < 4.0 * sd + 1e-3,
        "{lost} vs {expected} (e {e})"
    );
}

/// A soft obstacle delays by 0.05-0.5 m by default and never reaches the tail.
#[test]
fn soft_obstacles_delay_a_little() {
    let f = noiseless(&format!(
        "{PAIR}duration_s = 300.0\n[simulation.excess]\ntail_share = 0.5\n\
         {WALL}kind = \"soft\"\n{}",
        still_tag(5.0, 0.0, 10.0)
    ));
    let a = &excesses(&f)["A"];
    assert_eq!(a.len(), 3000);
    let (lo, hi) = a
        .iter()
        .fold((f64::MAX, f64::MIN), |(l, h), x| (l.min(x.1), h.max(x.1)));
    assert!(lo >= 0.05 - 1e-9 && hi <= 0.5 + 1e-9, "[{lo}, {hi}]");
    assert!(lo < 0.07 && hi > 0.48, "[{lo}, {hi}]");
}

/// Dwells: a loop with `dwell_s` stands at its waypoint for that long each pass, facing the
/// way it came; a line's stop holds the tag at `at_m` on the way out only.
#[test]
fn dwells_hold_the_tag_at_its_stops() {
    let f = facility(&format!(
        "{PAIR}duration_s = 100.0\n\
         [[simulation.tags]]\nid = \"L\"\nrate_hz = 10.0\nphase_s = 0.0\nspeed_mps = 1.0\n\
         path = {{ kind = \"loop\", waypoints = [[1.0, 1.0], [5.0, 1.0], [5.0, 4.0]], dwell_s = [0.0, 7.0, 0.0] }}\n\
         [[simulation.tags]]\nid = \"S\"\nrate_hz = 10.0\nphase_s = 0.0\nspeed_mps = 1.0\n\
         path = {{ kind = \"line\", from = [1.0, 2.0], to = [9.0, 2.0], pause_s = 1.0, stops = [{{ at_m = 3.0, dwell_s = 5.0 }}] }}\n"
    ));
    let (_, truth) = run(&f, None);
    let at = |tag: &str, p: [f64; 2]| {
        truth
            .iter()
            .filter(|s| s.tag.as_str() == tag)
            .filter(|s| (s.position[0] - p[0]).abs() < 1e-9 && (s.position[1] - p[1]).abs() < 1e-9)
            .count()
    };
    // The loop is 4 + 3 + 5 = 12 m, a cycle 19 s: 5 passes in 100 s (the sixth starts at
    // 95 s and reaches the corner at 99 s): 70 epochs per pass, give or take the edges.
    let n = at("L", [5.0, 1.0]);
    assert!((5 * 70..=5 * 71 + 10).contains(&n), "{n}");
    // The line: out 8 m with a 5 s stop, pause 1 s, back 8 m, pause 1 s: a 23 s cycle, 4.3
    // cycles in 100 s, so 5 stops of 51 epochs (the fifth, from 95 s, of 50), and one epoch
    // exactly at the stop's point on each of the 4 ways back.
    let n = at("S", [4.0, 2.0]);
    assert!((4 * 51 + 50..=4 * 51 + 50 + 4).contains(&n), "{n}");
    // The same scenario without dwells never stands still at the corner.
    let plain = facility(&f_without_dwells());
    let (_, truth) = run(&plain, None);
    let still = truth
        .windows(2)
        .filter(|w| w[0].tag == w[1].tag && w[0].position == w[1].position)
        .count();
    assert_eq!(still, 0);
}

fn f_without_dwells() -> String {
    format!(
        "{PAIR}duration_s = 100.0\n\
         [[simulation.tags]]\nid = \"L\"\nrate_hz = 10.0\nphase_s = 0.0\nspeed_mps = 1.0\n\
         path = {{ kind = \"loop\", waypoints = [[1.0, 1.0], [5.0, 1.0], [5.0, 4.0]] }}\n"
    )
}

/// Every new key's bad value is refused with an error naming it.
#[test]
fn the_new_keys_are_validated_by_name() {
    let tag = still_tag(5.0, 0.0, 10.0);
    let cases: &[(&str, &str)] = &[
        (
            "[simulation.excess]\ncorrelation_m = 0.0",
            "simulation.excess.correlation_m",
        ),
        (
            "[simulation.excess]\nfield_terms = 0",
            "simulation.excess.field_terms",
        ),
        (
            "[simulation.excess]\ntail_share = 1.0",
            "simulation.excess.tail_share",
        ),
        (
            "[simulation.excess]\ntail_from_m = -1.0",
            "simulation.excess.tail_from_m",
        ),
        (
            "[simulation.excess]\ntail_median_m = 0.0",
            "simulation.excess.tail_median_m",
        ),
        (
            "[simulation.excess]\ntail_sigma = 0.0",
            "simulation.excess.tail_sigma",
        ),
        (
            "[simulation.excess]\nloss_per_m = -0.1",
            "simulation.excess.loss_per_m",
        ),
        (
            "anchor_survey_error_m = -0.07",
            "simulation.anchor_survey_error_m",
        ),
        ("outage_rate_per_h = -1.0", "simulation.outage_rate_per_h"),
        (
            "outage_duration_s = [0.0, 10.0]",
            "simulation.outage_duration_s",
        ),
        (
            "outage_duration_s = [20.0, 10.0]",
            "simulation.outage_duration_s",
        ),
        (
            "[[simulation.outages]]\nanchor = \"Q\"\nfrom_s = 1.0\nto_s = 2.0",
            "simulation.outages[0].anchor",
        ),
        (
            "[[simulation.outages]]\nanchor = \"A\"\nfrom_s = 3.0\nto_s = 2.0",
            "simulation.outages[0].to_s",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nexcess_m = [0.1, 0.2]\nloss = 1.5",
            "simulation.obstacles[0].loss",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nkind = \"soft\"\ndrop = true",
            "simulation.obstacles[0].drop",
        ),
        (
            "[[simulation.anchors]]\nid = \"A\"\nsurvey_error_m = [0.0, 0.0, 20.0]",
            "simulation.anchors[0].survey_error_m",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nbody_shadowing = { loss = 2.0 }\n\
             path = { kind = \"stationary\", position = [1.0, 1.0] }",
            "simulation.tags[1].body_shadowing.loss",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nbody_shadowing = { excess_m = [0.5, 0.1] }\n\
             path = { kind = \"stationary\", position = [1.0, 1.0] }",
            "simulation.tags[1].body_shadowing.excess_m",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nbody_shadowing = { half_angle_deg = 0.0 }\n\
             path = { kind = \"stationary\", position = [1.0, 1.0] }",
            "simulation.tags[1].body_shadowing.half_angle_deg",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nspeed_mps = 1.0\n\
             path = { kind = \"loop\", waypoints = [[1.0, 1.0], [2.0, 1.0]], dwell_s = [1.0] }",
            "simulation.tags[1].path.dwell_s",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nspeed_mps = 1.0\n\
             path = { kind = \"loop\", waypoints = [[1.0, 1.0], [2.0, 1.0]], dwell_s = [1.0, -1.0] }",
            "simulation.tags[1].path.dwell_s[1]",
        ),
        (
            "[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nspeed_mps = 1.0\n\
             path = { kind = \"line\", from = [1.0, 1.0], to = [3.0, 1.0], stops = [{ at_m = 5.0, dwell_s = 1.0 }] }",
            "simulation.tags[1].path.stops[0].at_m",
        ),
    ];
    for (text, key) in cases {
        // Keys of the [simulation] table itself go right after its header.
        let full = if text.starts_with('[') {
            format!("{PAIR}{tag}{text}\n")
        } else {
            format!("{PAIR}{text}\n{tag}")
        };
        match Scenario::from_toml(&full) {
            Err(crate::config::ConfigError::Invalid { key: k, .. }) => {
                assert_eq!(&k, key, "{text}");
            }
            other => panic!("{text}: {other:?}"),
        }
    }
    // `body_shadowing` takes a bool or a table, and names an unknown key inside it.
    let with = |v: &str| {
        Scenario::from_toml(&format!(
            "{PAIR}[[simulation.tags]]\nid = \"P\"\nrate_hz = 1.0\nbody_shadowing = {v}\n\
             path = {{ kind = \"stationary\", position = [1.0, 1.0] }}\n"
        ))
    };
    let on = with("true").unwrap();
    assert_eq!(
        on.simulation.unwrap().tags[0].body_shadowing,
        Some(BodyShadowingSpec::default())
    );
    assert_eq!(
        with("false").unwrap().simulation.unwrap().tags[0].body_shadowing,
        None
    );
    let e = with("{ los = 0.2 }").unwrap_err().to_string();
    assert!(e.contains("los"), "{e}");
}

/// A line of zero length with a stop (nothing ever moves) stands still rather than failing.
#[test]
fn a_line_of_zero_length_with_stops_stands_still() {
    let f = facility(&format!(
        "{PAIR}duration_s = 5.0\n\
         [[simulation.tags]]\nid = \"Z\"\nrate_hz = 2.0\nspeed_mps = 1.0\n\
         path = {{ kind = \"line\", from = [2.0, 2.0], to = [2.0, 2.0], stops = [{{ at_m = 0.0, dwell_s = 0.0 }}] }}\n"
    ));
    let (_, truth) = run(&f, None);
    assert_eq!(truth.len(), 10);
    assert!(truth.iter().all(|s| s.position == [2.0, 2.0, 1.0]));
}
