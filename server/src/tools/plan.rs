//! `belfryd plan`: how good an anchor layout is, before any tag moves (`positioning.md` §3).
//!
//! This module owns the tool's outputs: the geometry figures at one point (`--at`, as JSON
//! with `--json`, else as text), or a grid over the floor as CSV with an optional PNG heat
//! map of the worst-case position error (`--png`). The figures themselves come from
//! `belfry_core::geometry` ([`Planner`]), the same code as `GET /api/v1/geometry` and the
//! accuracy benchmarks.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::Context;
use belfry_core::Vector3;
use belfry_core::config::Facility;
use belfry_core::geometry::{Geometry, Grid, Planner};
use belfry_proto::{Bounds, Point3};
/// The heat map is at least this wide when the grid allows, pixels.
const MIN_IMAGE_WIDTH_PX: usize = 400;
/// Most pixels of a heat map.
const MAX_IMAGE_PIXELS: usize = 16_000_000;

/// Arguments of `belfryd plan`.
#[derive(clap::Args, Debug)]
pub struct PlanArgs {
    /// Facility file with the anchors (and `[tracking] dims`, `tag_height_m`).
    #[arg(long, value_name = "FILE")]
    pub anchors: PathBuf,
    /// Analyse this tag position, metres; without it, a grid over the floor.
    #[arg(long, value_name = "X,Y,Z", allow_hyphen_values = true)]
    pub at: Option<Point3>,
    /// Worst-case error of every range, metres, applied to every anchor; default: each
    /// anchor's own (its `range_error_m`, or its technology's default).
    #[arg(long, value_name = "M", value_parser = parse_positive)]
    pub range_error: Option<f64>,
    /// Estimated coordinates (2: x, y at a known height; 3: x, y, z); default the facility's
    /// `tracking.dims`.
    #[arg(long, value_parser = clap::value_parser!(u8).range(2..=3))]
    pub dims: Option<u8>,
    /// With `--at`: print the figures as one JSON object.
    #[arg(long, requires = "at")]
    pub json: bool,
    /// Grid spacing, metres.
    #[arg(long, value_name = "M", default_value_t = 0.25, value_parser = parse_positive, conflicts_with = "at")]
    pub step: f64,
    /// Grid height, metres; default the facility's `tracking.tag_height_m`.
    #[arg(
        long,
        value_name = "M",
        allow_hyphen_values = true,
        conflicts_with = "at"
    )]
    pub z: Option<f64>,
    /// Grid extent XMIN,YMIN,XMAX,YMAX, metres; default the anchors' x-y bounding box plus
    /// 1 m on every side.
    #[arg(
        long,
        value_name = "XMIN,YMIN,XMAX,YMAX",
        allow_hyphen_values = true,
        conflicts_with = "at"
    )]
    pub bounds: Option<Bounds>,
    /// Also write a PNG heat map of `max_position_error_m` over the grid to this file.
    #[arg(long, value_name = "FILE", conflicts_with = "at")]
    pub png: Option<PathBuf>,
}

fn parse_positive(s: &str) -> Result<f64, String> {
    match s.trim().parse::<f64>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("expected a positive number of metres, got {s:?}")),
    }
}

/// Runs `belfryd plan`, writing the point report or the grid CSV to `out`.
///
/// # Errors
/// The facility cannot be loaded or has no anchors; with `--at`, the geometry there cannot be
/// analysed (singular, tag at an anchor); the grid is too large; writing fails.
pub fn run(args: &PlanArgs, out: impl Write) -> anyhow::Result<()> {
    let facility = super::load_facility(&args.anchors)?;
    let setup = Planner::new(&facility, args.range_error, args.dims)?;
    match args.at {
        Some(at) => point(&setup, at.to_array(), args.json, out),
        None => grid(&setup, &facility, args, out),
    }
}

