//! Reverse-interface messages: 8 big-endian int32 (read timeout ms, six values × 1e6, control mode).

use crate::error::{value, Error};

/// Scale of the fixed-point values (URCL `MULT_jointstate`).
pub const MULT: f64 = 1_000_000.0;
/// Message length in bytes.
pub const LEN: usize = 32;

/// Control modes of word 7 (URCL `comm/control_mode.h`).
pub mod mode {
    pub const STOPPED: i32 = -2;
    pub const IDLE: i32 = 0;
    pub const SERVOJ: i32 = 1;
    pub const SPEEDJ: i32 = 2;
    pub const FREEDRIVE: i32 = 6;
}

/// Pack one message; refuses (nothing to send) a non-positive timeout or a value that is not finite or does
/// not fit the int32 fixed-point range. With `scaled == false` the values are integer control words.
pub fn pack(
    timeout_ms: i32,
    values: &[f64; 6],
    control_mode: i32,
    scaled: bool,
) -> Result<[u8; LEN], Error> {
    if timeout_ms <= 0 {
        return Err(value(format!(
            "reverse message: timeout_ms must be > 0, got {timeout_ms}"
        )));
    }
    let mut out = [0u8; LEN];
    out[0..4].copy_from_slice(&timeout_ms.to_be_bytes());
    for (i, &v) in values.iter().enumerate() {
        if !v.is_finite() {
            return Err(value(format!(
                "reverse message: value {i} is not finite ({v})"
            )));
        }
        let word = if scaled {
            (v * MULT).round()
        } else {
            v.round()
        };
        if word.abs() > f64::from(i32::MAX) {
            return Err(value(format!(
                "reverse message: value {i} = {v} does not fit the int32 fixed-point range"
            )));
        }
        let w = word as i32;
        out[4 + 4 * i..8 + 4 * i].copy_from_slice(&w.to_be_bytes());
    }
    out[28..32].copy_from_slice(&control_mode.to_be_bytes());
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn word(m: &[u8; LEN], i: usize) -> i32 {
        i32::from_be_bytes(m[4 * i..4 * i + 4].try_into().unwrap())
    }

    #[test]
    fn packs_scaled_values_and_mode() {
        let m = pack(8, &[0.5, -1.25, 0.0, 1e-6, 2.0, -3.0], mode::SERVOJ, true).unwrap();
        assert_eq!(word(&m, 0), 8);
        assert_eq!(word(&m, 1), 500_000);
        assert_eq!(word(&m, 2), -1_250_000);
        assert_eq!(word(&m, 4), 1);
        assert_eq!(word(&m, 6), -3_000_000);
        assert_eq!(word(&m, 7), mode::SERVOJ);
    }

    #[test]
    fn refuses_nan_overflow_and_bad_timeout() {
        assert!(pack(8, &[f64::NAN, 0.0, 0.0, 0.0, 0.0, 0.0], 1, true).is_err());
        assert!(pack(8, &[3000.0, 0.0, 0.0, 0.0, 0.0, 0.0], 1, true).is_err());
        assert!(pack(0, &[0.0; 6], 1, true).is_err());
        let m = pack(8, &[1.0, 0.0, 0.0, 0.0, 0.0, 0.0], mode::FREEDRIVE, false).unwrap();
        assert_eq!(word(&m, 1), 1);
    }
}
