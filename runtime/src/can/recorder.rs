//! A candump-format recorder (wraps any [`Bus`], logs every frame sent and received) and the
//! matching log reader and replayer.
//!
//! The log format is `candump -L`'s, so `canplayer` and `log2asc` from can-utils read it:
//! `(1699999999.123456) can0 123#DEADBEEF`, one frame per line; extended ids have 8 hex digits,
//! FD frames use `##` followed by the flags nibble, remote frames `#R` with an optional DLC.

use super::{Bus, BusError, Frame, MAX_DATA_LEN, is_valid_fd_len, make_id};
use std::fmt;
use std::io::{self, Write};
use std::time::{SystemTime, UNIX_EPOCH};

/// Microseconds since the Unix epoch, the recorder's timestamps.
pub type UnixMicros = u64;

/// The wall clock as Unix microseconds (0 if the clock is before 1970).
pub fn wall_clock_us() -> UnixMicros {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// Writes one candump `-L` line for `frame` (no allocation: formats straight into `out`).
pub fn write_line(
    out: &mut impl Write,
    time_us: UnixMicros,
    iface: &str,
    frame: &Frame,
) -> io::Result<()> {
    writeln!(
        out,
        "({}.{:06}) {} {}",
        time_us / 1_000_000,
        time_us % 1_000_000,
        iface,
        frame
    )
}

/// Wraps a bus and logs every frame sent and received to `out` in candump format.
///
/// A write error does not stop the bus (the arm matters more than the log); it is counted and the
/// first one kept for [`Recorder::finish`].
pub struct Recorder<B, W: Write, C = fn() -> UnixMicros> {
    inner: B,
    out: W,
    iface: String,
    clock: C,
    write_errors: u64,
    first_error: Option<io::Error>,
    frames: u64,
}

impl<B: Bus, W: Write> Recorder<B, W> {
    /// Records `inner` to `out`, naming the interface `iface`, stamped with the wall clock.
    pub fn new(inner: B, out: W, iface: &str) -> Self {
        Self::with_clock(inner, out, iface, wall_clock_us)
    }
}

impl<B: Bus, W: Write, C: FnMut() -> UnixMicros> Recorder<B, W, C> {
    /// Like [`Recorder::new`] with an injected clock (deterministic tests and the demo's
    /// simulated time).
    pub fn with_clock(inner: B, out: W, iface: &str, clock: C) -> Self {
        Self {
            inner,
            out,
            iface: iface.to_string(),
            clock,
            write_errors: 0,
            first_error: None,
            frames: 0,
        }
    }

    fn log(&mut self, frame: &Frame) {
        let t = (self.clock)();
        self.frames += 1;
        if let Err(e) = write_line(&mut self.out, t, &self.iface, frame) {
            self.write_errors += 1;
            self.first_error.get_or_insert(e);
        }
    }

    /// Frames logged so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// The wrapped bus.
    pub fn inner(&self) -> &B {
        &self.inner
    }

    /// The wrapped bus, mutably.
    pub fn inner_mut(&mut self) -> &mut B {
        &mut self.inner
    }

    /// Flushes the log and returns the bus and writer, or the first write error.
    pub fn finish(mut self) -> io::Result<(B, W)> {
        if let Some(e) = self.first_error.take() {
            return Err(io::Error::new(
                e.kind(),
                format!(
                    "{} of {} candump lines failed to write: {e}",
                    self.write_errors, self.frames
                ),
            ));
        }
        self.out.flush()?;
        Ok((self.inner, self.out))
    }
}

impl<B: Bus, W: Write, C: FnMut() -> UnixMicros> Bus for Recorder<B, W, C> {
    fn send(&mut self, frame: &Frame) -> Result<(), BusError> {
        self.inner.send(frame)?;
        // Only frames that made it onto the bus are logged, as candump would see them.
        self.log(frame);
        Ok(())
    }

    fn set_tick_deadline(&mut self, deadline: Option<std::time::Instant>) {
        self.inner.set_tick_deadline(deadline);
    }

    fn recv(&mut self) -> Result<Option<Frame>, BusError> {
        let f = self.inner.recv()?;
        if let Some(frame) = &f {
            self.log(frame);
        }
        Ok(f)
    }
}

/// One line of a candump log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct LogEntry {
    /// Timestamp (Unix µs).
    pub time_us: UnixMicros,
    /// Interface name as logged.
    pub iface: String,
    /// The frame.
    pub frame: Frame,
}

/// Why a candump log line could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("line {line}: {message} (expected `(SECONDS.MICROS) IFACE ID#HEXDATA`, got {text:?})")]
pub struct ParseError {
    /// 1-based line number.
    pub line: usize,
    /// What was wrong.
    pub message: String,
    /// The offending line (truncated to 80 characters).
    pub text: String,
}

