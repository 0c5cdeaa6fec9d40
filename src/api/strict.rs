//! A strict view of any serde `Deserializer`: the one place where the wire
//! contract is tighter than serde's derive.
//!
//! - **Objects are objects.** serde's derived `Deserialize` of a struct also
//!   takes a sequence of its fields in order (`"truth_mm": [305, 0, 170]` as
//!   x, y, z). [`Strict`] refuses a sequence wherever a struct is asked
//!   for, at every depth, for every DTO: the error is serde's own
//!   `invalid type: sequence, expected an object with x, y, z`, so it
//!   carries the path like any wrong type.
//! - **Fixed-length arrays are exactly that long.** `[f64; 2]` with a third
//!   element is an `invalid length`, not a syntax error of the document.
//! - **Expectations in the client's words.** Every visitor is asked through
//!   a wrapper whose `expecting` says what the wire holds ("a number", "an
//!   array", "an object with x, y, z", "one of \"fit\", \"paper\"") instead of
//!   the Rust type ("f64", "struct Point3"); [`super::wording`] turns the
//!   rest of serde's and the formats' messages into the same vocabulary.
//!
//! The wrappers only forward (they are generic and inline), so the plain
//! decode of a 150 000-number scan costs what it did. A format that is not
//! self-describing in struct position (CBOR: `deserialize_struct` demands a
//! map) is asked for any value there instead, so that a CBOR array meets
//! the same refusal and the same words as a JSON one.

use serde::de::{
    self, DeserializeSeed, Deserializer, EnumAccess, IgnoredAny, MapAccess, SeqAccess, Unexpected,
    VariantAccess, Visitor,
};
use std::fmt;

/// The strict deserializer around `D`.
pub struct Strict<D>(pub D);

/// What a wrapped visitor says it expects.
#[derive(Clone, Copy)]
enum Expect {
    /// The visitor's own words (identifiers, options, custom visitors).
    Inherit,
    Text(&'static str),
    /// A struct: an object with these fields; a sequence is refused.
    Object(&'static [&'static str]),
    /// A fixed-length array.
    Tuple(usize),
    /// An enum's unit variants.
    OneOf(&'static [&'static str]),
}

struct Wrap<V> {
    inner: V,
    expect: Expect,
}

impl<V> Wrap<V> {
    #[inline]
    fn new(inner: V, expect: Expect) -> Self {
        Wrap { inner, expect }
    }
}

fn join(f: &mut fmt::Formatter, items: &[&str], quote: bool) -> fmt::Result {
    for (i, it) in items.iter().enumerate() {
        if i > 0 {
            f.write_str(if i + 1 == items.len() { " or " } else { ", " })?;
        }
        if quote {
            write!(f, "\"{it}\"")?;
        } else {
            f.write_str(it)?;
        }
    }
    Ok(())
}

