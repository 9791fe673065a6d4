//! Enables `cfg(dynamind_socketcan)` once the SocketCAN backend file exists, so the runtime builds
//! (and `dynamind run` says clearly that the backend is missing) before that backend lands.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(dynamind_socketcan)");
    println!("cargo::rerun-if-changed=src/can");
    if std::path::Path::new("src/can/socketcan.rs").exists() {
        println!("cargo::rustc-cfg=dynamind_socketcan");
    }
}
