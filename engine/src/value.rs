//! An observation as an openpi client sends it: a map of names to numpy
//! arrays, strings, numbers and nested maps, the values msgpack-numpy carries
//! (OPENPI.md §4). A server decodes each message into a [`Value`]; the
//! policy presets ([`crate::policy`]) read their keys from it.
//!
//! Arrays keep what the wire gives — numpy's dtype string (`"|u1"`, `"<f4"`,
//! `">i8"`, `"<U15"`), the shape and the C-order bytes — and are checked only
//! when a key is read, so an error can name the key. A numpy scalar
//! (`__npgeneric__`) may be decoded either as a 0-d [`Array`] or as a plain
//! [`Value::Int`] / [`Value::Float`] / [`Value::Bool`]: both read the same.

use std::collections::BTreeMap;

use crate::error::{EngineError, Result};

/// One decoded msgpack value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    Nil,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// msgpack `bin` that is not an array's data.
    Bytes(Vec<u8>),
    Array(Array),
    List(Vec<Value>),
    Map(BTreeMap<String, Value>),
}

/// A numpy array as msgpack-numpy carries it.
#[derive(Clone, Debug, PartialEq)]
pub struct Array {
    /// numpy's `dtype.str`: byte order (`<`, `>`, `|`, `=`), kind, item size.
    pub dtype: String,
    pub shape: Vec<usize>,
    /// C-order bytes in the dtype's byte order.
    pub data: Vec<u8>,
}

/// The element types d2vla reads (numpy kinds `b`, `u`, `i`, `f`, `U`, `S`).
/// Object, void, complex and datetime arrays are refused when read.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Elem {
    Bool,
    U8,
    I8,
    U16,
    I16,
    U32,
    I32,
    U64,
    I64,
    F16,
    F32,
    F64,
    /// `U<n>`: `n` UTF-32 code units.
    Unicode(usize),
    /// `S<n>`: `n` bytes.
    ByteStr(usize),
}

/// A parsed dtype string.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct DType {
    pub elem: Elem,
    pub big_endian: bool,
}

impl DType {
    /// Parses numpy's `dtype.str`. Errors say what the dtype is when it is
    /// one numpy has but d2vla refuses.
    pub fn parse(s: &str) -> std::result::Result<DType, String> {
        let mut chars = s.chars();
        let (big_endian, rest) = match chars.next() {
            Some('<') | Some('|') | Some('=') => (false, chars.as_str()),
            Some('>') => (true, chars.as_str()),
            _ => (false, s),
        };
        let mut rc = rest.chars();
        let kind = rc.next().ok_or_else(|| format!("empty dtype `{s}`"))?;
        // Refused kinds first: numpy writes some without a size (`|O`).
        match kind {
            'c' => return Err(format!("dtype `{s}` is complex")),
            'O' => return Err(format!("dtype `{s}` is an object array")),
            'V' => return Err(format!("dtype `{s}` is a void (structured) array")),
            'M' | 'm' => return Err(format!("dtype `{s}` is a datetime")),
            _ => {}
        }
        let size: usize = rc
            .as_str()
            .parse()
            .map_err(|_| format!("dtype `{s}` is not a numpy dtype string such as \"<f4\""))?;
        use Elem::*;
        let elem = match (kind, size) {
            ('b', 1) => Bool,
            ('u', 1) => U8,
            ('i', 1) => I8,
            ('u', 2) => U16,
            ('i', 2) => I16,
            ('u', 4) => U32,
            ('i', 4) => I32,
            ('u', 8) => U64,
            ('i', 8) => I64,
            ('f', 2) => F16,
            ('f', 4) => F32,
            ('f', 8) => F64,
            ('U', n) => Unicode(n),
            ('S', n) => ByteStr(n),
            _ => return Err(format!("dtype `{s}` is not supported")),
        };
        Ok(DType { elem, big_endian })
    }

    /// Bytes per element.
    pub fn item_size(&self) -> usize {
        use Elem::*;
        match self.elem {
            Bool | U8 | I8 => 1,
            U16 | I16 | F16 => 2,
            U32 | I32 | F32 => 4,
            U64 | I64 | F64 => 8,
            Unicode(n) => 4 * n,
            ByteStr(n) => n,
        }
    }

    pub fn is_float(&self) -> bool {
        matches!(self.elem, Elem::F16 | Elem::F32 | Elem::F64)
    }
}

impl Array {
    pub fn new(dtype: &str, shape: Vec<usize>, data: Vec<u8>) -> Array {
        Array {
            dtype: dtype.to_string(),
            shape,
            data,
        }
    }

