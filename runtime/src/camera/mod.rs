//! A V4L2 camera as a [`FrameSource`]: open, negotiate YUYV at the size closest to the model's,
//! stream through mmap'd driver buffers, convert each frame to the model's channel-first RGB.
//!
//! Start-up does all the allocation (format lists, mappings, the converter's tables); a
//! [`V4l2Source::capture`] waits for the driver (poll), takes the newest filled buffer, converts it
//! straight from the mapping into the frame ring's buffer and hands the driver buffer back. Older
//! filled buffers are returned unread, so a capture thread that sleeps between frames still gets a
//! fresh image, never a queue of old ones.
//!
//! Only packed 4:2:2 (YUYV, UYVY, YVYU, VYUY) is decoded: nearly every USB/UVC camera offers YUYV,
//! and none of them needs a decoder. MJPEG (and anything else) is refused at open with the formats
//! the device does offer.

mod convert;
mod sys;

pub use convert::{Matrix, Packing, Range, Yuv422ToRgb, spans};

use crate::frames::FrameSource;
use nix::errno::Errno;
use std::fs::File;
use std::os::fd::AsFd;
use std::os::unix::fs::OpenOptionsExt;
use std::path::{Path, PathBuf};

/// The pixel formats this source can turn into RGB, in the order it prefers them.
pub const SUPPORTED_FORMATS: &[[u8; 4]] = &[*b"YUYV", *b"UYVY", *b"YVYU", *b"VYUY"];

/// The byte order of a supported fourcc.
fn packing_of(fourcc: u32) -> Option<Packing> {
    [Packing::Yuyv, Packing::Uyvy, Packing::Yvyu, Packing::Vyuy]
        .into_iter()
        .zip(SUPPORTED_FORMATS)
        .find(|&(_, f)| sys::fourcc(f) == fourcc)
        .map(|(p, _)| p)
}

/// What went wrong with the camera; every variant names the device.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CameraError {
    /// The device node cannot be opened (missing, permissions).
    #[error(
        "camera {device}: cannot open: {source} (is it plugged in? `ls /dev/video*` lists the nodes; the user needs the `video` group)"
    )]
    Open {
        /// The device node.
        device: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The node is not a V4L2 video capture device with streaming I/O.
    #[error(
        "camera {device}: not a video capture device with streaming I/O ({detail}); pick the capture node (`v4l2-ctl --list-devices`)"
    )]
    NotCapture {
        /// The device node.
        device: PathBuf,
        /// What the device is instead.
        detail: String,
    },
    /// The requested pixel format is one the runtime cannot decode.
    #[error(
        "camera {device}: pixel format {requested} is not supported by the runtime (it decodes {supported}); the device offers: {offered}"
    )]
    UnsupportedFormat {
        /// The device node.
        device: PathBuf,
        /// The fourcc asked for.
        requested: String,
        /// What the runtime decodes.
        supported: String,
        /// The device's own formats.
        offered: String,
    },
    /// The device does not offer the pixel format (or changed it on `S_FMT`).
    #[error("camera {device}: no {requested} format; the device offers: {offered}")]
    FormatMissing {
        /// The device node.
        device: PathBuf,
        /// The fourcc asked for.
        requested: String,
        /// The device's formats.
        offered: String,
    },
    /// A negotiated format the converter cannot use (odd width, unknown colour encoding…).
    #[error("camera {device}: negotiated format unusable: {detail}")]
    BadFormat {
        /// The device node.
        device: PathBuf,
        /// Why.
        detail: String,
    },
    /// A V4L2 call failed.
    #[error("camera {device}: {call} failed: {errno}")]
    Ioctl {
        /// The device node.
        device: PathBuf,
        /// The ioctl or syscall.
        call: &'static str,
        /// The kernel's error.
        errno: Errno,
    },
    /// No frame arrived in time.
    #[error("camera {device}: no frame within {timeout_ms} ms (camera stalled or unplugged)")]
    Timeout {
        /// The device node.
        device: PathBuf,
        /// The wait that passed.
        timeout_ms: u32,
    },
}

