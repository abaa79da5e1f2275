use clap::Parser;

fn main() {
    let cli = d2viz::cli::Cli::parse();
    if let Err(err) = d2viz::cli::run(cli) {
        // One line naming the problem; the chain of causes joined with ": ".
        eprintln!("error: {err:#}");
        std::process::exit(1);
    }
}
