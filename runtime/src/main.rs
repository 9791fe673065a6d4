fn main() { eprintln!("dynamind: not built yet"); std::process::exit(2); }