impl<'de, V: Visitor<'de>> Visitor<'de> for Wrap<V> {
    type Value = V::Value;

    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
        match self.expect {
            Expect::Inherit => self.inner.expecting(f),
            Expect::Text(t) => f.write_str(t),
            Expect::Object([]) => f.write_str("an object"),
            Expect::Object(fields) => {
                f.write_str("an object with ")?;
                // "an object with x, y, z": a list, not a choice
                for (i, it) in fields.iter().enumerate() {
                    if i > 0 {
                        f.write_str(", ")?;
                    }
                    f.write_str(it)?;
                }
                Ok(())
            }
            Expect::Tuple(n) => write!(f, "an array of {n} values"),
            Expect::OneOf(variants) => {
                f.write_str("one of ")?;
                join(f, variants, true)
            }
        }
    }

    #[inline]
    fn visit_bool<E: de::Error>(self, v: bool) -> Result<Self::Value, E> {
        self.inner.visit_bool(v)
    }
    #[inline]
    fn visit_i8<E: de::Error>(self, v: i8) -> Result<Self::Value, E> {
        self.inner.visit_i8(v)
    }
    #[inline]
    fn visit_i16<E: de::Error>(self, v: i16) -> Result<Self::Value, E> {
        self.inner.visit_i16(v)
    }
    #[inline]
    fn visit_i32<E: de::Error>(self, v: i32) -> Result<Self::Value, E> {
        self.inner.visit_i32(v)
    }
    #[inline]
    fn visit_i64<E: de::Error>(self, v: i64) -> Result<Self::Value, E> {
        self.inner.visit_i64(v)
    }
    #[inline]
    fn visit_i128<E: de::Error>(self, v: i128) -> Result<Self::Value, E> {
        self.inner.visit_i128(v)
    }
    #[inline]
    fn visit_u8<E: de::Error>(self, v: u8) -> Result<Self::Value, E> {
        self.inner.visit_u8(v)
    }
    #[inline]
    fn visit_u16<E: de::Error>(self, v: u16) -> Result<Self::Value, E> {
        self.inner.visit_u16(v)
    }
    #[inline]
    fn visit_u32<E: de::Error>(self, v: u32) -> Result<Self::Value, E> {
        self.inner.visit_u32(v)
    }
    #[inline]
    fn visit_u64<E: de::Error>(self, v: u64) -> Result<Self::Value, E> {
        self.inner.visit_u64(v)
    }
    #[inline]
    fn visit_u128<E: de::Error>(self, v: u128) -> Result<Self::Value, E> {
        self.inner.visit_u128(v)
    }
    #[inline]
    fn visit_f32<E: de::Error>(self, v: f32) -> Result<Self::Value, E> {
        self.inner.visit_f32(v)
    }
    #[inline]
    fn visit_f64<E: de::Error>(self, v: f64) -> Result<Self::Value, E> {
        self.inner.visit_f64(v)
    }
    #[inline]
    fn visit_char<E: de::Error>(self, v: char) -> Result<Self::Value, E> {
        self.inner.visit_char(v)
    }
    #[inline]
    fn visit_str<E: de::Error>(self, v: &str) -> Result<Self::Value, E> {
        self.inner.visit_str(v)
    }
    #[inline]
    fn visit_borrowed_str<E: de::Error>(self, v: &'de str) -> Result<Self::Value, E> {
        self.inner.visit_borrowed_str(v)
    }
    #[inline]
    fn visit_string<E: de::Error>(self, v: String) -> Result<Self::Value, E> {
        self.inner.visit_string(v)
    }
    #[inline]
    fn visit_bytes<E: de::Error>(self, v: &[u8]) -> Result<Self::Value, E> {
        self.inner.visit_bytes(v)
    }
    #[inline]
    fn visit_borrowed_bytes<E: de::Error>(self, v: &'de [u8]) -> Result<Self::Value, E> {
        self.inner.visit_borrowed_bytes(v)
    }
    #[inline]
    fn visit_byte_buf<E: de::Error>(self, v: Vec<u8>) -> Result<Self::Value, E> {
        self.inner.visit_byte_buf(v)
    }
    #[inline]
    fn visit_none<E: de::Error>(self) -> Result<Self::Value, E> {
        self.inner.visit_none()
    }
    #[inline]
    fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        self.inner.visit_some(Strict(d))
    }
    #[inline]
    fn visit_unit<E: de::Error>(self) -> Result<Self::Value, E> {
        self.inner.visit_unit()
    }
    #[inline]
    fn visit_newtype_struct<D: Deserializer<'de>>(self, d: D) -> Result<Self::Value, D::Error> {
        self.inner.visit_newtype_struct(Strict(d))
    }
    #[inline]
    fn visit_seq<A: SeqAccess<'de>>(self, seq: A) -> Result<Self::Value, A::Error> {
        match self.expect {
            Expect::Object(_) => Err(de::Error::invalid_type(Unexpected::Seq, &self)),
            Expect::Tuple(len) => {
                let mut s = StrictSeq(seq);
                let v = self.inner.visit_seq(&mut s)?;
                let mut extra = 0;
                while s.0.next_element::<IgnoredAny>()?.is_some() {
                    extra += 1;
                }
                if extra > 0 {
                    return Err(de::Error::invalid_length(len + extra, &Self::tuple(len)));
                }
                Ok(v)
            }
            _ => self.inner.visit_seq(StrictSeq(seq)),
        }
    }
    #[inline]
    fn visit_map<A: MapAccess<'de>>(self, map: A) -> Result<Self::Value, A::Error> {
        self.inner.visit_map(StrictMap(map))
    }
    #[inline]
    fn visit_enum<A: EnumAccess<'de>>(self, data: A) -> Result<Self::Value, A::Error> {
        self.inner.visit_enum(StrictEnum(data))
    }
}

/// The expectation of a fixed-length array, as an `Expected`.
struct TupleLen(usize);

impl de::Expected for TupleLen {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        write!(f, "an array of {} values", self.0)
    }
}

impl<V> Wrap<V> {
    fn tuple(len: usize) -> TupleLen {
        TupleLen(len)
    }
}

/// A seed whose deserializer is strict too.
struct StrictSeed<S>(S);

