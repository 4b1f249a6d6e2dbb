use clap::Parser;

fn main() {
    let cli = qemesh::cli::Cli::parse();
    if let Err(e) = qemesh::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
