//! `belfryd solve`: snapshot positions from ranges typed or piped in, one epoch per line.
//!
//! This module owns the tool's line protocol: each input line is a JSON object mapping anchor
//! ids of the facility file to ranges in metres, `{"A1":3.2,"A2":4.1,"A3":5.0}`; each output
//! line is `{"x":..,"y":..,"z":..}` or `{"error":"..."}`. A bad line (invalid JSON, an unknown
//! anchor, a range that is not a non-negative number, degenerate geometry) gives an error
//! line and the tool goes on with the next one; blank lines are skipped. Only I/O failures
//! end it.

use std::io::{BufRead, Write};
use std::path::PathBuf;

use anyhow::Context;
use belfry_core::config::Facility;
use belfry_core::solve::{self, Side};
use belfry_core::{Dims, HasPosition, Vector3};
use serde_json::{Value, json};

/// Which solver `belfryd solve` runs.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Method {
    /// The closed-form direct inverse, always 3-D.
    DirectInverse,
    /// Linear least squares by differencing: 2-D at the facility's tag height, or 3-D.
    Linear,
    /// Weighted nonlinear least squares (LM) started from the snapshot logic, in the
    /// facility's dimensions; weights are 1 / range variance of each anchor.
    Nlls,
}

/// `--side`: which mirror image to take for (nearly) coplanar anchors in 3-D.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum SideArg {
    /// The smaller z (tags below ceiling anchors).
    Below,
    /// The larger z (tags above floor anchors).
    Above,
}

impl From<SideArg> for Side {
    fn from(s: SideArg) -> Self {
        match s {
            SideArg::Below => Side::Below,
            SideArg::Above => Side::Above,
        }
    }
}

/// Arguments of `belfryd solve`.
#[derive(clap::Args, Debug)]
pub struct SolveArgs {
    /// Facility file with the anchors (and optionally `[tracking] dims` and `tag_height_m`).
    #[arg(long, value_name = "FILE")]
    pub anchors: PathBuf,
    /// Solver.
    #[arg(long, value_enum, default_value_t = Method::Nlls)]
    pub method: Method,
    /// Side of the anchors' plane the tags are on, for coplanar anchors in 3-D.
    #[arg(long, value_enum, default_value_t = SideArg::Below)]
    pub side: SideArg,
}

/// Solves every line of `input`, writing one JSON line per non-blank input line to `out`.
///
/// # Errors
/// The facility file cannot be read or is invalid; reading `input` or writing `out` fails.
/// Bad input lines are not errors: they produce `{"error": ...}` lines.
pub fn run(args: &SolveArgs, input: impl BufRead, out: impl Write) -> anyhow::Result<()> {
    let facility = super::load_facility(&args.anchors)?;
    run_with(&facility, args.method, args.side.into(), input, out)
}

/// [`run`] for an already loaded facility.
fn run_with(
    facility: &Facility,
    method: Method,
    side: Side,
    mut input: impl BufRead,
    mut out: impl Write,
) -> anyhow::Result<()> {
    let mut buf = Vec::new();
    loop {
        buf.clear();
        let n = input
            .read_until(b'\n', &mut buf)
            .context("cannot read standard input")?;
        if n == 0 {
            return Ok(());
        }
        // Invalid UTF-8 is a bad line, not the end of the input.
        let reply = match std::str::from_utf8(&buf) {
            Ok(line) if line.trim().is_empty() => continue,
            Ok(line) => match solve_line(facility, method, side, line) {
                Ok(x) => json!({"x": x.x, "y": x.y, "z": x.z}),
                Err(e) => json!({ "error": e }),
            },
            Err(_) => json!({"error": "the line is not valid UTF-8"}),
        };
        writeln!(out, "{reply}").context("cannot write standard output")?;
        // Flushed per line so that a pipe sees each answer as soon as its epoch is in.
        out.flush().context("cannot write standard output")?;
    }
}