fn point(setup: &Planner, at: [f64; 3], json: bool, mut out: impl Write) -> anyhow::Result<()> {
    let where_ = format!("at ({}, {}, {})", at[0], at[1], at[2]);
    let report = setup.report(at)?;
    if json {
        serde_json::to_writer(&mut out, &report)?;
        writeln!(out)?;
    } else {
        let r = &report;
        let list = |v: &[f64]| {
            v.iter()
                .map(|s| format!("{s:.4}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        writeln!(
            out,
            "{where_}: {}-D, {} anchors, largest range error {} m",
            r.dims, r.anchors, r.range_error_m
        )?;
        writeln!(out, "singular values:      {}", list(&r.singular_values))?;
        writeln!(out, "max position error:   {:.4} m", r.max_position_error_m)?;
        match (r.sensitivity_min, r.sensitivity_max) {
            (Some(lo), Some(hi)) => writeln!(out, "sensitivity:          {lo:.4} .. {hi:.4}")?,
            _ => writeln!(out, "sensitivity:          undefined at the origin")?,
        }
        writeln!(out, "GDOP:                 {:.4}", r.gdop)?;
        writeln!(out, "CRLB rms:             {:.4} m", r.crlb_rms_m)?;
    }
    Ok(())
}

/// Grid coordinates printed without binary noise (0.30000000000000004 -> 0.3).
fn coord(v: f64) -> String {
    format!("{}", (v * 1e9).round() / 1e9 + 0.0)
}

fn cell(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| v.to_string())
}

fn grid(
    setup: &Planner,
    facility: &Facility,
    args: &PlanArgs,
    out: impl Write,
) -> anyhow::Result<()> {
    let z = args.z.unwrap_or(facility.tracking.tag_height_m);
    let bounds = args.bounds.unwrap_or_else(|| setup.default_bounds());
    let g = setup.grid(bounds, args.step, z)?;
    let Grid {
        xmin,
        ymin,
        step,
        nx,
        ny,
        ..
    } = g;
    // Every point first, then the PNG, then the CSV: a reader that stops early (`| head`)
    // must not cost the heat map.
    let cells: Vec<(f64, f64, Option<Geometry>)> = g
        .cells
        .into_iter()
        .enumerate()
        .map(|(k, c)| {
            (
                xmin + (k % nx) as f64 * step,
                ymin + (k / nx) as f64 * step,
                c,
            )
        })
        .collect();
    if let Some(path) = &args.png {
        let values: Vec<Option<f64>> = cells
            .iter()
            .map(|(_, _, g)| g.as_ref().map(|g| g.max_position_error_m))
            .collect();
        let map = HeatMap {
            nx,
            ny,
            xmin,
            ymin,
            step,
            z,
            values: &values,
        };
        map.write(path, setup.anchors())
            .with_context(|| format!("cannot write {}", path.display()))?;
    }
    let mut out = BufWriter::new(out);
    writeln!(
        out,
        "x,y,z,max_position_error_m,gdop,sensitivity_min,sensitivity_max"
    )?;
    for (x, y, g) in &cells {
        let (e, gdop, smin, smax) = match g {
            Some(g) => (
                Some(g.max_position_error_m),
                Some(g.gdop),
                g.sensitivity_min,
                g.sensitivity_max,
            ),
            None => (None, None, None, None),
        };
        writeln!(
            out,
            "{},{},{},{},{},{},{}",
            coord(*x),
            coord(*y),
            coord(z),
            cell(e),
            cell(gdop),
            cell(smin),
            cell(smax)
        )?;
    }
    out.flush()?;
    Ok(())
}

/// Viridis (matplotlib's perceptually uniform map) at nine evenly spaced stops.
const VIRIDIS: [[u8; 3]; 9] = [
    [68, 1, 84],
    [71, 44, 122],
    [59, 81, 139],
    [44, 113, 142],
    [33, 144, 141],
    [39, 173, 129],
    [92, 200, 99],
    [170, 220, 50],
    [253, 231, 37],
];
/// Cells where the geometry is singular or the tag is at an anchor.
const NO_VALUE: [u8; 3] = [160, 160, 160];

fn viridis(t: f64) -> [u8; 3] {
    let t = t.clamp(0.0, 1.0) * (VIRIDIS.len() - 1) as f64;
    // t is within 0..=8, so the index conversion is exact.
    let i = (t.floor() as usize).min(VIRIDIS.len() - 2);
    let f = t - i as f64;
    let mut c = [0u8; 3];
    for (k, c) in c.iter_mut().enumerate() {
        let (a, b) = (f64::from(VIRIDIS[i][k]), f64::from(VIRIDIS[i + 1][k]));
        // Between two u8 values, so the conversion cannot overflow.
        *c = (a + (b - a) * f).round() as u8;
    }
    c
}

/// A grid of values, row `j` at `ymin + j step`, to be drawn with +y up.
struct HeatMap<'a> {
    nx: usize,
    ny: usize,
    xmin: f64,
    ymin: f64,
    step: f64,
    z: f64,
    values: &'a [Option<f64>],
}

