//! Validation of the `[simulation]` table and the shipped scenarios.

use super::*;

#[test]
fn validation_names_the_key() {
    let cases: &[(&str, &str, &str)] = &[
        (
            "speed_mps = 0.7",
            "speed_mps = 0.0",
            "simulation.tags[0].speed_mps",
        ),
        (
            "rate_hz = 4.0",
            "rate_hz = 0.0",
            "simulation.tags[1].rate_hz",
        ),
        (
            "waypoints = [[1.0, 1.0], [7.0, 1.0, 1.5], [7.0, 5.0], [1.0, 5.0, 0.5]]",
            "waypoints = [[1.0, 1.0]]",
            "simulation.tags[0].path.waypoints",
        ),
        (
            "[7.0, 5.0]",
            "[7.0]",
            "simulation.tags[0].path.waypoints[2]",
        ),
        (
            "max = [7.5, 5.5]",
            "max = [0.5, 5.5]",
            "simulation.tags[2].path.max",
        ),
        ("id = \"S1\"", "id = \"L1\"", "simulation.tags[1].id"),
        (
            "duration_s = 20.0",
            "duration_s = -1.0",
            "simulation.duration_s",
        ),
        (
            "noise_m = 0.003",
            "noise_m = -0.003",
            "simulation.tags[0].odometry.noise_m",
        ),
    ];
    for (from, to, key) in cases {
        assert!(MIXED.contains(from), "{from}");
        // Loading the facility file validates its [simulation] table too.
        match Scenario::from_toml(&MIXED.replacen(from, to, 1)) {
            Err(crate::config::ConfigError::Invalid { key: k, .. }) => {
                assert_eq!(&k, key, "{to}");
            }
            other => panic!("{to}: {other:?}"),
        }
    }
    let appended: &[(&str, &str)] = &[
        (
            "[[simulation.nlos]]\nanchor = \"Q\"\nfrom_s = 1.0\nto_s = 2.0\ndrop = true",
            "simulation.nlos[0].anchor",
        ),
        (
            "[[simulation.nlos]]\nanchor = \"U1\"\nfrom_s = 3.0\nto_s = 2.0\ndrop = true",
            "simulation.nlos[0].to_s",
        ),
        (
            "[[simulation.nlos]]\nanchor = \"U1\"\ntag = \"ZZ\"\nfrom_s = 1.0\nto_s = 2.0\ndrop = true",
            "simulation.nlos[0].tag",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 0, 1]\ndrop = true",
            "simulation.obstacles[0].max",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]",
            "simulation.obstacles[0]",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\ndrop = true\nexcess_m = [0.1, 0.2]",
            "simulation.obstacles[0].drop",
        ),
        (
            "[[simulation.obstacles]]\nmin = [0, 0, 0]\nmax = [1, 1, 1]\nexcess_m = [0.3, 0.2]",
            "simulation.obstacles[0].excess_m",
        ),
        (
            "[[simulation.anchors]]\nid = \"Q\"\nmax_range_m = 3.0",
            "simulation.anchors[0].id",
        ),
        (
            "[simulation.noise.css]\nbias = -1.5",
            "simulation.noise.css.bias",
        ),
        (
            "[simulation.twr]\nreply_max_s = 1e-6",
            "simulation.twr.reply_max_s",
        ),
    ];
    for (text, key) in appended {
        match Scenario::from_toml(&format!("{MIXED}\n{text}\n")) {
            Err(crate::config::ConfigError::Invalid { key: k, .. }) => {
                assert_eq!(&k, key, "{text}");
            }
            other => panic!("{text}: {other:?}"),
        }
    }
    // Stagger beyond the epoch window.
    let text = MIXED.replacen("temperature_c = 27.0", "anchor_stagger_s = 0.02", 1);
    assert!(matches!(
        Scenario::from_toml(&text),
        Err(crate::config::ConfigError::Invalid { key, .. }) if key == "simulation.anchor_stagger_s"
    ));
    // Unknown keys are parse errors that name the key, also inside paths and odometry.
    for (from, to, word) in [
        ("pause_s = 2.0", "pause = 2.0", "pause"),
        ("speed_noise_mps", "speed_noise", "speed_noise"),
        (
            "temperature_c = 27.0",
            "temprature_c = 27.0",
            "temprature_c",
        ),
        ("kind = \"loop\"", "kind = \"circle\"", "circle"),
    ] {
        let e = Scenario::from_toml(&MIXED.replacen(from, to, 1)).unwrap_err();
        assert!(e.to_string().contains(word), "{word}: {e}");
    }
    assert_eq!(
        Simulator::new(&Scenario::default(), None).unwrap_err(),
        SimError::NoSimulation
    );
}

