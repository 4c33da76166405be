//! numpy arrays as pickles carry them: a dtype (kind, item size, byte order) and the raw element
//! bytes, plus a shape. Only plain (non-structured, non-object) dtypes are accepted: booleans,
//! signed and unsigned integers, IEEE floats, and fixed-width `U` (UTF-32) and `S` (bytes)
//! strings, which is everything the driving-log pickles hold.

use std::fmt;

/// What an element is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DtypeKind {
    /// `b1`.
    Bool,
    /// `i1` … `i8`.
    Int,
    /// `u1` … `u8`.
    UInt,
    /// `f4`, `f8`.
    Float,
    /// `U<n>`: n UTF-32 code units, zero-padded.
    Unicode,
    /// `S<n>`: n bytes, zero-padded.
    Bytes,
}

/// A numpy dtype.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Dtype {
    /// Element kind.
    pub kind: DtypeKind,
    /// Bytes per element (a `U<n>` element has 4n).
    pub itemsize: usize,
    /// Whether multi-byte elements are stored big-endian (`>`).
    pub big_endian: bool,
}

impl Dtype {
    /// 64-bit little-endian float (`<f8`).
    pub const F64: Dtype = Dtype { kind: DtypeKind::Float, itemsize: 8, big_endian: false };
    /// 32-bit little-endian float (`<f4`), NAVSIM's trajectory poses.
    pub const F32: Dtype = Dtype { kind: DtypeKind::Float, itemsize: 4, big_endian: false };
    /// 64-bit little-endian signed integer (`<i8`).
    pub const I64: Dtype = Dtype { kind: DtypeKind::Int, itemsize: 8, big_endian: false };

    /// Parses the type code numpy pickles as the dtype constructor's first argument (`f8`, `i4`,
    /// `u1`, `b1`, `U12`, `S5`); the byte order comes later with the dtype's state.
    pub fn from_code(code: &str) -> Result<Dtype, String> {
        let code = code.trim_start_matches(['<', '>', '|', '=']);
        let split = code.find(|c: char| c.is_ascii_digit()).unwrap_or(code.len());
        let (letters, digits) = code.split_at(split);
        let n: usize = if digits.is_empty() { 0 } else { digits.parse().map_err(|_| format!("dtype `{code}` has a bad size"))? };
        let (kind, itemsize) = match (letters, n) {
            ("b", 1) | ("?", 0) => (DtypeKind::Bool, 1),
            ("i", 1 | 2 | 4 | 8) => (DtypeKind::Int, n),
            ("u", 1 | 2 | 4 | 8) => (DtypeKind::UInt, n),
            ("f", 4 | 8) => (DtypeKind::Float, n),
            ("U", _) => (DtypeKind::Unicode, 4 * n),
            ("S", _) => (DtypeKind::Bytes, n),
            _ => {
                return Err(format!(
                    "numpy dtype `{code}` is not supported (expected bool, int, uint, float32/64, U or S strings)"
                ))
            }
        };
        Ok(Dtype { kind, itemsize, big_endian: false })
    }

    /// The type code numpy writes for this dtype (`f8`, `U12`, …), without byte order.
    pub fn code(&self) -> String {
        match self.kind {
            DtypeKind::Bool => "b1".into(),
            DtypeKind::Int => format!("i{}", self.itemsize),
            DtypeKind::UInt => format!("u{}", self.itemsize),
            DtypeKind::Float => format!("f{}", self.itemsize),
            DtypeKind::Unicode => format!("U{}", self.itemsize / 4),
            DtypeKind::Bytes => format!("S{}", self.itemsize),
        }
    }

    /// Whether the byte order matters (numpy writes `|` for the others).
    pub fn has_byte_order(&self) -> bool {
        match self.kind {
            DtypeKind::Bool | DtypeKind::Bytes => false,
            DtypeKind::Unicode => true,
            _ => self.itemsize > 1,
        }
    }

    fn is_string(&self) -> bool {
        matches!(self.kind, DtypeKind::Unicode | DtypeKind::Bytes)
    }
}

impl fmt::Display for Dtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let order = if !self.has_byte_order() {
            "|"
        } else if self.big_endian {
            ">"
        } else {
            "<"
        };
        write!(f, "{order}{}", self.code())
    }
}

/// An n-dimensional array with its elements in C (row-major) order.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Element type.
    pub dtype: Dtype,
    /// Shape (empty for a 0-d array).
    pub shape: Vec<usize>,
    data: Vec<u8>,
}

impl NdArray {
    /// Builds an array from raw element bytes laid out in C order, or in Fortran order when
    /// `fortran_order` (then reordered to C order).
    pub fn from_raw(dtype: Dtype, shape: Vec<usize>, data: Vec<u8>, fortran_order: bool) -> Result<NdArray, String> {
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or("array shape overflows")?;
        let want = count.checked_mul(dtype.itemsize).ok_or("array size overflows")?;
        if data.len() != want {
            return Err(format!("array of shape {shape:?} and dtype {dtype} needs {want} bytes, the pickle gives {}", data.len()));
        }
        let data = if fortran_order && shape.len() > 1 { fortran_to_c(&shape, dtype.itemsize, &data) } else { data };
        Ok(NdArray { dtype, shape, data })
    }

