//! The fixed top-down camera: an orthographic view of the whole table rendered to u8 RGB
//! channel-first `[3, H, W]`, the exact layout the model's `image` input takes.
//!
//! Drawn for a small CNN at 64×64: saturated blocks (8 cm ≈ 5 px), a dark bin outline, two pastel
//! goal zones, arm links as thick dark lines, and gripper fingers whose spacing shows the opening.
//! Rendering writes straight into the caller's buffer: no allocation per frame.

use crate::world::{BLOCK_SIZE_M, Region, World};

/// Table colour.
const TABLE: [u8; 3] = [205, 195, 175];
/// Bin rim.
const BIN_RIM: [u8; 3] = [70, 50, 35];
/// Bin floor, drawn flat and used by nothing else (the trainer finds the bin by it).
pub const BIN_FLOOR: [u8; 3] = [140, 115, 90];
/// Goal zones' floors, left and right ([`crate::tasks::Zone`] order), drawn flat and used by
/// nothing else.
pub const ZONES: [[u8; 3]; 2] = [[130, 215, 225], [245, 175, 120]];
const ZONE_EDGE: [u8; 3] = [250, 250, 250];
const LINK: [u8; 3] = [55, 55, 65];
const JOINT: [u8; 3] = [20, 20, 25];
const FINGER: [u8; 3] = [10, 10, 10];

/// A camera of a given image size.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Camera {
    /// Image height (px).
    pub height: usize,
    /// Image width (px).
    pub width: usize,
}

impl Default for Camera {
    fn default() -> Self {
        Camera {
            height: 64,
            width: 64,
        }
    }
}

/// A view of the output buffer as three planes.
struct Canvas<'a> {
    out: &'a mut [u8],
    h: usize,
    w: usize,
}

impl Canvas<'_> {
    fn px(&self, x: f32) -> f32 {
        x * self.w as f32
    }
    fn py(&self, y: f32) -> f32 {
        (1.0 - y) * self.h as f32
    }
    fn fill(&mut self, c: [u8; 3]) {
        let n = self.h * self.w;
        for (k, plane) in self.out.chunks_exact_mut(n).enumerate().take(3) {
            plane.fill(c[k]);
        }
    }
    #[inline]
    fn put(&mut self, x: usize, y: usize, c: [u8; 3]) {
        let n = self.h * self.w;
        let i = y * self.w + x;
        self.out[i] = c[0];
        self.out[n + i] = c[1];
        self.out[2 * n + i] = c[2];
    }
    /// Fill the axis-aligned rectangle with table-space centre and half sides.
    fn rect(&mut self, center: [f32; 2], half: [f32; 2], c: [u8; 3]) {
        let x0 = self.px(center[0] - half[0]).round().max(0.0) as usize;
        let x1 = (self.px(center[0] + half[0]).round().max(0.0) as usize).min(self.w);
        let y0 = self.py(center[1] + half[1]).round().max(0.0) as usize;
        let y1 = (self.py(center[1] - half[1]).round().max(0.0) as usize).min(self.h);
        for y in y0..y1 {
            for x in x0..x1 {
                self.put(x, y, c);
            }
        }
    }
    /// A thick segment (capsule) from `a` to `b` of radius `r` (table units).
    fn capsule(&mut self, a: [f32; 2], b: [f32; 2], r: f32, c: [u8; 3]) {
        let (ax, ay, bx, by) = (self.px(a[0]), self.py(a[1]), self.px(b[0]), self.py(b[1]));
        let rp = r * self.w.min(self.h) as f32;
        let x0 = (ax.min(bx) - rp).floor().max(0.0) as usize;
        let x1 = ((ax.max(bx) + rp).ceil().max(0.0) as usize).min(self.w);
        let y0 = (ay.min(by) - rp).floor().max(0.0) as usize;
        let y1 = ((ay.max(by) + rp).ceil().max(0.0) as usize).min(self.h);
        let (dx, dy) = (bx - ax, by - ay);
        let len2 = (dx * dx + dy * dy).max(1e-9);
        let r2 = rp * rp;
        for y in y0..y1 {
            let cy = y as f32 + 0.5;
            for x in x0..x1 {
                let cx = x as f32 + 0.5;
                let t = (((cx - ax) * dx + (cy - ay) * dy) / len2).clamp(0.0, 1.0);
                let (ex, ey) = (cx - ax - t * dx, cy - ay - t * dy);
                if ex * ex + ey * ey <= r2 {
                    self.put(x, y, c);
                }
            }
        }
    }
    fn region(&mut self, r: &Region, fill: [u8; 3], edge: [u8; 3], edge_m: f32) {
        self.rect(r.center, [r.half_m, r.half_m], edge);
        let inner = r.half_m - edge_m;
        self.rect(r.center, [inner, inner], fill);
    }
}

impl Camera {
    /// A camera rendering `height × width` images.
    pub fn new(height: usize, width: usize) -> Self {
        Camera { height, width }
    }

    /// Bytes of one image: `3 · H · W`.
    pub fn frame_len(&self) -> usize {
        3 * self.height * self.width
    }

