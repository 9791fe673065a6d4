//! The V4L2 frame source against a real kernel camera: the `vivid` virtual driver in the QEMU
//! guest (`ci/vcan/run.sh --modules vivid`, see docs/edge.md, Camera). Each test skips with a
//! message where no vivid capture node exists (the build host), so `cargo test --workspace` stays
//! green there.
//!
//! vivid's default picture is 75 % colour bars (white, yellow, cyan, green, magenta, red, blue,
//! black, left to right) with a text overlay in the top rows; the tests read the bars below it.

use dynamind_runtime::camera::{
    CameraError, CameraOptions, StampSource, V4l2Source, monotonic_now_us,
};
use dynamind_runtime::frames::{FrameRing, FrameSource};
use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// The model's image size in the demo spec (ModelSpec::demo: 64×64).
const H: usize = 64;
const W: usize = 64;

struct Counting;
static ALLOCS: AtomicU64 = AtomicU64::new(0);
thread_local! {
    static COUNT: Cell<bool> = const { Cell::new(false) };
}
// SAFETY: forwards to the system allocator unchanged; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNT.try_with(Cell::get).unwrap_or(false) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if COUNT.try_with(Cell::get).unwrap_or(false) {
            ALLOCS.fetch_add(1, Ordering::Relaxed);
        }
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}
#[global_allocator]
static GLOBAL: Counting = Counting;

/// The `/dev/videoN` whose sysfs name ends with `suffix` (`vid-cap`, `vid-out`) on a vivid device.
fn vivid_node(suffix: &str) -> Option<PathBuf> {
    let mut nodes: Vec<_> = std::fs::read_dir("/sys/class/video4linux")
        .ok()?
        .filter_map(|e| e.ok())
        .filter(|e| e.file_name().to_string_lossy().starts_with("video"))
        .filter(|e| {
            std::fs::read_to_string(e.path().join("name")).is_ok_and(|n| {
                let n = n.trim();
                n.starts_with("vivid-") && n.ends_with(suffix)
            })
        })
        .map(|e| Path::new("/dev").join(e.file_name()))
        .collect();
    nodes.sort();
    nodes.into_iter().next()
}

fn vivid_capture() -> Option<PathBuf> {
    let node = vivid_node("vid-cap");
    if node.is_none() {
        eprintln!(
            "SKIP: no vivid capture node in /sys/class/video4linux (load the vivid module; in CI: \
             ci/vcan/run.sh --modules vivid --tests \"-p dynamind-runtime --test v4l2_vivid\")"
        );
    }
    node
}

/// The guest's /out (the harness brings it back to target/vcan-qemu/ARCH/out/), else nowhere.
fn save_ppm(name: &str, chw: &[u8], h: usize, w: usize) {
    let dir = Path::new("/out");
    if !dir.is_dir() {
        return;
    }
    let mut ppm = format!("P6\n{w} {h}\n255\n").into_bytes();
    for p in 0..h * w {
        ppm.extend([chw[p], chw[h * w + p], chw[2 * h * w + p]]);
    }
    let _ = std::fs::write(dir.join(name), ppm);
}

/// Per bar: which of R, G, B are on (75 % ≈ 191) and off (≈ 0).
const BARS: [(&str, [bool; 3]); 8] = [
    ("white", [true, true, true]),
    ("yellow", [true, true, false]),
    ("cyan", [false, true, true]),
    ("green", [false, true, false]),
    ("magenta", [true, false, true]),
    ("red", [true, false, false]),
    ("blue", [false, false, true]),
    ("black", [false, false, false]),
];

/// Checks the bars at row `y` of a `3 × H × W` frame; returns what it found when they are wrong.
fn bars_at_row(frame: &[u8], y: usize) -> Result<(), String> {
    let plane = H * W;
    let mut found = Vec::new();
    let mut ok = true;
    for (k, (name, on)) in BARS.iter().enumerate() {
        // The middle of bar k: bars are W/8 wide.
        let x = (2 * k + 1) * W / 16;
        let rgb = [0, 1, 2].map(|c| frame[c * plane + y * W + x]);
        let good = (0..3).all(|c| {
            if on[c] {
                (150..=230).contains(&rgb[c])
            } else {
                rgb[c] <= 40
            }
        });
        ok &= good;
        found.push(format!(
            "{name}={rgb:?}{}",
            if good { "" } else { "(wrong)" }
        ));
    }
    if ok { Ok(()) } else { Err(found.join(" ")) }
}