/// One epoch: parse, look up the anchors, solve.
fn solve_line(
    facility: &Facility,
    method: Method,
    side: Side,
    line: &str,
) -> Result<Vector3<f64>, String> {
    let value: Value = serde_json::from_str(line).map_err(|e| format!("invalid JSON: {e}"))?;
    let Value::Object(map) = value else {
        return Err("expected a JSON object mapping anchor ids to ranges in metres".into());
    };
    if map.is_empty() {
        return Err("no ranges in the line".into());
    }
    let mut anchors = Vec::with_capacity(map.len());
    let mut ranges_m = Vec::with_capacity(map.len());
    let mut weights = Vec::with_capacity(map.len());
    for (id, range) in &map {
        let anchor = facility
            .anchor(id)
            .ok_or_else(|| format!("unknown anchor id {id:?}"))?;
        let range_m = range
            .as_f64()
            .filter(|r| r.is_finite())
            .ok_or_else(|| format!("range of anchor {id:?} is not a number: {range}"))?;
        if range_m < 0.0 {
            return Err(format!("range of anchor {id:?} is negative: {range_m} m"));
        }
        if range_m > belfry_proto::frame::MAX_DISTANCE_M {
            return Err(format!(
                "range of anchor {id:?} is {range_m} m, more than the {} m a range may be",
                belfry_proto::frame::MAX_DISTANCE_M
            ));
        }
        anchors.push(anchor.position());
        ranges_m.push(range_m);
        weights.push(1.0 / facility.tracking.range_variance_m2(anchor));
    }
    let dims = facility.tracking.dims();
    let result = match (method, dims) {
        (Method::DirectInverse, _) => solve::direct_inverse(&anchors, &ranges_m, side),
        (Method::Linear, Dims::Two { tag_height_m }) => {
            solve::linear_2d(&anchors, &ranges_m, tag_height_m)
        }
        (Method::Linear, Dims::Three) => solve::linear_3d(&anchors, &ranges_m),
        (Method::Nlls, _) => {
            solve::snapshot(&anchors, &ranges_m, Some(&weights), dims, side).map(|f| f.position)
        }
    };
    result.map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use belfry_core::testing::{Corners, FourAnchors};
    use belfry_proto::api::Ranging;

    /// A 4 m square of ceiling anchors at 3 m; tag height 1 m in 2-D.
    const CEILING: FourAnchors = FourAnchors {
        width_m: 4.0,
        depth_m: 4.0,
        z_m: 3.0,
        ranging: Ranging::Uwb,
        corners: Corners::Rows,
    };

    fn facility(dims: u8) -> Facility {
        // (A 3-D facility needs a 3-D initial position: the default has two coordinates.)
        CEILING.facility(&format!(
            "[tracking]\ndims = {dims}\ntag_height_m = 1.0\n\
             initial_position = [0.0, 0.0, 1.0]\n"
        ))
    }

    fn lines(f: &Facility, method: Method, side: Side, input: &str) -> Vec<Value> {
        let mut out = Vec::new();
        run_with(f, method, side, input.as_bytes(), &mut out).unwrap();
        String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect()
    }

    fn xyz(v: &Value) -> [f64; 3] {
        [
            v["x"].as_f64().unwrap(),
            v["y"].as_f64().unwrap(),
            v["z"].as_f64().unwrap(),
        ]
    }

    fn close(a: [f64; 3], b: [f64; 3]) -> bool {
        a.iter().zip(b).all(|(a, b)| (a - b).abs() < 1e-6)
    }

    /// Tag at (1, 2, 1): |(0,0,3) - (1,2,1)|^2 = 1 + 4 + 4 = 9, to A2 9 + 4 + 4 = 17,
    /// to A3 1 + 4 + 4 = 9, to A4 9 + 4 + 4 = 17. Mirror across z = 3: (1, 2, 5).
    const EPOCH: &str = r#"{"A1":3.0,"A2":4.123105625617661,"A3":3.0,"A4":4.123105625617661}"#;

    #[test]
    fn every_method_finds_the_tag() {
        for dims in [2, 3] {
            let f = facility(dims);
            for method in [Method::DirectInverse, Method::Linear, Method::Nlls] {
                if dims == 3 && method == Method::Linear {
                    continue; // coplanar anchors: tested below
                }
                let out = lines(&f, method, Side::Below, EPOCH);
                assert_eq!(out.len(), 1);
                assert!(
                    close(xyz(&out[0]), [1.0, 2.0, 1.0]),
                    "{dims} {method:?} {out:?}"
                );
            }
        }
        let f = facility(3);
        let out = lines(&f, Method::Nlls, Side::Above, EPOCH);
        assert!(close(xyz(&out[0]), [1.0, 2.0, 5.0]), "{out:?}");
        let out = lines(&f, Method::DirectInverse, Side::Above, EPOCH);
        assert!(close(xyz(&out[0]), [1.0, 2.0, 5.0]), "{out:?}");
    }

    #[test]
    fn bad_lines_give_error_lines_and_the_tool_goes_on() {
        let f = facility(2);
        let input = format!(
            "not json\n\n   \n[1,2]\n{{}}\n{{\"A1\":3.0,\"B9\":1.0,\"A2\":4.0}}\n\
             {{\"A1\":\"x\",\"A2\":4.0,\"A3\":3.0}}\n{{\"A1\":-1.0,\"A2\":4.0,\"A3\":3.0}}\n\
             {{\"A1\":3.0,\"A2\":4.0}}\n{{\"A1\":1e400}}\n{{\"A1\":3.0,\"A2\":1e9,\"A3\":3.0}}\n{EPOCH}\n"
        );
        let mut bytes = input.into_bytes();
        bytes.extend_from_slice(b"\xff\xfe\n");
        bytes.extend_from_slice(EPOCH.as_bytes()); // no trailing newline
        let mut out = Vec::new();
        run_with(&f, Method::Nlls, Side::Below, bytes.as_slice(), &mut out).unwrap();
        let out: Vec<Value> = String::from_utf8(out)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str(l).unwrap())
            .collect();
        let errors: Vec<&str> = out.iter().filter_map(|v| v["error"].as_str()).collect();
        let expect = [
            "invalid JSON",
            "expected a JSON object",
            "no ranges",
            "unknown anchor id \"B9\"",
            "range of anchor \"A1\" is not a number",
            "range of anchor \"A1\" is negative",
            "need at least 3 anchors, got 2",
            "invalid JSON",
            "more than the 10000 m",
            "not valid UTF-8",
        ];
        assert_eq!(errors.len(), expect.len(), "{out:?}");
        for (e, want) in errors.iter().zip(expect) {
            assert!(e.contains(want), "{e:?} should contain {want:?}");
        }
        assert_eq!(out.len(), expect.len() + 2);
        assert!(close(xyz(&out[9]), [1.0, 2.0, 1.0]));
        assert!(close(xyz(&out[11]), [1.0, 2.0, 1.0]));
    }

    #[test]
    fn degenerate_geometry_is_an_error_line() {
        let out = lines(&facility(3), Method::Linear, Side::Below, EPOCH);
        assert!(
            out[0]["error"].as_str().unwrap().contains("coplanar"),
            "{out:?}"
        );
    }
}
