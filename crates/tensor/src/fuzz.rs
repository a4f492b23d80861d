//! A small deterministic mutation fuzzer for the readers of files from outside (safetensors,
//! pickles, torch zips, PLY, PNG/EXR, camera JSON, tars, configs). It is library code only so that
//! every crate's test suite shares one mutator; nothing in the product calls it.
//!
//! [`run`] takes valid seed files, applies 1–3 stacked [`Mutation`]s per case (bit flips, byte
//! overwrites, truncations, inserted/duplicated/deleted chunks, binary length fields overwritten
//! with huge values, decimal numbers in text headers replaced by huge or negative ones, plus any
//! format-specific structured mutation the caller adds), feeds each case to the reader under
//! `catch_unwind` and fails, naming format, case and mutations, on any panic. A mutated file may
//! still be valid, so a reader may return `Ok`, but the caller bounds how many cases may be
//! accepted: a reader that accepts garbage fails the suite.
//!
//! An out-of-memory abort cannot be caught, so [`LimitAlloc`] (a test binary's global allocator)
//! refuses, while a case runs, any single allocation above `64 × input + 16 MiB` and prints the
//! format and case before the process aborts.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;
use std::fmt;
use std::io::Write;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

/// SplitMix64: tiny, fixed-seed, good enough to pick mutations.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E3779B97F4A7C15);
        crate::rng::mix64(self.0)
    }
    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n.max(1) as u64) as usize
    }
    /// One of `items`, which must not be empty.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.below(items.len())]
    }
}

/// Values that break size arithmetic: overflow on multiplication, sign flips, off-by-one.
pub const HUGE: &[u64] = &[
    u64::MAX,
    u64::MAX - 7,
    1 << 63,
    u32::MAX as u64,
    1 << 32,
    1 << 31,
    (1 << 31) - 1,
    1 << 40,
    0,
    1,
];

/// Decimal replacements for numbers found in text headers.
pub const HUGE_TEXT: &[&str] = &[
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775808",
    "4294967295",
    "4294967296",
    "2147483648",
    "1000000000000",
    "-1",
    "0",
    "1e300",
    "99999999999999999999999999",
];

/// One edit of a file.
#[derive(Clone, Debug)]
pub enum Mutation {
    BitFlip {
        at: usize,
        bit: u8,
    },
    SetByte {
        at: usize,
        value: u8,
    },
    Truncate {
        len: usize,
    },
    Insert {
        at: usize,
        len: usize,
    },
    Duplicate {
        from: usize,
        len: usize,
        to: usize,
    },
    Delete {
        at: usize,
        len: usize,
    },
    /// A little-endian integer of `width` bytes at `at` set to `value` (a length field, a count).
    SetInt {
        at: usize,
        width: usize,
        value: u64,
    },
    /// The decimal number at `at..at + len` replaced by `text` (`element vertex N`, JSON shapes).
    SetNumber {
        at: usize,
        len: usize,
        text: String,
    },
    /// A format-specific edit, described by the caller.
    Structured(String),
}

impl fmt::Display for Mutation {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Mutation::BitFlip { at, bit } => write!(f, "flip bit {bit} of byte {at}"),
            Mutation::SetByte { at, value } => write!(f, "byte {at} = 0x{value:02x}"),
            Mutation::Truncate { len } => write!(f, "truncate to {len} bytes"),
            Mutation::Insert { at, len } => write!(f, "insert {len} random bytes at {at}"),
            Mutation::Duplicate { from, len, to } => {
                write!(f, "copy {len} bytes from {from} to {to}")
            }
            Mutation::Delete { at, len } => write!(f, "delete {len} bytes at {at}"),
            Mutation::SetInt { at, width, value } => {
                write!(f, "u{} at byte {at} = {value}", 8 * width)
            }
            Mutation::SetNumber { at, len, text } => {
                write!(f, "number at byte {at} ({len} chars) = {text}")
            }
            Mutation::Structured(d) => f.write_str(d),
        }
    }
}