/// Statistics of a shipped scenario's first `duration_s` seconds.
struct Stats {
    tags: usize,
    epochs: usize,
    ranging: usize,
    odom: usize,
    /// Per epoch: how many of its ranges are more than `nlos_m` long.
    nlos_per_epoch: Vec<usize>,
    /// Per epoch: how many ranges it has.
    ranges_per_epoch: Vec<usize>,
    /// Sum of measured and of true ranges per technology.
    sums: HashMap<Ranging, (f64, f64, usize)>,
}

fn scenario(text: &str, duration_s: f64, nlos_m: f64) -> (Scenario, Stats) {
    let f = facility(text);
    let options = SimOptions {
        duration_s: Some(duration_s),
        ..SimOptions::default()
    };
    let sim = Simulator::with_options(&f, &options).unwrap();
    let tags = sim.tag_ids().count();
    let mut st = Stats {
        tags,
        epochs: 0,
        ranging: 0,
        odom: 0,
        nlos_per_epoch: Vec::new(),
        ranges_per_epoch: Vec::new(),
        sums: HashMap::new(),
    };
    let mut last: HashMap<TagId, (TruthSample, usize)> = HashMap::new();
    let mut prev_t = 0.0;
    for e in sim {
        assert!(e.t() >= prev_t);
        prev_t = e.t();
        match e {
            Event::Truth(s) => {
                st.epochs += 1;
                st.nlos_per_epoch.push(0);
                st.ranges_per_epoch.push(0);
                last.insert(s.tag.clone(), (s, st.epochs - 1));
            }
            Event::Frame(fr) => {
                Frame::from_json(&fr.to_json()).unwrap();
                let Some(id) = fr.anchor() else {
                    st.odom += 1;
                    continue;
                };
                st.ranging += 1;
                let a = f.facility.anchor(id.as_str()).unwrap();
                let (truth, epoch) = &last[&fr.tag];
                let measured = range_m(&fr.body, a).unwrap();
                let true_m = dist(a.position, truth.position);
                st.ranges_per_epoch[*epoch] += 1;
                if a.ranging != Ranging::Css && measured - true_m > nlos_m {
                    st.nlos_per_epoch[*epoch] += 1;
                }
                let e = st.sums.entry(a.ranging).or_insert((0.0, 0.0, 0));
                *e = (e.0 + measured, e.1 + true_m, e.2 + 1);
            }
        }
    }
    (f, st)
}

fn share(st: &Stats, pred: impl Fn(usize) -> bool) -> f64 {
    st.nlos_per_epoch.iter().filter(|&&n| pred(n)).count() as f64 / st.epochs as f64
}

#[test]
fn shipped_scenarios_have_what_they_promise() {
    let (f, st) = scenario(
        include_str!("../../../../scenarios/ceiling-room.toml"),
        120.0,
        0.1,
    );
    assert_eq!(f.facility.tracking.dims, 3);
    assert!(
        f.facility
            .anchors
            .iter()
            .all(|a| a.position[2] == 3.0 && a.ranging == Ranging::Ultrasonic)
    );
    assert_eq!((st.tags, st.epochs, st.ranging), (1, 1200, 4800));
    assert_eq!(share(&st, |n| n > 0), 0.0);

    let (f, st) = scenario(
        include_str!("../../../../scenarios/css-floor.toml"),
        300.0,
        1.0,
    );
    assert_eq!(
        (f.facility.tracking.dims, f.facility.tracking.tag_height_m),
        (2, 0.0)
    );
    assert!(
        f.facility
            .anchors
            .iter()
            .all(|a| a.position[2] == 0.0 && a.ranging == Ranging::Css)
    );
    assert_eq!((st.epochs, st.ranging, st.odom), (600, 2400, 2999));
    let (m, t, _) = st.sums[&Ranging::Css];
    assert!((m / t - 1.18).abs() < 0.02, "CSS ratio {}", m / t);

    let (f, st) = scenario(
        include_str!("../../../../scenarios/ultrasonic-room.toml"),
        120.0,
        0.2,
    );
    assert_eq!(f.facility.anchors.len(), 3);
    assert_eq!((st.epochs, st.ranging, st.odom), (600, 1800, 1199));
    let (one, two, three) = (
        share(&st, |n| n >= 1),
        share(&st, |n| n == 2),
        share(&st, |n| n == 3),
    );
    println!("ultrasonic room: NLOS >= 1: {one:.2}, 2: {two:.2}, 3: {three:.2}");
    assert!(one > 0.6 && (0.1..0.3).contains(&two) && three == 0.0);

    let (f, st) = scenario(
        include_str!("../../../../scenarios/warehouse.toml"),
        20.0,
        0.4,
    );
    assert!(st.tags >= 50 && f.facility.anchors.len() >= 12);
    let per_epoch = st.ranging as f64 / st.epochs as f64;
    let nlos = st.nlos_per_epoch.iter().sum::<usize>() as f64 / st.sums[&Ranging::Uwb].2 as f64;
    println!(
        "warehouse: {} epochs, {per_epoch:.2} anchors per epoch, UWB NLOS share {nlos:.2}",
        st.epochs
    );
    assert!((4.0..=8.0).contains(&per_epoch), "{per_epoch}");
    let few = st.ranges_per_epoch.iter().filter(|&&n| n < 4).count() as f64 / st.epochs as f64;
    let many = st.ranges_per_epoch.iter().max().copied().unwrap_or(0);
    println!("warehouse: {few:.3} of epochs with fewer than 4 ranges, at most {many}");
    assert!(few < 0.05 && many <= 8, "{few} {many}");
    assert!((0.1..0.4).contains(&nlos), "{nlos}");
    assert!(!f.facility.gateways.is_empty());
}