/// CLOCK_MONOTONIC now, µs: the clock of [`FrameStamp::monotonic_us`] (a frame's age is the
/// difference).
pub fn monotonic_now_us() -> u64 {
    sys::monotonic_now_us()
}

/// Knobs of [`V4l2Source::open`]; the defaults fit a USB webcam.
#[derive(Debug, Clone)]
pub struct CameraOptions {
    /// Pixel format fourcc to negotiate; `None` takes the first of [`SUPPORTED_FORMATS`] the
    /// device offers. Packed 4:2:2 only: MJPEG and the rest are refused with the device's list.
    pub fourcc: Option<[u8; 4]>,
    /// Driver buffers to request (the driver may grant more or fewer).
    pub buffers: u32,
    /// Longest wait for one frame before [`CameraError::Timeout`].
    pub frame_timeout_ms: u32,
    /// Frame rate to ask for (`VIDIOC_S_PARM`), e.g. the control rate; `None` keeps the
    /// driver's. A driver that cannot set it keeps its own; [`Negotiated::frame_rate_hz`] says.
    pub frame_rate_hz: Option<u32>,
}

impl Default for CameraOptions {
    fn default() -> Self {
        Self {
            fourcc: None,
            buffers: 4,
            frame_timeout_ms: 2000,
            frame_rate_hz: None,
        }
    }
}

/// Where a frame's timestamp came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StampSource {
    /// The driver's own CLOCK_MONOTONIC timestamp (`V4L2_BUF_FLAG_TIMESTAMP_MONOTONIC`).
    Driver,
    /// The driver gives no monotonic stamp: CLOCK_MONOTONIC read when the buffer was dequeued.
    Dequeue,
}

/// The capture time and driver sequence number of the last frame [`V4l2Source::capture`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameStamp {
    /// CLOCK_MONOTONIC time of the frame, µs.
    pub monotonic_us: u64,
    /// The driver's frame counter (gaps mean frames the driver dropped).
    pub sequence: u32,
    /// Where `monotonic_us` came from.
    pub source: StampSource,
}

/// What was negotiated with the device at open.
#[derive(Debug, Clone, PartialEq)]
pub struct Negotiated {
    /// Driver name (`v4l2_capability.driver`).
    pub driver: String,
    /// Device name (`v4l2_capability.card`).
    pub card: String,
    /// Pixel format fourcc.
    pub fourcc: String,
    /// Camera frame width, pixels.
    pub width_px: u32,
    /// Camera frame height, pixels.
    pub height_px: u32,
    /// Bytes per camera line.
    pub stride_bytes: u32,
    /// Y'CbCr matrix used for the conversion.
    pub matrix: Matrix,
    /// Y'CbCr code range used for the conversion.
    pub range: Range,
    /// Driver buffers granted.
    pub buffers: u32,
    /// Frame rate the driver reports after open (`timeperframe` inverted); `None` when it does
    /// not say.
    pub frame_rate_hz: Option<f64>,
    /// Every pixel format the device offers.
    pub offered: Vec<String>,
}

/// A frame size a device offers for a format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FrameSizes {
    /// One fixed size.
    Discrete {
        /// Width, pixels.
        width_px: u32,
        /// Height, pixels.
        height_px: u32,
    },
    /// A range with steps (continuous is step 1).
    Stepwise {
        /// Smallest width.
        min_width_px: u32,
        /// Largest width.
        max_width_px: u32,
        /// Width step.
        step_width_px: u32,
        /// Smallest height.
        min_height_px: u32,
        /// Largest height.
        max_height_px: u32,
        /// Height step.
        step_height_px: u32,
    },
}

