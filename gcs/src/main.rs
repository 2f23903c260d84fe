//! The `gcs` binary: everything, parsing included, is in `gcs::cli`.

fn main() -> std::process::ExitCode {
    gcs::cli::main()
}
