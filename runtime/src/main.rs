//! `dynamind`: the DynaMind Edge runtime binary (see `dynamind --help`).
#![deny(unsafe_code)]

mod cli;

use std::process::ExitCode;

fn main() -> ExitCode {
    match cli::run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("dynamind: {e:#}");
            ExitCode::FAILURE
        }
    }
}
