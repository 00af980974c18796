//! OMG CDR (XCDR1), the serialization ROS 2 messages use on the wire and in bags (`cdr`).
//!
//! A message is a 4-byte encapsulation header (`00 01 00 00` little-endian, `00 00 00 00` big-endian)
//! followed by its fields in declaration order. Every primitive is aligned to its own size (1, 2, 4, 8),
//! counted from the end of the encapsulation header; a string is a `u32` length that counts its NUL,
//! the bytes and the NUL; a sequence is a `u32` count then its elements; a fixed array is its elements.
//!
//! The reader borrows the message (strings and byte sequences are slices of it) and checks every length
//! against what is left before it trusts it, so a corrupt or hostile message gives a [`CdrError`] that
//! says where, never a panic or a large allocation.

/// Why a CDR message could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CdrError {
    #[error("{len} bytes: shorter than the 4-byte CDR encapsulation header")]
    NoHeader { len: usize },
    #[error(
        "encapsulation {kind:#04x}: not plain CDR (little- or big-endian XCDR1, as ROS 2 writes it)"
    )]
    Encapsulation { kind: u8 },
    #[error("truncated at byte {offset}: {what} needs {need} bytes, {left} left")]
    Truncated {
        offset: usize,
        what: &'static str,
        need: usize,
        left: usize,
    },
    #[error("{what} at byte {offset}: {reason}")]
    Invalid {
        offset: usize,
        what: &'static str,
        reason: &'static str,
    },
}

/// Length of the encapsulation header.
pub const HEADER_LEN: usize = 4;

/// A cursor over one CDR message.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    /// The message after the encapsulation header (alignment counts from here).
    body: &'a [u8],
    pos: usize,
    big_endian: bool,
}

impl<'a> CdrReader<'a> {
    /// Reads the encapsulation header of `message`.
    pub fn new(message: &'a [u8]) -> Result<Self, CdrError> {
        if message.len() < HEADER_LEN {
            return Err(CdrError::NoHeader { len: message.len() });
        }
        let big_endian = match (message[0], message[1]) {
            (0, 0) => true,
            (0, 1) => false,
            (_, kind) => return Err(CdrError::Encapsulation { kind }),
        };
        Ok(Self {
            body: &message[HEADER_LEN..],
            pos: 0,
            big_endian,
        })
    }

    /// Byte offset in the whole message (for error messages).
    pub fn offset(&self) -> usize {
        self.pos + HEADER_LEN
    }

    /// Bytes not read yet.
    pub fn remaining(&self) -> usize {
        self.body.len() - self.pos
    }

    fn align(&mut self, n: usize) {
        let pad = (n - self.pos % n) % n;
        // Padding past the end is left for the next `take` to report.
        self.pos = (self.pos + pad).min(self.body.len());
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        if n > self.remaining() {
            return Err(CdrError::Truncated {
                offset: self.offset(),
                what,
                need: n,
                left: self.remaining(),
            });
        }
        let s = &self.body[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], CdrError> {
        self.align(N);
        let s = self.take(N, what)?;
        let mut b = [0u8; N];
        b.copy_from_slice(s);
        if self.big_endian {
            b.reverse();
        }
        Ok(b)
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(1, what)?[0])
    }

    pub fn bool(&mut self, what: &'static str) -> Result<bool, CdrError> {
        let offset = self.offset();
        match self.u8(what)? {
            0 => Ok(false),
            1 => Ok(true),
            _ => Err(CdrError::Invalid {
                offset,
                what,
                reason: "a bool is 0 or 1",
            }),
        }
    }

    pub fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        self.array::<4>(what).map(u32::from_le_bytes)
    }

    pub fn i32(&mut self, what: &'static str) -> Result<i32, CdrError> {
        self.array::<4>(what).map(i32::from_le_bytes)
    }

    pub fn f32(&mut self, what: &'static str) -> Result<f32, CdrError> {
        self.array::<4>(what).map(f32::from_le_bytes)
    }

    pub fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        self.array::<8>(what).map(f64::from_le_bytes)
    }

    pub fn u64(&mut self, what: &'static str) -> Result<u64, CdrError> {
        self.array::<8>(what).map(u64::from_le_bytes)
    }

    /// A fixed array of `N` float64.
    pub fn f64s<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = self.f64(what)?;
        }
        Ok(out)
    }

    /// A string (UTF-8; the NUL is checked and not returned).
    pub fn string(&mut self, what: &'static str) -> Result<&'a str, CdrError> {
        let offset = self.offset();
        let len = self.u32(what)? as usize;
        if len == 0 {
            // Not what ROS 2 writes (an empty string is length 1, a NUL), but unambiguous.
            return Ok("");
        }
        let s = self.take(len, what)?;
        let (text, nul) = s.split_at(len - 1);
        if nul != [0] {
            return Err(CdrError::Invalid {
                offset,
                what,
                reason: "a string ends with NUL",
            });
        }
        std::str::from_utf8(text).map_err(|_| CdrError::Invalid {
            offset,
            what,
            reason: "not UTF-8",
        })
    }

    /// The element count of a sequence whose elements take at least `min_elem` bytes each, checked
    /// against the bytes left (so a corrupt count cannot make a caller loop or allocate for long).
    pub fn seq_len(&mut self, what: &'static str, min_elem: usize) -> Result<usize, CdrError> {
        let offset = self.offset();
        let n = self.u32(what)? as usize;
        if n.saturating_mul(min_elem.max(1)) > self.remaining() && min_elem > 0 {
            return Err(CdrError::Truncated {
                offset,
                what,
                need: n.saturating_mul(min_elem),
                left: self.remaining(),
            });
        }
        Ok(n)
    }

    /// A `uint8[]` sequence, borrowed.
    pub fn bytes(&mut self, what: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.seq_len(what, 1)?;
        self.take(n, what)
    }

    /// Skips a `float64[]` sequence.
    pub fn skip_f64_seq(&mut self, what: &'static str) -> Result<(), CdrError> {
        let n = self.seq_len(what, 8)?;
        if n > 0 {
            self.align(8);
            self.take(n * 8, what)?;
        }
        Ok(())
    }
}

