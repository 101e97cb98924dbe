//! The bounded cursor every decoder reads through, and its counterpart for encoding.
//!
//! [`Reader`] follows rustls' `codec.rs`: it borrows the datagram, every read checks the length
//! first and fails with [`ReadError`] instead of panicking, `sub(len)` hands out a reader over
//! a declared length, and `expect_empty` checks that nothing trails. [`Writer`] appends the
//! same little-endian values to a `Vec<u8>`.

use super::{ABSENT, PRESENT};

/// Why a [`Reader`] stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum ReadError {
    /// Fewer bytes are left than a read needs.
    #[error("{needed} bytes needed at offset {offset}, {left} left")]
    Short {
        /// Offset of the read from the start of the outermost reader.
        offset: usize,
        /// Bytes the read needs.
        needed: usize,
        /// Bytes that were left.
        left: usize,
    },
    /// Bytes are left where the input should end.
    #[error("{left} unexpected bytes at offset {offset}")]
    Trailing {
        /// Offset of the first unexpected byte.
        offset: usize,
        /// How many bytes are left.
        left: usize,
    },
}

/// A cursor over borrowed bytes. Every read checks the length first and returns
/// [`ReadError::Short`] rather than panicking; nothing is copied. Multi-byte values are
/// little-endian.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    rest: &'a [u8],
    /// Offset of `rest` from the start of the outermost reader, for error messages and for
    /// sub-readers that report positions in the whole datagram.
    offset: usize,
}

impl<'a> Reader<'a> {
    /// A reader over `bytes`, at offset 0.
    #[must_use]
    pub fn new(bytes: &'a [u8]) -> Self {
        Self {
            rest: bytes,
            offset: 0,
        }
    }

    /// Offset of the next byte from the start of the outermost reader.
    #[must_use]
    pub fn offset(&self) -> usize {
        self.offset
    }

    /// Bytes not read yet.
    #[must_use]
    pub fn left(&self) -> usize {
        self.rest.len()
    }

    /// The next `n` bytes.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than `n` are left; the reader is then unchanged.
    pub fn take(&mut self, n: usize) -> Result<&'a [u8], ReadError> {
        let (head, tail) = self.rest.split_at_checked(n).ok_or(ReadError::Short {
            offset: self.offset,
            needed: n,
            left: self.rest.len(),
        })?;
        self.rest = tail;
        self.offset += n;
        Ok(head)
    }

    /// A reader over the next `len` bytes, which this reader skips. The sub-reader keeps
    /// reporting offsets from the start of the outermost reader.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than `len` bytes are left.
    pub fn sub(&mut self, len: usize) -> Result<Reader<'a>, ReadError> {
        let offset = self.offset;
        let rest = self.take(len)?;
        Ok(Reader { rest, offset })
    }

    /// Everything not read yet.
    pub fn rest(&mut self) -> &'a [u8] {
        let rest = self.rest;
        self.offset += rest.len();
        self.rest = &[];
        rest
    }

    /// Checks that everything has been read.
    ///
    /// # Errors
    /// [`ReadError::Trailing`] when bytes are left.
    pub fn expect_empty(&self) -> Result<(), ReadError> {
        if self.rest.is_empty() {
            Ok(())
        } else {
            Err(ReadError::Trailing {
                offset: self.offset,
                left: self.rest.len(),
            })
        }
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], ReadError> {
        let (head, tail) = self.rest.split_first_chunk::<N>().ok_or(ReadError::Short {
            offset: self.offset,
            needed: N,
            left: self.rest.len(),
        })?;
        self.rest = tail;
        self.offset += N;
        Ok(*head)
    }

    /// One byte.
    ///
    /// # Errors
    /// [`ReadError::Short`] at the end of the input.
    pub fn u8(&mut self) -> Result<u8, ReadError> {
        self.array().map(u8::from_le_bytes)
    }

    /// A little-endian `u16`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 2 bytes are left.
    pub fn u16(&mut self) -> Result<u16, ReadError> {
        self.array().map(u16::from_le_bytes)
    }

    /// A little-endian `u32`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 4 bytes are left.
    pub fn u32(&mut self) -> Result<u32, ReadError> {
        self.array().map(u32::from_le_bytes)
    }

    /// A little-endian `u64`.
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 8 bytes are left.
    pub fn u64(&mut self) -> Result<u64, ReadError> {
        self.array().map(u64::from_le_bytes)
    }

    /// A little-endian IEEE 754 binary64, bit for bit (NaN payloads and `-0.0` survive, so
    /// re-encoding gives the same bytes; whether the value is acceptable is the caller's call).
    ///
    /// # Errors
    /// [`ReadError::Short`] when fewer than 8 bytes are left.
    pub fn f64(&mut self) -> Result<f64, ReadError> {
        self.array().map(f64::from_le_bytes)
    }
}

/// Appends little-endian values to a `Vec<u8>`; the counterpart of [`Reader`].
#[derive(Debug)]
pub struct Writer<'a> {
    buf: &'a mut Vec<u8>,
}

impl<'a> Writer<'a> {
    /// A writer appending to `buf`.
    pub fn new(buf: &'a mut Vec<u8>) -> Self {
        Self { buf }
    }

    /// Bytes in the underlying buffer (including what was there before this writer).
    #[must_use]
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Whether the underlying buffer is empty.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// Appends raw bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }

    /// Appends one byte.
    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    /// Appends a little-endian `u16`.
    pub fn u16(&mut self, v: u16) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian `u32`.
    pub fn u32(&mut self, v: u32) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian `u64`.
    pub fn u64(&mut self, v: u64) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends a little-endian IEEE 754 binary64, bit for bit.
    pub fn f64(&mut self, v: f64) {
        self.bytes(&v.to_le_bytes());
    }

    /// Appends an id: one length byte, then its ASCII characters. Ids are at most 64 bytes by
    /// construction (`ids.rs`), so the length always fits.
    pub(super) fn id(&mut self, id: &str) {
        self.u8(u8::try_from(id.len()).unwrap_or(u8::MAX));
        self.bytes(id.as_bytes());
    }

    /// Appends an optional value: a presence byte, then the value if present.
    pub(super) fn opt_f64(&mut self, v: Option<f64>) {
        match v {
            None => self.u8(ABSENT),
            Some(v) => {
                self.u8(PRESENT);
                self.f64(v);
            }
        }
    }
}
