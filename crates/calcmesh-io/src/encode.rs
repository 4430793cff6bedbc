//! Numbers as the writers put them into files: integers and shortest round-trip decimals
//! as text, fixed-size binary values streamed through a buffer.

use std::io::{self, Write};

/// The decimal digits of `v`.
#[inline]
pub(crate) fn push_u64(buf: &mut Vec<u8>, mut v: u64) {
    let mut tmp = [0u8; 20];
    let mut i = 20;
    loop {
        i -= 1;
        tmp[i] = b'0' + (v % 10) as u8;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    buf.extend_from_slice(&tmp[i..]);
}

/// Shortest representation that parses back to the same `f64` (Rust's `{:?}`).
#[inline]
pub(crate) fn push_f64(buf: &mut Vec<u8>, x: f64) {
    use std::io::Write as _;
    let _ = write!(buf, "{x:?}");
}

/// Formats an `f64` with the shortest decimal that parses back to the same value.
pub(crate) fn fmt_f64(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 || (1e-5..1e16).contains(&a) || !x.is_finite() {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// Streams `n` fixed-size values through a buffer.
pub(crate) fn put_all<const N: usize>(
    w: &mut dyn Write,
    n: usize,
    mut f: impl FnMut(usize) -> [u8; N],
) -> io::Result<()> {
    const CHUNK: usize = 1 << 16;
    let mut buf = Vec::with_capacity(CHUNK + N);
    for i in 0..n {
        buf.extend_from_slice(&f(i));
        if buf.len() >= CHUNK {
            w.write_all(&buf)?;
            buf.clear();
        }
    }
    w.write_all(&buf)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn float_text_round_trips_bit_for_bit() {
        for x in [0.1, -1.0 / 3.0, 1e-300, 6.02e23, 123456.789, -0.0, 5e-6, 1e16] {
            let s = fmt_f64(x);
            assert_eq!(s.parse::<f64>().unwrap().to_bits(), x.to_bits(), "{s}");
        }
    }
}
