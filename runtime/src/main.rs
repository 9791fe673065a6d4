//! `dynamind`: the DynaMind Edge runtime binary (see `dynamind --help`).
#![deny(unsafe_code)]

mod cli;

/// Counts heap allocations for `dynamind bench` (own vs tract's); forwards to the system allocator.
#[global_allocator]
static ALLOC: dynamind_runtime::bench::CountingAlloc = dynamind_runtime::bench::CountingAlloc;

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
