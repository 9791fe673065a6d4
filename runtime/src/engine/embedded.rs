//! The demo bundle, built into the binary: `dynamind demo` on a copied binary (the edge box, a
//! fresh machine) needs no files beside it. Rebuilt whenever `runtime/bundles/demo-int8` changes.

/// How errors name the embedded bundle.
pub const LABEL: &str = "<built-in demo-int8>";

/// The bundle's manifest.
pub const MANIFEST: &str = include_str!("../../bundles/demo-int8/manifest.json");

const FILES: [(&str, &[u8]); 3] = [
    (
        "frame.onnx",
        include_bytes!("../../bundles/demo-int8/frame.onnx"),
    ),
    (
        "reason.onnx",
        include_bytes!("../../bundles/demo-int8/reason.onnx"),
    ),
    (
        "act.onnx",
        include_bytes!("../../bundles/demo-int8/act.onnx"),
    ),
];

/// The bytes of graph file `name` (`None` if the bundle has no such file).
pub fn file(name: &str) -> Option<&'static [u8]> {
    FILES.iter().find(|(n, _)| *n == name).map(|(_, b)| *b)
}
