//! `belfryd solve` and `belfryd plan` end to end: the real binary, facility files on disk,
//! epochs on stdin, hand-checked numbers on stdout.

use std::path::PathBuf;

use belfry_core::testing::{Corners, FourAnchors};
use belfry_proto::api::Ranging;
use serde_json::Value;

use crate::common::{belfryd, stderr, stdout, temp_dir};

/// Four ceiling anchors at z = 3 over a 4 m square, UWB: A1 (0,0) A2 (4,0) A3 (0,4) A4 (4,4).
const CEILING: FourAnchors = FourAnchors {
    width_m: 4.0,
    depth_m: 4.0,
    z_m: 3.0,
    ranging: Ranging::Uwb,
    corners: Corners::Rows,
};

/// Tag at (1, 2, 1): squared distances 1+4+4 = 9 to A1 and A3, 9+4+4 = 17 to A2 and A4.
/// Its mirror image across the anchors' plane z = 3 is (1, 2, 5).
const EPOCH: &str = r#"{"A1":3.0,"A2":4.123105625617661,"A3":3.0,"A4":4.123105625617661}"#;

fn facility(label: &str, tracking: &str) -> PathBuf {
    let path = temp_dir(label).join("facility.toml");
    std::fs::write(
        &path,
        format!("{}\n[tracking]\n{tracking}\n", CEILING.toml()),
    )
    .expect("write");
    path
}

fn json_lines(text: &str) -> Vec<Value> {
    text.lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("{l:?}: {e}")))
        .collect()
}

fn assert_at(v: &Value, want: [f64; 3]) {
    for (k, w) in ["x", "y", "z"].iter().zip(want) {
        let got = v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"));
        assert!((got - w).abs() < 1e-6, "{k}: {got} != {w} in {v}");
    }
}

#[test]
fn solve_finds_the_tag_with_every_method() {
    let two = facility("solve2", "dims = 2\ntag_height_m = 1.0");
    let three = facility("solve3", "dims = 3\ninitial_position = [0.0, 0.0, 0.0]");
    let cases: [(&PathBuf, &[&str], [f64; 3]); 6] = [
        (&two, &[], [1.0, 2.0, 1.0]),
        (&two, &["--method", "linear"], [1.0, 2.0, 1.0]),
        (&two, &["--method", "direct-inverse"], [1.0, 2.0, 1.0]),
        (&three, &["--method", "nlls"], [1.0, 2.0, 1.0]),
        (&three, &["--side", "above"], [1.0, 2.0, 5.0]),
        (
            &three,
            &["--method", "direct-inverse", "--side", "above"],
            [1.0, 2.0, 5.0],
        ),
    ];
    for (file, extra, want) in cases {
        let mut args = vec!["solve", "--anchors", file.to_str().unwrap()];
        args.extend_from_slice(extra);
        let out = belfryd(&args, &format!("{EPOCH}\n\n{EPOCH}\n"));
        assert!(out.status.success(), "{args:?}: {}", stderr(&out));
        let lines = json_lines(&stdout(&out));
        assert_eq!(lines.len(), 2, "{args:?}: {lines:?}");
        for l in &lines {
            assert_at(l, want);
        }
    }
}