/// The hard warehouse (first 60 s; the file runs an hour): the same hall and tags as
/// warehouse.toml, with what its comments promise switched on and visible in the output.
#[test]
fn warehouse_hard_has_what_it_promises() {
    let text = include_str!("../../../../scenarios/warehouse-hard.toml");
    let full = facility(text);
    let sim_spec = full.simulation.as_ref().unwrap();
    assert_eq!(sim_spec.duration_s, 3600.0);
    assert!(sim_spec.excess.field && sim_spec.excess.tail_share > 0.0);
    assert_eq!(sim_spec.anchor_survey_error_m, 0.07);
    assert!(sim_spec.outages.len() >= 2);
    let plain = facility(include_str!("../../../../scenarios/warehouse.toml"));
    // The same anchors at the same places (their variances are calibrated for the harder
    // world), and the same profiles apart from the tag heights.
    let places = |s: &Scenario| -> Vec<(String, [f64; 3])> {
        s.facility
            .anchors
            .iter()
            .map(|a| (a.id.to_string(), a.position))
            .collect()
    };
    assert_eq!(places(&full), places(&plain));
    // The same NLOS settings but the outlier threshold: the hard world's excess has a
    // log-normal tail (5 % above 3 m) that the hypotheses' excess interval cannot explain.
    let mut nlos = full.facility.tracking.nlos.clone();
    assert!(nlos.outlier_threshold < plain.facility.tracking.nlos.outlier_threshold);
    nlos.outlier_threshold = plain.facility.tracking.nlos.outlier_threshold;
    assert_eq!(nlos, plain.facility.tracking.nlos);
    let names = |s: &Scenario| -> Vec<String> {
        s.facility
            .tracking
            .profiles
            .iter()
            .map(|p| p.name.clone())
            .collect()
    };
    assert_eq!(names(&full), names(&plain));
    let ids = |s: &Scenario| -> Vec<String> {
        s.simulation
            .as_ref()
            .unwrap()
            .tags
            .iter()
            .map(|t| t.id.to_string())
            .collect()
    };
    assert_eq!(ids(&full), ids(&plain));
    for t in &sim_spec.tags {
        let h = t.height_m.unwrap();
        assert!((0.4..=1.5).contains(&h), "{}: {h}", t.id);
        assert_eq!(
            t.id.as_str().starts_with('P'),
            t.body_shadowing.is_some(),
            "{}",
            t.id
        );
    }
    let (f, st) = scenario(text, 60.0, 0.4);
    let per_epoch = st.ranging as f64 / st.epochs as f64;
    println!(
        "warehouse-hard: {} epochs, {per_epoch:.2} anchors per epoch",
        st.epochs
    );
    assert!((3.0..=8.0).contains(&per_epoch), "{per_epoch}");
    // Truth heights vary as configured, and anchors are off their surveyed positions.
    let sim = Simulator::new(&f, None).unwrap();
    let rms = (0..f.facility.anchors.len())
        .map(|i| {
            dist(
                sim.true_anchor_position(i).unwrap(),
                f.facility.anchors[i].position,
            )
            .powi(2)
        })
        .sum::<f64>()
        / f.facility.anchors.len() as f64;
    println!("warehouse-hard: survey error RMS {:.3} m", rms.sqrt());
    assert!(rms.sqrt() > 0.02 && rms.sqrt() < 0.15);
    let a06 = f
        .facility
        .anchors
        .iter()
        .position(|a| a.id.as_str() == "A06")
        .unwrap();
    let start = sim.start_t();
    assert!(
        sim.outages(a06)
            .any(|w| w == (start + 600.0, start + 840.0))
    );
}
