//! `dynamind`: the DynaMind Edge runtime binary.
fn main() -> std::process::ExitCode {
    eprintln!("dynamind: not built yet");
    std::process::ExitCode::from(2)
}
