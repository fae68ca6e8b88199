//! A minimal protobuf wire-format reader and writer: just enough to read the initializers
//! of an ONNX file and to write the backbone's ONNX graph. No code generation, no schema:
//! the ONNX field numbers live in [`crate::onnx`].

use crate::error::ModelError;

/// Wire type of a protobuf field.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum WireType {
    Varint,
    Len,
    Fixed32,
}

/// One field read from a message: its number and its payload.
#[derive(Debug, Clone, Copy)]
pub(crate) enum Field<'a> {
    Varint(u32, u64),
    /// A 64-bit fixed field (its value is not needed by skylane, so not kept).
    Fixed64(u32),
    Len(u32, &'a [u8]),
    Fixed32(u32, u32),
}

impl Field<'_> {
    /// The field number.
    pub(crate) fn number(&self) -> u32 {
        match *self {
            Field::Varint(n, _) | Field::Fixed64(n) | Field::Len(n, _) | Field::Fixed32(n, _) => n,
        }
    }
}

/// Iterates over the fields of one message body.
pub(crate) struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    /// A reader over `buf`; `what` names the message in errors.
    pub(crate) fn new(buf: &'a [u8], what: &'static str) -> Self {
        Reader { buf, pos: 0, what }
    }

    fn truncated(&self) -> ModelError {
        ModelError::Onnx(format!(
            "{}: truncated protobuf at byte {} of {}",
            self.what,
            self.pos,
            self.buf.len()
        ))
    }

    fn varint(&mut self) -> Result<u64, ModelError> {
        let mut v: u64 = 0;
        for shift in (0..64).step_by(7) {
            let b = *self.buf.get(self.pos).ok_or_else(|| self.truncated())?;
            self.pos += 1;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(ModelError::Onnx(format!(
            "{}: varint longer than 10 bytes",
            self.what
        )))
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], ModelError> {
        let end = self.pos.checked_add(n).ok_or_else(|| self.truncated())?;
        if end > self.buf.len() {
            return Err(self.truncated());
        }
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    /// The next field, or `None` at the end of the message.
    pub(crate) fn next_field(&mut self) -> Result<Option<Field<'a>>, ModelError> {
        if self.pos >= self.buf.len() {
            return Ok(None);
        }
        let key = self.varint()?;
        let number = u32::try_from(key >> 3)
            .map_err(|_| ModelError::Onnx(format!("{}: field number too large", self.what)))?;
        let f = match key & 7 {
            0 => Field::Varint(number, self.varint()?),
            1 => {
                self.take(8)?;
                Field::Fixed64(number)
            }
            2 => {
                let n = usize::try_from(self.varint()?).map_err(|_| self.truncated())?;
                Field::Len(number, self.take(n)?)
            }
            5 => {
                let b = self.take(4)?;
                let mut a = [0u8; 4];
                a.copy_from_slice(b);
                Field::Fixed32(number, u32::from_le_bytes(a))
            }
            t => {
                return Err(ModelError::Onnx(format!(
                    "{}: unsupported protobuf wire type {t}",
                    self.what
                )))
            }
        };
        Ok(Some(f))
    }
}

/// Decodes a packed repeated varint field body.
pub(crate) fn packed_varints(buf: &[u8], what: &'static str) -> Result<Vec<u64>, ModelError> {
    let mut r = Reader::new(buf, what);
    let mut out = Vec::new();
    while r.pos < buf.len() {
        out.push(r.varint()?);
    }
    Ok(out)
}

/// Builds one message body.
#[derive(Debug, Default, Clone)]
pub(crate) struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    /// An empty message.
    pub(crate) fn new() -> Self {
        Writer::default()
    }

    fn raw_varint(&mut self, mut v: u64) {
        loop {
            let b = (v & 0x7f) as u8;
            v >>= 7;
            if v == 0 {
                self.buf.push(b);
                return;
            }
            self.buf.push(b | 0x80);
        }
    }

    fn key(&mut self, number: u32, wt: WireType) {
        let t = match wt {
            WireType::Varint => 0,
            WireType::Len => 2,
            WireType::Fixed32 => 5,
        };
        self.raw_varint((u64::from(number) << 3) | t);
    }

    /// A varint field (int32, int64, enum; negative values as 10-byte two's complement).
    pub(crate) fn varint(&mut self, number: u32, v: i64) -> &mut Self {
        self.key(number, WireType::Varint);
        self.raw_varint(v as u64);
        self
    }

    /// A float field.
    pub(crate) fn float(&mut self, number: u32, v: f32) -> &mut Self {
        self.key(number, WireType::Fixed32);
        self.buf.extend_from_slice(&v.to_le_bytes());
        self
    }

    /// A bytes / string / sub-message field.
    pub(crate) fn bytes(&mut self, number: u32, v: &[u8]) -> &mut Self {
        self.key(number, WireType::Len);
        self.raw_varint(v.len() as u64);
        self.buf.extend_from_slice(v);
        self
    }

    /// A string field.
    pub(crate) fn string(&mut self, number: u32, v: &str) -> &mut Self {
        self.bytes(number, v.as_bytes())
    }

    /// A sub-message field.
    pub(crate) fn message(&mut self, number: u32, m: &Writer) -> &mut Self {
        self.bytes(number, &m.buf)
    }

    /// A packed repeated int64 field.
    pub(crate) fn packed_i64(&mut self, number: u32, vs: &[i64]) -> &mut Self {
        let mut inner = Writer::new();
        for &v in vs {
            inner.raw_varint(v as u64);
        }
        self.bytes(number, &inner.buf)
    }

    /// The encoded body.
    pub(crate) fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_fields() {
        let mut w = Writer::new();
        w.varint(1, 300)
            .float(2, 1.5)
            .string(3, "abc")
            .varint(4, -1);
        w.packed_i64(5, &[1, 2, 300]);
        let buf = w.finish();
        let mut r = Reader::new(&buf, "test");
        let mut seen = Vec::new();
        while let Some(f) = r.next_field().expect("field") {
            seen.push(f);
        }
        assert!(matches!(seen[0], Field::Varint(1, 300)));
        assert!(matches!(seen[1], Field::Fixed32(2, b) if f32::from_bits(b) == 1.5));
        assert!(matches!(seen[2], Field::Len(3, b"abc")));
        assert!(matches!(seen[3], Field::Varint(4, v) if v as i64 == -1));
        match seen[4] {
            Field::Len(5, b) => assert_eq!(packed_varints(b, "t").expect("p"), vec![1, 2, 300]),
            _ => panic!("field 5"),
        }
    }

    #[test]
    fn truncated_is_an_error() {
        let mut w = Writer::new();
        w.string(3, "abcdef");
        let buf = w.finish();
        let mut r = Reader::new(&buf[..4], "test");
        let e = r.next_field().expect_err("truncated");
        assert!(e.to_string().contains("truncated"), "{e}");
    }
}