/// The camera size to ask for, given what the device offers and the model's `want_w × want_h`:
/// the smallest offered size that covers the model's in both directions (so the resample only
/// shrinks, and shrinks least), else the largest offered. `None` when nothing is offered.
pub fn choose_size(offered: &[FrameSizes], want_w: u32, want_h: u32) -> Option<(u32, u32)> {
    let candidates = offered.iter().map(|s| match *s {
        FrameSizes::Discrete {
            width_px,
            height_px,
        } => (width_px, height_px),
        FrameSizes::Stepwise {
            min_width_px,
            max_width_px,
            step_width_px,
            min_height_px,
            max_height_px,
            step_height_px,
        } => {
            let fit = |want: u32, min: u32, max: u32, step: u32| {
                let step = step.max(1);
                // Round up onto the grid, then stay inside the range.
                let k = want.saturating_sub(min).div_ceil(step);
                (min + k * step).min(max).max(min)
            };
            (
                fit(want_w, min_width_px, max_width_px, step_width_px),
                fit(want_h, min_height_px, max_height_px, step_height_px),
            )
        }
    });
    let area = |(w, h): (u32, u32)| u64::from(w) * u64::from(h);
    let covering = candidates
        .clone()
        .filter(|&(w, h)| w >= want_w && h >= want_h)
        .min_by_key(|&s| area(s));
    covering.or_else(|| candidates.max_by_key(|&s| area(s)))
}

/// A V4L2 capture device streaming YUYV into the model's RGB frames.
pub struct V4l2Source {
    device: PathBuf,
    // Field order matters on drop: the mappings go before the file descriptor closes.
    maps: Vec<sys::Mapping>,
    file: File,
    converter: Yuv422ToRgb,
    negotiated: Negotiated,
    last: Option<FrameStamp>,
    frames: u64,
    skipped: u64,
    corrupt: u64,
    timeout_ms: u32,
    streaming: bool,
}

impl V4l2Source {
    /// Opens `device` with default options for a model image of `height × width`.
    pub fn open(device: &Path, height: usize, width: usize) -> Result<Self, CameraError> {
        Self::open_with(device, height, width, &CameraOptions::default())
    }

    /// Opens `device`, negotiates `opts.fourcc` at the size closest to `height × width`, maps the
    /// driver's buffers and starts streaming.
    pub fn open_with(
        device: &Path,
        height: usize,
        width: usize,
        opts: &CameraOptions,
    ) -> Result<Self, CameraError> {
        let dev = device.to_path_buf();
        let ioctl = |call: &'static str| {
            let dev = dev.clone();
            move |errno| CameraError::Ioctl {
                device: dev,
                call,
                errno,
            }
        };
        let file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            // Non-blocking: DQBUF returns EAGAIN instead of waiting; we wait in poll, bounded.
            .custom_flags(nix::libc::O_NONBLOCK)
            .open(device)
            .map_err(|source| CameraError::Open {
                device: dev.clone(),
                source,
            })?;
        let fd = file.as_fd();
        let cap = sys::querycap(fd).map_err(|e| CameraError::NotCapture {
            device: dev.clone(),
            detail: if e == Errno::ENOTTY {
                "VIDIOC_QUERYCAP: not a V4L2 device".into()
            } else {
                format!("VIDIOC_QUERYCAP: {e}")
            },
        })?;
        let caps = if cap.capabilities & sys::CAP_DEVICE_CAPS != 0 {
            cap.device_caps
        } else {
            cap.capabilities
        };
        let (driver, card) = (sys::c_str(&cap.driver), sys::c_str(&cap.card));
        if caps & sys::CAP_VIDEO_CAPTURE == 0 || caps & sys::CAP_STREAMING == 0 {
            return Err(CameraError::NotCapture {
                device: dev,
                detail: format!(
                    "driver {driver}, card {card:?}, device caps {caps:#010x}: video capture {}, streaming {}",
                    caps & sys::CAP_VIDEO_CAPTURE != 0,
                    caps & sys::CAP_STREAMING != 0
                ),
            });
        }

