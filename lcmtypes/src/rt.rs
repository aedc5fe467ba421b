//! Runtime used by the generated code: bounds-checked big-endian reader and writer, and the
//! [`Field`] trait that every LCM value (primitive, string, array, struct) implements.
//!
//! Arrays are handled generically: `[T; N]` is a fixed dimension, `Vec<T>` a variable one
//! whose length comes from a `dims` slice (one entry per variable dimension, outermost
//! first), so the generated code only names its length members once per member.

use crate::codec::{DecodeError, EncodeError, Message};

/// Cursor over the caller's output buffer. Never writes past its end.
pub struct Writer<'a> {
    buf: &'a mut [u8],
    pos: usize,
}

impl<'a> Writer<'a> {
    pub fn new(buf: &'a mut [u8]) -> Self {
        Writer { buf, pos: 0 }
    }

    /// Bytes written so far.
    pub fn position(&self) -> usize {
        self.pos
    }

    /// The next `n` bytes of the buffer, to be filled by the caller.
    #[inline]
    pub fn reserve(&mut self, n: usize) -> Result<&mut [u8], EncodeError> {
        let end = self.pos.saturating_add(n);
        let available = self.buf.len();
        match self.buf.get_mut(self.pos..end) {
            Some(dst) => {
                self.pos = end;
                Ok(dst)
            }
            None => Err(EncodeError::BufferTooSmall {
                needed: end,
                available,
            }),
        }
    }

    #[inline]
    pub fn put(&mut self, bytes: &[u8]) -> Result<(), EncodeError> {
        let end = self.pos.saturating_add(bytes.len());
        match self.buf.get_mut(self.pos..end) {
            Some(dst) => {
                dst.copy_from_slice(bytes);
                self.pos = end;
                Ok(())
            }
            None => Err(EncodeError::BufferTooSmall {
                needed: end,
                available: self.buf.len(),
            }),
        }
    }
}

/// Deepest nesting of a recursive type that decoding accepts, so that a hostile buffer
/// cannot overflow the stack. Deeper input is reported as `DecodeError::InvalidLength`
/// with `value` = the depth.
pub const MAX_DEPTH: usize = 64;

/// Cursor over a received buffer. Every read is bounds-checked.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    depth: usize,
}

impl<'a> Reader<'a> {
    pub fn new(buf: &'a [u8]) -> Self {
        Reader {
            buf,
            pos: 0,
            depth: 0,
        }
    }

    /// Called by recursive types on entry; fails beyond [`MAX_DEPTH`].
    pub fn enter(&mut self, field: &'static str) -> Result<(), DecodeError> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(DecodeError::InvalidLength {
                field,
                value: self.depth as i64,
            });
        }
        Ok(())
    }

    pub fn leave(&mut self) {
        self.depth = self.depth.saturating_sub(1);
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.buf.len() - self.pos
    }

    #[inline]
    pub fn take(&mut self, n: usize, field: &'static str) -> Result<&'a [u8], DecodeError> {
        let end = self
            .pos
            .checked_add(n)
            .ok_or(DecodeError::Truncated { field })?;
        let s = self
            .buf
            .get(self.pos..end)
            .ok_or(DecodeError::Truncated { field })?;
        self.pos = end;
        Ok(s)
    }

    #[inline]
    pub fn take_array<const N: usize>(
        &mut self,
        field: &'static str,
    ) -> Result<[u8; N], DecodeError> {
        let s = self.take(N, field)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }
}

/// One LCM value on the wire (without a fingerprint).
pub trait Field: Sized {
    /// Smallest encoded size: variable arrays empty, strings empty. Used to reject length
    /// fields that the remaining bytes cannot possibly hold before allocating.
    const MIN_LEN: usize;

    /// The default value; also for `[T; N]` with N > 32, which has no `Default`.
    fn zero() -> Self;

    /// Encoded size in bytes.
    fn field_len(&self) -> usize;

    /// Checks variable dimensions against their length fields (outermost first).
    fn check_dims(&self, _field: &'static str, _dims: &[i64]) -> Result<(), EncodeError> {
        Ok(())
    }

    fn encode_field(&self, w: &mut Writer<'_>, field: &'static str) -> Result<(), EncodeError>;

    /// Decodes in place; `dims` are the lengths of the variable dimensions, outermost first.
    fn decode_field_into(
        &mut self,
        r: &mut Reader<'_>,
        field: &'static str,
        dims: &[usize],
    ) -> Result<(), DecodeError>;