impl<'de, S: DeserializeSeed<'de>> DeserializeSeed<'de> for StrictSeed<S> {
    type Value = S::Value;
    #[inline]
    fn deserialize<D: Deserializer<'de>>(self, d: D) -> Result<S::Value, D::Error> {
        self.0.deserialize(Strict(d))
    }
}

struct StrictSeq<A>(A);

impl<'de, A: SeqAccess<'de>> SeqAccess<'de> for StrictSeq<A> {
    type Error = A::Error;
    #[inline]
    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, A::Error> {
        self.0.next_element_seed(StrictSeed(seed))
    }
    #[inline]
    fn size_hint(&self) -> Option<usize> {
        self.0.size_hint()
    }
}

struct StrictMap<A>(A);

impl<'de, A: MapAccess<'de>> MapAccess<'de> for StrictMap<A> {
    type Error = A::Error;
    #[inline]
    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, A::Error> {
        self.0.next_key_seed(StrictSeed(seed))
    }
    #[inline]
    fn next_value_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<T::Value, A::Error> {
        self.0.next_value_seed(StrictSeed(seed))
    }
    #[inline]
    fn size_hint(&self) -> Option<usize> {
        self.0.size_hint()
    }
}

struct StrictEnum<A>(A);

impl<'de, A: EnumAccess<'de>> EnumAccess<'de> for StrictEnum<A> {
    type Error = A::Error;
    type Variant = StrictVariant<A::Variant>;
    #[inline]
    fn variant_seed<S: DeserializeSeed<'de>>(
        self,
        seed: S,
    ) -> Result<(S::Value, Self::Variant), A::Error> {
        self.0
            .variant_seed(StrictSeed(seed))
            .map(|(v, rest)| (v, StrictVariant(rest)))
    }
}

struct StrictVariant<A>(A);

impl<'de, A: VariantAccess<'de>> VariantAccess<'de> for StrictVariant<A> {
    type Error = A::Error;
    #[inline]
    fn unit_variant(self) -> Result<(), A::Error> {
        self.0.unit_variant()
    }
    #[inline]
    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, A::Error> {
        self.0.newtype_variant_seed(StrictSeed(seed))
    }
    #[inline]
    fn tuple_variant<V: Visitor<'de>>(self, len: usize, v: V) -> Result<V::Value, A::Error> {
        self.0.tuple_variant(len, Wrap::new(v, Expect::Tuple(len)))
    }
    #[inline]
    fn struct_variant<V: Visitor<'de>>(
        self,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, A::Error> {
        self.0
            .struct_variant(fields, Wrap::new(v, Expect::Object(fields)))
    }
}

macro_rules! forward {
    ($($method:ident => $expect:expr),* $(,)?) => {
        $(
            #[inline]
            fn $method<V: Visitor<'de>>(self, v: V) -> Result<V::Value, D::Error> {
                self.0.$method(Wrap::new(v, $expect))
            }
        )*
    };
}

const INTEGER: Expect = Expect::Text("an integer");
const NON_NEGATIVE: Expect = Expect::Text("a non-negative integer");

