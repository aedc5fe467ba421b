//! A minimal object dictionary: a sorted table of typed entries with access rights and value
//! ranges, answering SDO reads and writes with the CiA 301 abort codes.
//!
//! Built once at start-up (allocates), then only read and written in place: lookups are binary
//! searches and hot objects are reached through a cached [`Slot`].

use crate::cia301::{AbortCode, Address, Expedited};
use thiserror::Error;

/// Data types used by the objects here.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DataType {
    U8,
    U16,
    U32,
    I8,
    I16,
    I32,
}

impl DataType {
    /// Size in bytes.
    pub fn size(self) -> usize {
        match self {
            DataType::U8 | DataType::I8 => 1,
            DataType::U16 | DataType::I16 => 2,
            DataType::U32 | DataType::I32 => 4,
        }
    }

    /// Value range of the type itself.
    pub fn range(self) -> (i64, i64) {
        match self {
            DataType::U8 => (0, u8::MAX as i64),
            DataType::U16 => (0, u16::MAX as i64),
            DataType::U32 => (0, u32::MAX as i64),
            DataType::I8 => (i8::MIN as i64, i8::MAX as i64),
            DataType::I16 => (i16::MIN as i64, i16::MAX as i64),
            DataType::I32 => (i32::MIN as i64, i32::MAX as i64),
        }
    }

    /// Interprets little-endian `bytes` (exactly `size()` of them) as this type.
    pub fn from_le(self, b: &[u8]) -> i64 {
        let mut w = [0u8; 4];
        let n = b.len().min(4);
        w[..n].copy_from_slice(&b[..n]);
        let u = u32::from_le_bytes(w);
        match self {
            DataType::U8 => (u as u8) as i64,
            DataType::U16 => (u as u16) as i64,
            DataType::U32 => u as i64,
            DataType::I8 => (u as u8 as i8) as i64,
            DataType::I16 => (u as u16 as i16) as i64,
            DataType::I32 => (u as i32) as i64,
        }
    }

    /// Little-endian bytes of `v` (low `size()` bytes are meaningful).
    pub fn to_le(self, v: i64) -> [u8; 4] {
        (v as u32).to_le_bytes()
    }
}

/// SDO access right.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Access {
    /// Read-only over SDO; the device itself updates it.
    Ro,
    /// Read-write.
    Rw,
    /// Constant.
    Const,
}

/// One object dictionary entry.
#[derive(Clone, Debug)]
pub struct Entry {
    pub addr: Address,
    pub ty: DataType,
    pub access: Access,
    /// May appear in a PDO mapping.
    pub mappable: bool,
    /// Value restored by NMT reset.
    pub default: i64,
    /// Inclusive bounds for SDO writes (abort 0x06090031 / 0x06090032 outside).
    pub min: i64,
    pub max: i64,
    /// If not empty, the only values an SDO write may store (abort 0x06090030 otherwise).
    pub allowed: &'static [i64],
    value: i64,
}

impl Entry {
    /// An entry spanning its type's whole range.
    pub fn new(index: u16, sub: u8, ty: DataType, access: Access, default: i64) -> Self {
        let (min, max) = ty.range();
        Entry {
            addr: Address { index, sub },
            ty,
            access,
            mappable: false,
            default,
            min,
            max,
            allowed: &[],
            value: default,
        }
    }

    /// Marks the entry PDO-mappable.
    pub fn mappable(mut self) -> Self {
        self.mappable = true;
        self
    }

    /// Restricts SDO writes to `min..=max`.
    pub fn range(mut self, min: i64, max: i64) -> Self {
        self.min = min;
        self.max = max;
        self
    }

    /// Restricts SDO writes to a set of values.
    pub fn allowed(mut self, values: &'static [i64]) -> Self {
        self.allowed = values;
        self
    }
}

/// Position of an entry, for allocation-free access in the cycle.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Slot(usize);

/// Building a dictionary failed.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum OdError {
    #[error("object 0x{index:04X}:{sub} is defined twice")]
    Duplicate { index: u16, sub: u8 },
    #[error("object 0x{index:04X}:{sub} default {value} outside its range {min}..={max}")]
    DefaultOutOfRange {
        index: u16,
        sub: u8,
        value: i64,
        min: i64,
        max: i64,
    },
}

/// The dictionary.
#[derive(Clone, Debug)]
pub struct ObjectDictionary {
    entries: Vec<Entry>,
}

impl ObjectDictionary {
    /// Sorts and checks `entries` (no duplicates, defaults inside the type range).
    pub fn new(mut entries: Vec<Entry>) -> Result<Self, OdError> {
        entries.sort_by_key(|e| (e.addr.index, e.addr.sub));
        for w in entries.windows(2) {
            if w[0].addr == w[1].addr {
                return Err(OdError::Duplicate {
                    index: w[0].addr.index,
                    sub: w[0].addr.sub,
                });
            }
        }
        for e in &entries {
            let (min, max) = e.ty.range();
            if e.default < min || e.default > max {
                return Err(OdError::DefaultOutOfRange {
                    index: e.addr.index,
                    sub: e.addr.sub,
                    value: e.default,
                    min,
                    max,
                });
            }
        }
        Ok(ObjectDictionary { entries })
    }

    /// Finds an entry.
    pub fn slot(&self, index: u16, sub: u8) -> Option<Slot> {
        self.entries
            .binary_search_by_key(&(index, sub), |e| (e.addr.index, e.addr.sub))
            .ok()
            .map(Slot)
    }