    /// Encodes a run of values (an array's innermost dimension). Numbers override it to
    /// bounds-check once per array instead of once per element.
    fn encode_slice(
        items: &[Self],
        w: &mut Writer<'_>,
        field: &'static str,
    ) -> Result<(), EncodeError> {
        items.iter().try_for_each(|e| e.encode_field(w, field))
    }

    /// Decodes a run of values in place; see [`Field::encode_slice`].
    fn decode_slice(
        items: &mut [Self],
        r: &mut Reader<'_>,
        field: &'static str,
        dims: &[usize],
    ) -> Result<(), DecodeError> {
        items
            .iter_mut()
            .try_for_each(|e| e.decode_field_into(r, field, dims))
    }
}

macro_rules! numeric_field {
    ($($t:ty),*) => {$(
        impl Field for $t {
            const MIN_LEN: usize = size_of::<$t>();
            fn zero() -> Self {
                0 as $t
            }
            #[inline]
            fn field_len(&self) -> usize {
                size_of::<$t>()
            }
            #[inline]
            fn encode_field(&self, w: &mut Writer<'_>, _field: &'static str) -> Result<(), EncodeError> {
                w.put(&self.to_be_bytes())
            }
            #[inline]
            fn decode_field_into(&mut self, r: &mut Reader<'_>, field: &'static str, _dims: &[usize]) -> Result<(), DecodeError> {
                *self = <$t>::from_be_bytes(r.take_array(field)?);
                Ok(())
            }
            fn encode_slice(items: &[Self], w: &mut Writer<'_>, _field: &'static str) -> Result<(), EncodeError> {
                let dst = w.reserve(items.len().saturating_mul(size_of::<$t>()))?;
                for (d, e) in dst.chunks_exact_mut(size_of::<$t>()).zip(items) {
                    d.copy_from_slice(&e.to_be_bytes());
                }
                Ok(())
            }
            fn decode_slice(items: &mut [Self], r: &mut Reader<'_>, field: &'static str, _dims: &[usize]) -> Result<(), DecodeError> {
                let src = r.take(items.len().saturating_mul(size_of::<$t>()), field)?;
                for (e, c) in items.iter_mut().zip(src.chunks_exact(size_of::<$t>())) {
                    let mut a = [0u8; size_of::<$t>()];
                    a.copy_from_slice(c);
                    *e = <$t>::from_be_bytes(a);
                }
                Ok(())
            }
        }
    )*};
}
numeric_field!(i8, i16, i32, i64, u8, f32, f64);

impl Field for bool {
    const MIN_LEN: usize = 1;
    fn zero() -> Self {
        false
    }
    fn field_len(&self) -> usize {
        1
    }
    fn encode_field(&self, w: &mut Writer<'_>, _field: &'static str) -> Result<(), EncodeError> {
        w.put(&[u8::from(*self)])
    }
    fn decode_field_into(
        &mut self,
        r: &mut Reader<'_>,
        field: &'static str,
        _dims: &[usize],
    ) -> Result<(), DecodeError> {
        let [b] = r.take_array::<1>(field)?;
        *self = match b {
            0 => false,
            1 => true,
            value => return Err(DecodeError::InvalidBool { field, value }),
        };
        Ok(())
    }
}

/// LCM strings: int32 length including the NUL, the bytes, the NUL. This contract allows
/// ASCII without NUL only, so every decoded string is valid UTF-8.
impl Field for String {
    const MIN_LEN: usize = 5;
    fn zero() -> Self {
        String::new()
    }
    fn field_len(&self) -> usize {
        4 + self.len() + 1
    }
    fn encode_field(&self, w: &mut Writer<'_>, field: &'static str) -> Result<(), EncodeError> {
        let ok = self.bytes().all(|b| b != 0 && b.is_ascii());
        let Ok(n) = i32::try_from(self.len() + 1) else {
            return Err(EncodeError::InvalidString { field });
        };
        if !ok {
            return Err(EncodeError::InvalidString { field });
        }
        w.put(&n.to_be_bytes())?;
        w.put(self.as_bytes())?;
        w.put(&[0])
    }
    fn decode_field_into(
        &mut self,
        r: &mut Reader<'_>,
        field: &'static str,
        _dims: &[usize],
    ) -> Result<(), DecodeError> {
        let n = i32::from_be_bytes(r.take_array(field)?);
        let Ok(n) = usize::try_from(n) else {
            return Err(DecodeError::InvalidString { field });
        };
        if n == 0 {
            return Err(DecodeError::InvalidString { field });
        }
        let bytes = r.take(n, field)?;
        let (body, nul) = bytes.split_at(n - 1);
        if nul != [0] || !body.iter().all(|&b| b != 0 && b.is_ascii()) {
            return Err(DecodeError::InvalidString { field });
        }
        self.clear();
        // ASCII was checked above, so every byte is a char.
        self.extend(body.iter().map(|&b| char::from(b)));
        Ok(())
    }
}

