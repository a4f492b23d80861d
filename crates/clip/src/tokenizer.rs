//! The CLIP byte-level BPE tokenizer (OpenAI CLIP / open_clip `SimpleTokenizer`), reading the
//! merges file `bpe_simple_vocab_16e6.txt.gz` that the `open_clip_torch` package ships.
//!
//! Conventions (the facts open_clip implements):
//! - text is cleaned by [`clean_lower`](crate::clean::clean_lower) and split by the pattern
//!   `<start_of_text>|<end_of_text>|'s|'t|'re|'ve|'m|'ll|'d|\p{L}+|\p{N}|[^\s\p{L}\p{N}]+`
//!   (case-insensitive, leftmost alternative first; whatever matches nothing — spaces — is dropped);
//! - each piece's UTF-8 bytes are mapped to printable characters by GPT-2's byte ↔ unicode table,
//!   its last symbol gets the `</w>` end-of-word marker, and merges apply lowest rank first;
//! - vocabulary: the 256 byte characters, the same with `</w>`, the first 48,894 merges of the
//!   file (the lines after the version header), then `<start_of_text>` (49406) and
//!   `<end_of_text>` (49407): 49,408 ids;
//! - [`ClipTokenizer::tokenize`]: `[sot] + ids + [eot]`, truncated to the context length (77) with
//!   the end token kept in the last slot, padded with id 0.

use crate::clean::clean_lower;
use lgaa_tensor::{Error, Result, Tensor};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use unicode_general_category::{get_general_category, GeneralCategory as Gc};

/// The merges file name inside `open_clip_torch` (and in the weights cache).
pub const VOCAB_FILE: &str = "bpe_simple_vocab_16e6.txt.gz";
/// Merges used from the file: `49152 − 256 − 2`.
pub const NUM_MERGES: usize = 48_894;
/// CLIP's context length.
pub const CONTEXT_LENGTH: usize = 77;
const SOT: &str = "<start_of_text>";
const EOT: &str = "<end_of_text>";

/// General category L (the pattern's `\p{L}`).
fn is_letter(c: char) -> bool {
    matches!(
        get_general_category(c),
        Gc::UppercaseLetter
            | Gc::LowercaseLetter
            | Gc::TitlecaseLetter
            | Gc::ModifierLetter
            | Gc::OtherLetter
    )
}

/// General category N (the pattern's `\p{N}`).
fn is_number(c: char) -> bool {
    matches!(
        get_general_category(c),
        Gc::DecimalNumber | Gc::LetterNumber | Gc::OtherNumber
    )
}

/// General category Nd (Python's `\d` on text).
pub(crate) fn is_decimal_digit(c: char) -> bool {
    get_general_category(c) == Gc::DecimalNumber
}

/// Characters no alternative of the pattern matches: whitespace, and U+0345 (combining
/// ypogegrammeni, a mark whose case folding is the letter ι, so that under case-insensitive
/// matching it is neither in `\p{L}` nor in its complement).
fn is_unmatched(c: char) -> bool {
    c.is_whitespace() || c == '\u{345}'
}

/// Case-insensitive equality with a lower-case ASCII pattern character under simple case
/// folding (after lower-casing only `ſ` still folds onto an ASCII letter of the pattern).
fn ci_eq(c: char, p: char) -> bool {
    c.to_ascii_lowercase() == p || (p == 's' && c == 'ſ') || (p == 'k' && c == '\u{212A}')
}

fn match_ci(text: &[char], at: usize, pat: &str) -> usize {
    let mut k = at;
    for p in pat.chars() {
        match text.get(k) {
            Some(&c) if ci_eq(c, p) => k += 1,
            _ => return 0,
        }
    }
    k - at
}

/// The pieces of cleaned text, as `regex.findall` of open_clip's pattern returns them.
pub fn pre_tokenize(text: &str) -> Vec<String> {
    let c: Vec<char> = text.chars().collect();
    let mut out = vec![];
    let mut i = 0;
    while i < c.len() {
        let mut n = [SOT, EOT]
            .iter()
            .map(|s| match_ci(&c, i, s))
            .find(|&n| n > 0)
            .unwrap_or(0);
        if n == 0 && c[i] == '\'' {
            n = ["'s", "'t", "'re", "'ve", "'m", "'ll", "'d"]
                .iter()
                .map(|s| match_ci(&c, i, s))
                .find(|&n| n > 0)
                .unwrap_or(0);
        }
        if n == 0 {
            if is_letter(c[i]) {
                n = c[i..].iter().take_while(|&&x| is_letter(x)).count();
            } else if is_number(c[i]) {
                n = 1;
            } else if !is_unmatched(c[i]) {
                n = c[i..]
                    .iter()
                    .take_while(|&&x| !is_letter(x) && !is_number(x) && !is_unmatched(x))
                    .count();
            }
        }
        if n == 0 {
            i += 1;
        } else {
            out.push(c[i..i + n].iter().collect());
            i += n;
        }
    }
    out
}