    /// Render `world` into `out` (u8 RGB `[3, H, W]`, channel-first). `out` must hold exactly
    /// [`Camera::frame_len`] bytes; a wrong length is a programming error and panics.
    pub fn render(&self, world: &World, out: &mut [u8]) {
        assert_eq!(
            out.len(),
            self.frame_len(),
            "camera buffer must be 3*H*W bytes"
        );
        let mut cv = Canvas {
            out,
            h: self.height,
            w: self.width,
        };
        let px_m = 1.0 / self.width.min(self.height) as f32;
        cv.fill(TABLE);
        for z in crate::tasks::Zone::ALL {
            cv.region(
                &world.zone(z),
                ZONES[z as usize],
                ZONE_EDGE,
                px_m.max(0.012),
            );
        }
        cv.region(&world.bin(), BIN_FLOOR, BIN_RIM, (1.5 * px_m).max(0.02));
        let half = BLOCK_SIZE_M / 2.0;
        for (i, b) in world.blocks().iter().enumerate() {
            if world.carried() != Some(i) {
                cv.rect(b.pos, [half, half], b.colour.rgb());
            }
        }
        let pts = world.arm_points();
        for seg in pts.windows(2) {
            cv.capsule(seg[0], seg[1], 0.018, LINK);
        }
        for &p in &pts[..pts.len() - 1] {
            cv.capsule(p, p, 0.024, JOINT);
        }
        if let Some(i) = world.carried() {
            let b = &world.blocks()[i];
            // A carried block is lifted: drawn slightly larger, above the arm.
            cv.rect(b.pos, [half * 1.1, half * 1.1], b.colour.rgb());
        }
        // Fingers: two short bars along the wrist direction, spaced by the opening.
        let ee = world.end_effector();
        let a = world.wrist_angle_rad();
        let (d, n) = ([a.cos(), a.sin()], [-a.sin(), a.cos()]);
        let (lo, hi) = world.gripper_range_mm();
        let frac = ((world.gripper_opening_mm() - lo) / (hi - lo).max(1e-6)).clamp(0.0, 1.0);
        let sep = 0.012 + 0.05 * frac;
        for s in [-1.0f32, 1.0] {
            let c = [ee[0] + n[0] * sep * s, ee[1] + n[1] * sep * s];
            let p0 = [c[0] - d[0] * 0.03, c[1] - d[1] * 0.03];
            let p1 = [c[0] + d[0] * 0.025, c[1] + d[1] * 0.025];
            cv.capsule(p0, p1, 0.011, FINGER);
        }
        // Palm bar joining the fingers behind the gripper centre.
        let back = [ee[0] - d[0] * 0.03, ee[1] - d[1] * 0.03];
        cv.capsule(
            [back[0] - n[0] * sep, back[1] - n[1] * sep],
            [back[0] + n[0] * sep, back[1] + n[1] * sep],
            0.011,
            FINGER,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tasks::Task;

    fn image(seed: u64, cam: Camera) -> Vec<u8> {
        let w = World::new(
            &crate::default_config(),
            &Task::from_id("reach/red").unwrap(),
            seed,
        );
        let mut out = vec![0u8; cam.frame_len()];
        cam.render(&w, &mut out);
        out
    }

    #[test]
    fn different_worlds_give_different_images_and_same_world_the_same() {
        let cam = Camera::default();
        assert_eq!(image(1, cam), image(1, cam));
        let (a, b) = (image(1, cam), image(2, cam));
        let differ = a.iter().zip(&b).filter(|(x, y)| x != y).count();
        assert!(differ > 100, "only {differ} bytes differ");
    }

    #[test]
    fn blocks_are_drawn_in_their_colour_channel_first() {
        let cfg = crate::default_config();
        let w = World::new(&cfg, &Task::from_id("reach/red").unwrap(), 3);
        let cam = Camera::new(64, 64);
        let mut out = vec![0u8; cam.frame_len()];
        cam.render(&w, &mut out);
        let n = 64 * 64;
        for b in w.blocks() {
            let (x, y) = (
                (b.pos[0] * 64.0) as usize,
                ((1.0 - b.pos[1]) * 64.0) as usize,
            );
            let i = y * 64 + x;
            let got = [out[i], out[n + i], out[2 * n + i]];
            // The arm may cover a block at the start; it points straight up from the base.
            if (b.pos[0] - 0.5).abs() > 0.06 {
                assert_eq!(got, b.colour.rgb(), "{:?} at {:?}", b.colour, b.pos);
            }
        }
        // 128x128 works too, and shows more pixels of the same red block.
        let big = Camera::new(128, 128);
        let mut out2 = vec![0u8; big.frame_len()];
        big.render(&w, &mut out2);
        let red = |img: &[u8], n: usize| {
            (0..n)
                .filter(|&i| img[i] == 225 && img[n + i] == 30)
                .count()
        };
        assert!(red(&out2, 128 * 128) > 3 * red(&out, 64 * 64));
        assert!(red(&out, n) >= 25, "block at least 5x5 px");
    }
}