/// Byte ranges of the decimal numbers in `data` (the digits of text headers).
fn numbers(data: &[u8]) -> Vec<(usize, usize)> {
    let mut out = vec![];
    let mut i = 0;
    while i < data.len() {
        if data[i].is_ascii_digit() {
            let s = i;
            while i < data.len() && data[i].is_ascii_digit() {
                i += 1;
            }
            out.push((s, i - s));
        } else {
            i += 1;
        }
    }
    out
}

/// Applies one random generic mutation to `data`; `focus` (a prefix length, e.g. the header) is
/// where half of the edits land, since that is where the sizes live.
pub fn mutate(rng: &mut Rng, data: &mut Vec<u8>, focus: usize) -> Mutation {
    let n = data.len();
    let span = if focus > 0 && rng.below(2) == 0 {
        focus.min(n)
    } else {
        n
    };
    let at = |rng: &mut Rng| rng.below(span.max(1));
    let m = match rng.below(9) {
        0 | 1 if n > 0 => Mutation::BitFlip {
            at: at(rng),
            bit: rng.below(8) as u8,
        },
        2 if n > 0 => Mutation::SetByte {
            at: at(rng),
            value: *rng.pick(&[0u8, 0xff, 0x7f, 0x80, b'0', b'9', b'\n', b'-']),
        },
        3 => Mutation::Truncate { len: rng.below(n) },
        4 => Mutation::Insert {
            at: rng.below(n + 1),
            len: 1 + rng.below(64),
        },
        5 if n > 1 => {
            let from = rng.below(n);
            Mutation::Duplicate {
                from,
                len: 1 + rng.below((n - from).min(256)),
                to: rng.below(n + 1),
            }
        }
        6 if n > 1 => {
            let at = rng.below(n);
            Mutation::Delete {
                at,
                len: 1 + rng.below((n - at).min(64)),
            }
        }
        7 => {
            let nums = numbers(&data[..span]);
            if nums.is_empty() {
                return mutate(rng, data, 0);
            }
            let (at, len) = *rng.pick(&nums);
            Mutation::SetNumber {
                at,
                len,
                text: rng.pick(HUGE_TEXT).to_string(),
            }
        }
        _ if n >= 2 => {
            let width = *rng.pick(&[2usize, 4, 8]).min(&n);
            // Length fields are usually aligned to their width; try both.
            let mut a = rng.below(span.saturating_sub(width - 1).max(1));
            if rng.below(2) == 0 {
                a -= a % width;
            }
            Mutation::SetInt {
                at: a,
                width,
                value: *rng.pick(HUGE),
            }
        }
        _ => Mutation::Insert { at: 0, len: 1 },
    };
    apply(rng, data, &m);
    m
}

fn apply(rng: &mut Rng, data: &mut Vec<u8>, m: &Mutation) {
    match *m {
        Mutation::BitFlip { at, bit } => data[at] ^= 1 << bit,
        Mutation::SetByte { at, value } => data[at] = value,
        Mutation::Truncate { len } => data.truncate(len),
        Mutation::Insert { at, len } => {
            let bytes: Vec<u8> = (0..len).map(|_| rng.next_u64() as u8).collect();
            data.splice(at..at, bytes);
        }
        Mutation::Duplicate { from, len, to } => {
            let chunk = data[from..from + len].to_vec();
            data.splice(to..to, chunk);
        }
        Mutation::Delete { at, len } => {
            data.drain(at..at + len);
        }
        Mutation::SetInt { at, width, value } => {
            data[at..at + width].copy_from_slice(&value.to_le_bytes()[..width]);
        }
        Mutation::SetNumber { at, len, ref text } => {
            data.splice(at..at + len, text.bytes());
        }
        Mutation::Structured(_) => {}
    }
}

