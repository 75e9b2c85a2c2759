//! Consistent Overhead Byte Stuffing (COBS), the framing of the serial link.
//!
//! COBS removes every zero byte from a frame at a cost of at most one byte
//! per 254 bytes (plus one), so that a single `0x00` can delimit frames and
//! a receiver can resynchronise on the next zero after any error.

/// Largest encoded length of `n` input bytes (without the `0x00` delimiter).
pub const fn max_encoded_len(n: usize) -> usize {
    n + n / 254 + 1
}

/// Errors of [`encode`] and [`decode`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum CobsError {
    /// The output buffer is too small.
    #[error("output buffer too small")]
    BufferTooSmall,
    /// The input is not a valid COBS encoding (a zero byte or a code that
    /// points past the end).
    #[error("invalid COBS encoding")]
    Invalid,
}

/// COBS-encode `input` into `out` (no delimiter). Returns the encoded length.
pub fn encode(input: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    if out.len() < max_encoded_len(input.len()) {
        return Err(CobsError::BufferTooSmall);
    }
    let mut code_at = 0; // index of the current code byte
    let mut w = 1; // write index
    let mut code: u8 = 1;
    for &b in input {
        if b == 0 {
            out[code_at] = code;
            code_at = w;
            w += 1;
            code = 1;
        } else {
            out[w] = b;
            w += 1;
            code += 1;
            if code == 0xFF {
                out[code_at] = code;
                code_at = w;
                w += 1;
                code = 1;
            }
        }
    }
    out[code_at] = code;
    Ok(w)
}

/// Decode a COBS frame (without its delimiter) into `out`. Returns the
/// decoded length.
pub fn decode(input: &[u8], out: &mut [u8]) -> Result<usize, CobsError> {
    let mut r = 0;
    let mut w = 0;
    while r < input.len() {
        let code = input[r];
        if code == 0 {
            return Err(CobsError::Invalid);
        }
        r += 1;
        let run = usize::from(code) - 1;
        if r + run > input.len() {
            return Err(CobsError::Invalid);
        }
        if w + run > out.len() {
            return Err(CobsError::BufferTooSmall);
        }
        for &b in &input[r..r + run] {
            if b == 0 {
                return Err(CobsError::Invalid);
            }
        }
        out[w..w + run].copy_from_slice(&input[r..r + run]);
        w += run;
        r += run;
        // A code below 0xFF implies a zero after the run, except at the end.
        if code != 0xFF && r < input.len() {
            if w >= out.len() {
                return Err(CobsError::BufferTooSmall);
            }
            out[w] = 0;
            w += 1;
        }
    }
    Ok(w)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rt(data: &[u8]) {
        let mut enc = [0u8; 600];
        let n = encode(data, &mut enc).expect("encode");
        assert!(!enc[..n].contains(&0));
        let mut dec = [0u8; 600];
        let m = decode(&enc[..n], &mut dec).expect("decode");
        assert_eq!(&dec[..m], data);
    }

    #[test]
    fn known_vectors() {
        let mut enc = [0u8; 16];
        let n = encode(&[0x11, 0x22, 0x00, 0x33], &mut enc).expect("encode");
        assert_eq!(&enc[..n], &[0x03, 0x11, 0x22, 0x02, 0x33]);
        let n = encode(&[0x00], &mut enc).expect("encode");
        assert_eq!(&enc[..n], &[0x01, 0x01]);
        let n = encode(&[], &mut enc).expect("encode");
        assert_eq!(&enc[..n], &[0x01]);
    }

    #[test]
    fn round_trips() {
        rt(&[]);
        rt(&[0]);
        rt(&[0, 0, 0]);
        rt(&[1; 253]);
        rt(&[1; 254]);
        rt(&[1; 255]);
        rt(&[7; 508]);
        let v: Vec<u8> = (0..=255u8).cycle().take(520).collect();
        rt(&v);
    }

    #[test]
    fn rejects_garbage() {
        let mut out = [0u8; 16];
        assert_eq!(decode(&[0x05, 1, 2], &mut out), Err(CobsError::Invalid));
        assert_eq!(decode(&[0x02, 0], &mut out), Err(CobsError::Invalid));
        assert_eq!(decode(&[0x00], &mut out), Err(CobsError::Invalid));
    }
}
