//! The text clean-up in front of the CLIP tokenizer, as open_clip's "lower" cleaning does it:
//! `whitespace_clean(basic_clean(text)).lower()`, where `basic_clean` is
//! `html.unescape(html.unescape(ftfy.fix_text(text))).strip()`.
//!
//! [`fix_text`] implements ftfy 6's default fixes in ftfy's order — HTML entities (strict form,
//! skipped from the first line that holds a `<`), C1 controls read as Windows-1252, Latin
//! ligatures, half/full-width forms, curly quotes, line breaks, ANSI terminal escapes, control
//! characters, NFC — repeated per line until nothing changes. Not implemented: ftfy's mojibake
//! detection and repair (`fix_encoding`: re-decoding text that was decoded with the wrong
//! codec, e.g. `cafÃ©` → `café`), which rests on statistical heuristics; such text is tokenized
//! as it stands. Rust strings cannot hold lone surrogates, so `fix_surrogates` has nothing to do.
//!
//! Whitespace is Python's `str.isspace` (Unicode White_Space plus U+001C–U+001F), lower-casing
//! is the full Unicode mapping (as Python's `str.lower`, final sigma included).

use crate::html::{self, CP1252_C1};
use unicode_normalization::UnicodeNormalization;

/// Python's `str.isspace`.
pub fn is_py_space(c: char) -> bool {
    matches!(
        c,
        '\t' | '\n'
            | '\x0B'
            | '\x0C'
            | '\r'
            | '\x1C'..='\x1F'
            | ' '
            | '\u{85}'
            | '\u{A0}'
            | '\u{1680}'
            | '\u{2000}'..='\u{200A}'
            | '\u{2028}'
            | '\u{2029}'
            | '\u{202F}'
            | '\u{205F}'
            | '\u{3000}'
    )
}

/// ftfy segments longer than this many code points are fixed in pieces (`max_decode_length`).
const MAX_SEGMENT: usize = 1_000_000;

/// ftfy's `fix_text` with its default configuration, without mojibake repair (see the module doc).
pub fn fix_text(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    // "auto" HTML unescaping: off from the first segment that contains a `<` onwards.
    let mut unescape = true;
    let mut rest = text;
    while !rest.is_empty() {
        let mut end = rest.find('\n').map_or(rest.len(), |p| p + 1);
        if let Some((b, _)) = rest[..end].char_indices().nth(MAX_SEGMENT) {
            end = b;
        }
        let seg = &rest[..end];
        if unescape && seg.contains('<') {
            unescape = false;
        }
        out.push_str(&fix_segment(seg, unescape));
        rest = &rest[end..];
    }
    out
}

fn fix_segment(seg: &str, unescape: bool) -> String {
    let mut text = seg.to_string();
    loop {
        let orig = text.clone();
        if unescape {
            text = html::unescape_strict(&text);
        }
        text = fix_c1_controls(&text);
        text = fix_latin_ligatures(&text);
        text = fix_character_width(&text);
        text = uncurl_quotes(&text);
        text = fix_line_breaks(&text);
        text = remove_terminal_escapes(&text);
        text = remove_control_chars(&text);
        text = text.nfc().collect();
        if text == orig {
            return text;
        }
    }
}

fn fix_c1_controls(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            '\u{80}'..='\u{9F}' => CP1252_C1[c as usize - 0x80],
            c => c,
        })
        .collect()
}

/// ftfy's list: Dutch ĳ, Afrikaans ŉ, the Serbo-Croatian digraphs and the Latin typographic
/// ligatures U+FB00–U+FB06 (not æ/œ, which are letters in their own right).
fn ligature(c: char) -> Option<&'static str> {
    Some(match c {
        'Ĳ' => "IJ",
        'ĳ' => "ij",
        'ŉ' => "ʼn",
        'Ǳ' => "DZ",
        'ǲ' => "Dz",
        'ǳ' => "dz",
        'Ǆ' => "DŽ",
        'ǅ' => "Dž",
        'ǆ' => "dž",
        'Ǉ' => "LJ",
        'ǈ' => "Lj",
        'ǉ' => "lj",
        'Ǌ' => "NJ",
        'ǋ' => "Nj",
        'ǌ' => "nj",
        'ﬀ' => "ff",
        'ﬁ' => "fi",
        'ﬂ' => "fl",
        'ﬃ' => "ffi",
        'ﬄ' => "ffl",
        'ﬅ' => "ſt",
        'ﬆ' => "st",
        _ => return None,
    })
}

