//! HTML character references, decoded two ways:
//!
//! - [`unescape`]: Python's `html.unescape` (the HTML5 rules for text): named references from the
//!   WHATWG table, the legacy names also without `;` and as the longest prefix of a longer word
//!   (`&notit;` → `¬it;`), numeric references with the HTML5 replacements (`&#128;` → `€`,
//!   `&#0;` → U+FFFD, surrogates and out-of-range → U+FFFD, control and non-characters → removed);
//! - [`unescape_strict`]: ftfy's `unescape_html`: only `&name;` / `&#…;` forms with at most 24
//!   ASCII letters or digits, plus upper-cased names of lower-case entities (`&EACUTE;` → `É`) where
//!   the upper-case spelling is not an entity of its own.
//!
//! The table (`data/html5_entities.tsv`, 2231 names) is the HTML standard's list as Python's
//! `html.entities.html5` holds it; `data/gen_html5_entities.py` regenerates it.

use std::collections::HashMap;
use std::sync::OnceLock;

const TABLE_TSV: &str = include_str!("../data/html5_entities.tsv");

/// Name (with or without the trailing `;`) → expansion.
fn html5() -> &'static HashMap<String, String> {
    static T: OnceLock<HashMap<String, String>> = OnceLock::new();
    T.get_or_init(|| {
        let mut m = HashMap::new();
        for line in TABLE_TSV.lines() {
            let Some((name, cps)) = line.split_once('\t') else {
                continue;
            };
            let exp: Option<String> = cps
                .split(' ')
                .map(|h| u32::from_str_radix(h, 16).ok().and_then(char::from_u32))
                .collect();
            if let Some(exp) = exp {
                m.insert(name.to_string(), exp);
            }
        }
        m
    })
}

/// Windows-1252 for the bytes 0x80–0x9F, the five bytes it leaves undefined mapped to the same
/// code point: what browsers (and Python's `html.unescape`, and ftfy's "sloppy" codec) do.
pub(crate) const CP1252_C1: [char; 32] = [
    '\u{20AC}', '\u{81}', '\u{201A}', '\u{192}', '\u{201E}', '\u{2026}', '\u{2020}', '\u{2021}',
    '\u{2C6}', '\u{2030}', '\u{160}', '\u{2039}', '\u{152}', '\u{8D}', '\u{17D}', '\u{8F}',
    '\u{90}', '\u{2018}', '\u{2019}', '\u{201C}', '\u{201D}', '\u{2022}', '\u{2013}', '\u{2014}',
    '\u{2DC}', '\u{2122}', '\u{161}', '\u{203A}', '\u{153}', '\u{9D}', '\u{17E}', '\u{178}',
];

/// The character a numeric reference stands for under the HTML5 rules, as Python applies them
/// (`None`: the reference is dropped).
fn numeric(num: u32) -> Option<char> {
    match num {
        0 => return Some('\u{FFFD}'),
        0x0D => return Some('\r'),
        0x80..=0x9F => return Some(CP1252_C1[(num - 0x80) as usize]),
        0xD800..=0xDFFF => return Some('\u{FFFD}'),
        n if n > 0x10FFFF => return Some('\u{FFFD}'),
        _ => {}
    }
    let invalid = matches!(num, 0x01..=0x08 | 0x0B | 0x0E..=0x1F | 0x7F..=0x9F | 0xFDD0..=0xFDEF)
        || (num & 0xFFFE) == 0xFFFE;
    if invalid {
        None
    } else {
        char::from_u32(num)
    }
}

/// Parses a run of digits in `radix`, saturating above the Unicode range.
fn parse_saturating(digits: &[char], radix: u32) -> u32 {
    let mut v: u32 = 0;
    for d in digits {
        // invariant: callers pass only digits of `radix`
        let x = d.to_digit(radix).unwrap_or(0);
        v = v.saturating_mul(radix).saturating_add(x).min(0x11_0000);
    }
    v
}

/// Characters that end a named reference in Python's pattern `[^\t\n\f <&#;]{1,32}`.
fn ends_name(c: char) -> bool {
    matches!(c, '\t' | '\n' | '\x0C' | ' ' | '<' | '&' | '#' | ';')
}

