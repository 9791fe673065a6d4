//! The loss-curve PNG: one panel per loss term (no font is available, so the panel order is the
//! documentation): row 1 total, action MSE, action BCE; row 2 dynamics MSE, consistency,
//! saliency. Each panel has its own y range (min..max of its series, marked by the grey frame);
//! the faint line is the raw value per step, the bold one a moving average.

use crate::train::LogRow;
use std::path::Path;

const PW: usize = 300;
const PH: usize = 180;
const PAD: usize = 8;

/// Series extracted from a log row, in panel order.
pub const SERIES: [&str; 6] = [
    "total",
    "action_mse",
    "action_bce",
    "dynamics",
    "consistency",
    "saliency",
];

fn value(r: &LogRow, i: usize) -> f32 {
    [
        r.total,
        r.action_mse,
        r.action_bce,
        r.dynamics,
        r.consistency,
        r.saliency,
    ][i]
}

/// Render the loss curves of `rows` into an RGB buffer `(width, height, pixels)`.
pub fn render(rows: &[LogRow]) -> (usize, usize, Vec<u8>) {
    let (w, h) = (3 * PW, 2 * PH);
    let mut img = vec![255u8; w * h * 3];
    let colours = [
        [0, 0, 0],
        [200, 30, 30],
        [230, 120, 0],
        [30, 90, 200],
        [20, 150, 60],
        [140, 40, 160],
    ];
    for (i, col) in colours.iter().enumerate() {
        let (ox, oy) = ((i % 3) * PW, (i / 3) * PH);
        let mut put = |x: usize, y: usize, c: [u8; 3]| {
            let p = ((oy + y) * w + ox + x) * 3;
            img[p..p + 3].copy_from_slice(&c);
        };
        for x in PAD..PW - PAD {
            put(x, PAD, [200; 3]);
            put(x, PH - PAD, [200; 3]);
        }
        for y in PAD..=PH - PAD {
            put(PAD, y, [200; 3]);
            put(PW - PAD, y, [200; 3]);
        }
        let v: Vec<f32> = rows
            .iter()
            .map(|r| value(r, i))
            .filter(|x| x.is_finite())
            .collect();
        if v.len() < 2 {
            continue;
        }
        let (lo, hi) = v
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &x| (a.min(x), b.max(x)));
        let span = (hi - lo).max(1e-12);
        let k = (v.len() / 50).max(1);
        let smooth: Vec<f32> = (0..v.len())
            .map(|j| {
                let s = j.saturating_sub(k);
                v[s..=j].iter().sum::<f32>() / (j - s + 1) as f32
            })
            .collect();
        let inner_w = PW - 2 * PAD - 2;
        let inner_h = (PH - 2 * PAD - 2) as f32;
        for (series, bold) in [(&v, false), (&smooth, true)] {
            let faint = [
                (col[0] as u16 + 2 * 255) / 3,
                (col[1] as u16 + 2 * 255) / 3,
                (col[2] as u16 + 2 * 255) / 3,
            ];
            let c = if bold {
                *col
            } else {
                [faint[0] as u8, faint[1] as u8, faint[2] as u8]
            };
            let mut prev: Option<(usize, usize)> = None;
            for (j, &x) in series.iter().enumerate() {
                let px = PAD + 1 + j * inner_w / (series.len() - 1);
                let py = PAD + 1 + ((hi - x) / span * inner_h) as usize;
                if let Some((qx, qy)) = prev {
                    let (y0, y1) = (qy.min(py), qy.max(py));
                    for y in y0..=y1 {
                        put(px, y, c);
                        if bold {
                            put(qx, y, c);
                        }
                    }
                }
                put(px, py, c);
                prev = Some((px, py));
            }
        }
    }
    (w, h, img)
}

/// Write the loss plot PNG.
pub fn write_png(rows: &[LogRow], path: &Path) -> std::io::Result<()> {
    let (w, h, img) = render(rows);
    write_rgb(path, w, h, &img)
}

/// Write an RGB buffer (`w × h`, 3 bytes per pixel) as an 8-bit PNG.
pub fn write_rgb(path: &Path, w: usize, h: usize, img: &[u8]) -> std::io::Result<()> {
    let file = std::io::BufWriter::new(std::fs::File::create(path)?);
    let mut enc = png::Encoder::new(file, w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(std::io::Error::other)?;
    wr.write_image_data(img).map_err(std::io::Error::other)
}