fn fix_latin_ligatures(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match ligature(c) {
            Some(r) => out.push_str(r),
            None => out.push(c),
        }
    }
    out
}

/// U+3000 → space, and each of U+FF01–U+FFEF whose NFKC form differs → that form (full-width
/// ASCII, half-width katakana and Hangul).
fn fix_character_width(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '\u{3000}' => out.push(' '),
            '\u{FF01}'..='\u{FFEF}' => out.extend(std::iter::once(c).nfkc()),
            c => out.push(c),
        }
    }
    out
}

fn uncurl_quotes(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            '\u{2BC}' | '\u{2018}'..='\u{201B}' => '\'',
            '\u{201C}'..='\u{201F}' => '"',
            c => c,
        })
        .collect()
}

fn fix_line_breaks(s: &str) -> String {
    s.replace("\r\n", "\n")
        .replace(['\r', '\u{2028}', '\u{2029}', '\u{85}'], "\n")
}

/// Removes `ESC [ (digit | ;)* letter` (ANSI colour codes and the like); digits are Unicode
/// decimal digits, as Python's `\d`.
fn remove_terminal_escapes(s: &str) -> String {
    if !s.contains('\x1B') {
        return s.to_string();
    }
    let c: Vec<char> = s.chars().collect();
    let mut out = String::with_capacity(s.len());
    let mut i = 0;
    while i < c.len() {
        if c[i] == '\x1B' && c.get(i + 1) == Some(&'[') {
            let mut j = i + 2;
            while j < c.len() && (c[j] == ';' || crate::tokenizer::is_decimal_digit(c[j])) {
                j += 1;
            }
            if c.get(j).is_some_and(|l| l.is_ascii_alphabetic()) {
                i = j + 1;
                continue;
            }
        }
        out.push(c[i]);
        i += 1;
    }
    out
}

/// ftfy's list: C0 controls but tab, newlines, form feed and carriage return; DEL; the
/// deprecated Arabic format controls; the byte-order mark; interlinear annotations and U+FFFC.
fn remove_control_chars(s: &str) -> String {
    s.chars()
        .filter(|c| {
            !matches!(c,
                '\x00'..='\x08' | '\x0B' | '\x0E'..='\x1F' | '\x7F'
                | '\u{206A}'..='\u{206F}' | '\u{FEFF}' | '\u{FFF9}'..='\u{FFFC}')
        })
        .collect()
}

/// open_clip's `basic_clean`: ftfy, then `html.unescape` twice, then `strip()`.
pub fn basic_clean(text: &str) -> String {
    let t = html::unescape(&html::unescape(&fix_text(text)));
    t.trim_matches(is_py_space).to_string()
}

/// open_clip's `whitespace_clean`: every run of whitespace becomes one space, ends stripped.
pub fn whitespace_clean(text: &str) -> String {
    text.split(is_py_space)
        .filter(|w| !w.is_empty())
        .collect::<Vec<_>>()
        .join(" ")
}

/// open_clip's "lower" cleaning, what the CLIP tokenizer sees.
pub fn clean_lower(text: &str) -> String {
    whitespace_clean(&basic_clean(text)).to_lowercase()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ftfy_docstring_examples() {
        // Examples from ftfy's documentation of the fixes implemented here.
        assert_eq!(
            fix_text("Broken text&hellip; it&#x2019;s ﬂubberiﬁc!"),
            "Broken text… it's flubberific!"
        );
        assert_eq!(fix_text("ＬＯＵＤ\u{3000}ＮＯＩＳＥＳ"), "LOUD NOISES");
        assert_eq!(fix_text("P&EACUTE;REZ"), "PÉREZ");
        assert_eq!(
            fix_text("\x1b[36;44mI'm blue, da ba dee da ba doo...\x1b[0m"),
            "I'm blue, da ba dee da ba doo..."
        );
    }
}
