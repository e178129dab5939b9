//! Tensor element types and shapes with symbolic dimensions (`(201, B, 256)`).

use std::fmt;

use serde::de::{self, Visitor};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// Element type of a tensor. The wire code (`code()`) is part of the shared-memory format.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    F64,
    F16,
    I64,
    I32,
    I8,
    U8,
    Bool,
}

impl DType {
    pub const ALL: [DType; 8] =
        [DType::F32, DType::F64, DType::F16, DType::I64, DType::I32, DType::I8, DType::U8, DType::Bool];

    /// Bytes per element.
    pub fn size(self) -> usize {
        match self {
            DType::F64 | DType::I64 => 8,
            DType::F32 | DType::I32 => 4,
            DType::F16 => 2,
            DType::I8 | DType::U8 | DType::Bool => 1,
        }
    }

    /// The code written into the wire header.
    pub fn code(self) -> u32 {
        match self {
            DType::F32 => 1,
            DType::F64 => 2,
            DType::F16 => 3,
            DType::I64 => 4,
            DType::I32 => 5,
            DType::I8 => 6,
            DType::U8 => 7,
            DType::Bool => 8,
        }
    }

    pub fn from_code(code: u32) -> Option<DType> {
        DType::ALL.into_iter().find(|d| d.code() == code)
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::F16 => "f16",
            DType::I64 => "i64",
            DType::I32 => "i32",
            DType::I8 => "i8",
            DType::U8 => "u8",
            DType::Bool => "bool",
        }
    }
}

impl fmt::Display for DType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// One dimension: a fixed size, or a symbol (`B`) bound per call.
#[derive(Clone, Debug, PartialEq, Eq, Hash)]
pub enum Dim {
    Fixed(u64),
    Symbol(String),
}

impl fmt::Display for Dim {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Dim::Fixed(n) => write!(f, "{n}"),
            Dim::Symbol(s) => f.write_str(s),
        }
    }
}

impl Serialize for Dim {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Dim::Fixed(n) => s.serialize_u64(*n),
            Dim::Symbol(name) => s.serialize_str(name),
        }
    }
}

impl<'de> Deserialize<'de> for Dim {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Dim, D::Error> {
        struct DimVisitor;
        impl Visitor<'_> for DimVisitor {
            type Value = Dim;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a dimension: a positive integer or a symbolic name such as \"B\"")
            }
            fn visit_u64<E: de::Error>(self, v: u64) -> Result<Dim, E> {
                if v == 0 {
                    return Err(E::custom("a dimension must be ≥ 1 (got 0)"));
                }
                Ok(Dim::Fixed(v))
            }
            fn visit_i64<E: de::Error>(self, v: i64) -> Result<Dim, E> {
                if v < 1 {
                    return Err(E::custom(format!("a dimension must be ≥ 1 or a symbolic name (got {v})")));
                }
                Ok(Dim::Fixed(v as u64))
            }
            fn visit_str<E: de::Error>(self, v: &str) -> Result<Dim, E> {
                let ok = v.chars().next().is_some_and(|c| c.is_alphabetic() || c == '_')
                    && v.chars().all(|c| c.is_alphanumeric() || c == '_');
                if !ok {
                    return Err(E::custom(format!("symbolic dimension `{v}` must be an identifier such as \"B\"")));
                }
                Ok(Dim::Symbol(v.to_string()))
            }
        }
        d.deserialize_any(DimVisitor)
    }
}

/// A tensor shape; symbolic dimensions match any size, the same symbol the same size in a call.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Eq, Hash, Default)]
#[serde(transparent)]
pub struct Shape(pub Vec<Dim>);

impl fmt::Display for Shape {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("(")?;
        for (i, d) in self.0.iter().enumerate() {
            if i > 0 {
                f.write_str(", ")?;
            }
            write!(f, "{d}")?;
        }
        f.write_str(")")
    }
}

impl Shape {
    pub fn fixed(dims: &[u64]) -> Shape {
        Shape(dims.iter().map(|&d| Dim::Fixed(d)).collect())
    }

    pub fn rank(&self) -> usize {
        self.0.len()
    }

    /// Whether two declared shapes can describe the same tensor: equal rank, and every pair
    /// of fixed dimensions equal (a symbol on either side matches anything).
    pub fn compatible(&self, other: &Shape) -> bool {
        self.rank() == other.rank()
            && self.0.iter().zip(&other.0).all(|pair| match pair {
                (Dim::Fixed(a), Dim::Fixed(b)) => a == b,
                _ => true,
            })
    }

    /// Check concrete dims against this shape; symbols must bind consistently within the
    /// shape. Returns a human sentence on mismatch.
    pub fn accepts(&self, dims: &[u64]) -> Result<(), String> {
        if dims.len() != self.rank() {
            return Err(format!("rank {} given, rank {} expected {}", dims.len(), self.rank(), self));
        }
        // Bindings in a fixed array (a shape has at most a handful of dimensions): checking a
        // tensor on a call path allocates nothing.
        let mut bound: [(&str, u64); crate::wire::MAX_RANK] = [("", 0); crate::wire::MAX_RANK];
        let mut bound_len = 0;
        for (i, (d, &n)) in self.0.iter().zip(dims).enumerate() {
            match d {
                Dim::Fixed(m) if *m != n => {
                    return Err(format!("dimension {i} is {n}, expected {m}"));
                }
                Dim::Symbol(s) => match bound[..bound_len].iter().find(|(name, _)| name == s) {
                    Some((_, prev)) if *prev != n => {
                        return Err(format!("dimension {i} is {n} but `{s}` was already bound to {prev}"));
                    }
                    Some(_) => {}
                    None if bound_len < bound.len() => {
                        bound[bound_len] = (s, n);
                        bound_len += 1;
                    }
                    // More symbols than the wire carries dimensions: unchecked beyond (the
                    // wire's rank limit rejects such a tensor anyway).
                    None => {}
                },
                _ => {}
            }
        }
        Ok(())
    }

