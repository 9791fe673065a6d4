//! Camera frames on their way to the engine: a preallocated ring of image buffers between a
//! capture thread (the producer) and the control loop (the consumer), plus the frame sources.
//!
//! The ring owns [`BUFFERS`] image buffers allocated once. Buffer indices travel through two
//! lock-free SPSC queues (`heapless::spsc`): *filled* (producer → consumer) and *free* (consumer →
//! producer). The producer writes into a free buffer and publishes it; when no buffer is free the
//! new frame is dropped and counted. The consumer takes the newest published frame, returns any
//! older ones unread (counted as stale) and keeps the one it reads until its next call. Each buffer
//! sits in its own `Mutex` only so the hand-over is safe Rust: a buffer index is owned by exactly
//! one side at a time, so the lock is never contended. Nothing is allocated per frame.

use heapless::spsc::{Consumer, Producer, Queue};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};

/// Image buffers in the ring: one being written, one being read, two in flight.
pub const BUFFERS: usize = 4;
/// Queue storage for the buffer indices (heapless queues hold `N - 1`).
const QUEUE_N: usize = BUFFERS + 1;

/// A published frame: buffer index and capture time (µs on the loop's clock).
#[derive(Debug, Clone, Copy)]
struct Slot {
    index: usize,
    stamp_us: u64,
    /// False for a buffer the producer hands back unfilled (its fill failed).
    valid: bool,
}

/// The ring's storage; [`FrameRing::split`] hands out the two ends.
pub struct FrameRing {
    buffers: Vec<Mutex<Box<[u8]>>>,
    filled: Queue<Slot, QUEUE_N>,
    free: Queue<usize, QUEUE_N>,
    dropped: AtomicU64,
}

/// The producer end (the capture thread).
pub struct FrameWriter<'a> {
    buffers: &'a [Mutex<Box<[u8]>>],
    filled: Producer<'a, Slot>,
    free: Consumer<'a, usize>,
    dropped: &'a AtomicU64,
}

/// The consumer end (the control loop).
pub struct FrameReader<'a> {
    buffers: &'a [Mutex<Box<[u8]>>],
    filled: Consumer<'a, Slot>,
    free: Producer<'a, usize>,
    dropped: &'a AtomicU64,
    current: Option<Slot>,
    stale: u64,
    taken: u64,
}

fn lock(m: &Mutex<Box<[u8]>>) -> MutexGuard<'_, Box<[u8]>> {
    // A producer that panicked mid-write leaves at worst a torn image, never broken memory.
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl FrameRing {
    /// A ring of [`BUFFERS`] images of `frame_len` bytes each.
    pub fn new(frame_len: usize) -> Self {
        Self {
            buffers: (0..BUFFERS)
                .map(|_| Mutex::new(vec![0u8; frame_len].into_boxed_slice()))
                .collect(),
            filled: Queue::new(),
            free: Queue::new(),
            dropped: AtomicU64::new(0),
        }
    }

    /// Splits the ring into its producer and consumer ends (all buffers start free).
    pub fn split(&mut self) -> (FrameWriter<'_>, FrameReader<'_>) {
        let (filled_p, filled_c) = self.filled.split();
        let (mut free_p, free_c) = self.free.split();
        for i in 0..BUFFERS {
            // The queue holds BUFFERS indices by construction.
            let _ = free_p.enqueue(i);
        }
        (
            FrameWriter {
                buffers: &self.buffers,
                filled: filled_p,
                free: free_c,
                dropped: &self.dropped,
            },
            FrameReader {
                buffers: &self.buffers,
                filled: filled_c,
                free: free_p,
                dropped: &self.dropped,
                current: None,
                stale: 0,
                taken: 0,
            },
        )
    }
}

impl FrameWriter<'_> {
    /// Fills a free buffer with `fill` and publishes it stamped `stamp_us`. Returns `Ok(false)`
    /// (and counts a dropped frame) when the consumer holds every buffer; errors from `fill`
    /// return the buffer unpublished.
    pub fn write<E>(
        &mut self,
        stamp_us: u64,
        fill: impl FnOnce(&mut [u8]) -> Result<(), E>,
    ) -> Result<bool, E> {
        let Some(index) = self.free.dequeue() else {
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return Ok(false);
        };
        let result = fill(&mut lock(&self.buffers[index]));
        if let Err(e) = result {
            // Put it back at the end of the free list: nothing was published.
            self.put_back(index);
            return Err(e);
        }
        if let Err(slot) = self.filled.enqueue(Slot {
            index,
            stamp_us,
            valid: true,
        }) {
            // Cannot happen (BUFFERS < capacity); never lose the buffer if it did.
            self.put_back(slot.index);
            self.dropped.fetch_add(1, Ordering::Relaxed);
            return Ok(false);
        }
        Ok(true)
    }

    fn put_back(&mut self, index: usize) {
        // Only the consumer returns buffers to `free`, so the producer cannot re-enqueue there;
        // publish it marked invalid; the reader returns it to the free list unread.
        let _ = self.filled.enqueue(Slot {
            index,
            stamp_us: 0,
            valid: false,
        });
    }

    /// Frames dropped because no buffer was free.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }
}