/// Parses a whole candump `-L` log. Blank lines are skipped; anything else malformed is an error
/// naming the line.
pub fn parse_log(text: &str) -> Result<Vec<LogEntry>, ParseError> {
    let mut out = Vec::new();
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() {
            continue;
        }
        out.push(parse_line(line).map_err(|message| ParseError {
            line: i + 1,
            message,
            text: line.chars().take(80).collect(),
        })?);
    }
    Ok(out)
}

/// Parses one candump `-L` line.
pub fn parse_line(line: &str) -> Result<LogEntry, String> {
    let mut parts = line.split_whitespace();
    let stamp = parts.next().ok_or("empty line")?;
    let iface = parts.next().ok_or("missing interface name")?;
    let body = parts.next().ok_or("missing frame")?;
    if let Some(extra) = parts.next() {
        return Err(format!("unexpected trailing text {extra:?}"));
    }
    let stamp = stamp
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or("timestamp must be in parentheses")?;
    let (secs, micros) = stamp.split_once('.').ok_or("timestamp needs a '.'")?;
    if micros.len() != 6 {
        return Err("timestamp needs exactly 6 digits after the '.'".into());
    }
    let secs: u64 = secs.parse().map_err(|_| format!("bad seconds {secs:?}"))?;
    let micros: u64 = micros
        .parse()
        .map_err(|_| format!("bad microseconds {micros:?}"))?;
    let frame = parse_frame(body)?;
    Ok(LogEntry {
        time_us: secs * 1_000_000 + micros,
        iface: iface.to_string(),
        frame,
    })
}

/// Parses the `ID#DATA` part of a candump line (also what `cansend` accepts).
pub fn parse_frame(body: &str) -> Result<Frame, String> {
    let (id_text, rest) = body
        .split_once('#')
        .ok_or("frame needs a '#' after the id")?;
    let extended = match id_text.len() {
        3 => false,
        8 => true,
        n => {
            return Err(format!(
                "id {id_text:?} has {n} hex digits; 3 (standard) or 8 (extended)"
            ));
        }
    };
    let raw = u32::from_str_radix(id_text, 16).map_err(|_| format!("id {id_text:?} is not hex"))?;
    let id = make_id(raw, extended).ok_or(format!("id {id_text} out of range"))?;
    if let Some(dlc) = rest.strip_prefix('R') {
        let dlc = if dlc.is_empty() {
            0
        } else {
            dlc.parse::<usize>()
                .map_err(|_| format!("bad remote DLC {dlc:?}"))?
        };
        return <Frame as embedded_can::Frame>::new_remote(id, dlc)
            .ok_or(format!("remote DLC {dlc} above 8"));
    }
    let (fd, hex) = match rest.strip_prefix('#') {
        Some(fd_rest) => {
            let mut chars = fd_rest.chars();
            let flags = chars
                .next()
                .ok_or("FD frame needs a flags digit after '##'")?;
            if !flags.is_ascii_hexdigit() {
                return Err(format!("bad FD flags {flags:?}"));
            }
            (true, chars.as_str())
        }
        None => (false, rest),
    };
    // Tolerate the optional '.' separators candump accepts between bytes.
    let mut data = [0u8; MAX_DATA_LEN];
    let mut len = 0;
    let digits: Vec<u8> = hex.bytes().filter(|&b| b != b'.').collect();
    if !digits.len().is_multiple_of(2) {
        return Err("data has an odd number of hex digits".into());
    }
    for pair in digits.chunks(2) {
        if len == MAX_DATA_LEN {
            return Err(format!("more than {MAX_DATA_LEN} data bytes"));
        }
        let s = std::str::from_utf8(pair).map_err(|_| "non-ASCII data")?;
        data[len] = u8::from_str_radix(s, 16).map_err(|_| format!("data byte {s:?} is not hex"))?;
        len += 1;
    }
    if fd {
        if !is_valid_fd_len(len) {
            return Err(format!("{len} bytes is not a valid CAN FD length"));
        }
        Frame::fd(id, &data[..len]).ok_or_else(|| "invalid FD frame".into())
    } else {
        Frame::classic(id, &data[..len]).ok_or_else(|| {
            format!("{len} data bytes; classic CAN carries at most 8 (use ## for FD)")
        })
    }
}

/// Sends a parsed log's frames onto a bus in order, returning how many were sent.
///
/// `pace` is called with each frame's offset from the first (µs) before it is sent, so a caller
/// can sleep to reproduce the original timing or pass a no-op to replay as fast as possible.
pub fn replay(
    entries: &[LogEntry],
    bus: &mut impl Bus,
    mut pace: impl FnMut(u64),
) -> Result<usize, ReplayError> {
    let t0 = entries.first().map_or(0, |e| e.time_us);
    for (i, e) in entries.iter().enumerate() {
        pace(e.time_us.saturating_sub(t0));
        bus.send(&e.frame)
            .map_err(|source| ReplayError { index: i, source })?;
    }
    Ok(entries.len())
}