    /// Like [`slot`](Self::slot) but tells a missing object from a missing sub-index.
    pub fn lookup(&self, addr: Address) -> Result<Slot, AbortCode> {
        match self.slot(addr.index, addr.sub) {
            Some(s) => Ok(s),
            None if self.entries.iter().any(|e| e.addr.index == addr.index) => {
                Err(AbortCode::NO_SUBINDEX)
            }
            None => Err(AbortCode::NO_OBJECT),
        }
    }

    /// The entry at `slot`.
    pub fn entry(&self, slot: Slot) -> &Entry {
        &self.entries[slot.0]
    }

    /// Current value.
    pub fn get(&self, slot: Slot) -> i64 {
        self.entries[slot.0].value
    }

    /// Device-side write: bypasses access rights, wraps to the entry's type.
    pub fn set(&mut self, slot: Slot, v: i64) {
        let e = &mut self.entries[slot.0];
        e.value = e.ty.from_le(&e.ty.to_le(v)[..e.ty.size()]);
    }

    /// Restores defaults of every object whose index lies in `lo..=hi`.
    pub fn reset_range(&mut self, lo: u16, hi: u16) {
        for e in &mut self.entries {
            if (lo..=hi).contains(&e.addr.index) {
                e.value = e.default;
            }
        }
    }

    /// SDO upload.
    pub fn sdo_read(&self, addr: Address) -> Result<Expedited, AbortCode> {
        let e = self.entry(self.lookup(addr)?);
        Ok(Expedited {
            data: e.ty.to_le(e.value),
            len: Some(e.ty.size() as u8),
        })
    }

    /// Checks an SDO download against access, length and range; does not store it.
    /// Returns the slot and the decoded value.
    pub fn sdo_check_write(
        &self,
        addr: Address,
        data: &Expedited,
    ) -> Result<(Slot, i64), AbortCode> {
        let slot = self.lookup(addr)?;
        let e = self.entry(slot);
        if e.access != Access::Rw {
            return Err(AbortCode::READ_ONLY);
        }
        let bytes = match data.len {
            Some(n) if n as usize != e.ty.size() => return Err(AbortCode::LENGTH),
            Some(_) => data.bytes(),
            // Size not indicated: the object's own size is meant.
            None => &data.data[..e.ty.size()],
        };
        let v = e.ty.from_le(bytes);
        if !e.allowed.is_empty() && !e.allowed.contains(&v) {
            return Err(AbortCode::INVALID_VALUE);
        }
        if v > e.max {
            return Err(AbortCode::TOO_HIGH);
        }
        if v < e.min {
            return Err(AbortCode::TOO_LOW);
        }
        Ok((slot, v))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn od() -> ObjectDictionary {
        ObjectDictionary::new(vec![
            Entry::new(0x6072, 0, DataType::U16, Access::Rw, 1000).range(0, 3000),
            Entry::new(0x6041, 0, DataType::U16, Access::Ro, 0),
            Entry::new(0x6060, 0, DataType::I8, Access::Rw, 0).allowed(&[0, 10]),
            Entry::new(0x1018, 0, DataType::U8, Access::Const, 1),
            Entry::new(0x1018, 1, DataType::U32, Access::Const, 0x1234),
        ])
        .unwrap()
    }

    fn a(index: u16, sub: u8) -> Address {
        Address { index, sub }
    }

    #[test]
    fn abort_codes() {
        let od = od();
        let w = |v, n| Expedited::from_value(v, n);
        assert_eq!(od.sdo_read(a(0x1234, 0)), Err(AbortCode::NO_OBJECT));
        assert_eq!(od.sdo_read(a(0x1018, 7)), Err(AbortCode::NO_SUBINDEX));
        assert_eq!(
            od.sdo_check_write(a(0x6041, 0), &w(1, 2)),
            Err(AbortCode::READ_ONLY)
        );
        assert_eq!(
            od.sdo_check_write(a(0x6072, 0), &w(1, 4)),
            Err(AbortCode::LENGTH)
        );
        assert_eq!(
            od.sdo_check_write(a(0x6072, 0), &w(3001, 2)),
            Err(AbortCode::TOO_HIGH)
        );
        assert_eq!(
            od.sdo_check_write(a(0x6060, 0), &w(3, 1)),
            Err(AbortCode::INVALID_VALUE)
        );
        let (slot, v) = od.sdo_check_write(a(0x6060, 0), &w(10, 1)).unwrap();
        assert_eq!((od.entry(slot).addr, v), (a(0x6060, 0), 10));
        // Signed decoding of a 1-byte write: 0xF6 is -10, which is not allowed.
        assert_eq!(
            od.sdo_check_write(a(0x6060, 0), &w(0xF6, 1)),
            Err(AbortCode::INVALID_VALUE)
        );
        assert_eq!(od.sdo_read(a(0x1018, 1)).unwrap().value(), 0x1234);
    }

    #[test]
    fn duplicate_and_default_checks() {
        let dup = ObjectDictionary::new(vec![
            Entry::new(1, 0, DataType::U8, Access::Rw, 0),
            Entry::new(1, 0, DataType::U8, Access::Rw, 0),
        ]);
        assert_eq!(dup.unwrap_err(), OdError::Duplicate { index: 1, sub: 0 });
        let bad = ObjectDictionary::new(vec![Entry::new(1, 0, DataType::U8, Access::Rw, 300)]);
        assert!(matches!(
            bad,
            Err(OdError::DefaultOutOfRange { value: 300, .. })
        ));
    }

    #[test]
    fn set_wraps_to_type_and_reset_restores() {
        let mut od = od();
        let s = od.slot(0x6072, 0).unwrap();
        od.set(s, 70000);
        assert_eq!(od.get(s), 70000 - 65536);
        od.reset_range(0x6000, 0x6FFF);
        assert_eq!(od.get(s), 1000);
    }
}