#[test]
fn solve_reports_bad_lines_and_goes_on() {
    let two = facility("solve-bad", "dims = 2\ntag_height_m = 1.0");
    let input = [
        "{not json",
        r#"{"A1":3.0,"ZZ":4.0,"A3":3.0}"#,
        r#"{"A1":"far","A2":4.0,"A3":3.0}"#,
        r#"{"A1":-3.0,"A2":4.0,"A3":3.0}"#,
        r#"{"A1":3.0,"A2":4.1}"#,
        EPOCH,
    ]
    .join("\n");
    let out = belfryd(&["solve", "--anchors", two.to_str().unwrap()], &input);
    assert!(out.status.success(), "{}", stderr(&out));
    let lines = json_lines(&stdout(&out));
    assert_eq!(lines.len(), 6, "{lines:?}");
    let want = [
        "invalid JSON",
        "unknown anchor id \"ZZ\"",
        "not a number",
        "negative",
        "need at least 3 anchors, got 2",
    ];
    for (line, want) in lines.iter().zip(want) {
        let e = line["error"]
            .as_str()
            .unwrap_or_else(|| panic!("no error in {line}"));
        assert!(e.contains(want), "{e:?} should contain {want:?}");
    }
    assert_at(&lines[5], [1.0, 2.0, 1.0]);

    // 3-D linear needs anchors off one plane: an error line, not a crash.
    let three = facility(
        "solve-coplanar",
        "dims = 3\ninitial_position = [0.0, 0.0, 0.0]",
    );
    let out = belfryd(
        &[
            "solve",
            "--anchors",
            three.to_str().unwrap(),
            "--method",
            "linear",
        ],
        EPOCH,
    );
    assert!(out.status.success());
    let lines = json_lines(&stdout(&out));
    assert!(
        lines[0]["error"].as_str().unwrap().contains("coplanar"),
        "{lines:?}"
    );

    // A missing facility file is a failure of the whole run, naming the file.
    let out = belfryd(&["solve", "--anchors", "/nonexistent/facility.toml"], EPOCH);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains("/nonexistent/facility.toml"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn plan_at_a_point_matches_hand_values() {
    // 2-D at the centre of the square, tag height 3 (in the anchors' plane): rows
    // (+-1, +-1)/sqrt2, A^T A = 2I, s = (sqrt2, sqrt2), gdop 1, bound e sqrt4 / sqrt2.
    let two = facility(
        "plan2",
        "dims = 2\ntag_height_m = 3.0\nrange_variance = 0.04",
    );
    let out = belfryd(
        &[
            "plan",
            "--anchors",
            two.to_str().unwrap(),
            "--at",
            "2,2,3",
            "--json",
        ],
        "",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_str(stdout(&out).trim()).expect("json");
    let num = |k: &str| v[k].as_f64().unwrap_or_else(|| panic!("no {k} in {v}"));
    let r2 = 2f64.sqrt();
    // Default range error: 3 sqrt(0.04) = 0.6 m for UWB anchors.
    assert!(
        (num("max_position_error_m") - 0.6 * 2.0 / r2).abs() < 1e-9,
        "{v}"
    );
    assert!((num("gdop") - 1.0).abs() < 1e-9, "{v}");
    let s: Vec<f64> = v["singular_values"]
        .as_array()
        .expect("singular values")
        .iter()
        .map(|s| s.as_f64().unwrap())
        .collect();
    assert_eq!(s.len(), 2);
    assert!(s.iter().all(|s| (s - r2).abs() < 1e-9), "{s:?}");
    // |R| = |(2,2)| = 2 sqrt2, |rho| = sqrt(4 * 8) = 4 sqrt2: S = (1/(2 sqrt2)) * 4 sqrt2 / sqrt2.
    assert!((num("sensitivity_min") - r2).abs() < 1e-9, "{v}");
    assert!((num("sensitivity_max") - r2).abs() < 1e-9, "{v}");
    // CRLB: sigma^2 (A^T A)^-1 = 0.04 / 2 I, root trace sqrt(0.04) = 0.2.
    assert!((num("crlb_rms_m") - 0.2).abs() < 1e-9, "{v}");

    // 3-D at (1, 2, 1) under the ceiling, range error 0.01 m. The unit vectors to the
    // anchors are (-1,-2,2)/3, (3,-2,2)/sqrt17, (-1,2,2)/3, (3,2,2)/sqrt17, so
    // A^T A = (1/153) [[196, 0, 40], [0, 208, 0], [40, 0, 208]] (xy and yz cancel by the
    // mirror symmetry in y; xx = 2/9 + 18/17, yy = zz = 8/9 + 8/17, xz = -4/9 + 12/17).
    // Its eigenvalues: 208/153 and (202 +- sqrt(6^2 + 40^2)) / 153; they sum to 4 (four unit
    // rows). Bound: 0.01 sqrt4 / s_min.
    let three = facility("plan3", "dims = 3\ninitial_position = [0.0, 0.0, 0.0]");
    let out = belfryd(
        &[
            "plan",
            "--anchors",
            three.to_str().unwrap(),
            "--at",
            "1,2,1",
            "--range-error",
            "0.01",
            "--json",
        ],
        "",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v: Value = serde_json::from_str(stdout(&out).trim()).expect("json");
    let s: Vec<f64> = v["singular_values"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s.as_f64().unwrap())
        .collect();
    let root = 1636f64.sqrt();
    let want = [
        ((202.0 + root) / 153.0).sqrt(),
        (208.0f64 / 153.0).sqrt(),
        ((202.0 - root) / 153.0).sqrt(),
    ];
    assert_eq!(s.len(), 3);
    for (s, w) in s.iter().zip(want) {
        assert!((s - w).abs() < 1e-9, "{s} != {w}");
    }
    let bound = v["max_position_error_m"].as_f64().unwrap();
    assert!((bound - 0.01 * 2.0 / want[2]).abs() < 1e-9, "{v}");
    let gdop = v["gdop"].as_f64().unwrap();
    let want_gdop = want.iter().map(|s| s.powi(-2)).sum::<f64>().sqrt();
    assert!((gdop - want_gdop).abs() < 1e-9, "{gdop} != {want_gdop}");

    // In the anchors' plane the 3-D geometry is singular: an error, not a number.
    let out = belfryd(
        &[
            "plan",
            "--anchors",
            three.to_str().unwrap(),
            "--at",
            "1,2,3",
            "--json",
        ],
        "",
    );
    assert!(!out.status.success());
    assert!(stderr(&out).contains("singular"), "{}", stderr(&out));
}

#[test]
fn plan_grid_writes_csv_and_png() {
    let two = facility("plan-grid", "dims = 2\ntag_height_m = 1.0");
    let png = temp_dir("plan-png").join("map.png");
    let out = belfryd(
        &[
            "plan",
            "--anchors",
            two.to_str().unwrap(),
            "--step",
            "1",
            "--png",
            png.to_str().unwrap(),
        ],
        "",
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let text = stdout(&out);
    let rows: Vec<&str> = text.lines().collect();
    assert_eq!(
        rows[0],
        "x,y,z,max_position_error_m,gdop,sensitivity_min,sensitivity_max"
    );
    // Default bounds: the anchors' box (0..4) plus 1 m: -1..5 in x and y, step 1: 7 x 7.
    assert_eq!(rows.len(), 1 + 49);
    assert!(rows[1].starts_with("-1,-1,1,"), "{}", rows[1]);
    assert!(rows[49].starts_with("5,5,1,"), "{}", rows[49]);
    // The centre (2, 2) at height 1, 2 m below the anchors: rows (+-2, +-2, 2)/sqrt12 in
    // x, y only, so A^T A = 4 * (4/12) I = (4/3) I, s = 2/sqrt3, gdop = sqrt(2 * 3/4).
    let centre: Vec<&str> = rows
        .iter()
        .find(|r| r.starts_with("2,2,1,"))
        .expect("centre row")
        .split(',')
        .collect();
    let gdop: f64 = centre[4].parse().unwrap();
    assert!((gdop - 1.5f64.sqrt()).abs() < 1e-9, "{centre:?}");
    // Default range error 3 sqrt(0.8547) m (UWB, default variance); bound e sqrt4 sqrt3 / 2.
    let e = 3.0 * 0.8547f64.sqrt();
    let bound: f64 = centre[3].parse().unwrap();
    assert!((bound - e * 3f64.sqrt()).abs() < 1e-9, "{centre:?}");

    let bytes = std::fs::read(&png).expect("png written");
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    assert_eq!(&bytes[12..16], b"IHDR");
    let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
    let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
    // 7 cells: ceil(400 / 7) = 58 px per cell.
    assert_eq!((w, h), (7 * 58, 7 * 58));
    // 8-bit RGB.
    assert_eq!((bytes[24], bytes[25]), (8, 2));
}
