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

/// `file:line:col` for `path`, falling back to `file:1:1`.
pub fn locate(file: &str, src: &str, path: &[&str], part: Part) -> String {
    let (l, c) = span_of(src, path, part).map_or((1, 1), |s| line_col(src, s.start));
    format!("{file}:{l}:{c}")
}

#[cfg(test)]
mod tests {
    use super::*;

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