/// Writes one little-endian CDR message into a caller's buffer (cleared first, reused across messages).
#[derive(Debug)]
pub struct CdrWriter<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> CdrWriter<'a> {
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&[0, 1, 0, 0]);
        Self { buf }
    }

    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - HEADER_LEN;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    pub fn bool(&mut self, v: bool) -> &mut Self {
        self.u8(u8::from(v))
    }

    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn f64(&mut self, v: f64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn u64(&mut self, v: u64) -> &mut Self {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    pub fn f64s(&mut self, v: &[f64]) -> &mut Self {
        for &x in v {
            self.f64(x);
        }
        self
    }

    pub fn string(&mut self, s: &str) -> &mut Self {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
        self
    }

    /// The count of a sequence whose elements follow.
    pub fn seq_len(&mut self, n: usize) -> &mut Self {
        self.u32(n as u32)
    }

    /// A `uint8[]` sequence.
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.seq_len(b.len());
        self.buf.extend_from_slice(b);
        self
    }

    /// A `uint8[]` sequence of `n` bytes that `fill` writes in place (no intermediate buffer).
    pub fn bytes_with(&mut self, n: usize, fill: impl FnOnce(&mut [u8])) -> &mut Self {
        self.seq_len(n);
        let start = self.buf.len();
        self.buf.resize(start + n, 0);
        fill(&mut self.buf[start..]);
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn primitives_round_trip_with_alignment() {
        let mut buf = Vec::new();
        let mut w = CdrWriter::new(&mut buf);
        w.u8(7)
            .f64(1.5)
            .string("ab")
            .bool(true)
            .u32(9)
            .bytes(&[1, 2, 3]);
        // u8 at 0, pad to 8, f64 at 8..16, string len at 16, "ab\0" 20..23, bool 23, pad, u32 at 24.
        assert_eq!(buf.len(), HEADER_LEN + 24 + 4 + 4 + 3);
        let mut r = CdrReader::new(&buf).expect("header");
        assert_eq!(r.u8("a").expect("u8"), 7);
        assert_eq!(r.f64("b").expect("f64"), 1.5);
        assert_eq!(r.string("c").expect("string"), "ab");
        assert!(r.bool("d").expect("bool"));
        assert_eq!(r.u32("e").expect("u32"), 9);
        assert_eq!(r.bytes("f").expect("bytes"), &[1, 2, 3]);
        assert_eq!(r.remaining(), 0);
    }

    #[test]
    fn big_endian_messages_are_read() {
        let msg = [0u8, 0, 0, 0, 0, 0, 0, 5, 0, 0, 0, 2, b'x', 0];
        let mut r = CdrReader::new(&msg).expect("header");
        assert_eq!(r.u32("n").expect("u32"), 5);
        assert_eq!(r.string("s").expect("string"), "x");
    }

    #[test]
    fn corrupt_lengths_are_errors_not_allocations() {
        let mut buf = Vec::new();
        CdrWriter::new(&mut buf).u32(u32::MAX);
        let mut r = CdrReader::new(&buf).expect("header");
        assert!(matches!(r.bytes("data"), Err(CdrError::Truncated { .. })));
        let mut r = CdrReader::new(&buf).expect("header");
        assert!(matches!(r.string("s"), Err(CdrError::Truncated { .. })));
        assert!(matches!(
            CdrReader::new(&[0, 2, 0, 0]),
            Err(CdrError::Encapsulation { kind: 2 })
        ));
        assert!(matches!(
            CdrReader::new(&[0, 1]),
            Err(CdrError::NoHeader { len: 2 })
        ));
    }
}