/// GPT-2's reversible byte → printable character table, in vocabulary order: the printable
/// Latin-1 bytes `!`..`~`, `¡`..`¬`, `®`..`ÿ` map to themselves, the other 68 bytes to U+0100…
fn byte_table() -> Vec<(u8, char)> {
    let mut bs: Vec<u32> = (33..=126).chain(161..=172).chain(174..=255).collect();
    let mut cs = bs.clone();
    let mut n = 0;
    for b in 0..256u32 {
        if !bs.contains(&b) {
            bs.push(b);
            cs.push(256 + n);
            n += 1;
        }
    }
    bs.iter()
        .zip(&cs)
        // invariant: every value is below U+0144
        .map(|(&b, &c)| (b as u8, char::from_u32(c).unwrap()))
        .collect()
}

/// One tokenized prompt.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Tokens {
    /// `context_length` ids: start, body, end, zero padding.
    pub ids: Vec<u32>,
    /// The body was cut to fit (`[sot] + body + [eot]` was longer than the context).
    pub truncated: bool,
}

/// The CLIP BPE tokenizer.
pub struct ClipTokenizer {
    encoder: HashMap<String, u32>,
    decoder: Vec<String>,
    /// (left id, right id) → (rank, merged id).
    merges: HashMap<(u32, u32), (u32, u32)>,
    byte_char: [char; 256],
    char_byte: HashMap<char, u8>,
    /// Id of each byte character, alone and with `</w>`.
    byte_ids: HashMap<char, (u32, u32)>,
    sot: u32,
    eot: u32,
    context_length: usize,
}

impl ClipTokenizer {
    /// Reads the gzip-compressed merges file (`bpe_simple_vocab_16e6.txt.gz`).
    pub fn from_file(path: impl AsRef<Path>) -> Result<ClipTokenizer> {
        let path = path.as_ref();
        let shown = path.display().to_string();
        let io = |e: std::io::Error| Error::Io {
            context: format!("reading the CLIP vocabulary {shown}"),
            source: e,
        };
        let f = std::fs::File::open(path).map_err(io)?;
        let mut text = String::new();
        flate2::read::GzDecoder::new(f)
            .read_to_string(&mut text)
            .map_err(|e| {
                Error::file(
                    &shown,
                    format!("not a gzip-compressed UTF-8 merges file ({e})"),
                )
            })?;
        ClipTokenizer::from_merges(&text, &shown)
    }

    /// Builds the tokenizer from the merges text (`#version` line, then one `left right` pair per
    /// line); `origin` names the source in errors.
    pub fn from_merges(text: &str, origin: &str) -> Result<ClipTokenizer> {
        let lines: Vec<&str> = text.split('\n').collect();
        if lines.len() < NUM_MERGES + 1 {
            return Err(Error::file(
                origin,
                format!(
                    "{} lines: a CLIP merges file has a header and at least {NUM_MERGES} merges",
                    lines.len()
                ),
            ));
        }
        let mut pairs = Vec::with_capacity(NUM_MERGES);
        for (k, line) in lines[1..=NUM_MERGES].iter().enumerate() {
            let parts: Vec<&str> = line
                .split(crate::clean::is_py_space)
                .filter(|p| !p.is_empty())
                .collect();
            match parts.as_slice() {
                [a, b] => pairs.push((*a, *b)),
                _ => {
                    return Err(Error::file(
                        origin,
                        format!("line {}: `{line}` is not a merge `left right`", k + 2),
                    ))
                }
            }
        }
        let table = byte_table();
        let mut vocab: Vec<String> = table.iter().map(|(_, c)| c.to_string()).collect();
        vocab.extend(table.iter().map(|(_, c)| format!("{c}</w>")));
        vocab.extend(pairs.iter().map(|(a, b)| format!("{a}{b}")));
        vocab.push(SOT.into());
        vocab.push(EOT.into());
        // As Python's dict(zip(…)): a repeated string keeps its last id.
        let mut encoder = HashMap::with_capacity(vocab.len());
        for (i, v) in vocab.iter().enumerate() {
            encoder.insert(v.clone(), i as u32);
        }
        let mut merges = HashMap::with_capacity(pairs.len());
        for (rank, (a, b)) in pairs.iter().enumerate() {
            // A side that is not a vocabulary string can never be a symbol: the merge never applies.
            if let (Some(&ia), Some(&ib), Some(&im)) = (
                encoder.get(*a),
                encoder.get(*b),
                encoder.get(&format!("{a}{b}")),
            ) {
                merges.insert((ia, ib), (rank as u32, im));
            }
        }
        let mut byte_char = ['\0'; 256];
        let mut char_byte = HashMap::new();
        let mut byte_ids = HashMap::new();
        for (b, c) in &table {
            byte_char[*b as usize] = *c;
            char_byte.insert(*c, *b);
            // invariant: both strings were inserted above
            byte_ids.insert(*c, (encoder[&c.to_string()], encoder[&format!("{c}</w>")]));
        }
        Ok(ClipTokenizer {
            sot: encoder[SOT],
            eot: encoder[EOT],
            encoder,
            decoder: vocab,
            merges,
            byte_char,
            char_byte,
            byte_ids,
            context_length: CONTEXT_LENGTH,
        })
    }

