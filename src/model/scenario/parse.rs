//! Parsing helpers: TOML errors turned into one-line [`ScenarioError`]s
//! with their line, and the array deserialisers that refuse NaN and
//! infinities with the key in the message.

use super::*;

/// The 1-based line of byte `offset` of `text`: one more than the line
/// breaks before it (a span that starts a line, as an unknown key's does,
/// is on that line, not the one before).
pub(in crate::model::scenario) fn line_of(text: &str, offset: usize) -> usize {
    let before = &text.as_bytes()[..offset.min(text.len())];
    before.iter().filter(|&&b| b == b'\n').count() + 1
}

/// A parse error in the reader's words: the field named once, no Rust
/// type names, one line.
pub(in crate::model::scenario) fn parse_error(origin: &str, line: usize, path: String, message: &str) -> ScenarioError {
    let message = message
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect::<Vec<_>>()
        .join(": ");
    let top = path == ".";
    let (field, message) = if let Some(key) = message.strip_prefix("missing field `") {
        let key = key.trim_end_matches('`');
        let field = if top { key.to_string() } else { format!("{path}.{key}") };
        (field, "missing: this key is required".to_string())
    } else if let Some(rest) = message.strip_prefix("unknown field `") {
        let keys = rest
            .split_once(", expected ")
            .map(|(_, e)| quoted(e))
            .unwrap_or_default();
        let table = match path.rsplit_once('.') {
            None => "the top level".to_string(),
            Some((parent, _)) if parent.ends_with(']') => {
                format!("[[{}]]", parent.split('[').next().unwrap_or(parent))
            }
            Some((parent, _)) => format!("[{parent}]"),
        };
        (path, format!("unknown key; {table} takes {}", keys.join(", ")))
    } else if let Some(rest) = message.strip_prefix("unknown variant `") {
        let (got, want) = rest.split_once("`, expected ").unwrap_or((rest, ""));
        let options: Vec<String> = quoted(want).iter().map(|o| format!("\"{o}\"")).collect();
        let options = match options.len() {
            0 | 1 => options.join(""),
            2 => options.join(" or "),
            _ => format!("one of {}", options.join(", ")),
        };
        (path, format!("must be {options}, got \"{got}\""))
    } else if top {
        ("TOML syntax".to_string(), message)
    } else if message == "wanted string or table" {
        (path, "must be a name in quotes".to_string())
    } else {
        (path, plain_type_message(&message))
    };
    ScenarioError::Parse {
        origin: origin.to_string(),
        line,
        field,
        message,
    }
}

/// The names between backquotes: "one of `a`, `b`" -> [a, b].
pub(in crate::model::scenario) fn quoted(s: &str) -> Vec<&str> {
    s.split('`').skip(1).step_by(2).collect()
}

/// serde's "invalid type: X, expected T" in words.
pub(in crate::model::scenario) fn plain_type_message(m: &str) -> String {
    let want = |w: &str| -> String {
        match w {
            "usize" | "u64" => "a whole number, 0 or more".into(),
            "u32" => "a whole number from 0 to 4294967295".into(),
            "u16" => "a whole number from 0 to 65535".into(),
            "f64" | "f32" => "a number".into(),
            "a boolean" => "true or false".into(),
            "a string" => "a string in quotes".into(),
            "a sequence" => "an array".into(),
            _ if w.starts_with("struct ") => "a table".into(),
            _ => match w.strip_prefix("an array of length ") {
                Some(n) => format!("an array of {n} numbers"),
                None => w.into(),
            },
        }
    };
    let got = |g: &str| -> String {
        for prefix in ["floating point `", "integer `", "boolean `"] {
            if let Some(v) = g.strip_prefix(prefix) {
                return v.trim_end_matches('`').into();
            }
        }
        match g {
            "sequence" => "an array".into(),
            "map" => "a table".into(),
            _ => g.strip_prefix("string ").unwrap_or(g).into(),
        }
    };
    for prefix in ["invalid type: ", "invalid value: "] {
        if let Some((g, w)) = m.strip_prefix(prefix).and_then(|r| r.split_once(", expected ")) {
            return format!("must be {}, got {}", want(w), got(g));
        }
    }
    if let Some((n, w)) = m
        .strip_prefix("invalid length ")
        .and_then(|r| r.split_once(", expected "))
    {
        return format!("must be {}, got {n}", want(w));
    }
    m.to_string()
}

/// An array of exactly N numbers: serde's fixed arrays would take the
/// first N of a longer TOML array and drop the rest without a word.
pub(in crate::model::scenario) struct Numbers<T, const N: usize>(std::marker::PhantomData<T>);

/// What the elements of a [`Numbers`] array are called in messages.
trait Element: Copy + for<'de> Deserialize<'de> {
    const NOUN: &'static str;
}

impl Element for f64 {
    const NOUN: &'static str = "numbers";
}

impl Element for u32 {
    const NOUN: &'static str = "whole numbers";
}

impl<'de, T: Element, const N: usize> serde::de::Visitor<'de> for Numbers<T, N> {
    type Value = [T; N];

    fn expecting(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "an array of {N} {}", T::NOUN)
    }

    fn visit_seq<A: serde::de::SeqAccess<'de>>(self, mut seq: A) -> Result<[T; N], A::Error> {
        let mut v = Vec::with_capacity(N);
        while let Some(x) = seq.next_element::<T>()? {
            v.push(x);
        }
        <[T; N]>::try_from(v.as_slice()).map_err(|_| serde::de::Error::invalid_length(v.len(), &self))
    }
}

pub(in crate::model::scenario) fn vec3<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 3], D::Error> {
    d.deserialize_seq(Numbers::<f64, 3>(std::marker::PhantomData))
}

pub(in crate::model::scenario) fn vec2<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[f64; 2], D::Error> {
    d.deserialize_seq(Numbers::<f64, 2>(std::marker::PhantomData))
}

pub(in crate::model::scenario) fn counts2<'de, D: serde::Deserializer<'de>>(d: D) -> Result<[u32; 2], D::Error> {
    d.deserialize_seq(Numbers::<u32, 2>(std::marker::PhantomData))
}