/// A fixed dimension: N values in a row, nothing on the wire about the length.
impl<T: Field, const N: usize> Field for [T; N] {
    const MIN_LEN: usize = N * T::MIN_LEN;
    fn zero() -> Self {
        std::array::from_fn(|_| T::zero())
    }
    fn field_len(&self) -> usize {
        self.iter().map(Field::field_len).sum()
    }
    fn check_dims(&self, field: &'static str, dims: &[i64]) -> Result<(), EncodeError> {
        self.iter().try_for_each(|e| e.check_dims(field, dims))
    }
    fn encode_field(&self, w: &mut Writer<'_>, field: &'static str) -> Result<(), EncodeError> {
        T::encode_slice(self, w, field)
    }
    fn decode_field_into(
        &mut self,
        r: &mut Reader<'_>,
        field: &'static str,
        dims: &[usize],
    ) -> Result<(), DecodeError> {
        T::decode_slice(self, r, field, dims)
    }
}

/// A variable dimension: its length is the first entry of `dims`.
impl<T: Field> Field for Vec<T> {
    const MIN_LEN: usize = 0;
    fn zero() -> Self {
        Vec::new()
    }
    fn field_len(&self) -> usize {
        self.iter().map(Field::field_len).sum()
    }
    fn check_dims(&self, field: &'static str, dims: &[i64]) -> Result<(), EncodeError> {
        let Some((&declared, rest)) = dims.split_first() else {
            return Err(EncodeError::LengthMismatch {
                field,
                declared: -1,
                actual: self.len(),
            });
        };
        if usize::try_from(declared) != Ok(self.len()) {
            return Err(EncodeError::LengthMismatch {
                field,
                declared,
                actual: self.len(),
            });
        }
        self.iter().try_for_each(|e| e.check_dims(field, rest))
    }
    fn encode_field(&self, w: &mut Writer<'_>, field: &'static str) -> Result<(), EncodeError> {
        T::encode_slice(self, w, field)
    }
    fn decode_field_into(
        &mut self,
        r: &mut Reader<'_>,
        field: &'static str,
        dims: &[usize],
    ) -> Result<(), DecodeError> {
        let Some((&n, rest)) = dims.split_first() else {
            return Err(DecodeError::InvalidLength { field, value: -1 });
        };
        // Reject before allocating: each element needs at least MIN_LEN bytes (and, so that
        // zero-size elements cannot ask for a huge allocation, at least one).
        let fits = n
            .checked_mul(T::MIN_LEN.max(1))
            .is_some_and(|b| b <= r.remaining());
        if !fits {
            return Err(DecodeError::InvalidLength {
                field,
                value: i64::try_from(n).unwrap_or(i64::MAX),
            });
        }
        // Reuse existing elements (and their capacity); grow or shrink to n.
        self.truncate(n);
        self.resize_with(n, T::zero);
        T::decode_slice(self, r, field, rest)
    }
}

/// Integer types that may size an array (`int8_t`..`int64_t`).
pub trait LenField: Copy {
    fn to_i64(self) -> i64;
    /// Length for sampling; negative values (never produced by `Gen`) become 0.
    fn to_len(self) -> usize {
        usize::try_from(self.to_i64()).unwrap_or(0)
    }
    /// From a small non-negative length (at most `Gen::max_len`, which fits in i8).
    fn from_len(n: usize) -> Self;
}

macro_rules! len_field {
    ($($t:ty),*) => {$(
        impl LenField for $t {
            fn to_i64(self) -> i64 {
                i64::from(self)
            }
            fn from_len(n: usize) -> Self {
                <$t>::try_from(n).unwrap_or(<$t>::MAX)
            }
        }
    )*};
}
len_field!(i8, i16, i32, i64);

/// A decoded length field as an array length; negative lengths are errors.
#[inline]
pub fn decode_dim<L: LenField>(len: L, field: &'static str) -> Result<usize, DecodeError> {
    let v = len.to_i64();
    usize::try_from(v).map_err(|_| DecodeError::InvalidLength { field, value: v })
}

/// Fingerprint, then the body; fails before writing if `buf` is too small.
pub fn encode_message<M: Message + Field>(m: &M, buf: &mut [u8]) -> Result<usize, EncodeError> {
    let needed = m.encoded_len();
    if buf.len() < needed {
        return Err(EncodeError::BufferTooSmall {
            needed,
            available: buf.len(),
        });
    }
    let mut w = Writer::new(buf);
    w.put(&M::FINGERPRINT.to_be_bytes())?;
    m.encode_field(&mut w, M::NAME)?;
    Ok(w.position())
}