        let offered = enum_formats(fd).map_err(ioctl("VIDIOC_ENUM_FMT"))?;
        let offered_names: Vec<String> = offered.iter().map(|&c| sys::fourcc_str(c)).collect();
        let offered_list = if offered_names.is_empty() {
            "(none)".to_string()
        } else {
            offered_names.join(", ")
        };
        let supported_list = SUPPORTED_FORMATS
            .iter()
            .map(|f| sys::fourcc_str(sys::fourcc(f)))
            .collect::<Vec<_>>()
            .join(", ");
        let want = match opts.fourcc.map(|f| sys::fourcc(&f)) {
            Some(want) if packing_of(want).is_none() => {
                return Err(CameraError::UnsupportedFormat {
                    device: dev,
                    requested: sys::fourcc_str(want),
                    supported: supported_list,
                    offered: offered_list,
                });
            }
            Some(want) if !offered.contains(&want) => {
                return Err(CameraError::FormatMissing {
                    device: dev,
                    requested: sys::fourcc_str(want),
                    offered: offered_list,
                });
            }
            Some(want) => want,
            None => SUPPORTED_FORMATS
                .iter()
                .map(sys::fourcc)
                .find(|f| offered.contains(f))
                .ok_or_else(|| CameraError::FormatMissing {
                    device: dev.clone(),
                    requested: format!("any of {supported_list}"),
                    offered: offered_list.clone(),
                })?,
        };
        let requested = sys::fourcc_str(want);
        let packing = packing_of(want).unwrap_or(Packing::Yuyv);

        let sizes = enum_sizes(fd, want).map_err(ioctl("VIDIOC_ENUM_FRAMESIZES"))?;
        let (want_w, want_h) = (width as u32, height as u32);
        // A driver that lists no sizes takes a request and adjusts it in S_FMT.
        let (req_w, req_h) = choose_size(&sizes, want_w, want_h).unwrap_or((want_w, want_h));
        let mut fmt = sys::zeroed::<sys::Format>();
        fmt.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        fmt.fmt.pix = sys::PixFormat {
            width: req_w,
            height: req_h,
            pixelformat: want,
            field: sys::FIELD_NONE,
            ..pix_zeroed()
        };
        sys::s_fmt(fd, &mut fmt).map_err(ioctl("VIDIOC_S_FMT"))?;
        let pix = sys::pix(&fmt);
        if pix.pixelformat != want {
            return Err(CameraError::FormatMissing {
                device: dev,
                requested: format!(
                    "{requested} (S_FMT gave {})",
                    sys::fourcc_str(pix.pixelformat)
                ),
                offered: offered_list,
            });
        }
        let bad = |detail: String| CameraError::BadFormat {
            device: dev.clone(),
            detail,
        };
        if pix.field != sys::FIELD_NONE {
            return Err(bad(format!(
                "interlaced field order {} (only progressive frames are supported)",
                pix.field
            )));
        }
        let (matrix, range) = colour_of(&pix).map_err(bad)?;
        let converter = Yuv422ToRgb::new(
            pix.width as usize,
            pix.height as usize,
            pix.bytesperline as usize,
            height,
            width,
            matrix,
            range,
        )
        .map_err(bad)?
        .with_packing(packing);

        let frame_rate_hz =
            set_frame_rate(fd, opts.frame_rate_hz).map_err(ioctl("VIDIOC_S_PARM"))?;

