//! LZF (liblzf) as PCD's `binary_compressed` uses it. Written by hand: the only Rust crates for it
//! bind the C library, and the format is two control codes.

/// Decompresses `src` into exactly `expected` bytes.
pub(crate) fn decompress(src: &[u8], expected: usize) -> Result<Vec<u8>, String> {
    let mut out = Vec::with_capacity(expected);
    let mut ip = 0;
    while ip < src.len() {
        let ctrl = src[ip] as usize;
        ip += 1;
        if ctrl < 32 {
            // literal run of ctrl + 1 bytes
            let len = ctrl + 1;
            let lit = src.get(ip..ip + len).ok_or("LZF stream ends inside a literal run")?;
            out.extend_from_slice(lit);
            ip += len;
        } else {
            // back reference: length (ctrl >> 5) + 2, offset ((ctrl & 31) << 8 | next) + 1
            let mut len = ctrl >> 5;
            if len == 7 {
                len += *src.get(ip).ok_or("LZF stream ends inside a length")? as usize;
                ip += 1;
            }
            len += 2;
            let lo = *src.get(ip).ok_or("LZF stream ends inside an offset")? as usize;
            ip += 1;
            let back = ((ctrl & 0x1f) << 8) + lo + 1;
            if back > out.len() {
                return Err(format!("LZF back reference {back} before the start of the output"));
            }
            let start = out.len() - back;
            for k in 0..len {
                let b = out[start + k];
                out.push(b);
            }
        }
        if out.len() > expected {
            return Err(format!("LZF output exceeds the declared {expected} bytes"));
        }
    }
    if out.len() != expected {
        return Err(format!("LZF output is {} bytes, header declares {expected}", out.len()));
    }
    Ok(out)
}

/// Compresses with a greedy single-probe hash matcher (liblzf's scheme).
pub(crate) fn compress(src: &[u8]) -> Vec<u8> {
    const MAX_OFF: usize = 1 << 13;
    const MAX_REF: usize = 264; // (7 + 255) + 2
    let mut out = Vec::with_capacity(src.len() / 2 + 16);
    let mut table = vec![usize::MAX; 1 << 14];
    let mut lit_start = 0;
    let flush = |out: &mut Vec<u8>, lits: &[u8]| {
        for chunk in lits.chunks(32) {
            out.push((chunk.len() - 1) as u8);
            out.extend_from_slice(chunk);
        }
    };
    let mut i = 0;
    while i + 2 < src.len() {
        let h = ((u32::from(src[i]) << 16 | u32::from(src[i + 1]) << 8 | u32::from(src[i + 2]))
            .wrapping_mul(2_654_435_761)
            >> 18) as usize;
        let cand = table[h];
        table[h] = i;
        if cand != usize::MAX && i - cand <= MAX_OFF && src[cand..cand + 3] == src[i..i + 3] {
            let max = (src.len() - i).min(MAX_REF);
            let mut len = 3;
            while len < max && src[cand + len] == src[i + len] {
                len += 1;
            }
            flush(&mut out, &src[lit_start..i]);
            let off = i - cand - 1;
            let l = len - 2;
            if l < 7 {
                out.push(((l << 5) | (off >> 8)) as u8);
            } else {
                out.push(((7 << 5) | (off >> 8)) as u8);
                out.push((l - 7) as u8);
            }
            out.push((off & 0xff) as u8);
            i += len;
            lit_start = i;
        } else {
            i += 1;
        }
    }
    flush(&mut out, &src[lit_start..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_repetitive_and_random() {
        let mut data: Vec<u8> = (0..5000u32).flat_map(|i| ((i / 7) as f32).to_le_bytes()).collect();
        let mut s = 12345u64;
        data.extend((0..3000).map(|_| {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 56) as u8
        }));
        data.extend(std::iter::repeat_n(7u8, 1000));
        let c = compress(&data);
        assert!(c.len() < data.len());
        assert_eq!(decompress(&c, data.len()).expect("valid stream"), data);
        assert_eq!(decompress(&compress(&[]), 0).expect("empty"), Vec::<u8>::new());
        assert_eq!(decompress(&compress(&[1, 2]), 2).expect("tiny"), vec![1, 2]);
    }

    #[test]
    fn corrupt_streams_are_errors() {
        assert!(decompress(&[5, 1, 2], 6).is_err()); // literal run cut short
        assert!(decompress(&[0x20, 0x05], 3).is_err()); // reference before start
        assert!(decompress(&[0, 1], 5).is_err()); // short output
    }
}
