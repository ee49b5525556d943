//! Realtime-interface frames (port 30003): a big-endian int32 total length, then big-endian f64 fields.
//!
//! Field `i` sits at byte `4 + 8 i`. Known lengths: 1044 (3.0), 1060 (3.2), 1108 (3.5 / 5.0), 1116
//! (3.10 / 5.4), 1140 (5.9), 1220 (5.10). The stream reads the fields it needs by prefix and keeps the raw
//! bytes of the last good frame, which the Python side parses in full when a reader asks for them. The
//! checks match the Python parser's (`robots/ur/realtime.py`): a frame it refuses is refused here too.

/// Frame lengths of the known software versions.
pub const KNOWN_LENGTHS: [u32; 6] = [1044, 1060, 1108, 1116, 1140, 1220];
const MIN_LEN: usize = 1044;
const MAX_LEN: usize = 1220;

/// Why a frame was refused.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameError(pub String);

/// The fields of one frame that the stream uses.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Frame {
    pub length: usize,
    /// Controller time, s.
    pub time: f64,
    pub q_target: [f64; 6],
    pub q_actual: [f64; 6],
    pub qd_actual: [f64; 6],
    /// The emulator's send time (CLOCK_MONOTONIC s); 0 on a real controller.
    pub test_value: f64,
    pub robot_mode: i32,
    pub safety_mode: i32,
    /// RTDE runtime state numbering; None before 3.2.
    pub program_state: Option<i32>,
}

fn f64_at(buf: &[u8], idx: usize) -> f64 {
    let o = 4 + 8 * idx;
    f64::from_be_bytes(buf[o..o + 8].try_into().expect("8 bytes"))
}

fn vec6(buf: &[u8], idx: usize) -> [f64; 6] {
    std::array::from_fn(|j| f64_at(buf, idx + j))
}

fn as_int(v: f64, name: &str) -> Result<i32, FrameError> {
    if !v.is_finite() || v.abs() > 2f64.powi(53) {
        return Err(FrameError(format!(
            "realtime frame field {name}: expected an integer-valued double, got {v}"
        )));
    }
    let r = v.round();
    if r.abs() > f64::from(i32::MAX) {
        return Err(FrameError(format!(
            "realtime frame field {name}: {v} out of range"
        )));
    }
    Ok(r as i32)
}

/// Parse one complete frame (length word included).
pub fn parse(buf: &[u8]) -> Result<Frame, FrameError> {
    if buf.len() < 4 {
        return Err(FrameError(format!(
            "realtime frame: need at least 4 bytes for the length word, got {}",
            buf.len()
        )));
    }
    let length = i32::from_be_bytes(buf[0..4].try_into().expect("4 bytes"));
    if usize::try_from(length).ok() != Some(buf.len()) {
        return Err(FrameError(format!(
            "realtime frame: length word says {length} bytes, got {}",
            buf.len()
        )));
    }
    let length = buf.len();
    if !(MIN_LEN..=MAX_LEN).contains(&length) || (length - 4) % 8 != 0 {
        return Err(FrameError(format!(
            "realtime frame: length {length} is not a supported layout"
        )));
    }
    let n = (length - 4) / 8;
    let time = f64_at(buf, 0);
    if !time.is_finite() || time < 0.0 {
        return Err(FrameError(format!(
            "realtime frame: controller time must be finite and >= 0, got {time}"
        )));
    }
    let robot_mode = as_int(f64_at(buf, 94), "robot_mode")?;
    if !(-1..=8).contains(&robot_mode) {
        return Err(FrameError(format!(
            "realtime frame: robot_mode must be in [-1, 8], got {robot_mode}"
        )));
    }
    let safety_mode = as_int(f64_at(buf, 101), "safety_mode")?;
    if !(0..=15).contains(&safety_mode) {
        return Err(FrameError(format!(
            "realtime frame: safety_mode must be in [0, 15], got {safety_mode}"
        )));
    }
    let q_actual = vec6(buf, 31);
    if q_actual.iter().any(|v| !v.is_finite()) {
        return Err(FrameError(format!(
            "realtime frame: q_actual is not finite: {q_actual:?}"
        )));
    }
    if n > 85 {
        as_int(f64_at(buf, 85), "digital_input_bits")?;
    }
    if n > 130 {
        as_int(f64_at(buf, 130), "digital_outputs")?;
    }
    let program_state = if n > 131 {
        let p = as_int(f64_at(buf, 131), "program_state")?;
        if !(0..=5).contains(&p) {
            return Err(FrameError(format!(
                "realtime frame: program_state must be in [0, 5], got {p}"
            )));
        }
        Some(p)
    } else {
        None
    };
    if n > 138 {
        as_int(f64_at(buf, 138), "safety_status")?;
    }
    Ok(Frame {
        length,
        time,
        q_target: vec6(buf, 1),
        q_actual,
        qd_actual: vec6(buf, 37),
        test_value: f64_at(buf, 93),
        robot_mode,
        safety_mode,
        program_state,
    })
}

