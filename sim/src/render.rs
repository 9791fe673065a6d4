//! Pictures of episodes for people: a PNG contact strip or a GIF animation of the frames.

use crate::dataset::Episode;
use std::path::{Path, PathBuf};

/// A picture that could not be written.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RenderError {
    /// The output file could not be created or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The encoder refused the image.
    #[error("{path}: {message}")]
    Encode {
        /// The file.
        path: PathBuf,
        /// The encoder's message.
        message: String,
    },
    /// Nothing to draw, or the image would be too large.
    #[error("{0}")]
    Invalid(String),
}

#[allow(clippy::too_many_arguments)] // a plain pixel copy; a struct would only rename them
/// Copy a channel-first `[3, h, w]` frame into an interleaved RGB image at `(x0, y0)`, scaled.
fn blit(
    frame: &[u8],
    h: usize,
    w: usize,
    scale: usize,
    out: &mut [u8],
    out_w: usize,
    x0: usize,
    y0: usize,
) {
    let n = h * w;
    for y in 0..h * scale {
        for x in 0..w * scale {
            let i = (y / scale) * w + x / scale;
            let o = ((y0 + y) * out_w + x0 + x) * 3;
            out[o] = frame[i];
            out[o + 1] = frame[n + i];
            out[o + 2] = frame[2 * n + i];
        }
    }
}

fn check(ep: &Episode, scale: usize) -> Result<(), RenderError> {
    if ep.steps() == 0 {
        return Err(RenderError::Invalid("the episode has no frames".into()));
    }
    if scale == 0 || scale > 16 {
        return Err(RenderError::Invalid(format!(
            "scale {scale} is out of range; allowed: 1 to 16"
        )));
    }
    Ok(())
}

/// The frame indices a strip shows: every `every`-th frame and always the last.
pub fn strip_frames(steps: usize, every: usize) -> Vec<usize> {
    let mut v: Vec<usize> = (0..steps).step_by(every.max(1)).collect();
    if v.last() != Some(&(steps.saturating_sub(1))) && steps > 0 {
        v.push(steps - 1);
    }
    v
}

/// Write every `every`-th frame side by side (rows of at most `per_row`) as a PNG.
pub fn write_strip_png(
    ep: &Episode,
    path: &Path,
    every: usize,
    per_row: usize,
    scale: usize,
) -> Result<(), RenderError> {
    check(ep, scale)?;
    let picks = strip_frames(ep.steps(), every);
    let per_row = per_row.clamp(1, picks.len());
    let rows = picks.len().div_ceil(per_row);
    let gap = 2;
    let (fh, fw) = (ep.height * scale, ep.width * scale);
    let (out_w, out_h) = (per_row * (fw + gap) - gap, rows * (fh + gap) - gap);
    let mut img = vec![255u8; out_w * out_h * 3];
    for (k, &t) in picks.iter().enumerate() {
        let (r, c) = (k / per_row, k % per_row);
        blit(
            ep.frame(t),
            ep.height,
            ep.width,
            scale,
            &mut img,
            out_w,
            c * (fw + gap),
            r * (fh + gap),
        );
    }
    let file = std::fs::File::create(path).map_err(|source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let enc_err = |e: png::EncodingError| RenderError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), out_w as u32, out_h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(enc_err)?;
    writer.write_image_data(&img).map_err(enc_err)?;
    writer.finish().map_err(enc_err)
}

/// Write the episode as a looping GIF animation at `delay_cs` hundredths of a second per frame.
pub fn write_gif(
    ep: &Episode,
    path: &Path,
    scale: usize,
    delay_cs: u16,
) -> Result<(), RenderError> {
    check(ep, scale)?;
    let (w, h) = (ep.width * scale, ep.height * scale);
    if w > usize::from(u16::MAX) || h > usize::from(u16::MAX) {
        return Err(RenderError::Invalid("image too large for GIF".into()));
    }
    let file = std::fs::File::create(path).map_err(|source| RenderError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let enc_err = |e: gif::EncodingError| RenderError::Encode {
        path: path.to_path_buf(),
        message: e.to_string(),
    };
    let mut enc = gif::Encoder::new(std::io::BufWriter::new(file), w as u16, h as u16, &[])
        .map_err(enc_err)?;
    enc.set_repeat(gif::Repeat::Infinite).map_err(enc_err)?;
    let mut rgb = vec![0u8; w * h * 3];
    for t in 0..ep.steps() {
        blit(ep.frame(t), ep.height, ep.width, scale, &mut rgb, w, 0, 0);
        let mut frame = gif::Frame::from_rgb_speed(w as u16, h as u16, &rgb, 10);
        frame.delay = delay_cs;
        enc.write_frame(&frame).map_err(enc_err)?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Camera;
    use crate::tasks::Task;

    #[test]
    fn strip_and_gif_are_written_and_decodable() {
        let cfg = crate::default_config();
        let ep = crate::dataset::record_episode(
            &cfg,
            &Task::from_id("reach/red").unwrap(),
            0,
            5,
            Camera::new(32, 32),
            0,
        );
        let dir = tempfile::tempdir().unwrap();
        let png_path = dir.path().join("ep.png");
        write_strip_png(&ep, &png_path, 5, 8, 2).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(
            std::fs::File::open(&png_path).unwrap(),
        ));
        let reader = dec.read_info().unwrap();
        let n = strip_frames(ep.steps(), 5).len().min(8);
        assert_eq!(reader.info().width as usize, n * 64 + (n - 1) * 2);
        let gif_path = dir.path().join("ep.gif");
        write_gif(&ep, &gif_path, 2, 5).unwrap();
        let bytes = std::fs::read(&gif_path).unwrap();
        assert_eq!(&bytes[..6], b"GIF89a");
        assert_eq!(strip_frames(10, 4), vec![0, 4, 8, 9]);
        assert!(write_gif(&ep, &gif_path, 0, 5).is_err());
    }
}
