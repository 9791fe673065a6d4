//! Packed 4:2:2 Y'CbCr (YUYV and its byte orders) at the camera's size → channel-first u8 RGB at
//! the model's size, in one pass with a box filter. Everything that depends only on the two sizes (the source span of each
//! output row and column, the accumulators) is computed once in [`Yuv422ToRgb::new`]; a frame costs
//! additions and one colour conversion per output pixel, and allocates nothing.

/// Which Y'CbCr → R'G'B' matrix the camera used (`v4l2_pix_format.ycbcr_enc`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Matrix {
    /// ITU-R BT.601 (SDTV, most webcams).
    Bt601,
    /// ITU-R BT.709 (HDTV).
    Bt709,
}

/// The code range of Y'CbCr (`v4l2_pix_format.quantization`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Range {
    /// Y' in 16..=235, Cb/Cr in 16..=240 (the V4L2 default for Y'CbCr).
    Limited,
    /// All of 0..=255 (JPEG-style).
    Full,
}

/// The byte order of a packed 4:2:2 pixel pair (two pixels, one Cb and one Cr, in 4 bytes).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Packing {
    /// `YUYV`: Y0 Cb Y1 Cr.
    Yuyv,
    /// `UYVY`: Cb Y0 Cr Y1.
    Uyvy,
    /// `YVYU`: Y0 Cr Y1 Cb.
    Yvyu,
    /// `VYUY`: Cr Y0 Cb Y1.
    Vyuy,
}

impl Packing {
    /// Byte offsets in a pair: (Y of the even pixel, Y of the odd pixel, Cb, Cr).
    const fn offsets(self) -> ([usize; 2], usize, usize) {
        match self {
            Packing::Yuyv => ([0, 2], 1, 3),
            Packing::Uyvy => ([1, 3], 0, 2),
            Packing::Yvyu => ([0, 2], 3, 1),
            Packing::Vyuy => ([1, 3], 2, 0),
        }
    }
}

/// Fixed-point scale of the colour coefficients (2^14: exact to well under one code value).
const SHIFT: u32 = 14;

/// The half-open source span `[start, end)` of each of `dst` output samples over `src` input
/// samples: a box when shrinking, the nearest sample when growing.
pub fn spans(src: usize, dst: usize) -> Vec<(u32, u32)> {
    (0..dst)
        .map(|o| {
            let start = o * src / dst;
            let end = ((o + 1) * src / dst).max(start + 1);
            (start as u32, end as u32)
        })
        .collect()
}

/// The preallocated converter for one (camera size, model size, colour encoding).
pub struct Yuv422ToRgb {
    src_w: usize,
    src_h: usize,
    stride_bytes: usize,
    dst_h: usize,
    dst_w: usize,
    cols: Vec<(u32, u32)>,
    rows: Vec<(u32, u32)>,
    /// Per output column of the current output row: sums of Y', Cb, Cr.
    acc: Vec<u32>,
    y_at: [usize; 2],
    cb_at: usize,
    cr_at: usize,
    y_offset: i32,
    y_gain: i32,
    cr_r: i32,
    cb_g: i32,
    cr_g: i32,
    cb_b: i32,
}