    /// Another context length (77 for every CLIP model; smaller for tiny test towers).
    pub fn with_context_length(mut self, n: usize) -> Result<ClipTokenizer> {
        if n < 2 {
            return Err(Error::arg(
                "ClipTokenizer::with_context_length",
                format!("{n}: the start and end tokens need at least 2 slots"),
            ));
        }
        self.context_length = n;
        Ok(self)
    }

    pub fn vocab_size(&self) -> usize {
        self.decoder.len()
    }

    /// `<start_of_text>` (49406).
    pub fn sot(&self) -> u32 {
        self.sot
    }

    /// `<end_of_text>` (49407), the highest id: the text tower pools where the id is largest.
    pub fn eot(&self) -> u32 {
        self.eot
    }

    pub fn context_length(&self) -> usize {
        self.context_length
    }

    /// The id of a vocabulary string (`"cat</w>"`), if it is one.
    pub fn token_id(&self, token: &str) -> Option<u32> {
        self.encoder.get(token).copied()
    }

    fn bpe(&self, piece: &str, out: &mut Vec<u32>) {
        let chars: Vec<char> = piece.chars().collect();
        let n = chars.len();
        // invariant: pieces are made of byte characters, all in `byte_ids`
        let mut word: Vec<u32> = chars
            .iter()
            .enumerate()
            .map(|(k, c)| {
                let (plain, end) = self.byte_ids[c];
                if k + 1 == n {
                    end
                } else {
                    plain
                }
            })
            .collect();
        while word.len() > 1 {
            let best = word
                .windows(2)
                .filter_map(|w| {
                    self.merges
                        .get(&(w[0], w[1]))
                        .map(|&(r, m)| (r, w[0], w[1], m))
                })
                .min();
            let Some((_, a, b, m)) = best else { break };
            let mut next = Vec::with_capacity(word.len());
            let mut i = 0;
            while i < word.len() {
                if i + 1 < word.len() && word[i] == a && word[i + 1] == b {
                    next.push(m);
                    i += 2;
                } else {
                    next.push(word[i]);
                    i += 1;
                }
            }
            word = next;
        }
        out.extend(word);
    }

    /// The ids of `text` without start/end tokens (open_clip `encode`).
    pub fn encode(&self, text: &str) -> Vec<u32> {
        let mut out = vec![];
        for piece in pre_tokenize(&clean_lower(text)) {
            if piece == SOT || piece == EOT {
                out.push(self.encoder[&piece]);
                continue;
            }
            let mapped: String = piece.bytes().map(|b| self.byte_char[b as usize]).collect();
            self.bpe(&mapped, &mut out);
        }
        out
    }

    /// `[sot] + encode(text) + [eot]` in a row of `context_length` ids (see the module doc).
    pub fn tokenize(&self, text: &str) -> Tokens {
        let n = self.context_length;
        let mut ids = Vec::with_capacity(n);
        ids.push(self.sot);
        ids.extend(self.encode(text));
        ids.push(self.eot);
        let truncated = ids.len() > n;
        if truncated {
            ids.truncate(n);
            ids[n - 1] = self.eot;
        }
        ids.resize(n, 0);
        Tokens { ids, truncated }
    }

    /// `[N, context_length]` i64 ids (what the text tower reads), and which prompts were truncated.
    pub fn tokenize_batch(&self, texts: &[&str]) -> Result<(Tensor, Vec<bool>)> {
        let rows: Vec<Tokens> = texts.iter().map(|t| self.tokenize(t)).collect();
        let flat: Vec<i64> = rows
            .iter()
            .flat_map(|r| r.ids.iter().map(|&i| i as i64))
            .collect();
        let t = Tensor::from_vec(flat, &[texts.len(), self.context_length])?;
        Ok((t, rows.iter().map(|r| r.truncated).collect()))
    }

    /// Text of ids, stopping at the end token (open_clip `decode`; `</w>` becomes a space).
    pub fn decode(&self, ids: &[u32]) -> String {
        let mut bytes = vec![];
        for &id in ids {
            let Some(tok) = self.decoder.get(id as usize) else {
                continue;
            };
            let end = id == self.eot;
            for c in tok.chars() {
                // Special tokens and `</w>` are ASCII, all in the byte table.
                if let Some(&b) = self.char_byte.get(&c) {
                    bytes.push(b);
                }
            }
            if end {
                break;
            }
        }
        String::from_utf8_lossy(&bytes).replace("</w>", " ")
    }
}
