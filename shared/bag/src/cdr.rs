//! OMG CDR (XCDR1, "classic"), the encoding of ROS 2 messages in a bag: a 4-byte encapsulation header
//! (`00 01` little-endian, `00 00` big-endian, then two option bytes), then the fields in order, each
//! primitive aligned to its own size (at most 8) from the end of the header. A string is a `u32`
//! length that counts its NUL terminator, the bytes and the NUL; a sequence is a `u32` count and its
//! elements; a fixed array has no count.

/// A decoding error: what was wanted, at which byte of the message.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("CDR byte {at}: {what}")]
pub struct CdrError {
    pub at: usize,
    pub what: String,
}

/// Reads one CDR message.
#[derive(Debug)]
pub struct Reader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> Reader<'a> {
    /// Checks the encapsulation header (plain CDR, either byte order).
    pub fn new(message: &'a [u8]) -> Result<Self, CdrError> {
        let err = |what: String| CdrError { at: 0, what };
        if message.len() < 4 {
            return Err(err(format!("{} bytes: shorter than the 4-byte encapsulation header", message.len())));
        }
        let little = match (message[0], message[1]) {
            (0, 0) => false,
            (0, 1) => true,
            (a, b) => {
                return Err(err(format!(
                    "encapsulation {a:02x} {b:02x}: only plain CDR (00 00 or 00 01) is supported, not parameter lists or XCDR2"
                )));
            }
        };
        Ok(Self { body: &message[4..], pos: 0, little })
    }

    fn err(&self, what: impl Into<String>) -> CdrError {
        CdrError { at: self.pos + 4, what: what.into() }
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    fn align(&mut self, n: usize) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        if pad > self.remaining() {
            return Err(self.err("message ends inside alignment padding"));
        }
        self.pos += pad;
        Ok(())
    }

    fn take<const N: usize>(&mut self) -> Result<[u8; N], CdrError> {
        self.align(N.min(8))?;
        let Some(b) = self.body.get(self.pos..self.pos + N) else {
            return Err(self.err(format!("wanted {N} bytes, {} left", self.remaining())));
        };
        self.pos += N;
        let mut a = [0u8; N];
        a.copy_from_slice(b);
        if !self.little {
            a.reverse();
        }
        Ok(a)
    }

    pub fn u8(&mut self) -> Result<u8, CdrError> {
        Ok(self.take::<1>()?[0])
    }
    pub fn bool(&mut self) -> Result<bool, CdrError> {
        Ok(self.u8()? != 0)
    }
    pub fn u32(&mut self) -> Result<u32, CdrError> {
        Ok(u32::from_le_bytes(self.take()?))
    }
    pub fn i32(&mut self) -> Result<i32, CdrError> {
        Ok(i32::from_le_bytes(self.take()?))
    }
    pub fn u64(&mut self) -> Result<u64, CdrError> {
        Ok(u64::from_le_bytes(self.take()?))
    }
    pub fn f64(&mut self) -> Result<f64, CdrError> {
        Ok(f64::from_le_bytes(self.take()?))
    }

    /// `n` raw bytes (no alignment).
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], CdrError> {
        let Some(b) = self.body.get(self.pos..self.pos.saturating_add(n)) else {
            return Err(self.err(format!("wanted {n} bytes, {} left", self.remaining())));
        };
        self.pos += n;
        Ok(b)
    }

    /// A sequence's element count, refused when even `min_size` bytes per element would not fit in
    /// what is left (a corrupt count allocates nothing).
    pub fn count(&mut self, min_size: usize) -> Result<usize, CdrError> {
        self.align(4)?;
        let at = self.pos + 4;
        let n = self.u32()? as usize;
        if n.saturating_mul(min_size.max(1)) > self.remaining() {
            return Err(CdrError {
                at,
                what: format!("a count of {n} does not fit in the {} bytes left", self.remaining()),
            });
        }
        Ok(n)
    }

    pub fn string(&mut self) -> Result<String, CdrError> {
        let n = self.count(1)?;
        let b = self.bytes(n)?;
        let b = b.strip_suffix(&[0]).unwrap_or(b);
        String::from_utf8(b.to_vec()).map_err(|_| self.err("a string that is not UTF-8"))
    }

    /// A `uint8[]` sequence, borrowed.
    pub fn byte_seq(&mut self) -> Result<&'a [u8], CdrError> {
        let n = self.count(1)?;
        self.bytes(n)
    }
}

/// Writes one little-endian CDR message.
#[derive(Debug)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Default for Writer {
    fn default() -> Self {
        Self::new()
    }
}

impl Writer {
    pub fn new() -> Self {
        Self { buf: vec![0, 1, 0, 0] }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }
    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }
    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn u64(&mut self, v: u64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f32(&mut self, v: f32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }
    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }
    pub fn byte_seq(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_the_end_of_the_header() {
        let mut w = Writer::new();
        w.u8(7);
        w.f64(1.5);
        w.string("ab");
        w.u32(9);
        let m = w.finish();
        // header 4 + u8 1 + pad 7 + f64 8 + len 4 + "ab\0" 3 + pad 1 + u32 4
        assert_eq!(m.len(), 4 + 1 + 7 + 8 + 4 + 3 + 1 + 4);
        let mut r = Reader::new(&m).expect("header");
        assert_eq!(r.u8().expect("u8"), 7);
        assert_eq!(r.f64().expect("f64"), 1.5);
        assert_eq!(r.string().expect("string"), "ab");
        assert_eq!(r.u32().expect("u32"), 9);
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn big_endian_reads_and_bad_input_names_the_byte() {
        let m = [0u8, 0, 0, 0, 0, 0, 0, 5, 0xff, 0xff, 0xff, 0xff];
        let mut r = Reader::new(&m).expect("header");
        assert_eq!(r.u32().expect("u32"), 5);
        let e = r.count(1).expect_err("count past the end");
        assert_eq!(e.at, 8, "{e}");
        assert!(Reader::new(&[0, 3, 0, 0]).expect_err("PL_CDR").what.contains("parameter lists"));
        assert!(Reader::new(&[0, 1]).is_err());
    }
}