    /// Element count with every symbol taken as `symbol_size` (e.g. batch 1).
    pub fn elements_with(&self, symbol_size: u64) -> u64 {
        self.0
            .iter()
            .map(|d| match d {
                Dim::Fixed(n) => *n,
                Dim::Symbol(_) => symbol_size,
            })
            .product()
    }
}

/// A tensor a tool reads or writes: its name in the ONNX model and the cache field it binds to.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct TensorSpec {
    /// Name of the tensor in the ONNX model.
    pub name: String,
    /// The memory-bank cache field (blueprint name) this tensor reads or writes.
    pub field: String,
    pub dtype: DType,
    pub shape: Shape,
}

/// A tensor as a model file (or a loaded ONNX Runtime session) declares it; used to check a
/// profile against the model it names.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelTensor {
    pub name: String,
    /// `None` when the model uses an element type this project does not carry.
    pub dtype: Option<DType>,
    /// Dimensions as the model declares them; `Dim::Symbol` for dynamic (named or not).
    pub shape: Shape,
}

/// Compare what a profile declares with what the model declares, for inputs or outputs.
/// Each problem names both sides.
pub fn compare_signature(side: &str, declared: &[TensorSpec], model: &[ModelTensor]) -> Vec<String> {
    let mut problems = Vec::new();
    for spec in declared {
        match model.iter().find(|m| m.name == spec.name) {
            None => problems.push(format!(
                "profile declares {side} `{}` but the model has no such {side} (model {side}s: {})",
                spec.name,
                model.iter().map(|m| format!("`{}`", m.name)).collect::<Vec<_>>().join(", ")
            )),
            Some(m) => {
                if m.dtype != Some(spec.dtype) {
                    problems.push(format!(
                        "{side} `{}`: profile says {} but the model says {}",
                        spec.name,
                        spec.dtype,
                        m.dtype.map_or("an unsupported element type".to_string(), |d| d.to_string())
                    ));
                }
                if !spec.shape.compatible(&m.shape) {
                    problems.push(format!(
                        "{side} `{}`: profile says shape {} but the model says {}",
                        spec.name, spec.shape, m.shape
                    ));
                }
            }
        }
    }
    for m in model {
        if !declared.iter().any(|s| s.name == m.name) {
            problems.push(format!("the model has {side} `{}` {} that the profile does not declare", m.name, m.shape));
        }
    }
    problems
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sym(s: &str) -> Dim {
        Dim::Symbol(s.into())
    }

    #[test]
    fn shapes_match_with_symbols() {
        let s = Shape(vec![Dim::Fixed(201), sym("B"), Dim::Fixed(256)]);
        assert_eq!(s.to_string(), "(201, B, 256)");
        assert!(s.accepts(&[201, 4, 256]).is_ok());
        assert_eq!(s.accepts(&[201, 4, 255]).unwrap_err(), "dimension 2 is 255, expected 256");
        assert!(s.accepts(&[201, 4]).unwrap_err().starts_with("rank 2 given"));
        let sq = Shape(vec![sym("N"), sym("N")]);
        assert!(sq.accepts(&[3, 3]).is_ok());
        assert!(sq.accepts(&[3, 4]).unwrap_err().contains("already bound to 3"));
        assert!(s.compatible(&Shape(vec![sym("X"), sym("B"), Dim::Fixed(256)])));
        assert!(!s.compatible(&Shape::fixed(&[201, 1, 128])));
    }

    #[test]
    fn dims_parse_from_ron() {
        let s: Shape = ron::from_str("[201, \"B\", 256]").unwrap();
        assert_eq!(s, Shape(vec![Dim::Fixed(201), sym("B"), Dim::Fixed(256)]));
        let e = ron::from_str::<Shape>("[0]").unwrap_err();
        assert!(e.to_string().contains("must be ≥ 1"), "{e}");
        let e = ron::from_str::<Shape>("[\"2x\"]").unwrap_err();
        assert!(e.to_string().contains("must be an identifier"), "{e}");
    }

    #[test]
    fn signature_mismatch_names_both_sides() {
        let declared = vec![TensorSpec {
            name: "x".into(),
            field: "bev".into(),
            dtype: DType::F32,
            shape: Shape(vec![sym("B"), Dim::Fixed(64)]),
        }];
        let model = vec![ModelTensor {
            name: "x".into(),
            dtype: Some(DType::F32),
            shape: Shape(vec![sym("batch"), Dim::Fixed(32)]),
        }];
        let p = compare_signature("input", &declared, &model);
        assert_eq!(p, vec!["input `x`: profile says shape (B, 64) but the model says (batch, 32)"]);
        let p = compare_signature("input", &declared, &[]);
        assert!(p[0].contains("profile declares input `x` but the model has no such input"));
    }

    #[test]
    fn dtype_codes_round_trip() {
        for d in DType::ALL {
            assert_eq!(DType::from_code(d.code()), Some(d));
        }
        assert_eq!(DType::from_code(0), None);
    }
}
