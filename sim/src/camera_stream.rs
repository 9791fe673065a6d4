//! The sim camera over a Unix socket: the firmware stand-in renders its world after each step and
//! publishes the frame, so `dynamind run --sim-camera PATH` sees the very world it drives over CAN.
//!
//! Wire format (all little-endian): a 12-byte header when the client connects — magic `DMC1`,
//! height u16, width u16, frame length u32 (`3·H·W`) — then per frame an 8-byte frame index (u64)
//! followed by the image (u8 RGB channel-first `[3, H, W]`, exactly what [`Camera::render`]
//! writes). The server closing the socket ends the stream (the end of an episode).

use crate::camera::Camera;
use std::io::{self, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

/// First bytes of the header.
pub const MAGIC: [u8; 4] = *b"DMC1";
/// Header length in bytes.
pub const HEADER_LEN: usize = 12;

/// The firmware side: listens on a path, serves one client.
pub struct CameraServer {
    listener: UnixListener,
    path: PathBuf,
    client: Option<UnixStream>,
    camera: Camera,
    image: Vec<u8>,
    sent: u64,
}

impl CameraServer {
    /// Listens on `path` (a stale socket file there is replaced) for frames of `camera`.
    pub fn bind(path: &Path, camera: Camera) -> io::Result<Self> {
        if path.exists() {
            std::fs::remove_file(path)?;
        }
        let listener = UnixListener::bind(path)?;
        listener.set_nonblocking(true)?;
        Ok(Self {
            listener,
            path: path.to_path_buf(),
            client: None,
            image: vec![0; camera.frame_len()],
            camera,
            sent: 0,
        })
    }

    /// Takes a waiting client, if any (non-blocking), and sends it the header.
    pub fn poll_accept(&mut self) -> io::Result<bool> {
        if self.client.is_some() {
            return Ok(true);
        }
        match self.listener.accept() {
            Ok((mut s, _)) => {
                s.set_nonblocking(false)?;
                let (h, w) = (self.camera.height, self.camera.width);
                let mut hdr = [0u8; HEADER_LEN];
                hdr[..4].copy_from_slice(&MAGIC);
                hdr[4..6].copy_from_slice(&(h as u16).to_le_bytes());
                hdr[6..8].copy_from_slice(&(w as u16).to_le_bytes());
                hdr[8..12].copy_from_slice(&(self.image.len() as u32).to_le_bytes());
                s.write_all(&hdr)?;
                self.client = Some(s);
                Ok(true)
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Whether a client is connected.
    pub fn connected(&self) -> bool {
        self.client.is_some()
    }

    /// Renders `world` and sends the frame to the client (`Ok(false)` without one).
    pub fn publish(&mut self, world: &crate::world::World) -> io::Result<bool> {
        let Some(s) = self.client.as_mut() else {
            return Ok(false);
        };
        self.camera.render(world, &mut self.image);
        s.write_all(&self.sent.to_le_bytes())?;
        s.write_all(&self.image)?;
        self.sent += 1;
        Ok(true)
    }

    /// Frames sent so far.
    pub fn frames_sent(&self) -> u64 {
        self.sent
    }

    /// Ends the stream: the client reads end-of-file after the last frame.
    pub fn close(&mut self) {
        if let Some(s) = self.client.take() {
            let _ = s.shutdown(std::net::Shutdown::Both);
        }
    }
}

impl Drop for CameraServer {
    fn drop(&mut self) {
        self.close();
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Why a camera stream could not be read.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum StreamError {
    /// Nothing listened on the path within the timeout.
    #[error(
        "sim camera {path}: cannot connect within {waited_ms} ms: {source} (is `dynamind-sim firmware --camera-socket {path}` running?)"
    )]
    Connect {
        /// The socket path.
        path: String,
        /// How long it was tried.
        waited_ms: u128,
        /// The last OS error.
        source: io::Error,
    },
    /// The header is not a sim camera header, or the image size is not what the model needs.
    #[error("sim camera {path}: {what}")]
    Header {
        /// The socket path.
        path: String,
        /// What was wrong.
        what: String,
    },
    /// Reading failed mid-stream.
    #[error("sim camera {path}: {source}")]
    Io {
        /// The socket path.
        path: String,
        /// The OS error.
        source: io::Error,
    },
}

/// The runtime side: connects, checks the header, reads frames.
pub struct CameraClient {
    stream: UnixStream,
    path: String,
    frame_len: usize,
}

impl CameraClient {
    /// Connects to `path` (retrying until `timeout`, the server may start later) and checks that
    /// its frames are `height × width`.
    pub fn connect(
        path: &Path,
        height: usize,
        width: usize,
        timeout: Duration,
    ) -> Result<Self, StreamError> {
        let name = path.display().to_string();
        let t0 = Instant::now();
        let mut stream = loop {
            match UnixStream::connect(path) {
                Ok(s) => break s,
                Err(e) if t0.elapsed() >= timeout => {
                    return Err(StreamError::Connect {
                        path: name,
                        waited_ms: t0.elapsed().as_millis(),
                        source: e,
                    });
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        };
        let mut hdr = [0u8; HEADER_LEN];
        stream
            .read_exact(&mut hdr)
            .map_err(|source| StreamError::Io {
                path: name.clone(),
                source,
            })?;
        let bad = |what: String| StreamError::Header {
            path: name.clone(),
            what,
        };
        if hdr[..4] != MAGIC {
            return Err(bad(format!(
                "header starts {:02X?}, not {:?}",
                &hdr[..4],
                std::str::from_utf8(&MAGIC).unwrap_or("")
            )));
        }
        let h = usize::from(u16::from_le_bytes([hdr[4], hdr[5]]));
        let w = usize::from(u16::from_le_bytes([hdr[6], hdr[7]]));
        let len = u32::from_le_bytes([hdr[8], hdr[9], hdr[10], hdr[11]]) as usize;
        if (h, w) != (height, width) || len != 3 * h * w {
            return Err(bad(format!(
                "frames are {w}x{h} ({len} bytes), the model needs {width}x{height} ({} bytes)",
                3 * height * width
            )));
        }
        Ok(Self {
            stream,
            path: name,
            frame_len: len,
        })
    }

    /// Reads the next frame into `out` (`3·H·W` bytes); `Ok(None)` when the stream has ended.
    pub fn read_frame(&mut self, out: &mut [u8]) -> Result<Option<u64>, StreamError> {
        let io = |source| StreamError::Io {
            path: self.path.clone(),
            source,
        };
        if out.len() != self.frame_len {
            return Err(io(io::Error::new(
                io::ErrorKind::InvalidInput,
                format!(
                    "buffer of {} bytes for {}-byte frames",
                    out.len(),
                    self.frame_len
                ),
            )));
        }
        let mut index = [0u8; 8];
        // End of file exactly at a frame boundary is the end of the stream; inside a frame, an error.
        let mut got = 0;
        while got < index.len() {
            match self.stream.read(&mut index[got..]) {
                Ok(0) if got == 0 => return Ok(None),
                Ok(0) => return Err(io(io::ErrorKind::UnexpectedEof.into())),
                Ok(n) => got += n,
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io(e)),
            }
        }
        self.stream.read_exact(out).map_err(io)?;
        Ok(Some(u64::from_le_bytes(index)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::Task;
    use crate::world::World;

    #[test]
    fn frames_arrive_as_rendered_and_the_stream_ends_cleanly() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cam.sock");
        let cam = Camera::new(16, 16);
        let mut server = CameraServer::bind(&path, cam).unwrap();
        let cfg = crate::default_config();
        let world = World::new(&cfg, &Task::from_id("reach/red").unwrap(), 3);
        let mut want = vec![0u8; cam.frame_len()];
        cam.render(&world, &mut want);
        let reader = std::thread::spawn(move || {
            let mut c = CameraClient::connect(&path, 16, 16, Duration::from_secs(5)).unwrap();
            let mut out = vec![0u8; 3 * 16 * 16];
            let mut got = Vec::new();
            while let Some(i) = c.read_frame(&mut out).unwrap() {
                got.push((i, out.clone()));
            }
            got
        });
        while !server.poll_accept().unwrap() {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(server.publish(&world).unwrap());
        assert!(server.publish(&world).unwrap());
        server.close();
        let got = reader.join().unwrap();
        assert_eq!(got.len(), 2);
        assert_eq!((got[0].0, got[1].0), (0, 1));
        assert_eq!(got[1].1, want);
    }

    #[test]
    fn a_size_the_model_cannot_take_is_refused_naming_both() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cam.sock");
        let mut server = CameraServer::bind(&path, Camera::new(16, 16)).unwrap();
        let p = path.clone();
        let client =
            std::thread::spawn(move || CameraClient::connect(&p, 64, 64, Duration::from_secs(5)));
        while !server.poll_accept().unwrap() {
            std::thread::sleep(Duration::from_millis(5));
        }
        let e = client.join().unwrap().err().expect("refused");
        let msg = e.to_string();
        assert!(msg.contains("16x16") && msg.contains("64x64"), "{msg}");
        let none = CameraClient::connect(
            &dir.path().join("nobody.sock"),
            16,
            16,
            Duration::from_millis(50),
        );
        assert!(none.err().unwrap().to_string().contains("cannot connect"));
    }
}