fn word_at(buf: &[u8], at: usize) -> Option<u32> {
    let b = buf.get(at..at + 4)?;
    let w = i32::from_be_bytes(b.try_into().ok()?);
    u32::try_from(w).ok()
}

/// Reassembles frames from a byte stream however `recv` cut it, skipping garbage up to the next plausible
/// length word and dropping a frame that does not parse one byte at a time (the rules of the Python
/// `FrameSplitter`).
#[derive(Debug, Clone)]
pub struct Splitter {
    accepted: Vec<u32>,
    buf: Vec<u8>,
    last_raw: Vec<u8>,
    /// Bytes skipped while resynchronising.
    pub skipped_bytes: u64,
    /// Frames dropped because they did not parse.
    pub bad_frames: u64,
}

impl Splitter {
    /// A splitter accepting `accepted` lengths (empty: every known layout).
    #[must_use]
    pub fn new(accepted: &[u32]) -> Self {
        let accepted = if accepted.is_empty() {
            KNOWN_LENGTHS.to_vec()
        } else {
            accepted.to_vec()
        };
        Splitter {
            accepted,
            buf: Vec::with_capacity(4 * MAX_LEN),
            last_raw: Vec::with_capacity(MAX_LEN),
            skipped_bytes: 0,
            bad_frames: 0,
        }
    }

    fn ok_len(&self, w: Option<u32>) -> bool {
        w.is_some_and(|w| self.accepted.contains(&w))
    }

    /// The raw bytes of the last good frame.
    #[must_use]
    pub fn last_raw(&self) -> &[u8] {
        &self.last_raw
    }

    /// Bytes buffered but not yet part of a complete frame.
    #[must_use]
    pub fn pending(&self) -> usize {
        self.buf.len()
    }

    fn resync(&mut self) -> bool {
        let found =
            (1..self.buf.len().saturating_sub(3)).find(|&i| self.ok_len(word_at(&self.buf, i)));
        if let Some(i) = found {
            self.skipped_bytes += i as u64;
            self.buf.drain(..i);
            true
        } else {
            let drop = self.buf.len().saturating_sub(3);
            self.skipped_bytes += drop as u64;
            self.buf.drain(..drop);
            false
        }
    }

    fn chain_ok(&self, start: usize) -> bool {
        if self.buf.len() < start + 4 {
            return true;
        }
        let Some(len) = word_at(&self.buf, start).filter(|w| self.accepted.contains(w)) else {
            return false;
        };
        let next = start + len as usize;
        if self.buf.len() < next + 4 {
            return true;
        }
        self.ok_len(word_at(&self.buf, next))
    }

    fn truncated_restart(&self, length: usize) -> usize {
        if self.buf.len() < length + 4 || self.chain_ok(0) {
            return 0;
        }
        (4..length)
            .find(|&i| self.ok_len(word_at(&self.buf, i)) && self.chain_ok(i))
            .unwrap_or(0)
    }

    /// Add received bytes; returns how many frames they completed and the newest of them.
    pub fn feed(&mut self, data: &[u8]) -> (usize, Option<Frame>) {
        self.buf.extend_from_slice(data);
        let mut count = 0;
        let mut newest = None;
        while self.buf.len() >= 4 {
            let w = word_at(&self.buf, 0);
            if !self.ok_len(w) {
                if !self.resync() {
                    break;
                }
                continue;
            }
            let length = w.unwrap_or(0) as usize;
            if self.buf.len() < length {
                break;
            }
            let restart = self.truncated_restart(length);
            if restart > 0 {
                self.bad_frames += 1;
                self.skipped_bytes += restart as u64;
                self.buf.drain(..restart);
                continue;
            }
            match parse(&self.buf[..length]) {
                Ok(f) => {
                    self.last_raw.clear();
                    self.last_raw.extend_from_slice(&self.buf[..length]);
                    self.buf.drain(..length);
                    count += 1;
                    newest = Some(f);
                }
                Err(_) => {
                    self.bad_frames += 1;
                    self.skipped_bytes += 1;
                    self.buf.drain(..1);
                }
            }
        }
        (count, newest)
    }
}

