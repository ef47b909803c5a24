//! Enum variants by their configuration names, for command-line options that take the names
//! the JSON files have.

/// The variant of `T` named `s` as serde names it; otherwise an error naming `what` was asked
/// for and the `names` there are.
pub fn by_name<T: serde::de::DeserializeOwned>(s: &str, what: &str, names: &str) -> Result<T, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|_| format!("unknown {what} {s:?} ({names})"))
}