        let mut req = sys::zeroed::<sys::RequestBuffers>();
        req.count = opts.buffers.max(2);
        req.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        req.memory = sys::MEMORY_MMAP;
        sys::reqbufs(fd, &mut req).map_err(ioctl("VIDIOC_REQBUFS"))?;
        if req.count < 2 {
            return Err(bad(format!(
                "driver granted {} mmap buffers; streaming needs at least 2",
                req.count
            )));
        }
        let mut maps = Vec::with_capacity(req.count as usize);
        for index in 0..req.count {
            let mut buf = capture_buffer(index);
            sys::querybuf(fd, &mut buf).map_err(ioctl("VIDIOC_QUERYBUF"))?;
            let map =
                sys::Mapping::new(fd, buf.m as u32, buf.length as usize).map_err(ioctl("mmap"))?;
            if map.bytes().len() < converter.min_frame_bytes() {
                return Err(bad(format!(
                    "buffer {index} has {} bytes, a frame needs {}",
                    map.bytes().len(),
                    converter.min_frame_bytes()
                )));
            }
            maps.push(map);
            sys::qbuf(fd, &mut buf).map_err(ioctl("VIDIOC_QBUF"))?;
        }
        sys::stream(fd, true).map_err(ioctl("VIDIOC_STREAMON"))?;
        let negotiated = Negotiated {
            driver,
            card,
            fourcc: sys::fourcc_str(pix.pixelformat),
            width_px: pix.width,
            height_px: pix.height,
            stride_bytes: pix.bytesperline,
            matrix,
            range,
            buffers: req.count,
            frame_rate_hz,
            offered: offered_names,
        };
        Ok(Self {
            device: dev,
            maps,
            file,
            converter,
            negotiated,
            last: None,
            frames: 0,
            skipped: 0,
            corrupt: 0,
            timeout_ms: opts.frame_timeout_ms,
            streaming: true,
        })
    }

    /// What was negotiated at open (format, camera size, colour encoding, buffers).
    pub fn negotiated(&self) -> &Negotiated {
        &self.negotiated
    }

    /// Timestamp and sequence of the frame the last successful capture returned.
    pub fn last_stamp(&self) -> Option<FrameStamp> {
        self.last
    }

    /// Frames returned, filled buffers passed over for a newer one, and buffers the driver
    /// flagged as corrupt (skipped).
    pub fn counts(&self) -> (u64, u64, u64) {
        (self.frames, self.skipped, self.corrupt)
    }

    /// Waits for the newest frame and converts it into `out` (the model's `3·H·W` RGB).
    pub fn capture_frame(&mut self, out: &mut [u8]) -> Result<FrameStamp, CameraError> {
        let deadline = std::time::Instant::now()
            + std::time::Duration::from_millis(u64::from(self.timeout_ms));
        loop {
            let Some(buf) = self.newest_buffer(deadline)? else {
                continue;
            };
            let bytes = self.maps[buf.index as usize].bytes();
            // A driver's `bytesused` past its own buffer would be a driver bug; never read past.
            let used = (buf.bytesused as usize).min(bytes.len());
            let result = self
                .converter
                .convert(&bytes[..used], out)
                .map_err(|detail| CameraError::BadFormat {
                    device: self.device.clone(),
                    detail,
                });
            // Hand the buffer back whatever the conversion said.
            self.requeue(buf.index)?;
            result?;
            let stamp =
                if buf.flags & sys::BUF_FLAG_TIMESTAMP_MASK == sys::BUF_FLAG_TIMESTAMP_MONOTONIC {
                    FrameStamp {
                        monotonic_us: (buf.timestamp.tv_sec.max(0) as u64) * 1_000_000
                            + buf.timestamp.tv_usec.max(0) as u64,
                        sequence: buf.sequence,
                        source: StampSource::Driver,
                    }
                } else {
                    FrameStamp {
                        monotonic_us: sys::monotonic_now_us(),
                        sequence: buf.sequence,
                        source: StampSource::Dequeue,
                    }
                };
            self.last = Some(stamp);
            self.frames += 1;
            return Ok(stamp);
        }
    }

    /// Dequeues every filled buffer, requeues all but the newest and returns it; `None` when the
    /// only ones were corrupt (the caller waits again).
    fn newest_buffer(
        &mut self,
        deadline: std::time::Instant,
    ) -> Result<Option<sys::Buffer>, CameraError> {
        self.wait_readable(deadline)?;
        let mut newest: Option<sys::Buffer> = None;
        loop {
            let mut buf = capture_buffer(0);
            match sys::dqbuf(self.file.as_fd(), &mut buf) {
                Ok(()) => {}
                Err(Errno::EAGAIN) => break,
                Err(errno) => {
                    return Err(CameraError::Ioctl {
                        device: self.device.clone(),
                        call: "VIDIOC_DQBUF",
                        errno,
                    });
                }
            }
            if buf.flags & sys::BUF_FLAG_ERROR != 0 || buf.index as usize >= self.maps.len() {
                self.corrupt += 1;
                self.requeue(buf.index)?;
                continue;
            }
            if let Some(old) = newest.replace(buf) {
                self.skipped += 1;
                self.requeue(old.index)?;
            }
        }
        Ok(newest)
    }

    fn wait_readable(&self, deadline: std::time::Instant) -> Result<(), CameraError> {
        use nix::poll::{PollFd, PollFlags, PollTimeout, poll};
        let timeout = |_| CameraError::Timeout {
            device: self.device.clone(),
            timeout_ms: self.timeout_ms,
        };
        loop {
            let left = deadline.saturating_duration_since(std::time::Instant::now());
            let left_ms = u16::try_from(left.as_millis()).unwrap_or(u16::MAX);
            let mut fds = [PollFd::new(self.file.as_fd(), PollFlags::POLLIN)];
            match poll(&mut fds, PollTimeout::from(left_ms)) {
                Ok(0) => return Err(timeout(())),
                Ok(_) => {
                    let revents = fds[0].revents().unwrap_or(PollFlags::empty());
                    if revents.intersects(PollFlags::POLLERR | PollFlags::POLLHUP) {
                        // Streaming stopped under us, or the device went away.
                        return Err(CameraError::Ioctl {
                            device: self.device.clone(),
                            call: "poll",
                            errno: Errno::EIO,
                        });
                    }
                    return Ok(());
                }
                Err(Errno::EINTR) => continue,
                Err(errno) => {
                    return Err(CameraError::Ioctl {
                        device: self.device.clone(),
                        call: "poll",
                        errno,
                    });
                }
            }
        }
    }

    fn requeue(&self, index: u32) -> Result<(), CameraError> {
        let mut q = capture_buffer(index);
        sys::qbuf(self.file.as_fd(), &mut q).map_err(|errno| CameraError::Ioctl {
            device: self.device.clone(),
            call: "VIDIOC_QBUF",
            errno,
        })
    }
}