impl<'de, D: Deserializer<'de>> Deserializer<'de> for Strict<D> {
    type Error = D::Error;

    forward! {
        deserialize_any => Expect::Inherit,
        deserialize_bool => Expect::Text("true or false"),
        deserialize_i8 => INTEGER,
        deserialize_i16 => INTEGER,
        deserialize_i32 => INTEGER,
        deserialize_i64 => INTEGER,
        deserialize_i128 => INTEGER,
        deserialize_u8 => Expect::Text("an integer from 0 to 255"),
        deserialize_u16 => Expect::Text("an integer from 0 to 65535"),
        deserialize_u32 => NON_NEGATIVE,
        deserialize_u64 => NON_NEGATIVE,
        deserialize_u128 => NON_NEGATIVE,
        deserialize_f32 => Expect::Text("a number"),
        deserialize_f64 => Expect::Text("a number"),
        deserialize_char => Expect::Text("a single character"),
        deserialize_str => Expect::Text("a string"),
        deserialize_string => Expect::Text("a string"),
        deserialize_bytes => Expect::Text("bytes"),
        deserialize_byte_buf => Expect::Text("bytes"),
        deserialize_option => Expect::Inherit,
        deserialize_unit => Expect::Text("null"),
        deserialize_seq => Expect::Text("an array"),
        deserialize_map => Expect::Text("an object"),
        deserialize_identifier => Expect::Inherit,
        deserialize_ignored_any => Expect::Inherit,
    }

    #[inline]
    fn deserialize_unit_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0
            .deserialize_unit_struct(name, Wrap::new(v, Expect::Text("null")))
    }

    #[inline]
    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0
            .deserialize_newtype_struct(name, Wrap::new(v, Expect::Inherit))
    }

    #[inline]
    fn deserialize_tuple<V: Visitor<'de>>(self, len: usize, v: V) -> Result<V::Value, D::Error> {
        self.0
            .deserialize_tuple(len, Wrap::new(v, Expect::Tuple(len)))
    }

    #[inline]
    fn deserialize_tuple_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        len: usize,
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0
            .deserialize_tuple_struct(name, len, Wrap::new(v, Expect::Tuple(len)))
    }

    #[inline]
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        fields: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, D::Error> {
        let v = Wrap::new(v, Expect::Object(fields));
        if self.0.is_human_readable() {
            self.0.deserialize_struct(name, fields, v)
        } else {
            // CBOR's deserialize_struct insists on a map before any visitor
            // is asked; any value reaches the visitor, which then refuses an
            // array in the same words as for JSON.
            self.0.deserialize_any(v)
        }
    }

    #[inline]
    fn deserialize_enum<V: Visitor<'de>>(
        self,
        name: &'static str,
        variants: &'static [&'static str],
        v: V,
    ) -> Result<V::Value, D::Error> {
        self.0
            .deserialize_enum(name, variants, Wrap::new(v, Expect::OneOf(variants)))
    }

    fn is_human_readable(&self) -> bool {
        self.0.is_human_readable()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct P {
        x: f64,
        y: f64,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    struct Outer {
        p: Option<P>,
        ps: Vec<P>,
        w: Option<[f64; 2]>,
    }

    fn json<T: serde::de::DeserializeOwned>(s: &str) -> Result<T, String> {
        let mut de = serde_json::Deserializer::from_str(s);
        T::deserialize(Strict(&mut de)).map_err(|e| e.to_string())
    }

    #[test]
    fn plain_serde_takes_a_sequence_for_a_struct_and_strict_does_not() {
        let plain: P = serde_json::from_str("[1, 2]").unwrap();
        assert_eq!(plain, P { x: 1.0, y: 2.0 });
        let e = json::<P>("[1, 2]").unwrap_err();
        assert!(
            e.starts_with("invalid type: sequence, expected an object with x, y"),
            "{e}"
        );
    }

    #[test]
    fn the_refusal_reaches_every_depth() {
        let ok: Outer =
            json(r#"{"p": {"x": 1, "y": 2}, "ps": [{"x": 3, "y": 4}], "w": [1, 2]}"#).unwrap();
        assert_eq!(ok.ps[0], P { x: 3.0, y: 4.0 });
        for bad in [
            r#"{"p": [1, 2], "ps": [], "w": null}"#,
            r#"{"p": null, "ps": [[1, 2]], "w": null}"#,
        ] {
            let e = json::<Outer>(bad).unwrap_err();
            assert!(e.contains("expected an object with x, y"), "{bad}: {e}");
        }
    }

    #[test]
    fn expectations_are_in_wire_words() {
        let e = json::<P>(r#"{"x": "high", "y": 1}"#).unwrap_err();
        assert!(e.contains("expected a number"), "{e}");
        let e = json::<Outer>(r#"{"p": null, "ps": 5, "w": null}"#).unwrap_err();
        assert!(e.contains("expected an array"), "{e}");
    }

    #[test]
    fn a_fixed_length_array_with_too_many_values_is_a_length_error() {
        let e = json::<Outer>(r#"{"p": null, "ps": [], "w": [1, 2, 3]}"#).unwrap_err();
        assert!(
            e.starts_with("invalid length 3, expected an array of 2 values"),
            "{e}"
        );
        let e = json::<Outer>(r#"{"p": null, "ps": [], "w": [1]}"#).unwrap_err();
        assert!(e.starts_with("invalid length 1"), "{e}");
    }

    #[test]
    fn cbor_arrays_are_refused_in_struct_position_too() {
        let mut bytes = Vec::new();
        ciborium::into_writer(&serde_json::json!([1.0, 2.0]), &mut bytes).unwrap();
        let mut de = minicbor_serde::Deserializer::new(&bytes);
        let e = P::deserialize(Strict(&mut de)).unwrap_err().to_string();
        assert!(e.contains("expected an object with x, y"), "{e}");
        let mut bytes = Vec::new();
        ciborium::into_writer(&serde_json::json!({"x": 1.0, "y": 2.0}), &mut bytes).unwrap();
        let mut de = minicbor_serde::Deserializer::new(&bytes);
        assert_eq!(
            P::deserialize(Strict(&mut de)).unwrap(),
            P { x: 1.0, y: 2.0 }
        );
    }
}