/// A format-specific mutation: edits the bytes and describes the edit, or returns `None` when it
/// does not apply to this input.
pub type Structured<'a> = &'a dyn Fn(&mut Rng, &mut Vec<u8>) -> Option<String>;

/// What a fuzz run saw.
#[derive(Debug, Default)]
pub struct Report {
    pub cases: usize,
    pub rejected: usize,
    pub accepted: usize,
}

/// One fuzz campaign over a format.
pub struct Campaign<'a> {
    pub format: &'static str,
    pub seeds: Vec<Vec<u8>>,
    pub cases: usize,
    pub seed: u64,
    /// Bytes at the start of the file where half of the generic edits land (0: anywhere).
    pub focus: usize,
    pub structured: Vec<Structured<'a>>,
}

impl<'a> Campaign<'a> {
    pub fn new(format: &'static str, seeds: Vec<Vec<u8>>) -> Campaign<'a> {
        Campaign {
            format,
            seeds,
            cases: 3000,
            seed: 0x5EED,
            focus: 0,
            structured: vec![],
        }
    }

    /// Runs every case through `read` (which returns whether the reader accepted the bytes) and
    /// panics, naming the format, case and mutations, if the reader panicked or, with
    /// [`LimitAlloc`] installed, allocated beyond the input's bound. Then checks that at least
    /// `min_rejected` of the cases were rejected.
    pub fn run(&self, min_rejected: f64, mut read: impl FnMut(&[u8]) -> bool) -> Report {
        assert!(!self.seeds.is_empty(), "{}: no seed files", self.format);
        let mut rng = Rng::new(self.seed);
        let mut report = Report::default();
        for case in 0..self.cases {
            let seed = &self.seeds[case % self.seeds.len()];
            let mut data = seed.clone();
            let mut done = vec![];
            for _ in 0..1 + rng.below(3) {
                if !self.structured.is_empty() && rng.below(3) == 0 {
                    let s = rng.below(self.structured.len());
                    if let Some(d) = (self.structured[s])(&mut rng, &mut data) {
                        done.push(Mutation::Structured(d));
                        continue;
                    }
                }
                done.push(mutate(&mut rng, &mut data, self.focus));
            }
            let what = || {
                let ms: Vec<String> = done.iter().map(|m| m.to_string()).collect();
                format!(
                    "{} case {case} (seed file {}): {}",
                    self.format,
                    case % self.seeds.len(),
                    ms.join("; ")
                )
            };
            arm(self.format, case, data.len());
            let r = catch_unwind(AssertUnwindSafe(|| read(&data)));
            disarm();
            match r {
                Ok(true) => report.accepted += 1,
                Ok(false) => report.rejected += 1,
                Err(p) => {
                    let msg = p
                        .downcast_ref::<String>()
                        .cloned()
                        .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                        .unwrap_or_default();
                    panic!("{}: the reader panicked: {msg}", what());
                }
            }
            report.cases += 1;
        }
        let frac = report.rejected as f64 / report.cases as f64;
        assert!(
            frac >= min_rejected,
            "{}: only {} of {} mutated files were rejected (at least {:.0}% expected): the reader \
             accepts garbage",
            self.format,
            report.rejected,
            report.cases,
            100.0 * min_rejected
        );
        report
    }
}

/// A fresh folder for the files a campaign writes (one per case), removed on drop: in RAM under
/// `/dev/shm` where there is one, since writing thousands of small files to a disk-backed temp
/// dir can take longer than reading them.
pub struct ScratchDir(PathBuf);

impl ScratchDir {
    pub fn new(name: &str) -> ScratchDir {
        let shm = Path::new("/dev/shm");
        let base = if shm.is_dir() {
            shm.to_path_buf()
        } else {
            std::env::temp_dir()
        };
        let p = base.join(format!("lgaa-fuzz-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&p);
        std::fs::create_dir_all(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        ScratchDir(p)
    }
    pub fn path(&self) -> &Path {
        &self.0
    }
}

impl Drop for ScratchDir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

thread_local! {
    /// The single-allocation limit of the case running on this thread (0: none).
    static LIMIT: Cell<usize> = const { Cell::new(0) };
    static CASE: Cell<usize> = const { Cell::new(0) };
    static FORMAT: Cell<&'static str> = const { Cell::new("") };
}

fn arm(format: &'static str, case: usize, input: usize) {
    FORMAT.with(|f| f.set(format));
    CASE.with(|c| c.set(case));
    LIMIT.with(|l| l.set(input.saturating_mul(64).saturating_add(16 << 20)));
}

fn disarm() {
    LIMIT.with(|l| l.set(0));
}

/// A global allocator for fuzz test binaries: the system allocator, except that while a fuzz case
/// runs on this thread one allocation above the case's bound is refused (the process then aborts
/// with the format and case printed, instead of swapping or being killed by the OOM killer).
pub struct LimitAlloc;

fn over_limit(size: usize) -> bool {
    // `try_with`: thread-local storage may be gone while a thread shuts down.
    let limit = LIMIT.try_with(|l| l.get()).unwrap_or(0);
    if limit == 0 || size <= limit {
        return false;
    }
    LIMIT.with(|l| l.set(0)); // the message below must not trip the limit again
    let fmt = FORMAT.with(|f| f.get());
    let case = CASE.with(|c| c.get());
    // Straight to the stream, not `eprintln!`: the test harness captures that, and the capture
    // is lost when the process aborts a moment later.
    let _ = writeln!(
        std::io::stderr(),
        "fuzz {fmt} case {case}: one allocation of {size} bytes exceeds the bound of {limit} \
         bytes for this input (a size taken from the file unchecked)"
    );
    true
}

// SAFETY: defers to the system allocator; only refuses (returns null) oversized requests.
unsafe impl GlobalAlloc for LimitAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if over_limit(layout.size()) {
            return std::ptr::null_mut();
        }
        System.alloc(layout)
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        if over_limit(layout.size()) {
            return std::ptr::null_mut();
        }
        System.alloc_zeroed(layout)
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        System.dealloc(ptr, layout)
    }
    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        if over_limit(new_size) {
            return std::ptr::null_mut();
        }
        System.realloc(ptr, layout, new_size)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mutations_are_deterministic_and_change_the_input() {
        let seed: Vec<u8> = b"ply\nelement vertex 12\nend_header\n".to_vec();
        let run = || {
            let mut rng = Rng::new(7);
            (0..200)
                .map(|_| {
                    let mut d = seed.clone();
                    let m = mutate(&mut rng, &mut d, 0);
                    (d, m.to_string())
                })
                .collect::<Vec<_>>()
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b);
        let changed = a.iter().filter(|(d, _)| *d != seed).count();
        assert!(
            changed > 180,
            "{changed} of 200 mutations changed the input"
        );
        // The vertex count is replaced by huge decimal numbers in some of the cases.
        let huge = a
            .iter()
            .filter(|(d, _)| {
                HUGE_TEXT[..7]
                    .iter()
                    .any(|h| d.windows(h.len()).any(|w| w == h.as_bytes()))
            })
            .count();
        assert!(huge > 0, "no huge vertex count in 200 mutations");
    }

    #[test]
    fn a_reader_that_accepts_garbage_fails_the_campaign() {
        let c = Campaign::new("always-ok", vec![vec![1, 2, 3, 4, 5, 6, 7, 8]]);
        let r = catch_unwind(AssertUnwindSafe(|| c.run(0.5, |_| true)));
        assert!(r.is_err());
        let r = catch_unwind(AssertUnwindSafe(|| {
            c.run(0.5, |d| d.len() == 99 || d[0] < 1)
        }));
        assert!(r.is_err(), "a panicking reader fails the campaign");
    }
}
