//! Weights files carry their origin in their `source` metadata (written by `lgaa weights …`); a
//! file without one, or one of randomly drawn weights, is refused where pretrained ones are meant.

use lgaa_tensor::{Error, Result};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

/// Set by benchmarks, which may run on randomly drawn weights (see [`check_provenance`]).
static ALLOW_RANDOM: AtomicBool = AtomicBool::new(false);

/// Lets this process load weight files marked as randomly drawn: for benchmarks only, whose
/// timings do not depend on the values (`lgaa bench` calls it).
pub fn allow_random_weights() {
    ALLOW_RANDOM.store(true, Ordering::SeqCst);
}

/// A pretrained-weights file must say where it came from (`source` metadata, written by
/// `lgaa weights …`), and one marked as randomly drawn (`source = "random …"`, as the GPU benchmark
/// makes) is never taken for the real one outside a benchmark: both are errors naming the file.
pub fn check_provenance(path: &Path, metadata: &BTreeMap<String, String>) -> Result<()> {
    let shown = path.display();
    match metadata.get("source") {
        None => Err(Error::file(
            shown,
            "no `source` metadata: not a weights file written by `lgaa weights` (create it with `lgaa weights lpips`)",
        )),
        Some(s) if s.starts_with("random") && !ALLOW_RANDOM.load(Ordering::SeqCst) => {
            Err(Error::file(
                shown,
                format!(
                    "holds randomly drawn weights (source: \"{s}\"), made for benchmarks only: \
                     fetch the pretrained ones with `lgaa weights lpips` into a weights folder of their own"
                ),
            ))
        }
        Some(_) => Ok(()),
    }
}
