//! `dynamind-sim`: record demonstrations, render episodes, measure the expert, and run the arm
//! firmware stand-in on a SocketCAN interface.

mod cli;

fn main() -> std::process::ExitCode {
    match cli::run() {
        Ok(code) => code,
        Err(e) => {
            eprintln!("dynamind-sim: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