/// A frame of a replay that the bus refused.
#[derive(Debug, thiserror::Error)]
#[error("replaying frame {index}: {source}")]
pub struct ReplayError {
    /// 0-based index into the log entries.
    pub index: usize,
    /// The bus error.
    pub source: BusError,
}

impl fmt::Display for LogEntry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "({}.{:06}) {} {}",
            self.time_us / 1_000_000,
            self.time_us % 1_000_000,
            self.iface,
            self.frame
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::can::virtual_bus::VirtualBus;

    #[test]
    fn parses_the_documented_example_and_writes_it_back_identically() {
        let line = "(1699999999.123456) can0 123#DEADBEEF";
        let e = parse_line(line).unwrap();
        assert_eq!(e.time_us, 1_699_999_999_123_456);
        assert_eq!(e.iface, "can0");
        assert_eq!(
            e.frame,
            Frame::from_raw(0x123, false, &[0xDE, 0xAD, 0xBE, 0xEF]).unwrap()
        );
        assert_eq!(e.to_string(), line);
        let mut out = Vec::new();
        write_line(&mut out, e.time_us, "can0", &e.frame).unwrap();
        assert_eq!(String::from_utf8(out).unwrap(), format!("{line}\n"));
    }

    #[test]
    fn parses_extended_fd_remote_and_empty_frames() {
        let e = parse_frame("1ABCDE00#0102").unwrap();
        assert!(embedded_can::Frame::is_extended(&e));
        let fd = parse_frame(&format!("123##1{}", "00".repeat(12))).unwrap();
        assert!(fd.is_fd());
        assert_eq!(embedded_can::Frame::dlc(&fd), 12);
        let r = parse_frame("123#R3").unwrap();
        assert!(embedded_can::Frame::is_remote_frame(&r));
        assert_eq!(parse_frame("7FF#").unwrap().to_string(), "7FF#");
    }

    #[test]
    fn malformed_lines_name_the_line_and_problem() {
        let text = "(1.000000) can0 123#00\n\n(2.000000) can0 12#00\n";
        let e = parse_log(text).unwrap_err();
        assert_eq!(e.line, 3);
        assert!(e.to_string().contains("hex digits"), "{e}");
        for (bad, why) in [
            ("(1.0) can0 123#00", "6 digits"),
            ("1.000000 can0 123#00", "parentheses"),
            ("(1.000000) can0 123#0", "odd"),
            ("(1.000000) can0 123#000102030405060708", "at most 8"),
            ("(1.000000) can0 800#00", "out of range"),
            ("(1.000000) can0 123#ZZ", "not hex"),
            ("(1.000000) can0 123##0000000000000000000", "FD length"),
        ] {
            let msg = parse_line(bad).unwrap_err();
            assert!(msg.contains(why), "{bad}: {msg}");
        }
    }

    #[test]
    fn candump_round_trip_record_replay_same_frames() {
        // Record both directions through a Recorder on a virtual bus.
        let bus = VirtualBus::new();
        let mut peer = bus.endpoint();
        let mut t = 1_700_000_000_000_000u64;
        let mut rec = Recorder::with_clock(bus.endpoint(), Vec::new(), "vcan0", move || {
            t += 1500;
            t
        });
        let sent = [
            Frame::from_raw(0x101, false, &[1, 2, 3, 4, 5, 6, 7, 8]).unwrap(),
            Frame::from_raw(0x700, false, &[9, 2]).unwrap(),
            Frame::from_raw(0x1234_5678, true, &[]).unwrap(),
        ];
        for f in &sent {
            rec.send(f).unwrap();
        }
        let reply = Frame::from_raw(0x181, false, &[0xAA; 8]).unwrap();
        peer.send(&reply).unwrap();
        assert_eq!(rec.recv().unwrap(), Some(reply));
        assert_eq!(rec.frames(), 4);
        let (_, log) = rec.finish().unwrap();
        let text = String::from_utf8(log).unwrap();
        assert_eq!(text.lines().count(), 4);
        assert!(
            text.starts_with("(1700000000.001500) vcan0 101#0102030405060708\n"),
            "{text}"
        );

        // Replay onto a fresh bus; a listener must see exactly the recorded frames, in order.
        let entries = parse_log(&text).unwrap();
        let replay_bus = VirtualBus::new();
        let mut player = replay_bus.endpoint();
        let mut listener = replay_bus.endpoint();
        let mut offsets = Vec::new();
        assert_eq!(
            replay(&entries, &mut player, |dt| offsets.push(dt)).unwrap(),
            4
        );
        assert_eq!(offsets, vec![0, 1500, 3000, 4500]);
        let mut got = Vec::new();
        while let Some(f) = listener.recv().unwrap() {
            got.push(f);
        }
        let mut want = sent.to_vec();
        want.push(reply);
        assert_eq!(got, want);
    }
}