    /// A little-endian `<f4` array.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Array {
        Array::new(
            "<f4",
            shape,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A little-endian `<f8` array.
    pub fn from_f64(shape: Vec<usize>, values: &[f64]) -> Array {
        Array::new(
            "<f8",
            shape,
            values.iter().flat_map(|v| v.to_le_bytes()).collect(),
        )
    }

    /// A `|u1` array.
    pub fn from_u8(shape: Vec<usize>, values: &[u8]) -> Array {
        Array::new("|u1", shape, values.to_vec())
    }

    /// The dtype, checked against the shape and the byte count: `what`
    /// (the key) names the array in the error.
    pub fn checked_dtype(&self, what: &str) -> Result<DType> {
        let dtype = DType::parse(&self.dtype).map_err(|m| input(what, m))?;
        let n = self.len(what)?;
        let want = n.checked_mul(dtype.item_size());
        if want != Some(self.data.len()) {
            return Err(input(
                what,
                format!(
                    "{} bytes of data for shape {:?} of dtype {}",
                    self.data.len(),
                    self.shape,
                    self.dtype
                ),
            ));
        }
        Ok(dtype)
    }

    /// Element count (the product of the shape; 1 for a 0-d array).
    pub fn len(&self, what: &str) -> Result<usize> {
        self.shape
            .iter()
            .try_fold(1usize, |n, &d| n.checked_mul(d))
            .ok_or_else(|| input(what, format!("shape {:?} overflows", self.shape)))
    }

    /// Element `i` as f64, for a checked numeric dtype (bool as 0/1).
    pub(crate) fn elem_f64(&self, dtype: DType, i: usize) -> f64 {
        let size = dtype.item_size();
        let b = &self.data[i * size..(i + 1) * size];
        macro_rules! read {
            ($t:ty, $n:literal) => {{
                let a: [u8; $n] = b.try_into().expect("item size checked");
                if dtype.big_endian {
                    <$t>::from_be_bytes(a)
                } else {
                    <$t>::from_le_bytes(a)
                }
            }};
        }
        use Elem::*;
        match dtype.elem {
            Bool => (b[0] != 0) as u8 as f64,
            U8 => b[0] as f64,
            I8 => b[0] as i8 as f64,
            U16 => read!(u16, 2) as f64,
            I16 => read!(i16, 2) as f64,
            U32 => read!(u32, 4) as f64,
            I32 => read!(i32, 4) as f64,
            U64 => read!(u64, 8) as f64,
            I64 => read!(i64, 8) as f64,
            F16 => half::f16::from_bits(read!(u16, 2)).to_f64(),
            F32 => read!(f32, 4) as f64,
            F64 => read!(f64, 8),
            Unicode(_) | ByteStr(_) => f64::NAN,
        }
    }
}

pub(crate) fn input(what: &str, m: impl std::fmt::Display) -> EngineError {
    EngineError::Input(format!("observation key `{what}`: {m}"))
}

impl Value {
    /// A map from `(key, value)` pairs.
    pub fn map<K: Into<String>>(entries: impl IntoIterator<Item = (K, Value)>) -> Value {
        Value::Map(entries.into_iter().map(|(k, v)| (k.into(), v)).collect())
    }

    pub fn str(s: impl Into<String>) -> Value {
        Value::Str(s.into())
    }

    /// The map's entry `key`, `None` if this is not a map or has no such key.
    pub fn get(&self, key: &str) -> Option<&Value> {
        match self {
            Value::Map(m) => m.get(key),
            _ => None,
        }
    }

    /// The entry `key`, or an error naming it.
    pub fn require(&self, key: &str) -> Result<&Value> {
        self.get(key)
            .ok_or_else(|| EngineError::Input(format!("observation has no key `{key}`")))
    }

    pub fn as_map(&self) -> Option<&BTreeMap<String, Value>> {
        match self {
            Value::Map(m) => Some(m),
            _ => None,
        }
    }

    /// What kind of value this is, for error messages.
    pub fn kind(&self) -> String {
        match self {
            Value::Nil => "nil".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(_) => "an integer".into(),
            Value::Float(_) => "a float".into(),
            Value::Str(_) => "a string".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::Array(a) => format!("an array of dtype {} and shape {:?}", a.dtype, a.shape),
            Value::List(_) => "a list".into(),
            Value::Map(_) => "a map".into(),
        }
    }

    /// A number array (any int or float dtype; scalars and lists of numbers
    /// too) as f64 with its shape. Bools, strings and the refused dtypes
    /// are errors naming `what`.
    pub fn numbers(&self, what: &str) -> Result<(Vec<usize>, Vec<f64>)> {
        match self {
            Value::Int(i) => Ok((vec![], vec![*i as f64])),
            Value::Float(f) => Ok((vec![], vec![*f])),
            Value::List(items) => {
                let v = items
                    .iter()
                    .map(|x| match x {
                        Value::Int(i) => Ok(*i as f64),
                        Value::Float(f) => Ok(*f),
                        other => Err(input(
                            what,
                            format!("a list holding {}, not numbers", other.kind()),
                        )),
                    })
                    .collect::<Result<Vec<f64>>>()?;
                Ok((vec![v.len()], v))
            }
            Value::Array(a) => {
                let dtype = a.checked_dtype(what)?;
                if matches!(dtype.elem, Elem::Bool | Elem::Unicode(_) | Elem::ByteStr(_)) {
                    return Err(input(
                        what,
                        format!("dtype {} is not a number dtype", a.dtype),
                    ));
                }
                let n = a.len(what)?;
                Ok((
                    a.shape.clone(),
                    (0..n).map(|i| a.elem_f64(dtype, i)).collect(),
                ))
            }
            other => Err(input(
                what,
                format!("expected numbers, got {}", other.kind()),
            )),
        }
    }

