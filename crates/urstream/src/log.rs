//! Per-cycle timing log in a ring: receive time, send time (NaN if nothing was sent), the frame's own
//! timestamp (`test_value`), frames in the batch, and new-target latency (NaN unless the cycle carried a
//! new target), all in CLOCK_MONOTONIC seconds.

/// Columns of one row.
pub const COLUMNS: usize = 5;

/// A ring of `capacity` rows.
#[derive(Debug, Clone)]
pub struct Log {
    rows: Vec<[f64; COLUMNS]>,
    capacity: usize,
    n: u64,
}

impl Log {
    /// An empty ring (`capacity >= 1`).
    #[must_use]
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Log {
            rows: Vec::with_capacity(capacity.min(1 << 20)),
            capacity,
            n: 0,
        }
    }

    #[must_use]
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Cycles recorded since the last clear (may exceed the capacity).
    #[must_use]
    pub fn recorded(&self) -> u64 {
        self.n
    }

    pub fn record(&mut self, row: [f64; COLUMNS]) {
        let i = (self.n % self.capacity as u64) as usize;
        if i < self.rows.len() {
            self.rows[i] = row;
        } else {
            self.rows.push(row);
        }
        self.n += 1;
    }

    pub fn clear(&mut self) {
        self.n = 0;
        self.rows.clear();
    }

    /// The kept rows, oldest first.
    #[must_use]
    pub fn rows(&self) -> Vec<[f64; COLUMNS]> {
        let len = self.rows.len();
        if self.n as usize <= self.capacity {
            return self.rows.clone();
        }
        let start = (self.n % self.capacity as u64) as usize;
        let mut out = Vec::with_capacity(len);
        out.extend_from_slice(&self.rows[start..]);
        out.extend_from_slice(&self.rows[..start]);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ring_keeps_the_newest_in_order() {
        let mut l = Log::new(3);
        for k in 0..5 {
            l.record([f64::from(k); COLUMNS]);
        }
        let r: Vec<f64> = l.rows().iter().map(|x| x[0]).collect();
        assert_eq!(r, vec![2.0, 3.0, 4.0]);
        l.clear();
        assert!(l.rows().is_empty());
        l.record([7.0; COLUMNS]);
        assert_eq!(l.rows().len(), 1);
    }
}