#[test]
fn vivid_colour_bars_arrive_in_order_with_increasing_driver_timestamps() {
    let Some(dev) = vivid_capture() else { return };
    let mut cam = V4l2Source::open(&dev, H, W).unwrap_or_else(|e| panic!("{e}"));
    let n = cam.negotiated().clone();
    eprintln!("{}: {n:?}", dev.display());
    assert_eq!(n.driver, "vivid");
    assert_eq!(n.fourcc, "YUYV");
    assert!(
        n.width_px >= W as u32 && n.height_px >= H as u32,
        "the chosen camera size covers the model's: {n:?}"
    );
    assert!(n.offered.iter().any(|f| f == "YUYV"), "{:?}", n.offered);
    let mut frame = vec![0u8; 3 * H * W];
    let mut stamps = Vec::new();
    const FRAMES: usize = 12;
    let t0 = std::time::Instant::now();
    for _ in 0..FRAMES {
        stamps.push(
            cam.capture_frame(&mut frame)
                .unwrap_or_else(|e| panic!("{e}")),
        );
    }
    let elapsed = t0.elapsed();
    let now_us = monotonic_now_us();
    save_ppm("vivid-64x64.ppm", &frame, H, W);
    eprintln!(
        "{FRAMES} frames in {:.0} ms; sequence {:?}; counts (frames, skipped, corrupt) {:?}",
        elapsed.as_secs_f64() * 1e3,
        stamps.iter().map(|s| s.sequence).collect::<Vec<_>>(),
        cam.counts()
    );
    for s in &stamps {
        assert_eq!(s.source, StampSource::Driver, "vivid stamps frames itself");
    }
    for w in stamps.windows(2) {
        assert!(
            w[1].monotonic_us > w[0].monotonic_us,
            "timestamps strictly increase: {w:?}"
        );
        assert!(w[1].sequence > w[0].sequence, "sequence increases: {w:?}");
    }
    if let Some(hz) = n.frame_rate_hz {
        let period_us = period_per_sequence_us(&stamps);
        assert!(
            (period_us * hz / 1e6 - 1.0).abs() < 0.25,
            "driver stamps {period_us:.0} µs apart at a reported {hz} Hz"
        );
    }
    let last = stamps.last().unwrap();
    // On CLOCK_MONOTONIC, near now (a REALTIME stamp would be decades off). vivid stamps the
    // ideal frame time (stream start + sequence × period), which under emulation runs ahead of
    // or behind the real clock by a few frame periods, so the bound is generous, not one-sided.
    let skew_us = now_us.abs_diff(last.monotonic_us);
    assert!(
        skew_us < 2_000_000,
        "last frame stamped {} µs, now {now_us} µs",
        last.monotonic_us
    );
    eprintln!(
        "frame period from the driver's stamps: {:?} µs; last stamp - now: {} µs",
        stamps
            .windows(2)
            .map(|w| w[1].monotonic_us - w[0].monotonic_us)
            .collect::<Vec<_>>(),
        last.monotonic_us as i64 - now_us as i64
    );
    assert_eq!(cam.last_stamp(), Some(*last));
    // The bars, below vivid's text overlay (its nine lines reach ~80 % down a 180-line frame).
    for y in (H - 8)..H {
        if let Err(found) = bars_at_row(&frame, y) {
            panic!("row {y}: {found}");
        }
    }
}

/// Driver time per sequence step over `stamps`, µs (robust to frames the driver dropped).
fn period_per_sequence_us(stamps: &[dynamind_runtime::camera::FrameStamp]) -> f64 {
    let (a, b) = (stamps[0], stamps[stamps.len() - 1]);
    (b.monotonic_us - a.monotonic_us) as f64 / f64::from(b.sequence - a.sequence)
}

#[test]
fn a_requested_frame_rate_sets_the_drivers_frame_period() {
    let Some(dev) = vivid_capture() else { return };
    for hz in [25u32, 10] {
        let opts = CameraOptions {
            frame_rate_hz: Some(hz),
            ..CameraOptions::default()
        };
        let mut cam = V4l2Source::open_with(&dev, H, W, &opts).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(cam.negotiated().frame_rate_hz, Some(f64::from(hz)));
        let mut frame = vec![0u8; 3 * H * W];
        let stamps: Vec<_> = (0..8)
            .map(|_| {
                cam.capture_frame(&mut frame)
                    .unwrap_or_else(|e| panic!("{e}"))
            })
            .collect();
        let period_us = period_per_sequence_us(&stamps);
        eprintln!(
            "{hz} Hz: {period_us:.0} µs per sequence step; sequence {:?}",
            stamps.iter().map(|s| s.sequence).collect::<Vec<_>>()
        );
        let want_us = 1e6 / f64::from(hz);
        assert!(
            (period_us - want_us).abs() < 0.25 * want_us,
            "{hz} Hz: {period_us:.0} µs per frame, want {want_us:.0}"
        );
    }
}

#[test]
fn every_packed_422_byte_order_gives_the_same_bars() {
    let Some(dev) = vivid_capture() else { return };
    for fourcc in dynamind_runtime::camera::SUPPORTED_FORMATS {
        let opts = CameraOptions {
            fourcc: Some(*fourcc),
            ..CameraOptions::default()
        };
        let mut cam = V4l2Source::open_with(&dev, H, W, &opts).unwrap_or_else(|e| panic!("{e}"));
        let name = String::from_utf8_lossy(fourcc).into_owned();
        assert_eq!(cam.negotiated().fourcc, name);
        let mut frame = vec![0u8; 3 * H * W];
        for _ in 0..2 {
            cam.capture_frame(&mut frame)
                .unwrap_or_else(|e| panic!("{e}"));
        }
        for y in (H - 8)..H {
            bars_at_row(&frame, y).unwrap_or_else(|found| panic!("{name}, row {y}: {found}"));
        }
    }
}

