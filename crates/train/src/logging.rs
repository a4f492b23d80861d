//! Log events of the binaries through `tracing`: one line per event on stderr, `RUST_LOG` picks
//! the levels (`RUST_LOG=debug`, `RUST_LOG=lgaa_train=debug,info`; default `info`).
//!
//! At the default level the lines are what the commands always printed: `<program>: <message>`
//! (`lgaa-train: resumed from …`, `lgaa synth: object 1/6 …`). Warnings already say so in their
//! message (the messages are unchanged), so only `debug` and `trace` lines add their level.
//! Lines go through [`lgaa_progress::with_bars_suspended`], above any progress bar.

use std::fmt;
use std::io::Write;
use tracing::{Event, Level, Subscriber};
use tracing_subscriber::fmt::format::Writer;
use tracing_subscriber::fmt::{FmtContext, FormatEvent, FormatFields};
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::EnvFilter;

struct Line {
    program: String,
}

impl<S, N> FormatEvent<S, N> for Line
where
    S: Subscriber + for<'a> LookupSpan<'a>,
    N: for<'a> FormatFields<'a> + 'static,
{
    fn format_event(
        &self,
        ctx: &FmtContext<'_, S, N>,
        mut w: Writer<'_>,
        event: &Event<'_>,
    ) -> fmt::Result {
        write!(w, "{}: ", self.program)?;
        let level = *event.metadata().level();
        if level > Level::INFO {
            write!(w, "{level} {}: ", event.metadata().target())?;
        }
        ctx.field_format().format_fields(w.by_ref(), event)?;
        writeln!(w)
    }
}

/// Stderr, with the progress bars cleared while a line is written.
struct Stderr;

impl Write for Stderr {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        lgaa_progress::with_bars_suspended(|| {
            let mut e = std::io::stderr().lock();
            e.write_all(buf)?;
            e.flush()
        })?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// Installs the subscriber for this process; `program` starts every line (`lgaa-train`,
/// `lgaa synth`). A second call (tests running commands in-process) keeps the first subscriber.
pub fn init(program: &str) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(|| Stderr)
        .event_format(Line {
            program: program.to_string(),
        })
        .try_init();
}