impl Yuv422ToRgb {
    /// A converter from `src_w × src_h` YUYV with `stride_bytes` per line to `3 × dst_h × dst_w`
    /// (another byte order: [`Yuv422ToRgb::with_packing`]). `src_w` must be even (4:2:2 pairs
    /// pixels) and the stride must hold a line.
    pub fn new(
        src_w: usize,
        src_h: usize,
        stride_bytes: usize,
        dst_h: usize,
        dst_w: usize,
        matrix: Matrix,
        range: Range,
    ) -> Result<Self, String> {
        if src_w == 0 || src_h == 0 || dst_w == 0 || dst_h == 0 {
            return Err(format!(
                "empty image: camera {src_w}x{src_h}, model {dst_w}x{dst_h}"
            ));
        }
        if !src_w.is_multiple_of(2) {
            return Err(format!("YUYV width {src_w} is odd"));
        }
        if stride_bytes < 2 * src_w {
            return Err(format!(
                "YUYV line of {stride_bytes} bytes is shorter than 2 x width {src_w}"
            ));
        }
        let (kr, kb) = match matrix {
            Matrix::Bt601 => (0.299f64, 0.114f64),
            Matrix::Bt709 => (0.2126, 0.0722),
        };
        let kg = 1.0 - kr - kb;
        // Limited range stretches 219 luma / 224 chroma codes onto 255; full range is 1:1.
        let (y_offset, y_scale, c_scale) = match range {
            Range::Limited => (16, 255.0 / 219.0, 255.0 / 224.0),
            Range::Full => (0, 1.0, 1.0),
        };
        let fixed = |v: f64| (v * f64::from(1u32 << SHIFT)).round() as i32;
        Ok(Self {
            src_w,
            src_h,
            stride_bytes,
            dst_h,
            dst_w,
            cols: spans(src_w, dst_w),
            rows: spans(src_h, dst_h),
            acc: vec![0; 3 * dst_w],
            y_at: Packing::Yuyv.offsets().0,
            cb_at: Packing::Yuyv.offsets().1,
            cr_at: Packing::Yuyv.offsets().2,
            y_offset,
            y_gain: fixed(y_scale),
            cr_r: fixed(c_scale * 2.0 * (1.0 - kr)),
            cb_g: fixed(c_scale * 2.0 * (1.0 - kb) * kb / kg),
            cr_g: fixed(c_scale * 2.0 * (1.0 - kr) * kr / kg),
            cb_b: fixed(c_scale * 2.0 * (1.0 - kb)),
        })
    }

    /// The same conversion for frames packed as `packing`.
    pub fn with_packing(mut self, packing: Packing) -> Self {
        (self.y_at, self.cb_at, self.cr_at) = packing.offsets();
        self
    }

    /// Bytes a frame must at least have (the last line need not be padded).
    pub fn min_frame_bytes(&self) -> usize {
        self.stride_bytes * (self.src_h - 1) + 2 * self.src_w
    }