#[test]
fn capture_allocates_nothing_per_frame() {
    let Some(dev) = vivid_capture() else { return };
    let mut cam = V4l2Source::open(&dev, H, W).unwrap_or_else(|e| panic!("{e}"));
    let mut frame = vec![0u8; 3 * H * W];
    cam.capture_frame(&mut frame).unwrap();
    ALLOCS.store(0, Ordering::Relaxed);
    COUNT.with(|c| c.set(true));
    let mut result = Ok(());
    for _ in 0..8 {
        if let Err(e) = cam.capture_frame(&mut frame) {
            result = Err(e);
            break;
        }
    }
    COUNT.with(|c| c.set(false));
    result.unwrap();
    assert_eq!(
        ALLOCS.load(Ordering::Relaxed),
        0,
        "heap allocations in 8 captures"
    );
}

#[test]
fn frames_reach_the_ring_through_a_capture_thread() {
    let Some(dev) = vivid_capture() else { return };
    let mut cam = V4l2Source::open(&dev, H, W).unwrap_or_else(|e| panic!("{e}"));
    let mut ring = FrameRing::new(3 * H * W);
    let (mut writer, mut reader) = ring.split();
    let got = std::thread::scope(|s| {
        s.spawn(move || {
            for _ in 0..6 {
                let stamp = cam.last_stamp().map_or(0, |s| s.monotonic_us);
                writer
                    .write(stamp + 1, |b| cam.capture(b).map(|_| ()))
                    .expect("capture");
            }
        })
        .join()
        .unwrap();
        let f = reader.latest().expect("a frame in the ring");
        (f.to_vec(), f.stamp_us)
    });
    assert!(got.1 > 1, "stamped from the driver");
    bars_at_row(&got.0, H - 2).unwrap_or_else(|found| panic!("{found}"));
}

#[test]
fn unsupported_format_and_non_capture_nodes_are_refused_by_name() {
    let Some(dev) = vivid_capture() else { return };
    let opts = CameraOptions {
        fourcc: Some(*b"MJPG"),
        ..CameraOptions::default()
    };
    let e = V4l2Source::open_with(&dev, H, W, &opts)
        .err()
        .expect("MJPG refused");
    let msg = e.to_string();
    assert!(matches!(e, CameraError::UnsupportedFormat { .. }), "{msg}");
    assert!(
        msg.contains(&dev.display().to_string()) && msg.contains("MJPG") && msg.contains("YUYV"),
        "names the device, the format and what it offers: {msg}"
    );
    // vivid's output node is a real V4L2 device, but not a capture one.
    if let Some(out) = vivid_node("vid-out") {
        let e = V4l2Source::open(&out, H, W)
            .err()
            .expect("output node refused");
        let msg = e.to_string();
        assert!(matches!(e, CameraError::NotCapture { .. }), "{msg}");
        assert!(
            msg.contains(&out.display().to_string()) && msg.contains("video capture false"),
            "{msg}"
        );
    }
    let e = V4l2Source::open(Path::new("/dev/video99"), H, W)
        .err()
        .expect("missing device refused");
    assert!(e.to_string().contains("/dev/video99"), "{e}");
}

/// The `dynamind` binary as a command, through `DYNAMIND_TEST_RUNNER` under qemu-user
/// (`ci/aarch64-tests.sh`); `None` where the build tree is absent (the QEMU guest).
fn dynamind() -> Option<std::process::Command> {
    let exe = Path::new(env!("CARGO_BIN_EXE_dynamind"));
    if !exe.exists() {
        eprintln!(
            "SKIP: {} not here (a guest without the build tree)",
            exe.display()
        );
        return None;
    }
    Some(match std::env::var_os("DYNAMIND_TEST_RUNNER") {
        Some(runner) if !runner.is_empty() => {
            let mut c = std::process::Command::new(runner);
            c.arg(exe);
            c
        }
        _ => std::process::Command::new(exe),
    })
}

#[test]
fn dynamind_run_with_a_missing_camera_fails_naming_it() {
    // Needs no camera: the device is opened before the CAN bus.
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("../firmware-config/examples/arm.toml");
    let Some(mut cmd) = dynamind() else { return };
    let out = cmd
        .args([
            "run",
            "--camera",
            "/dev/video-missing",
            "--ticks",
            "1",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "exit status {:?}: {err}", out.status);
    assert!(
        err.contains("camera /dev/video-missing: cannot open"),
        "names the device: {err}"
    );
    let Some(mut cmd) = dynamind() else { return };
    let out = cmd
        .args([
            "run",
            "--camera",
            "/dev/video0",
            "--frames",
            "/tmp",
            "--config",
        ])
        .arg(&config)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && err.contains("cannot be used with"),
        "--camera with --frames is refused: {err}"
    );
}