impl FrameSource for V4l2Source {
    fn capture(&mut self, out: &mut [u8]) -> anyhow::Result<bool> {
        self.capture_frame(out)?;
        Ok(true)
    }
    fn paced(&self) -> bool {
        // `capture` waits for the camera's next frame: the camera sets the pace.
        true
    }
}

impl Drop for V4l2Source {
    fn drop(&mut self) {
        if self.streaming {
            // Stops DMA into the buffers before they are unmapped.
            let _ = sys::stream(self.file.as_fd(), false);
        }
    }
}

/// A capture/mmap `v4l2_buffer` for `index`.
fn capture_buffer(index: u32) -> sys::Buffer {
    let mut b = sys::zeroed::<sys::Buffer>();
    b.index = index;
    b.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    b.memory = sys::MEMORY_MMAP;
    b
}

fn pix_zeroed() -> sys::PixFormat {
    sys::pix(&sys::zeroed::<sys::Format>())
}

/// Asks for `want_hz` frames per second where the driver supports it (else reads the current
/// rate); returns the rate the driver then reports.
fn set_frame_rate(
    fd: std::os::fd::BorrowedFd<'_>,
    want_hz: Option<u32>,
) -> Result<Option<f64>, Errno> {
    let mut p = sys::zeroed::<sys::StreamParm>();
    p.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
    let result = match want_hz.filter(|&hz| hz > 0) {
        Some(hz) => {
            p.time_per_frame = [1, hz];
            sys::s_parm(fd, &mut p)
        }
        None => sys::g_parm(fd, &mut p),
    };
    match result {
        Ok(()) => {}
        // Drivers without frame-rate control (many embedded sensors) do not implement it.
        Err(Errno::ENOTTY | Errno::EINVAL) => return Ok(None),
        Err(e) => return Err(e),
    }
    let [num, den] = p.time_per_frame;
    Ok(
        (p.capability & sys::CAP_TIMEPERFRAME != 0 && num > 0 && den > 0)
            .then(|| f64::from(den) / f64::from(num)),
    )
}