    /// Converts one frame. `src` is the driver's buffer, `out` the model's `3·H·W` image.
    pub fn convert(&mut self, src: &[u8], out: &mut [u8]) -> Result<(), String> {
        let plane = self.dst_h * self.dst_w;
        if out.len() != 3 * plane {
            return Err(format!(
                "frame buffer has {} bytes, the model's {}x{} RGB needs {}",
                out.len(),
                self.dst_w,
                self.dst_h,
                3 * plane
            ));
        }
        if src.len() < self.min_frame_bytes() {
            return Err(format!(
                "short frame: {} bytes, a {}x{} YUYV frame with {}-byte lines needs {}",
                src.len(),
                self.src_w,
                self.src_h,
                self.stride_bytes,
                self.min_frame_bytes()
            ));
        }
        let (r_plane, rest) = out.split_at_mut(plane);
        let (g_plane, b_plane) = rest.split_at_mut(plane);
        for (oy, &(y0, y1)) in self.rows.iter().enumerate() {
            self.acc.fill(0);
            for sy in y0 as usize..y1 as usize {
                let line = &src[sy * self.stride_bytes..sy * self.stride_bytes + 2 * self.src_w];
                for (ox, &(x0, x1)) in self.cols.iter().enumerate() {
                    let (mut y, mut cb, mut cr) = (0u32, 0u32, 0u32);
                    for sx in x0 as usize..x1 as usize {
                        // Pixel sx has its own Y' and the chroma of its pair.
                        let pair = 4 * (sx / 2);
                        y += u32::from(line[pair + self.y_at[sx & 1]]);
                        cb += u32::from(line[pair + self.cb_at]);
                        cr += u32::from(line[pair + self.cr_at]);
                    }
                    self.acc[3 * ox] += y;
                    self.acc[3 * ox + 1] += cb;
                    self.acc[3 * ox + 2] += cr;
                }
            }
            for (ox, &(x0, x1)) in self.cols.iter().enumerate() {
                let n = (y1 - y0) * (x1 - x0);
                let mean = |s: u32| ((s + n / 2) / n) as i32;
                let y = (mean(self.acc[3 * ox]) - self.y_offset) * self.y_gain;
                let cb = mean(self.acc[3 * ox + 1]) - 128;
                let cr = mean(self.acc[3 * ox + 2]) - 128;
                let round = 1 << (SHIFT - 1);
                let to_u8 = |v: i32| ((v + round) >> SHIFT).clamp(0, 255) as u8;
                let p = oy * self.dst_w + ox;
                r_plane[p] = to_u8(y + self.cr_r * cr);
                g_plane[p] = to_u8(y - self.cb_g * cb - self.cr_g * cr);
                b_plane[p] = to_u8(y + self.cb_b * cb);
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One line of YUYV from (Y0, Cb, Y1, Cr) pairs.
    fn line(pairs: &[[u8; 4]]) -> Vec<u8> {
        pairs.concat()
    }

    fn rgb_at(out: &[u8], plane: usize, p: usize) -> [u8; 3] {
        [out[p], out[plane + p], out[2 * plane + p]]
    }

    #[test]
    fn bt601_limited_primaries_land_in_the_right_planes() {
        // BT.601 limited-range codes of pure red, green, blue and white (Rec. 601 tables):
        // red Y'=81 Cb=90 Cr=240, green 145/54/34, blue 41/240/110, white 235/128/128.
        let src = line(&[
            [81, 90, 81, 240],
            [145, 54, 145, 34],
            [41, 240, 41, 110],
            [235, 128, 235, 128],
        ]);
        let mut c = Yuv422ToRgb::new(8, 1, 16, 1, 8, Matrix::Bt601, Range::Limited).unwrap();
        let mut out = [0u8; 24];
        c.convert(&src, &mut out).unwrap();
        let want = [[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]];
        for (i, w) in want.iter().enumerate() {
            for px in [2 * i, 2 * i + 1] {
                let got = rgb_at(&out, 8, px);
                for ch in 0..3 {
                    assert!(
                        got[ch].abs_diff(w[ch]) <= 2,
                        "pixel {px}: got {got:?}, want {w:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn chroma_belongs_to_its_own_pixel_pair() {
        // Pair 0 grey (Y'=126, no chroma), pair 1 blue. A pixel reading the next pair's chroma
        // (or Cb/Cr swapped) would turn pixel 1 blue or the blue pair orange.
        let src = line(&[[126, 128, 126, 128], [41, 240, 41, 110]]);
        let mut c = Yuv422ToRgb::new(4, 1, 8, 1, 4, Matrix::Bt601, Range::Limited).unwrap();
        let mut out = [0u8; 12];
        c.convert(&src, &mut out).unwrap();
        // Grey: 255/219·(126-16) = 128.08.
        assert_eq!(rgb_at(&out, 4, 0), [128, 128, 128]);
        assert_eq!(rgb_at(&out, 4, 1), [128, 128, 128]);
        let b = rgb_at(&out, 4, 2);
        assert!(b[0] <= 2 && b[1] <= 2 && b[2] >= 253, "{b:?}");
        assert_eq!(rgb_at(&out, 4, 3), b);
    }

    #[test]
    fn every_byte_order_reads_its_own_positions() {
        // One pair: left pixel grey (Y'=126), right pixel white (Y'=235), chroma of blue
        // (Cb=240, Cr=110), laid out in each order. Every order must give the same two pixels.
        let (y0, y1, cb, cr) = (126u8, 235u8, 240u8, 110u8);
        let cases = [
            (Packing::Yuyv, [y0, cb, y1, cr]),
            (Packing::Uyvy, [cb, y0, cr, y1]),
            (Packing::Yvyu, [y0, cr, y1, cb]),
            (Packing::Vyuy, [cr, y0, cb, y1]),
        ];
        let mut want = None;
        for (packing, bytes) in cases {
            let mut c = Yuv422ToRgb::new(2, 1, 4, 1, 2, Matrix::Bt601, Range::Limited)
                .unwrap()
                .with_packing(packing);
            let mut out = [0u8; 6];
            c.convert(&bytes, &mut out).unwrap();
            // Y' 126 + blue chroma: R = 128 + 1.596·(-18) = 99, B = 128 + 2.017·112 → 255;
            // the right pixel is brighter in every channel.
            assert!(
                out[0].abs_diff(99) <= 1 && out[4] == 255,
                "{packing:?}: {out:?}"
            );
            assert!(out[1] > out[0] && out[3] > out[2], "{packing:?}: {out:?}");
            assert_eq!(*want.get_or_insert(out), out, "{packing:?}");
        }
    }

    #[test]
    fn box_filter_averages_each_output_pixels_own_block() {
        // 4x2 grey source (Cb = Cr = 128), lines padded to 12 bytes; 2x1 output.
        //   line 0: Y' 16 16 235 235 | pad     line 1: Y' 16 16 125 125 | pad
        // left box: all 16 → 0; right box: mean 180 → 255/219·164 = 190.96 → 191.
        let mut src = Vec::new();
        src.extend(line(&[[16, 128, 16, 128], [235, 128, 235, 128]]));
        src.extend([9, 9, 9, 9]);
        src.extend(line(&[[16, 128, 16, 128], [125, 128, 125, 128]]));
        let mut c = Yuv422ToRgb::new(4, 2, 12, 1, 2, Matrix::Bt601, Range::Limited).unwrap();
        let mut out = [0u8; 6];
        c.convert(&src, &mut out).unwrap();
        assert_eq!(out, [0, 191, 0, 191, 0, 191]);
    }

    #[test]
    fn growing_repeats_the_nearest_pixel() {
        let src = line(&[[235, 128, 16, 128]]);
        let mut c = Yuv422ToRgb::new(2, 1, 4, 2, 4, Matrix::Bt601, Range::Full).unwrap();
        let mut out = [0u8; 24];
        c.convert(&src, &mut out).unwrap();
        // Full range: Y' is the value itself; each source pixel covers two columns, both rows.
        assert_eq!(&out[..8], &[235, 235, 16, 16, 235, 235, 16, 16]);
        assert_eq!(&out[8..16], &out[..8]);
    }

    #[test]
    fn spans_cover_the_source_without_gaps() {
        assert_eq!(spans(6, 4), vec![(0, 1), (1, 3), (3, 4), (4, 6)]);
        assert_eq!(spans(2, 4), vec![(0, 1), (0, 1), (1, 2), (1, 2)]);
        let s = spans(1920, 64);
        assert_eq!(s[0], (0, 30));
        assert_eq!(s[63], (1890, 1920));
        assert!(s.windows(2).all(|w| w[0].1 == w[1].0));
    }

    #[test]
    fn bt709_differs_from_601_where_it_should() {
        // The same codes (Y'=81 Cb=90 Cr=240, 601's red) through the 709 matrix give more red and
        // less green loss: R = 1.164·65 + 1.793·112 > 255, G = 1.164·65 - 0.213·(-38) - 0.533·112.
        let src = line(&[[81, 90, 81, 240]]);
        let mut c = Yuv422ToRgb::new(2, 1, 4, 1, 2, Matrix::Bt709, Range::Limited).unwrap();
        let mut out = [0u8; 6];
        c.convert(&src, &mut out).unwrap();
        assert_eq!(out[0], 255);
        // 75.68 + 8.10 - 59.7 = 24.1
        assert!(out[2].abs_diff(24) <= 1, "G = {}", out[2]);
    }

    #[test]
    fn short_frames_and_wrong_buffers_are_refused() {
        let mut c = Yuv422ToRgb::new(4, 2, 8, 2, 2, Matrix::Bt601, Range::Limited).unwrap();
        let e = c.convert(&[0u8; 15], &mut [0u8; 12]).unwrap_err();
        assert!(e.contains("short frame: 15 bytes"), "{e}");
        let e = c.convert(&[0u8; 16], &mut [0u8; 11]).unwrap_err();
        assert!(e.contains("needs 12"), "{e}");
        assert!(Yuv422ToRgb::new(3, 2, 8, 2, 2, Matrix::Bt601, Range::Limited).is_err());
        assert!(Yuv422ToRgb::new(4, 2, 7, 2, 2, Matrix::Bt601, Range::Limited).is_err());
    }
}
