//! Cross-crate scenarios live in `tests/tests/`: the pipeline a user runs (sim record →
//! `dynamind-train fit` → `dynamind-export` → `dynamind demo`) through the real binaries and the
//! files they hand each other, so a contract drift between two crates fails here even when each
//! crate's own fixtures still agree with it.
