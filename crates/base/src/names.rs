//! Names of the library's enums in files and on the command line: one spelling, serde's
//! (lower case), parsed by [`parse`] so that the command line needs no derive of its own and the
//! library does not depend on clap.

use crate::error::{Error, Result};
use serde::de::value::{Error as ValueError, StrDeserializer};
use serde::de::DeserializeOwned;

/// Parses `s` as the serde name of a `T`; the error lists the names there are.
pub fn parse<T: DeserializeOwned>(s: &str) -> Result<T> {
    T::deserialize(StrDeserializer::<ValueError>::new(s)).map_err(|e| Error::Invalid(e.to_string()))
}

/// The serde name of `v` (what [`parse`] reads back), or its JSON where it is not a plain name.
pub fn name<T: serde::Serialize>(v: &T) -> String {
    match serde_json::to_value(v) {
        Ok(serde_json::Value::String(s)) => s,
        Ok(other) => other.to_string(),
        Err(e) => format!("<{e}>"),
    }
}

/// `FromStr` by the serde name for each listed type.
#[macro_export]
macro_rules! from_str_by_name {
    ($($t:ty),* $(,)?) => {
        $(
            impl std::str::FromStr for $t {
                type Err = $crate::error::Error;
                fn from_str(s: &str) -> $crate::error::Result<Self> {
                    $crate::names::parse(s)
                }
            }
        )*
    };
}

#[cfg(test)]
mod tests {
    /// A name type as the library's enums declare theirs.
    #[derive(Debug, PartialEq, serde::Serialize, serde::Deserialize)]
    #[serde(rename_all = "lowercase")]
    enum Variant {
        Marvin,
        Nolstm,
        Gat,
    }
    crate::from_str_by_name!(Variant);

    #[test]
    fn names_parse_and_unknown_ones_list_the_known() {
        assert_eq!("gat".parse::<Variant>().ok(), Some(Variant::Gat));
        assert_eq!(super::name(&Variant::Nolstm), "nolstm");
        let e = "lstm".parse::<Variant>().expect_err("unknown").to_string();
        assert!(
            e.contains("`lstm`") && e.contains("`nolstm`") && e.contains("`gat`"),
            "{e}"
        );
    }
}
