//! Locating keys of a TOML source, so that every error about a case file
//! names its file, line and column.

use std::ops::Range;

use toml::de::{DeTable, DeValue};

/// 1-based line and column of byte offset `at` in `src`.
pub fn line_col(src: &str, at: usize) -> (usize, usize) {
    let at = at.min(src.len());
    let before = &src[..at];
    let line = before.matches('\n').count() + 1;
    let col = before.rfind('\n').map_or(at, |p| at - p - 1) + 1;
    (line, col)
}

/// What part of an entry to point at.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The key.
    Key,
    /// The value.
    Value,
}

/// Span of the key or value at `path` (e.g. `["scene", "reynolds"]`), or
/// of the closest enclosing entry that exists. `None` only when the source
/// does not parse or the path's first element is absent.
pub fn span_of(src: &str, path: &[&str], part: Part) -> Option<Range<usize>> {
    let doc = DeTable::parse(src).ok()?;
    let mut table: &DeTable<'_> = doc.get_ref();
    let mut best: Option<Range<usize>> = None;
    let mut depth = 0;
    while depth < path.len() {
        let name = path[depth];
        let Some((k, v)) = table.iter().find(|(k, _)| k.get_ref().as_ref() == name) else {
            return best;
        };
        let mut last = depth + 1 == path.len();
        best = Some(if last && part == Part::Value {
            v.span()
        } else {
            k.span()
        });
        let mut v = v;
        // An array of tables (`[[variant]]`): the next element is an index.
        if let (DeValue::Array(a), Some(i)) = (v.get_ref(), path.get(depth + 1).and_then(|s| s.parse::<usize>().ok())) {
            let Some(item) = a.get(i) else {
                return best;
            };
            v = item;
            depth += 1;
            last = depth + 1 == path.len();
            if last {
                return Some(v.span());
            }
        }
        match v.get_ref() {
            DeValue::Table(t) => table = t,
            _ => return best,
        }
        depth += 1;
    }
    best
}

/// The dotted key path (e.g. `particles.integrator`, `variant.2.set.x`)
/// of the value whose span is `at`: what a deserialisation error with that
/// span is about. `None` when the source does not parse or no value has
/// that span (an error at a key, or about the whole document).
pub fn path_at(src: &str, at: Range<usize>) -> Option<String> {
    // Every entry is searched: a table opened by a `[header]` spans only
    // its header, not the entries under it.
    fn walk(t: &DeTable<'_>, at: &Range<usize>, prefix: &str) -> Option<String> {
        t.iter().find_map(|(k, v)| {
            let here = if prefix.is_empty() {
                k.get_ref().to_string()
            } else {
                format!("{prefix}.{}", k.get_ref())
            };
            inner(v, at, here)
        })
    }
    fn inner(v: &toml::Spanned<DeValue<'_>>, at: &Range<usize>, here: String) -> Option<String> {
        let deeper = match v.get_ref() {
            DeValue::Table(t) => walk(t, at, &here),
            DeValue::Array(a) => a
                .iter()
                .enumerate()
                .find_map(|(i, item)| inner(item, at, format!("{here}.{i}"))),
            _ => None,
        };
        deeper.or_else(|| (v.span() == *at).then_some(here))
    }
    let doc = DeTable::parse(src).ok()?;
    walk(doc.get_ref(), &at, "")
}

/// `file:line:col` for `path`, falling back to `file:1:1`.
pub fn locate(file: &str, src: &str, path: &[&str], part: Part) -> String {
    let (l, c) = span_of(src, path, part).map_or((1, 1), |s| line_col(src, s.start));
    format!("{file}:{l}:{c}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_the_key_of_a_value_span() {
        let src =
            "name = \"x\"\n[scene]\nunits = \"si\"\n[[variant]]\nset = { a = 1 }\n[[variant]]\nset = { a = [1, 2] }\n";
        let at = |needle: &str, nth: usize| {
            let start = src.match_indices(needle).nth(nth).map(|(i, _)| i).unwrap();
            start..start + needle.len()
        };
        assert_eq!(path_at(src, at("\"si\"", 0)).as_deref(), Some("scene.units"));
        assert_eq!(path_at(src, at("\"x\"", 0)).as_deref(), Some("name"));
        assert_eq!(path_at(src, at("2", 0)).as_deref(), Some("variant.1.set.a.1"));
        // A span that is no value's (the whole document, a key): none.
        assert_eq!(path_at(src, 0..src.len()), None);
        assert_eq!(path_at(src, at("units", 0)), None);
    }

    #[test]
    fn finds_nested_keys_and_values() {
        let src = "name = \"x\"\n[scene]\nunits = \"si\"\n  rho_p = -3.0\n";
        let s = span_of(src, &["scene", "rho_p"], Part::Value).unwrap();
        assert_eq!(&src[s.clone()], "-3.0");
        assert_eq!(line_col(src, s.start), (4, 11));
        let k = span_of(src, &["scene", "rho_p"], Part::Key).unwrap();
        assert_eq!(line_col(src, k.start), (4, 3));
        // Missing leaf: the enclosing table's key.
        let t = span_of(src, &["scene", "nu"], Part::Key).unwrap();
        assert_eq!(line_col(src, t.start), (2, 2));
    }
}
