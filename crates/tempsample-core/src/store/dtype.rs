//! Element types of stored features and their safetensors spellings.

use std::fmt;

/// Element type of a feature. Values are stored little-endian, as safetensors requires.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum DType {
    Bool,
    U8,
    U16,
    U32,
    U64,
    I8,
    I16,
    I32,
    I64,
    F16,
    F32,
    F64,
}

impl DType {
    /// Every supported type, in the order error messages list them.
    pub const ALL: [DType; 12] = [
        DType::F16,
        DType::F32,
        DType::F64,
        DType::I8,
        DType::I16,
        DType::I32,
        DType::I64,
        DType::U8,
        DType::U16,
        DType::U32,
        DType::U64,
        DType::Bool,
    ];

    /// Parses the LeRobot / numpy name (`"float32"`, `"uint8"`, `"bool"`).
    pub fn from_name(name: &str) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.name() == name)
    }

    /// Parses the safetensors code (`"F32"`, `"U8"`, `"BOOL"`).
    pub fn from_safetensors(code: &str) -> Option<DType> {
        DType::ALL
            .into_iter()
            .find(|d| d.safetensors_code() == code)
    }

    /// The numpy / LeRobot name.
    pub fn name(self) -> &'static str {
        match self {
            DType::Bool => "bool",
            DType::U8 => "uint8",
            DType::U16 => "uint16",
            DType::U32 => "uint32",
            DType::U64 => "uint64",
            DType::I8 => "int8",
            DType::I16 => "int16",
            DType::I32 => "int32",
            DType::I64 => "int64",
            DType::F16 => "float16",
            DType::F32 => "float32",
            DType::F64 => "float64",
        }
    }

    /// The dtype code written into safetensors headers.
    pub fn safetensors_code(self) -> &'static str {
        match self {
            DType::Bool => "BOOL",
            DType::U8 => "U8",
            DType::U16 => "U16",
            DType::U32 => "U32",
            DType::U64 => "U64",
            DType::I8 => "I8",
            DType::I16 => "I16",
            DType::I32 => "I32",
            DType::I64 => "I64",
            DType::F16 => "F16",
            DType::F32 => "F32",
            DType::F64 => "F64",
        }
    }

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::Bool | DType::U8 | DType::I8 => 1,
            DType::U16 | DType::I16 | DType::F16 => 2,
            DType::U32 | DType::I32 | DType::F32 => 4,
            DType::U64 | DType::I64 | DType::F64 => 8,
        }
    }

    pub fn is_float(self) -> bool {
        matches!(self, DType::F16 | DType::F32 | DType::F64)
    }

    /// Comma-separated list of the accepted names, for error messages.
    pub fn all_names() -> String {
        DType::ALL.map(|d| d.name()).join(", ")
    }

    /// Position of the first element that is NaN or infinite, if any.
    ///
    /// Works on the raw little-endian bytes so the writer never has to reinterpret (and align)
    /// the caller's buffer: a value is non-finite exactly when all exponent bits are set.
    pub fn first_non_finite(self, bytes: &[u8]) -> Option<(usize, f64)> {
        match self {
            DType::F16 => bytes.chunks_exact(2).position(|c| {
                let bits = u16::from_le_bytes([c[0], c[1]]);
                bits & 0x7c00 == 0x7c00
            }),
            DType::F32 => bytes.chunks_exact(4).position(|c| {
                let bits = u32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                bits & 0x7f80_0000 == 0x7f80_0000
            }),
            DType::F64 => bytes.chunks_exact(8).position(|c| {
                let bits = u64::from_le_bytes(c.try_into().expect("chunk of 8"));
                bits & 0x7ff0_0000_0000_0000 == 0x7ff0_0000_0000_0000
            }),
            _ => None,
        }
        .map(|i| (i, self.decode_float(bytes, i)))
    }

    fn decode_float(self, bytes: &[u8], i: usize) -> f64 {
        let s = self.size();
        let c = &bytes[i * s..(i + 1) * s];
        match self {
            DType::F16 => {
                let bits = u16::from_le_bytes([c[0], c[1]]);
                let negative = bits & 0x8000 != 0;
                let value = if bits & 0x03ff != 0 {
                    f64::NAN
                } else {
                    f64::INFINITY
                };
                if negative {
                    -value
                } else {
                    value
                }
            }
            DType::F32 => f64::from(f32::from_le_bytes([c[0], c[1], c[2], c[3]])),
            DType::F64 => f64::from_le_bytes(c.try_into().expect("chunk of 8")),
            _ => 0.0,
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::from_name(d.name()), Some(d));
            assert_eq!(DType::from_safetensors(d.safetensors_code()), Some(d));
        }
        assert_eq!(DType::from_name("float"), None);
        assert_eq!(DType::from_safetensors("f32"), None);
    }

    #[test]
    fn non_finite_detection() {
        let v: Vec<u8> = [1.0f32, 2.0, f32::INFINITY]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert_eq!(DType::F32.first_non_finite(&v), Some((2, f64::INFINITY)));
        let v: Vec<u8> = [1.0f64, f64::NAN]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        let (i, x) = DType::F64.first_non_finite(&v).unwrap();
        assert_eq!(i, 1);
        assert!(x.is_nan());
        // f16: 1.0 = 0x3c00, -inf = 0xfc00, nan = 0x7e00
        let v: Vec<u8> = [0x3c00u16, 0xfc00, 0x7e00]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert_eq!(
            DType::F16.first_non_finite(&v),
            Some((1, f64::NEG_INFINITY))
        );
        assert_eq!(DType::F16.first_non_finite(&v[..2]), None);
        assert_eq!(DType::I32.first_non_finite(&[0xff; 8]), None);
    }
}