    /// A little-endian float64 array.
    pub fn from_f64(shape: Vec<usize>, values: &[f64]) -> Result<NdArray, String> {
        Self::from_raw(Dtype::F64, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect(), false)
    }

    /// A little-endian float32 array.
    pub fn from_f32(shape: Vec<usize>, values: &[f32]) -> Result<NdArray, String> {
        Self::from_raw(Dtype::F32, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect(), false)
    }

    /// A little-endian int64 array.
    pub fn from_i64(shape: Vec<usize>, values: &[i64]) -> Result<NdArray, String> {
        Self::from_raw(Dtype::I64, shape, values.iter().flat_map(|v| v.to_le_bytes()).collect(), false)
    }

    /// A 1-d `U<n>` array (n = the longest string, at least 1), as `numpy.array(list_of_str)`.
    pub fn from_strings(values: &[&str]) -> NdArray {
        let width = values.iter().map(|s| s.chars().count()).max().unwrap_or(0).max(1);
        let mut data = Vec::with_capacity(values.len() * width * 4);
        for s in values {
            let n = s.chars().count();
            data.extend(s.chars().flat_map(|c| (c as u32).to_le_bytes()));
            data.extend(std::iter::repeat_n(0u8, (width - n) * 4));
        }
        NdArray { dtype: Dtype { kind: DtypeKind::Unicode, itemsize: 4 * width, big_endian: false }, shape: vec![values.len()], data }
    }

    /// Number of elements.
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    /// Whether the array has no elements.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The element bytes in C order, in the dtype's byte order.
    pub fn raw(&self) -> &[u8] {
        &self.data
    }

    fn item(&self, i: usize) -> &[u8] {
        &self.data[i * self.dtype.itemsize..(i + 1) * self.dtype.itemsize]
    }

    fn word(&self, i: usize) -> [u8; 8] {
        let b = self.item(i);
        let mut w = [0u8; 8];
        if self.dtype.big_endian {
            w[8 - b.len()..].copy_from_slice(b);
        } else {
            w[..b.len()].copy_from_slice(b);
        }
        w
    }

    fn int_at(&self, i: usize) -> i128 {
        let n = self.dtype.itemsize;
        let w = self.word(i);
        let u = if self.dtype.big_endian { u64::from_be_bytes(w) } else { u64::from_le_bytes(w) };
        match self.dtype.kind {
            DtypeKind::Int => {
                let shift = 64 - 8 * n as u32;
                (((u << shift) as i64) >> shift) as i128
            }
            _ => u as i128,
        }
    }

    fn float_at(&self, i: usize) -> f64 {
        let w = self.word(i);
        let be = self.dtype.big_endian;
        match self.dtype.itemsize {
            4 => {
                let b = if be { [w[4], w[5], w[6], w[7]] } else { [w[0], w[1], w[2], w[3]] };
                (if be { f32::from_be_bytes(b) } else { f32::from_le_bytes(b) }) as f64
            }
            _ => {
                if be {
                    f64::from_be_bytes(w)
                } else {
                    f64::from_le_bytes(w)
                }
            }
        }
    }

    /// Every element as f64 in C order (booleans as 0/1; strings are an error, except in an
    /// empty array).
    pub fn to_f64(&self) -> Result<Vec<f64>, String> {
        if self.dtype.is_string() && !self.is_empty() {
            return Err(format!("a {} array holds strings, not numbers", self.dtype));
        }
        Ok((0..self.len())
            .map(|i| match self.dtype.kind {
                DtypeKind::Float => self.float_at(i),
                _ => self.int_at(i) as f64,
            })
            .collect())
    }

    /// Every element as i64 in C order (floats must be whole numbers).
    pub fn to_i64(&self) -> Result<Vec<i64>, String> {
        (0..self.len())
            .map(|i| match self.dtype.kind {
                DtypeKind::Float => {
                    let v = self.float_at(i);
                    if v.fract() == 0.0 && v.abs() < 9.2e18 {
                        Ok(v as i64)
                    } else {
                        Err(format!("element {i} = {v} is not an integer"))
                    }
                }
                DtypeKind::Unicode | DtypeKind::Bytes => Err(format!("a {} array holds strings, not numbers", self.dtype)),
                _ => i64::try_from(self.int_at(i)).map_err(|_| format!("element {i} does not fit in an i64")),
            })
            .collect()
    }

    /// Every element of a `U` or `S` array as a string (trailing zero padding removed). An
    /// empty array of any dtype is an empty list: `numpy.array([])` is float64.
    pub fn to_strings(&self) -> Result<Vec<String>, String> {
        (0..self.len()).map(|i| self.string_at(i)).collect()
    }