/// Build a frame of `length` bytes (for tests and benchmarks): time `t`, `q_actual = q`, robot mode 7,
/// safety mode 1, program state 2 (playing), `test_value = stamp`.
#[must_use]
pub fn synthetic(length: usize, t: f64, q: &[f64; 6], stamp: f64) -> Vec<u8> {
    let n = (length - 4) / 8;
    let mut d = vec![0.0f64; n];
    d[0] = t;
    d[1..7].copy_from_slice(q);
    d[31..37].copy_from_slice(q);
    d[93] = stamp;
    d[94] = 7.0;
    d[101] = 1.0;
    if n > 131 {
        d[131] = 2.0;
    }
    if n > 138 {
        d[138] = 1.0;
    }
    let mut out = Vec::with_capacity(length);
    out.extend_from_slice(&(length as i32).to_be_bytes());
    for v in d {
        out.extend_from_slice(&v.to_be_bytes());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const Q: [f64; 6] = [0.1, -1.2, 1.3, -0.4, 0.5, 0.6];

    #[test]
    fn parses_every_known_layout() {
        for len in KNOWN_LENGTHS {
            let f = parse(&synthetic(len as usize, 1.5, &Q, 9.0)).unwrap();
            assert_eq!(f.length, len as usize);
            assert_eq!(f.q_actual, Q);
            assert_eq!(f.test_value, 9.0);
            assert_eq!(f.program_state, (len >= 1060).then_some(2));
        }
    }

    #[test]
    fn refuses_implausible_frames() {
        let mut b = synthetic(1116, 1.0, &Q, 0.0);
        b[4 + 8 * 31..4 + 8 * 32].copy_from_slice(&f64::NAN.to_be_bytes());
        assert!(parse(&b).is_err());
        let mut b = synthetic(1116, 1.0, &Q, 0.0);
        b[4 + 8 * 101..4 + 8 * 102].copy_from_slice(&99.0f64.to_be_bytes());
        assert!(parse(&b).is_err());
        let b = synthetic(1116, 1.0, &Q, 0.0);
        assert!(parse(&b[..1100]).is_err());
        let mut b = synthetic(1116, -1.0, &Q, 0.0);
        assert!(parse(&b).is_err());
        b.truncate(3);
        assert!(parse(&b).is_err());
    }

    #[test]
    fn splitter_reassembles_any_cut_and_skips_garbage() {
        let mut stream = vec![1u8, 2, 3, 250, 7];
        for k in 0..4 {
            stream.extend(synthetic(1140, f64::from(k), &Q, f64::from(k)));
        }
        for cut in [1usize, 7, 500, 1140, 5000] {
            let mut s = Splitter::new(&[1140]);
            let mut times = vec![];
            for chunk in stream.chunks(cut) {
                let (n, f) = s.feed(chunk);
                if n > 0 {
                    times.push(f.unwrap().time);
                }
            }
            let total: usize = times.len();
            assert!(total >= 1, "cut {cut}");
            assert_eq!(*times.last().unwrap(), 3.0, "cut {cut}");
            assert_eq!(s.skipped_bytes, 5, "cut {cut}");
            assert_eq!(s.pending(), 0);
            assert_eq!(s.last_raw().len(), 1140);
        }
    }

    #[test]
    fn splitter_recovers_after_a_truncated_frame() {
        let good = synthetic(1116, 2.0, &Q, 0.0);
        let mut stream = good[..600].to_vec(); // a frame cut short, then whole frames
        stream.extend(&good);
        stream.extend(&good);
        let mut s = Splitter::new(&[1116]);
        let (n, f) = s.feed(&stream);
        assert!(n >= 1);
        assert_eq!(f.unwrap().time, 2.0);
        assert_eq!(s.pending(), 0);
    }
}