/// Python's `html.unescape`.
pub fn unescape(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    let c: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut i = 0;
    while i < c.len() {
        if c[i] != '&' {
            out.push(c[i]);
            i += 1;
            continue;
        }
        let j = i + 1;
        let at = |k: usize| c.get(k).copied();
        // `#[0-9]+;?` first, then `#[xX][0-9a-fA-F]+;?`, then a name (leftmost-first alternation).
        if at(j) == Some('#') {
            let (start, radix) = match at(j + 1) {
                Some(d) if d.is_ascii_digit() => (j + 1, 10),
                Some('x' | 'X') if at(j + 2).is_some_and(|d| d.is_ascii_hexdigit()) => (j + 2, 16),
                _ => {
                    out.push('&');
                    i += 1;
                    continue;
                }
            };
            let mut end = start;
            while at(end).is_some_and(|d| d.is_digit(radix) && d.is_ascii()) {
                end += 1;
            }
            if let Some(ch) = numeric(parse_saturating(&c[start..end], radix)) {
                out.push(ch);
            }
            i = if at(end) == Some(';') { end + 1 } else { end };
            continue;
        }
        let mut end = j;
        while end < c.len() && end - j < 32 && !ends_name(c[end]) {
            end += 1;
        }
        if end == j {
            out.push('&');
            i += 1;
            continue;
        }
        if at(end) == Some(';') {
            end += 1;
        }
        let name: String = c[j..end].iter().collect();
        let table = html5();
        if let Some(e) = table.get(&name) {
            out.push_str(e);
        } else {
            // The longest prefix (of at least 2 characters) that is an entity, as the standard has it.
            let found = (2..end - j).rev().find_map(|x| {
                let p: String = c[j..j + x].iter().collect();
                table.get(&p).map(|e| (e, j + x))
            });
            match found {
                Some((e, rest)) => {
                    out.push_str(e);
                    out.extend(&c[rest..end]);
                }
                None => {
                    out.push('&');
                    out.push_str(&name);
                }
            }
        }
        i = end;
    }
    out
}

/// ftfy's table: `&name;` for every `;`-terminated HTML5 name, plus `&NAME;` → upper-cased
/// expansion for all-lower-case names whose upper-case spelling is not itself a reference.
fn strict_table() -> &'static HashMap<String, String> {
    static T: OnceLock<HashMap<String, String>> = OnceLock::new();
    T.get_or_init(|| {
        let mut m = HashMap::new();
        let mut names: Vec<(&String, &String)> = html5().iter().collect();
        names.sort();
        for (name, exp) in names {
            if !name.ends_with(';') {
                continue;
            }
            m.insert(format!("&{name}"), exp.clone());
            if *name == name.to_lowercase() {
                let upper = format!("&{}", name.to_uppercase());
                if unescape(&upper) == upper {
                    m.insert(upper, exp.to_uppercase());
                }
            }
        }
        m
    })
}

/// ftfy's `unescape_html`: decodes `&#?[0-9A-Za-z]{1,24};` matches that are unambiguous.
pub fn unescape_strict(s: &str) -> String {
    if !s.contains('&') {
        return s.to_string();
    }
    let c: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut i = 0;
    while i < c.len() {
        if c[i] != '&' {
            out.push(c[i]);
            i += 1;
            continue;
        }
        let hash = c.get(i + 1) == Some(&'#');
        let start = i + 1 + hash as usize;
        let mut end = start;
        while end < c.len() && c[end].is_ascii_alphanumeric() {
            end += 1;
        }
        let run = end - start;
        if !(1..=24).contains(&run) || c.get(end) != Some(&';') {
            out.push('&');
            i += 1;
            continue;
        }
        let text: String = c[i..=end].iter().collect();
        if let Some(e) = strict_table().get(&text) {
            out.push_str(e);
        } else if hash {
            // Accepted only when the whole reference, `;` included, was consumed.
            let u = unescape(&text);
            out.push_str(if u.contains(';') { &text } else { &u });
        } else {
            out.push_str(&text);
        }
        i = end + 1;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_holds_the_whole_html5_list() {
        assert_eq!(html5().len(), 2231, "data/html5_entities.tsv is incomplete");
        assert_eq!(html5()["amp"], "&");
        assert_eq!(html5()["NotNestedGreaterGreater;"], "\u{2AA2}\u{338}");
    }
}