    fn string_at(&self, i: usize) -> Result<String, String> {
        let b = self.item(i);
        match self.dtype.kind {
            DtypeKind::Unicode => {
                let mut s = String::new();
                for cu in b.chunks_exact(4) {
                    let arr = [cu[0], cu[1], cu[2], cu[3]];
                    let code = if self.dtype.big_endian { u32::from_be_bytes(arr) } else { u32::from_le_bytes(arr) };
                    if code == 0 {
                        break;
                    }
                    s.push(char::from_u32(code).ok_or_else(|| format!("element {i} holds the invalid code point {code:#x}"))?);
                }
                Ok(s)
            }
            DtypeKind::Bytes => {
                let end = b.iter().rposition(|&c| c != 0).map_or(0, |p| p + 1);
                String::from_utf8(b[..end].to_vec()).map_err(|_| format!("element {i} is not UTF-8"))
            }
            _ => Err(format!("a {} array holds numbers, not strings", self.dtype)),
        }
    }

    /// Element `i` (C order) as a plain value: bool, int, float or str.
    pub fn element(&self, i: usize) -> Result<super::Value, String> {
        use super::Value;
        Ok(match self.dtype.kind {
            DtypeKind::Bool => Value::Bool(self.int_at(i) != 0),
            DtypeKind::Int | DtypeKind::UInt => {
                Value::Int(i64::try_from(self.int_at(i)).map_err(|_| "a uint64 value does not fit in an i64".to_string())?)
            }
            DtypeKind::Float => Value::Float(self.float_at(i)),
            DtypeKind::Unicode | DtypeKind::Bytes => Value::Str(self.string_at(i)?),
        })
    }
}

/// Reorders Fortran-order element bytes to C order.
fn fortran_to_c(shape: &[usize], itemsize: usize, data: &[u8]) -> Vec<u8> {
    let count: usize = shape.iter().product();
    let mut out = vec![0u8; data.len()];
    let mut idx = vec![0usize; shape.len()];
    for c in 0..count {
        // Fortran offset of the C-order multi-index `idx`.
        let mut f = 0;
        for d in (0..shape.len()).rev() {
            f = f * shape[d] + idx[d];
        }
        out[c * itemsize..(c + 1) * itemsize].copy_from_slice(&data[f * itemsize..(f + 1) * itemsize]);
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_round_trip_and_bad_codes_are_named() {
        for code in ["b1", "i1", "i2", "i4", "i8", "u1", "u8", "f4", "f8", "U7", "S3"] {
            assert_eq!(Dtype::from_code(code).unwrap().code(), code);
        }
        assert_eq!(Dtype::from_code("U7").unwrap().itemsize, 28);
        for bad in ["O8", "c16", "M8", "f2", "V16"] {
            assert!(Dtype::from_code(bad).unwrap_err().contains(bad), "{bad}");
        }
    }

    #[test]
    fn fortran_order_is_reordered() {
        // [[0, 1, 2], [3, 4, 5]] stored column by column.
        let f: Vec<u8> = [0u8, 3, 1, 4, 2, 5].to_vec();
        let dt = Dtype::from_code("u1").unwrap();
        let a = NdArray::from_raw(dt, vec![2, 3], f, true).unwrap();
        assert_eq!(a.to_i64().unwrap(), vec![0, 1, 2, 3, 4, 5]);
    }

    #[test]
    fn big_endian_and_narrow_ints_decode() {
        let dt = Dtype { kind: DtypeKind::Int, itemsize: 2, big_endian: true };
        let a = NdArray::from_raw(dt, vec![2], vec![0xff, 0xfe, 0x01, 0x00], false).unwrap();
        assert_eq!(a.to_i64().unwrap(), vec![-2, 256]);
        let dt = Dtype { kind: DtypeKind::Float, itemsize: 4, big_endian: true };
        let a = NdArray::from_raw(dt, vec![1], 1.5f32.to_be_bytes().to_vec(), false).unwrap();
        assert_eq!(a.to_f64().unwrap(), vec![1.5]);
    }

    #[test]
    fn strings_pad_and_unpad() {
        let a = NdArray::from_strings(&["car", "pedestrian", ""]);
        assert_eq!(a.dtype.code(), "U10");
        assert_eq!(a.to_strings().unwrap(), vec!["car", "pedestrian", ""]);
        assert!(a.to_f64().is_err());
        // `numpy.array([])` (no names) is float64: still an empty list of strings.
        assert_eq!(NdArray::from_f64(vec![0], &[]).unwrap().to_strings().unwrap(), Vec::<String>::new());
    }

    #[test]
    fn wrong_byte_count_is_an_error() {
        let e = NdArray::from_raw(Dtype::F64, vec![2, 2], vec![0; 31], false).unwrap_err();
        assert!(e.contains("needs 32 bytes"), "{e}");
    }
}