    /// A text value: a string, UTF-8 bytes, or a 0-d numpy `U`/`S` array
    /// (numpy's `.item()`: trailing NULs dropped).
    pub fn text(&self, what: &str) -> Result<String> {
        let utf8 = |b: Vec<u8>| {
            String::from_utf8(b).map_err(|e| input(what, format!("text is not UTF-8 ({e})")))
        };
        match self {
            Value::Str(s) => Ok(s.clone()),
            Value::Bytes(b) => utf8(b.clone()),
            Value::Array(a) => {
                let dtype = a.checked_dtype(what)?;
                if !a.shape.is_empty() {
                    return Err(input(
                        what,
                        format!("expected one string, got an array of shape {:?}", a.shape),
                    ));
                }
                match dtype.elem {
                    Elem::Unicode(_) => {
                        let mut s = String::new();
                        for c in a.data.chunks_exact(4) {
                            let c: [u8; 4] = c.try_into().expect("chunks of 4");
                            let u = if dtype.big_endian {
                                u32::from_be_bytes(c)
                            } else {
                                u32::from_le_bytes(c)
                            };
                            s.push(char::from_u32(u).ok_or_else(|| {
                                input(what, format!("{u:#x} is not a unicode scalar value"))
                            })?);
                        }
                        Ok(s.trim_end_matches('\0').to_string())
                    }
                    Elem::ByteStr(_) => {
                        let end = a.data.iter().rposition(|&b| b != 0).map_or(0, |i| i + 1);
                        utf8(a.data[..end].to_vec())
                    }
                    _ => Err(input(
                        what,
                        format!("expected a string, got {}", self.kind()),
                    )),
                }
            }
            other => Err(input(
                what,
                format!("expected a string, got {}", other.kind()),
            )),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtypes_parse_as_numpy_writes_them() {
        assert_eq!(
            DType::parse("<f4").unwrap(),
            DType {
                elem: Elem::F32,
                big_endian: false
            }
        );
        assert!(DType::parse(">i8").unwrap().big_endian);
        assert_eq!(DType::parse("|b1").unwrap().elem, Elem::Bool);
        assert_eq!(DType::parse("<U15").unwrap().item_size(), 60);
        for (bad, why) in [
            ("|O", "object"),
            ("<c8", "complex"),
            ("|V8", "void"),
            ("<M8[ns]", "datetime"),
            ("<f16", "not supported"),
            ("", "empty"),
            ("<", "empty"),
            ("<fx", "not a numpy dtype"),
        ] {
            let e = DType::parse(bad).unwrap_err();
            assert!(e.contains(why), "{bad}: {e}");
        }
    }

    #[test]
    fn numbers_read_every_byte_order_and_kind() {
        let be = Value::Array(Array::new(
            ">f8",
            vec![2],
            [1.5f64.to_be_bytes(), (-2.0f64).to_be_bytes()].concat(),
        ));
        assert_eq!(be.numbers("x").unwrap(), (vec![2], vec![1.5, -2.0]));
        let i = Value::Array(Array::new("<i2", vec![1], (-7i16).to_le_bytes().to_vec()));
        assert_eq!(i.numbers("x").unwrap().1, vec![-7.0]);
        let h = Value::Array(Array::new(
            "<f2",
            vec![],
            half::f16::from_f32(0.5).to_le_bytes().to_vec(),
        ));
        assert_eq!(h.numbers("x").unwrap(), (vec![], vec![0.5]));
        let short = Value::Array(Array::new("<f4", vec![3], vec![0; 8]));
        assert!(short.numbers("x").is_err());
        let b = Value::Array(Array::new("|b1", vec![1], vec![1]));
        assert!(b.numbers("x").is_err());
    }

    #[test]
    fn text_reads_numpy_strings() {
        let u: Vec<u8> = "hé\0\0"
            .chars()
            .flat_map(|c| (c as u32).to_le_bytes())
            .collect();
        assert_eq!(
            Value::Array(Array::new("<U4", vec![], u))
                .text("p")
                .unwrap(),
            "hé"
        );
        assert_eq!(
            Value::Array(Array::new("|S3", vec![], b"ab\0".to_vec()))
                .text("p")
                .unwrap(),
            "ab"
        );
        assert!(Value::Bytes(vec![0xff]).text("p").is_err());
        assert!(Value::Int(3).text("p").is_err());
    }
}