/// The newest frame, borrowed from the ring until the next [`FrameReader::latest`].
pub struct LatestFrame<'g> {
    guard: MutexGuard<'g, Box<[u8]>>,
    /// Capture time (µs).
    pub stamp_us: u64,
}

impl std::ops::Deref for LatestFrame<'_> {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &self.guard
    }
}

impl FrameReader<'_> {
    /// The newest frame published since the last call, if any. Older unread frames are returned to
    /// the producer and counted as stale; the previously read buffer is released.
    pub fn latest(&mut self) -> Option<LatestFrame<'_>> {
        let mut newest: Option<Slot> = None;
        while let Some(slot) = self.filled.dequeue() {
            if !slot.valid {
                let _ = self.free.enqueue(slot.index);
            } else if let Some(old) = newest.replace(slot) {
                self.stale += 1;
                let _ = self.free.enqueue(old.index);
            }
        }
        let newest = newest?;
        if let Some(prev) = self.current.replace(newest) {
            let _ = self.free.enqueue(prev.index);
        }
        self.taken += 1;
        Some(LatestFrame {
            guard: lock(&self.buffers[newest.index]),
            stamp_us: newest.stamp_us,
        })
    }

    /// Whether a frame was published since the last [`FrameReader::latest`] (no lock, no wait).
    pub fn has_new(&self) -> bool {
        self.filled.ready()
    }

    /// Frames skipped because a newer one had arrived.
    pub fn stale(&self) -> u64 {
        self.stale
    }

    /// Frames dropped by the producer because no buffer was free.
    pub fn dropped(&self) -> u64 {
        self.dropped.load(Ordering::Relaxed)
    }

    /// Frames handed to the loop.
    pub fn taken(&self) -> u64 {
        self.taken
    }
}

/// Something that produces camera images (u8 RGB, channel-first `[3, H, W]`): the sim camera
/// ([`crate::demo::SimCameraSource`]), a directory of PNG frames ([`PngDirSource`]); a V4L2
/// camera is its own issue. `dynamind run` moves its source to the capture thread, so it needs
/// `Send` there; the demo's sim camera is driven in-thread.
pub trait FrameSource {
    /// Writes the next image into `out` (`3·H·W` bytes); `Ok(false)` at the end of a finite source.
    fn capture(&mut self, out: &mut [u8]) -> anyhow::Result<bool>;
    /// True if `capture` waits for the next frame itself (a camera, a stream), so the capture
    /// thread must not add its own pause; false for sources that are read as fast as asked.
    fn paced(&self) -> bool {
        false
    }
}

/// The sim firmware's camera over its Unix socket (`dynamind-sim firmware --camera-socket`):
/// each frame is the world right after a step, so the loop sees what it drives.
pub struct SimCameraStream {
    client: dynamind_sim::camera_stream::CameraClient,
    frames: u64,
}

impl SimCameraStream {
    /// Connects to `path`, waiting up to `timeout` for the firmware, and checks the frame size.
    pub fn connect(
        path: &Path,
        height: usize,
        width: usize,
        timeout: std::time::Duration,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            client: dynamind_sim::camera_stream::CameraClient::connect(
                path, height, width, timeout,
            )?,
            frames: 0,
        })
    }

    /// Frames read so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }
}

impl FrameSource for SimCameraStream {
    fn capture(&mut self, out: &mut [u8]) -> anyhow::Result<bool> {
        match self.client.read_frame(out)? {
            Some(_) => {
                self.frames += 1;
                Ok(true)
            }
            None => Ok(false),
        }
    }
    fn paced(&self) -> bool {
        true
    }
}

/// A directory of PNG frames, read in file-name order (the first frame repeats if `looped`).
pub struct PngDirSource {
    files: Vec<PathBuf>,
    next: usize,
    height: usize,
    width: usize,
    looped: bool,
    /// Decode buffer, sized once for the PNG's own output.
    scratch: Vec<u8>,
}

