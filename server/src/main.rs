//! `belfryd`: the Belfry server binary and its offline tools.

use std::io::Write;

use anyhow::Context;
use belfry_server::tools;
use clap::{Parser, Subcommand};

/// Belfry indoor localization server.
#[derive(Parser, Debug)]
#[command(name = "belfryd", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand, Debug)]
enum Command {
    /// Solve single epochs of ranges (stdin: one JSON object per line, anchor id -> metres).
    Solve(tools::solve::SolveArgs),
    /// Geometry quality of an anchor layout: at one point (--at, --json) or as a floor grid.
    Plan(tools::plan::PlanArgs),
    /// Run recorded frames through the tracker; estimates to stdout, accuracy to stderr.
    Replay(tools::replay::ReplayArgs),
    /// Simulate a scenario: frames (JSONL) and ground truth (CSV).
    Simulate(tools::simulate::SimulateArgs),
    /// Accuracy of every method on simulated scenarios against ground truth (Markdown table).
    Accuracy(tools::accuracy::AccuracyArgs),
}

fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("BELFRY_LOG")
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Command::Solve(args) => {
            let stdin = std::io::stdin().lock();
            let stdout = std::io::stdout().lock();
            tools::solve::run(&args, stdin, stdout)
        }
        Command::Plan(args) => tools::plan::run(&args, std::io::stdout().lock()),
        Command::Replay(args) => {
            tools::replay::run(&args, std::io::stdout().lock(), std::io::stderr().lock())?;
            std::io::stderr().flush().context("stderr")?;
            Ok(())
        }
        Command::Simulate(args) => tools::simulate::run(&args),
        Command::Accuracy(args) => tools::accuracy::run(&args, std::io::stdout().lock()),
    }
}