fn enum_formats(fd: std::os::fd::BorrowedFd<'_>) -> Result<Vec<u32>, Errno> {
    let mut out = Vec::new();
    for index in 0.. {
        let mut d = sys::zeroed::<sys::FmtDesc>();
        d.index = index;
        d.type_ = sys::BUF_TYPE_VIDEO_CAPTURE;
        match sys::enum_fmt(fd, &mut d) {
            Ok(()) => out.push(d.pixelformat),
            // EINVAL past the last index ends the list.
            Err(Errno::EINVAL) => break,
            Err(e) => return Err(e),
        }
    }
    Ok(out)
}

fn enum_sizes(fd: std::os::fd::BorrowedFd<'_>, fourcc: u32) -> Result<Vec<FrameSizes>, Errno> {
    let mut out = Vec::new();
    for index in 0.. {
        let mut s = sys::zeroed::<sys::FrmSizeEnum>();
        s.index = index;
        s.pixel_format = fourcc;
        match sys::enum_framesizes(fd, &mut s) {
            Ok(()) => {}
            // EINVAL past the end; ENOTTY from drivers without the ioctl (they adjust in S_FMT).
            Err(Errno::EINVAL | Errno::ENOTTY) => break,
            Err(e) => return Err(e),
        }
        let z = s.sizes;
        if s.type_ == sys::FRMSIZE_TYPE_DISCRETE {
            out.push(FrameSizes::Discrete {
                width_px: z[0],
                height_px: z[1],
            });
        } else {
            // Continuous and stepwise share the layout; only one entry exists (index 0).
            out.push(FrameSizes::Stepwise {
                min_width_px: z[0],
                max_width_px: z[1],
                step_width_px: z[2],
                min_height_px: z[3],
                max_height_px: z[4],
                step_height_px: z[5],
            });
            break;
        }
    }
    Ok(out)
}

/// The conversion a negotiated format needs, following the kernel's `V4L2_MAP_*_DEFAULT` rules
/// for the fields a driver leaves at DEFAULT.
fn colour_of(pix: &sys::PixFormat) -> Result<(Matrix, Range), String> {
    let enc = if pix.ycbcr_enc == sys::YCBCR_ENC_DEFAULT {
        match pix.colorspace {
            sys::COLORSPACE_REC709 | sys::COLORSPACE_DCI_P3 => sys::YCBCR_ENC_709,
            sys::COLORSPACE_BT2020 | sys::COLORSPACE_SMPTE240M => {
                return Err(format!(
                    "colorspace {} (BT.2020 / SMPTE 240M Y'CbCr) is not supported; only BT.601 and BT.709",
                    pix.colorspace
                ));
            }
            _ => sys::YCBCR_ENC_601,
        }
    } else {
        pix.ycbcr_enc
    };
    let matrix = match enc {
        sys::YCBCR_ENC_601 => Matrix::Bt601,
        sys::YCBCR_ENC_709 => Matrix::Bt709,
        other => {
            return Err(format!(
                "Y'CbCr encoding {other} is not supported; only BT.601 (1) and BT.709 (2)"
            ));
        }
    };
    let range = match pix.quantization {
        sys::QUANTIZATION_FULL_RANGE => Range::Full,
        sys::QUANTIZATION_LIM_RANGE => Range::Limited,
        sys::QUANTIZATION_DEFAULT if pix.colorspace == sys::COLORSPACE_JPEG => Range::Full,
        sys::QUANTIZATION_DEFAULT => Range::Limited,
        other => return Err(format!("quantization {other} is unknown")),
    };
    Ok((matrix, range))
}

