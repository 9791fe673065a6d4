//! A fixed-capacity ring of fixed-width f32 rows: sized once, never grown.

/// `capacity` rows of `width` floats; pushing onto a full ring overwrites the oldest row.
#[derive(Debug, Clone)]
pub struct Ring {
    data: Box<[f32]>,
    width: usize,
    capacity: usize,
    /// Index of the oldest row.
    start: usize,
    len: usize,
}

impl Ring {
    /// An empty ring of `capacity` rows of `width` floats (the only allocation it ever makes).
    pub fn new(capacity: usize, width: usize) -> Self {
        Self {
            data: vec![0.0; capacity * width].into_boxed_slice(),
            width,
            capacity,
            start: 0,
            len: 0,
        }
    }

    /// Forget every row.
    pub fn clear(&mut self) {
        self.start = 0;
        self.len = 0;
    }

    /// Rows held.
    pub fn len(&self) -> usize {
        self.len
    }

    /// True if no row is held.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Row width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Appends a zeroed row (dropping the oldest when full) and returns it for writing.
    pub fn push(&mut self) -> &mut [f32] {
        let slot = if self.len < self.capacity {
            self.len += 1;
            (self.start + self.len - 1) % self.capacity
        } else {
            let s = self.start;
            self.start = (self.start + 1) % self.capacity;
            s
        };
        let row = &mut self.data[slot * self.width..(slot + 1) * self.width];
        row.fill(0.0);
        row
    }

    /// The `i`-th row, oldest first.
    pub fn row(&self, i: usize) -> &[f32] {
        let slot = (self.start + i) % self.capacity;
        &self.data[slot * self.width..(slot + 1) * self.width]
    }

    /// The newest row, for writing (`None` when empty).
    pub fn newest_mut(&mut self) -> Option<&mut [f32]> {
        if self.len == 0 {
            return None;
        }
        let slot = (self.start + self.len - 1) % self.capacity;
        Some(&mut self.data[slot * self.width..(slot + 1) * self.width])
    }

    /// The newest row (`None` when empty).
    pub fn newest(&self) -> Option<&[f32]> {
        (self.len > 0).then(|| self.row(self.len - 1))
    }

    /// Writes the rows left-aligned, oldest first, into `out` (`capacity × width`), zeros after,
    /// and 1.0/0.0 per slot into `mask` (`capacity`), as the graphs expect.
    pub fn copy_left_aligned(&self, out: &mut [f32], mask: Option<&mut [f32]>) {
        let w = self.width;
        for i in 0..self.capacity {
            let dst = &mut out[i * w..(i + 1) * w];
            if i < self.len {
                dst.copy_from_slice(self.row(i));
            } else {
                dst.fill(0.0);
            }
        }
        if let Some(mask) = mask {
            for (i, m) in mask.iter_mut().enumerate() {
                *m = if i < self.len { 1.0 } else { 0.0 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_newest_rows_oldest_first_and_left_aligned() {
        let mut r = Ring::new(3, 2);
        for v in 1..=4 {
            r.push().fill(v as f32);
        }
        assert_eq!(r.len(), 3);
        assert_eq!(r.row(0), &[2.0, 2.0], "oldest (1) was dropped");
        assert_eq!(r.newest().unwrap(), &[4.0, 4.0]);
        let mut out = [9.0; 6];
        let mut mask = [9.0; 3];
        r.copy_left_aligned(&mut out, Some(&mut mask));
        assert_eq!(out, [2.0, 2.0, 3.0, 3.0, 4.0, 4.0]);
        assert_eq!(mask, [1.0; 3]);
        r.clear();
        r.push().fill(7.0);
        r.copy_left_aligned(&mut out, Some(&mut mask));
        assert_eq!(out, [7.0, 7.0, 0.0, 0.0, 0.0, 0.0]);
        assert_eq!(mask, [1.0, 0.0, 0.0]);
    }

    #[test]
    fn push_returns_a_zeroed_row_even_when_overwriting() {
        let mut r = Ring::new(1, 2);
        r.push().fill(5.0);
        assert_eq!(r.push(), &[0.0, 0.0]);
    }
}