impl PngDirSource {
    /// Lists `dir/*.png`; every file must be `width × height` RGB or RGBA 8-bit.
    pub fn open(dir: &Path, height: usize, width: usize, looped: bool) -> anyhow::Result<Self> {
        use anyhow::Context as _;
        let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
            .with_context(|| format!("frame directory {}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x.eq_ignore_ascii_case("png")))
            .collect();
        files.sort();
        anyhow::ensure!(
            !files.is_empty(),
            "frame directory {}: no *.png files",
            dir.display()
        );
        Ok(Self {
            files,
            next: 0,
            height,
            width,
            looped,
            scratch: Vec::new(),
        })
    }
}

impl FrameSource for PngDirSource {
    fn capture(&mut self, out: &mut [u8]) -> anyhow::Result<bool> {
        use anyhow::Context as _;
        if self.next == self.files.len() {
            if !self.looped {
                return Ok(false);
            }
            self.next = 0;
        }
        let path = &self.files[self.next];
        self.next += 1;
        let file = std::fs::File::open(path).with_context(|| format!("{}", path.display()))?;
        let mut decoder = png::Decoder::new(std::io::BufReader::new(file));
        decoder.set_transformations(png::Transformations::EXPAND | png::Transformations::STRIP_16);
        let mut reader = decoder
            .read_info()
            .with_context(|| format!("{}: not a PNG", path.display()))?;
        let size = reader.output_buffer_size();
        if self.scratch.len() < size {
            // Grows once to the PNG size, then reused.
            self.scratch.resize(size, 0);
        }
        let info = reader
            .next_frame(&mut self.scratch)
            .with_context(|| format!("{}: decode", path.display()))?;
        let (w, h) = (info.width as usize, info.height as usize);
        anyhow::ensure!(
            (h, w) == (self.height, self.width),
            "{}: {w}x{h} pixels, the model needs {}x{}",
            path.display(),
            self.width,
            self.height
        );
        let channels = match info.color_type {
            png::ColorType::Rgb => 3,
            png::ColorType::Rgba => 4,
            other => anyhow::bail!(
                "{}: colour type {other:?}; frames must be RGB or RGBA",
                path.display()
            ),
        };
        anyhow::ensure!(
            out.len() == 3 * h * w,
            "frame buffer has {} bytes, need {}",
            out.len(),
            3 * h * w
        );
        // Interleaved HWC → channel-first CHW, the layout the frame graph takes.
        let plane = h * w;
        for p in 0..plane {
            for c in 0..3 {
                out[c * plane + p] = self.scratch[p * channels + c];
            }
        }
        Ok(true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_takes_the_newest_and_counts_stale_frames() {
        let mut ring = FrameRing::new(2);
        let (mut w, mut r) = ring.split();
        assert!(r.latest().is_none());
        for v in 1..=3u8 {
            assert!(
                w.write::<()>(u64::from(v), |b| {
                    b.fill(v);
                    Ok(())
                })
                .unwrap()
            );
        }
        {
            let f = r.latest().unwrap();
            assert_eq!(&*f, &[3, 3]);
            assert_eq!(f.stamp_us, 3);
        }
        assert_eq!(r.stale(), 2);
        assert!(r.latest().is_none(), "nothing new since");
        assert_eq!(r.taken(), 1);
    }

    #[test]
    fn writer_drops_and_counts_when_every_buffer_is_taken() {
        let mut ring = FrameRing::new(1);
        let (mut w, mut r) = ring.split();
        let ok = |b: &mut [u8]| -> Result<(), ()> {
            b[0] = 1;
            Ok(())
        };
        for i in 0..BUFFERS {
            assert!(w.write(i as u64 + 1, ok).unwrap(), "buffer {i}");
        }
        assert!(!w.write(99, ok).unwrap(), "no free buffer: dropped");
        assert_eq!(w.dropped(), 1);
        assert!(r.latest().is_some());
        // The reader released the stale ones; the writer can go on.
        assert!(w.write(100, ok).unwrap());
        assert_eq!(r.dropped(), 1);
    }

    #[test]
    fn failed_fill_publishes_nothing() {
        let mut ring = FrameRing::new(1);
        let (mut w, mut r) = ring.split();
        assert!(w.write(5, |_| Err("camera gone")).is_err());
        assert!(r.latest().is_none());
        assert_eq!(r.stale(), 0);
        // And the buffer came back into circulation.
        for i in 0..BUFFERS {
            assert!(w.write::<()>(i as u64 + 1, |_| Ok(())).unwrap());
        }
    }

    #[test]
    fn png_directory_frames_are_channel_first() {
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (2u32, 2u32);
        let pixels: Vec<u8> = (0..(w * h * 3) as u8).collect();
        let file = std::fs::File::create(dir.path().join("000.png")).unwrap();
        let mut enc = png::Encoder::new(file, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.write_header()
            .unwrap()
            .write_image_data(&pixels)
            .unwrap();
        let mut src = PngDirSource::open(dir.path(), 2, 2, false).unwrap();
        let mut out = [0u8; 12];
        assert!(src.capture(&mut out).unwrap());
        // R plane = bytes 0,3,6,9 of the interleaved image.
        assert_eq!(&out[..4], &[0, 3, 6, 9]);
        assert_eq!(&out[4..8], &[1, 4, 7, 10]);
        assert!(!src.capture(&mut out).unwrap(), "finite source ends");
        let mut wrong = PngDirSource::open(dir.path(), 4, 4, false).unwrap();
        let e = wrong.capture(&mut [0u8; 48]).unwrap_err();
        assert!(format!("{e:#}").contains("2x2 pixels"), "{e:#}");
    }
}