#[cfg(test)]
mod tests {
    use super::*;

    const fn d(w: u32, h: u32) -> FrameSizes {
        FrameSizes::Discrete {
            width_px: w,
            height_px: h,
        }
    }

    #[test]
    fn choose_size_takes_the_smallest_covering_size() {
        // vivid's webcam sizes, out of order.
        let offered = [d(1280, 720), d(320, 180), d(640, 360), d(640, 480)];
        assert_eq!(choose_size(&offered, 64, 64), Some((320, 180)));
        assert_eq!(choose_size(&offered, 256, 200), Some((640, 360)));
        assert_eq!(choose_size(&offered, 640, 400), Some((640, 480)));
        // Nothing covers 2000x2000: the largest there is.
        assert_eq!(choose_size(&offered, 2000, 2000), Some((1280, 720)));
        assert_eq!(choose_size(&[], 64, 64), None);
    }

    #[test]
    fn choose_size_rounds_stepwise_ranges_onto_their_grid() {
        let s = FrameSizes::Stepwise {
            min_width_px: 48,
            max_width_px: 4096,
            step_width_px: 16,
            min_height_px: 32,
            max_height_px: 2160,
            step_height_px: 8,
        };
        assert_eq!(choose_size(&[s], 100, 61), Some((112, 64)));
        assert_eq!(choose_size(&[s], 16, 16), Some((48, 32)));
        assert_eq!(choose_size(&[s], 9000, 9000), Some((4096, 2160)));
    }

    #[test]
    fn colour_defaults_follow_the_kernel_rules() {
        let mut p = pix_zeroed();
        p.colorspace = 8; // sRGB: 601, limited for Y'CbCr
        assert_eq!(colour_of(&p), Ok((Matrix::Bt601, Range::Limited)));
        p.colorspace = sys::COLORSPACE_REC709;
        assert_eq!(colour_of(&p), Ok((Matrix::Bt709, Range::Limited)));
        p.colorspace = sys::COLORSPACE_JPEG;
        assert_eq!(colour_of(&p), Ok((Matrix::Bt601, Range::Full)));
        p.quantization = sys::QUANTIZATION_LIM_RANGE;
        assert_eq!(colour_of(&p), Ok((Matrix::Bt601, Range::Limited)));
        p.colorspace = sys::COLORSPACE_BT2020;
        p.ycbcr_enc = sys::YCBCR_ENC_DEFAULT;
        assert!(colour_of(&p).unwrap_err().contains("BT.2020"));
        p.ycbcr_enc = 6;
        assert!(colour_of(&p).unwrap_err().contains("encoding 6"));
    }

    #[test]
    fn the_source_can_move_to_the_capture_thread() {
        fn send<T: Send>() {}
        send::<V4l2Source>();
    }

    #[test]
    fn a_missing_device_is_named_in_the_error() {
        let e = V4l2Source::open(Path::new("/dev/video-does-not-exist"), 64, 64)
            .err()
            .unwrap();
        assert!(matches!(e, CameraError::Open { .. }), "{e}");
        let msg = e.to_string();
        assert!(
            msg.contains("/dev/video-does-not-exist") && msg.contains("No such file"),
            "{msg}"
        );
    }

    #[test]
    fn a_file_that_is_not_a_v4l2_device_is_refused_by_name() {
        let f = tempfile::NamedTempFile::new().unwrap();
        let e = V4l2Source::open(f.path(), 64, 64).err().unwrap();
        let msg = e.to_string();
        assert!(matches!(e, CameraError::NotCapture { .. }), "{msg}");
        // ENOTTY natively ("not a V4L2 device"); qemu-user answers ENOSYS for ioctls it does not
        // know (ci/aarch64-tests.sh), which is refused the same way.
        assert!(
            msg.contains(&f.path().display().to_string()) && msg.contains("VIDIOC_QUERYCAP"),
            "{msg}"
        );
    }
}
