//! `belfry-loadgen`: the load generator binary; everything is in the library (see its docs).

use clap::Parser;

/// Load generator for `belfryd serve`: authenticated datagrams for many tags over the
/// gateways' uplink, WebSocket subscribers, and a JSON report of what the server sustained.
#[derive(Parser, Debug)]
#[command(name = "belfry-loadgen", version, about)]
struct Cli {
    #[command(flatten)]
    args: belfry_loadgen::LoadgenArgs,
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    // It prints its JSON report and a summary line itself.
    belfry_loadgen::run(&cli.args).map(|_| ())
}