impl HeatMap<'_> {
    /// The colour scale: from the best value to the smaller of the 95th percentile and five
    /// times the best, so that the blow-up near singular places (outside the anchors, or on
    /// their line) does not flatten the interesting interior into one colour.
    fn scale(&self) -> (f64, f64) {
        let mut v: Vec<f64> = self.values.iter().flatten().copied().collect();
        v.sort_by(f64::total_cmp);
        let Some(&lo) = v.first() else {
            return (0.0, 1.0);
        };
        let p95 = v[(v.len() - 1) * 95 / 100];
        (lo, p95.min(5.0 * lo))
    }

    fn write(&self, path: &Path, anchors: &[Vector3<f64>]) -> anyhow::Result<()> {
        let mut ppc = MIN_IMAGE_WIDTH_PX.div_ceil(self.nx).max(1);
        while ppc > 1 && self.nx * self.ny * ppc * ppc > MAX_IMAGE_PIXELS {
            ppc -= 1;
        }
        let (w, h) = (self.nx * ppc, self.ny * ppc);
        let (lo, hi) = self.scale();
        let mut rgb = vec![0u8; w * h * 3];
        for py in 0..h {
            let j = self.ny - 1 - py / ppc;
            for px in 0..w {
                let i = px / ppc;
                let c = match self.values[j * self.nx + i] {
                    Some(v) if hi > lo => viridis((v - lo) / (hi - lo)),
                    Some(_) => viridis(0.0),
                    None => NO_VALUE,
                };
                rgb[(py * w + px) * 3..][..3].copy_from_slice(&c);
            }
        }
        // Anchors: a white square with a black rim, centred on the anchor's pixel.
        let ymax = self.ymin + (self.ny - 1) as f64 * self.step;
        for a in anchors {
            let cx = ((a.x - self.xmin) / self.step + 0.5) * ppc as f64;
            let cy = ((ymax - a.y) / self.step + 0.5) * ppc as f64;
            for (r, colour) in [(3.0, [0u8, 0, 0]), (2.0, [255u8, 255, 255])] {
                let (x0, x1) = ((cx - r).floor(), (cx + r).floor());
                let (y0, y1) = ((cy - r).floor(), (cy + r).floor());
                let mut y = y0;
                while y <= y1 {
                    let mut x = x0;
                    while x <= x1 {
                        if x >= 0.0 && y >= 0.0 && x < w as f64 && y < h as f64 {
                            // In range and whole, so the conversion is exact.
                            let k = (y as usize * w + x as usize) * 3;
                            rgb[k..k + 3].copy_from_slice(&colour);
                        }
                        x += 1.0;
                    }
                    y += 1.0;
                }
            }
        }
        let file = File::create(path)?;
        let width = u32::try_from(w).context("image too wide")?;
        let height = u32::try_from(h).context("image too tall")?;
        let mut enc = png::Encoder::new(BufWriter::new(file), width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.add_text_chunk("Title".into(), "belfry plan: max_position_error_m".into())?;
        let xmax = self.xmin + (self.nx - 1) as f64 * self.step;
        enc.add_text_chunk(
            "Comment".into(),
            format!(
                "viridis from {lo} m (dark) to {hi} m and above (yellow); grey: singular geometry; \
                 white squares: anchors; x {} .. {}, y {} .. {}, step {} m, z {} m, {ppc} px per cell",
                coord(self.xmin),
                coord(xmax),
                coord(self.ymin),
                coord(ymax),
                self.step,
                self.z
            ),
        )?;
        let mut writer = enc.write_header()?;
        writer.write_image_data(&rgb)?;
        writer.finish()?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use belfry_core::testing::{Corners, FourAnchors, anchors_toml};
    use belfry_proto::api::Ranging;
    use clap::Parser;

    #[derive(Parser, Debug)]
    struct Cli {
        #[command(flatten)]
        plan: PlanArgs,
    }

    /// A 2 m square of floor anchors at z = 0, UWB with range_error 0.1 m on A1 and the
    /// default 3 sqrt(variance) = 3 * 0.1 = 0.3 m on the others (range_variance 0.01).
    fn facility_text() -> String {
        let mut anchors = FourAnchors {
            width_m: 2.0,
            depth_m: 2.0,
            z_m: 0.0,
            ranging: Ranging::Uwb,
            corners: Corners::Rows,
        }
        .anchors();
        anchors[0].range_error_m = Some(0.1);
        format!(
            "{}\n[tracking]\ndims = 2\ntag_height_m = 0.0\nrange_variance = 0.01\n",
            anchors_toml(&anchors)
        )
    }

    fn facility_file(label: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("belfry-plan-{}-{label}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("facility.toml");
        std::fs::write(&path, facility_text()).unwrap();
        path
    }

    fn run_args(args: &[&str]) -> anyhow::Result<String> {
        let cli = Cli::try_parse_from(std::iter::once("plan").chain(args.iter().copied()))?;
        let mut out = Vec::new();
        run(&cli.plan, &mut out)?;
        Ok(String::from_utf8(out)?)
    }

    /// At the centre (1,1,0): A^T A = 2I, s = (sqrt2, sqrt2), gdop 1; default range error is
    /// the largest, 0.3 m, so the bound is 0.3 sqrt4 / sqrt2 = 0.3 sqrt2; the sensitivity is
    /// sqrt2 both ways (see the geometry tests); CRLB: sigma^2 / 2 I = 0.005 I, rms 0.1.
    #[test]
    fn point_json_by_hand() {
        let f = facility_file("point");
        let f = f.to_str().unwrap();
        let out = run_args(&["--anchors", f, "--at", "1,1,0", "--json"]).unwrap();
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let r2 = 2f64.sqrt();
        let num = |k: &str| v[k].as_f64().unwrap();
        assert!(
            (num("max_position_error_m") - 0.3 * r2).abs() < 1e-12,
            "{v}"
        );
        assert!((num("gdop") - 1.0).abs() < 1e-12);
        assert!((num("sensitivity_min") - r2).abs() < 1e-12);
        assert!((num("sensitivity_max") - r2).abs() < 1e-12);
        assert!((num("crlb_rms_m") - 0.1).abs() < 1e-12);
        assert!((num("range_error_m") - 0.3).abs() < 1e-12);
        let s = v["singular_values"].as_array().unwrap();
        assert_eq!(s.len(), 2);
        assert!((s[1].as_f64().unwrap() - r2).abs() < 1e-12);
        // --range-error and --dims 3 (tag below the floor plane by 1 m: rows
        // (+-1, +-1, 1)/sqrt3, A^T A = diag(4/3, 4/3, 4/3), s = 2/sqrt3, bound e sqrt4 sqrt3/2).
        let out = run_args(&[
            "--anchors",
            f,
            "--at",
            "1,1,-1",
            "--dims",
            "3",
            "--range-error",
            "0.01",
            "--json",
        ])
        .unwrap();
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let e = v["max_position_error_m"].as_f64().unwrap();
        assert!((e - 0.01 * 3f64.sqrt()).abs() < 1e-12, "{v}");
        // Text form.
        let out = run_args(&["--anchors", f, "--at", "1,1,0"]).unwrap();
        assert!(out.contains("GDOP:                 1.0000"), "{out}");
        // Singular: 3-D in the anchors' plane.
        let e = run_args(&["--anchors", f, "--at", "1,1,0", "--dims", "3"]).unwrap_err();
        assert!(format!("{e:#}").contains("singular"), "{e:#}");
        // On an anchor: named by its id (A2 is the second, index 1).
        let e = run_args(&["--anchors", f, "--at", "2,0,0"]).unwrap_err();
        assert!(format!("{e:#}").contains("anchor A2"), "{e:#}");
        assert!(run_args(&["--anchors", f, "--at", "1,1"]).is_err());
        assert!(run_args(&["--anchors", f, "--json"]).is_err());
    }

    #[test]
    fn grid_csv_and_png() {
        let f = facility_file("grid");
        let dir = f.parent().unwrap().to_path_buf();
        let png_path = dir.join("map.png");
        let f = f.to_str().unwrap();
        let out = run_args(&[
            "--anchors",
            f,
            "--bounds",
            "0,0,2,1",
            "--step",
            "0.5",
            "--png",
            png_path.to_str().unwrap(),
        ])
        .unwrap();
        let rows: Vec<&str> = out.lines().collect();
        assert_eq!(
            rows[0],
            "x,y,z,max_position_error_m,gdop,sensitivity_min,sensitivity_max"
        );
        // 5 x 3 points, y outer.
        assert_eq!(rows.len(), 1 + 15);
        // The first point is anchor A1 itself: empty cells.
        assert_eq!(rows[1], "0,0,0,,,,");
        // (1, 1) is the centre: bound 0.3 sqrt2, gdop 1.
        let centre: Vec<&str> = rows
            .iter()
            .find(|r| r.starts_with("1,1,0,"))
            .unwrap()
            .split(',')
            .collect();
        assert!((centre[3].parse::<f64>().unwrap() - 0.3 * 2f64.sqrt()).abs() < 1e-12);
        assert!((centre[4].parse::<f64>().unwrap() - 1.0).abs() < 1e-12);
        assert_eq!(rows[2].split(',').next(), Some("0.5"));
        let bytes = std::fs::read(&png_path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        let w = u32::from_be_bytes(bytes[16..20].try_into().unwrap());
        let h = u32::from_be_bytes(bytes[20..24].try_into().unwrap());
        // 5 cells wide: 80 px per cell.
        assert_eq!((w, h), (400, 240));
        let decoded = png::Decoder::new(bytes.as_slice()).read_info().unwrap();
        assert_eq!(decoded.info().width, 400);
    }

    #[test]
    fn colour_ramp_ends() {
        assert_eq!(viridis(0.0), VIRIDIS[0]);
        assert_eq!(viridis(1.0), VIRIDIS[8]);
        assert_eq!(viridis(7.0), VIRIDIS[8]);
        assert_eq!(viridis(0.5), VIRIDIS[4]);
    }
}
