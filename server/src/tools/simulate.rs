//! `belfryd simulate`: runs the `[simulation]` of a scenario (facility) file and writes what
//! the hardware would have sent, as JSONL frames, and the ground truth, as CSV.
//!
//! The simulation itself is `belfry_core::sim` and the writing `belfry_gateway`'s, the same
//! code as `belfry-gateway simulate --out`; this module only opens and names the files.
//! Output is deterministic: the same file and seed give byte-identical files.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use anyhow::{Context, bail};
use belfry_core::sim::{SimOptions, Simulator};
use belfry_gateway::source::simulate::write_files;

/// Arguments of `belfryd simulate`.
#[derive(clap::Args, Debug)]
pub struct SimulateArgs {
    /// Scenario: a facility file with a `[simulation]` table.
    #[arg(long, value_name = "FILE")]
    pub scenario: PathBuf,
    /// Where to write the frames, one JSON object per line (`-`: standard output).
    #[arg(long, value_name = "FRAMES.jsonl")]
    pub out: PathBuf,
    /// Where to write the ground truth: CSV with header `t,x,y,z,tag`, one row per ranging
    /// epoch of each tag.
    #[arg(long, value_name = "TRUTH.csv")]
    pub truth: PathBuf,
    /// Seed instead of the scenario's `simulation.seed`.
    #[arg(long)]
    pub seed: Option<u64>,
    /// Simulated seconds instead of the scenario's `simulation.duration_s`.
    #[arg(long, value_name = "S")]
    pub duration: Option<f64>,
}

/// Runs the simulation and writes both files.
///
/// # Errors
/// The scenario cannot be read or is invalid (the message names the file and the key), the
/// duration is not a positive finite number, or an output file cannot be written.
pub fn run(args: &SimulateArgs) -> anyhow::Result<()> {
    if let Some(d) = args.duration
        && !(d.is_finite() && d > 0.0)
    {
        bail!("--duration must be a positive number of seconds, is {d}");
    }
    let scenario = super::load_scenario(&args.scenario)?;
    let options = SimOptions {
        seed: args.seed,
        duration_s: args.duration,
        start_t: None,
    };
    let sim = Simulator::with_options(&scenario, &options)
        .with_context(|| format!("invalid scenario {}", args.scenario.display()))?;
    if !sim.end_t().is_finite() {
        bail!(
            "{}: simulation.duration_s is endless; give --duration",
            args.scenario.display()
        );
    }
    let seed = sim.seed();
    let tags = sim.tag_ids().count();

    let mut frames_out: BufWriter<Box<dyn Write>> = BufWriter::with_capacity(
        1 << 16,
        if args.out == Path::new("-") {
            Box::new(std::io::stdout().lock())
        } else {
            Box::new(create(&args.out)?)
        },
    );
    let mut truth_out = BufWriter::with_capacity(1 << 16, create(&args.truth)?);
    let path = |which: &str| {
        if which == "truth" {
            args.truth.display().to_string()
        } else {
            args.out.display().to_string()
        }
    };
    let counts = write_files(sim, &mut frames_out, &mut truth_out)
        .and_then(|c| {
            frames_out.flush().map_err(|e| ("frames", e))?;
            truth_out.flush().map_err(|e| ("truth", e))?;
            Ok(c)
        })
        .map_err(|(which, e)| anyhow::anyhow!("cannot write {}: {e}", path(which)))?;
    let (n_frames, n_truth) = (counts.frames, counts.truth);
    eprintln!("simulated {tags} tags (seed {seed}): {n_frames} frames, {n_truth} truth samples");
    Ok(())
}

fn create(path: &Path) -> anyhow::Result<File> {
    File::create(path).with_context(|| format!("cannot create {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_both_files_deterministically() {
        let dir = std::env::temp_dir().join(format!("belfry-simulate-unit-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let scenario = Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenarios/css-floor.toml");
        let go = |name: &str, seed: u64| {
            let args = SimulateArgs {
                scenario: scenario.clone(),
                out: dir.join(format!("{name}.jsonl")),
                truth: dir.join(format!("{name}.csv")),
                seed: Some(seed),
                duration: Some(10.0),
            };
            run(&args).unwrap();
            (
                std::fs::read_to_string(&args.out).unwrap(),
                std::fs::read_to_string(&args.truth).unwrap(),
            )
        };
        let (f1, t1) = go("a", 3);
        let (f2, t2) = go("b", 3);
        let (f3, t3) = go("c", 4);
        assert_eq!((&f1, &t1), (&f2, &t2));
        assert_ne!(f1, f3);
        // The robot's path does not depend on the seed, only the noise does.
        assert_eq!(t1, t3);
        // 2 Hz epochs from t = 0 for 10 s: 20 rows; 4 frames each plus 99 odom frames.
        assert_eq!(t1.lines().count(), 21);
        assert_eq!(f1.lines().count(), 20 * 4 + 99);
        for line in f1.lines() {
            belfry_proto::Frame::from_json(line).unwrap();
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