/// Checks the fingerprint, decodes the body in place and rejects trailing bytes.
pub fn decode_message_into<M: Message + Field>(m: &mut M, buf: &[u8]) -> Result<(), DecodeError> {
    let mut r = Reader::new(buf);
    let found = u64::from_be_bytes(r.take_array(M::NAME)?);
    if found != M::FINGERPRINT {
        return Err(DecodeError::WrongFingerprint {
            expected: M::FINGERPRINT,
            found,
        });
    }
    m.decode_field_into(&mut r, M::NAME, &[])?;
    match r.remaining() {
        0 => Ok(()),
        count => Err(DecodeError::TrailingBytes { count }),
    }
}

/// Deterministic pseudo-random source for [`Sample`] (xorshift64*), so that property tests
/// and benches can build arbitrary, well-formed messages of any generated type.
#[derive(Debug, Clone)]
pub struct Gen {
    state: u64,
    depth: usize,
    /// Upper bound (inclusive) for variable array lengths and string lengths.
    pub max_len: usize,
}

impl Gen {
    pub fn new(seed: u64, max_len: usize) -> Self {
        // Max 100 keeps every length representable in int8_t.
        Gen {
            state: (seed ^ 0x9e37_79b9_7f4a_7c15) | 1,
            depth: 0,
            max_len: max_len.min(100),
        }
    }

    pub fn next_u64(&mut self) -> u64 {
        self.state ^= self.state >> 12;
        self.state ^= self.state << 25;
        self.state ^= self.state >> 27;
        self.state.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }

    /// A length in `0..=max_len`; 0 below three levels of a recursive type, so that
    /// sampled trees stay finite.
    pub fn length(&mut self) -> usize {
        if self.depth > 3 {
            return 0;
        }
        (self.next_u64() % (self.max_len as u64 + 1)) as usize
    }

    /// Entering and leaving a recursive type (generated code).
    pub fn enter(&mut self) {
        self.depth += 1;
    }

    pub fn leave(&mut self) {
        self.depth = self.depth.saturating_sub(1);
    }

    /// A length for a length member, in its own integer type.
    pub fn length_field<L: LenField>(&mut self) -> L {
        L::from_len(self.length())
    }
}

/// Builds an arbitrary value; `dims` as in [`Field::decode_field_into`].
pub trait Sample: Sized {
    fn sample(g: &mut Gen, dims: &[usize]) -> Self;
}

macro_rules! int_sample {
    ($($t:ty),*) => {$(
        impl Sample for $t {
            fn sample(g: &mut Gen, _dims: &[usize]) -> Self {
                g.next_u64() as $t
            }
        }
    )*};
}
int_sample!(i8, i16, i32, i64, u8);

impl Sample for f64 {
    /// Any bit pattern but NaN (so that `==` holds after a round trip), often a plain number.
    fn sample(g: &mut Gen, _dims: &[usize]) -> Self {
        let bits = g.next_u64();
        let v = if bits & 1 == 0 {
            f64::from_bits(bits)
        } else {
            (bits >> 40) as f64 / 1024.0 - 8192.0
        };
        if v.is_nan() { -0.0 } else { v }
    }
}

impl Sample for f32 {
    fn sample(g: &mut Gen, _dims: &[usize]) -> Self {
        let bits = g.next_u64();
        let v = if bits & 1 == 0 {
            f32::from_bits((bits >> 32) as u32)
        } else {
            (bits >> 48) as f32 / 64.0
        };
        if v.is_nan() { 1.5 } else { v }
    }
}

impl Sample for bool {
    fn sample(g: &mut Gen, _dims: &[usize]) -> Self {
        g.next_u64() & 1 == 1
    }
}

impl Sample for String {
    /// Printable and control ASCII without NUL.
    fn sample(g: &mut Gen, _dims: &[usize]) -> Self {
        let n = g.length();
        (0..n)
            .map(|_| char::from((g.next_u64() % 127) as u8 + 1))
            .collect()
    }
}

impl<T: Sample, const N: usize> Sample for [T; N] {
    fn sample(g: &mut Gen, dims: &[usize]) -> Self {
        std::array::from_fn(|_| T::sample(g, dims))
    }
}

impl<T: Sample> Sample for Vec<T> {
    fn sample(g: &mut Gen, dims: &[usize]) -> Self {
        let (n, rest) = dims.split_first().map_or((0, &[][..]), |(n, r)| (*n, r));
        (0..n).map(|_| T::sample(g, rest)).collect()
    }
}
