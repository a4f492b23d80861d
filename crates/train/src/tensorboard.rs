//! TensorBoard event files: `lgaa-train` writes every scalar of `metrics.jsonl` and the validation
//! images under `out_dir/tb/`, so `tensorboard --logdir runs` shows the runs.
//!
//! The format is TensorFlow's: a file of TFRecords (u64 little-endian payload length, the masked
//! CRC32C of those 8 bytes, the payload, the masked CRC32C of the payload), each payload an `Event`
//! protobuf. The first record carries `file_version = "brain.Event:2"`, which the readers require.
//! The protobufs are encoded by hand: five write-only messages with a dozen fields (below, with
//! their field numbers from tensorboard's `event.proto` / `summary.proto`) need no code generator
//! and no protobuf runtime; `tests/reference/read_tensorboard.py` reads our files back with
//! tensorboard's own reader (`crates/train/tests/tensorboard.rs`).
//!
//! A resumed run opens a new file in the same folder (what TensorFlow's writers do: the readers
//! read a folder's files in name order) and first writes a `SessionLog { status: START }` at the
//! step it continues from, so that TensorBoard drops the steps the interrupted run logged after its
//! last checkpoint, as `metrics.jsonl` drops them.

use lgaa_tensor::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// CRC32C (Castagnoli) rotated and offset as TFRecord stores it, so that a CRC of data that itself
/// holds CRCs does not degenerate (TensorFlow's `crc32c::Mask`).
pub fn masked_crc32c(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// One TFRecord around `payload`.
pub fn frame_record(payload: &[u8]) -> Vec<u8> {
    let len = (payload.len() as u64).to_le_bytes();
    let mut out = Vec::with_capacity(payload.len() + 16);
    out.extend_from_slice(&len);
    out.extend_from_slice(&masked_crc32c(&len).to_le_bytes());
    out.extend_from_slice(payload);
    out.extend_from_slice(&masked_crc32c(payload).to_le_bytes());
    out
}

/// Protobuf wire format: just what the messages below use.
mod pb {
    pub fn varint(out: &mut Vec<u8>, mut v: u64) {
        while v >= 0x80 {
            out.push((v as u8) | 0x80);
            v >>= 7;
        }
        out.push(v as u8);
    }
    fn key(out: &mut Vec<u8>, field: u32, wire: u8) {
        varint(out, (u64::from(field) << 3) | u64::from(wire));
    }
    /// int32/int64/enum: negative values are sign-extended to 64 bits, as protobuf does.
    pub fn int(out: &mut Vec<u8>, field: u32, v: i64) {
        key(out, field, 0);
        varint(out, v as u64);
    }
    pub fn double(out: &mut Vec<u8>, field: u32, v: f64) {
        key(out, field, 1);
        out.extend_from_slice(&v.to_le_bytes());
    }
    pub fn float(out: &mut Vec<u8>, field: u32, v: f32) {
        key(out, field, 5);
        out.extend_from_slice(&v.to_le_bytes());
    }
    pub fn bytes(out: &mut Vec<u8>, field: u32, v: &[u8]) {
        key(out, field, 2);
        varint(out, v.len() as u64);
        out.extend_from_slice(v);
    }
}

/// What a `Summary.Value` holds.
pub enum Value<'a> {
    Scalar(f32),
    /// A PNG with its size and channel count (`colorspace`: 1 grey, 2 grey + alpha, 3 RGB, 4 RGBA).
    Png {
        height: u32,
        width: u32,
        colorspace: u32,
        png: &'a [u8],
    },
}

/// `Event { wall_time = 1, step = 2, summary = 5 { value = 1 { tag = 1, simple_value = 2,
/// image = 4 { height = 1, width = 2, colorspace = 3, encoded_image_string = 4 } } } }`.
pub fn summary_event(wall_time: f64, step: i64, values: &[(&str, Value)]) -> Vec<u8> {
    let mut summary = vec![];
    for (tag, v) in values {
        let mut val = vec![];
        pb::bytes(&mut val, 1, tag.as_bytes());
        match v {
            Value::Scalar(x) => pb::float(&mut val, 2, *x),
            Value::Png {
                height,
                width,
                colorspace,
                png,
            } => {
                let mut img = vec![];
                pb::int(&mut img, 1, i64::from(*height));
                pb::int(&mut img, 2, i64::from(*width));
                pb::int(&mut img, 3, i64::from(*colorspace));
                pb::bytes(&mut img, 4, png);
                pb::bytes(&mut val, 4, &img);
            }
        }
        pb::bytes(&mut summary, 1, &val);
    }
    let mut ev = vec![];
    pb::double(&mut ev, 1, wall_time);
    pb::int(&mut ev, 2, step);
    pb::bytes(&mut ev, 5, &summary);
    ev
}

/// `Event { wall_time = 1, step = 2, file_version = 3 }`: the first record of every file.
pub fn file_version_event(wall_time: f64) -> Vec<u8> {
    let mut ev = vec![];
    pb::double(&mut ev, 1, wall_time);
    pb::int(&mut ev, 2, 0);
    pb::bytes(&mut ev, 3, b"brain.Event:2");
    ev
}

/// `Event { wall_time = 1, step = 2, session_log = 7 { status = 1: START = 1 } }`: TensorBoard
/// discards what an earlier file logged at `step` and after.
pub fn session_start_event(wall_time: f64, step: i64) -> Vec<u8> {
    let mut log = vec![];
    pb::int(&mut log, 1, 1);
    let mut ev = vec![];
    pb::double(&mut ev, 1, wall_time);
    pb::int(&mut ev, 2, step);
    pb::bytes(&mut ev, 7, &log);
    ev
}

fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// An open event file.
pub struct EventWriter {
    file: std::io::BufWriter<std::fs::File>,
    path: PathBuf,
}

impl EventWriter {
    /// A new `events.out.tfevents.<unix secs>.<hostname>` in `dir` (created if missing); a name
    /// already taken (two runs within a second) gets a `.N` suffix, which sorts after it.
    pub fn create(dir: &Path) -> Result<EventWriter> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            context: format!("creating {}", dir.display()),
            source,
        })?;
        let wall = now();
        let host = gethostname::gethostname()
            .to_string_lossy()
            .replace('/', "_");
        let base = format!("events.out.tfevents.{}.{host}", wall as u64);
        let mut n = 0;
        let (file, path) = loop {
            let name = if n == 0 {
                base.clone()
            } else {
                format!("{base}.{n}")
            };
            let path = dir.join(name);
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(f) => break (f, path),
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => n += 1,
                Err(source) => {
                    return Err(Error::Io {
                        context: format!("creating {}", path.display()),
                        source,
                    })
                }
            }
        };
        let mut w = EventWriter {
            file: std::io::BufWriter::new(file),
            path,
        };
        w.record(&file_version_event(wall))?;
        Ok(w)
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, payload: &[u8]) -> Result<()> {
        self.file
            .write_all(&frame_record(payload))
            .map_err(|source| Error::Io {
                context: format!("writing {}", self.path.display()),
                source,
            })
    }

    /// Marks a resumed run continuing at `step` (see the module comment).
    pub fn session_start(&mut self, step: u64) -> Result<()> {
        self.record(&session_start_event(now(), step as i64))
    }

    /// One event holding every `(tag, value)` of `step`.
    pub fn scalars(&mut self, step: u64, values: &[(String, f64)]) -> Result<()> {
        let v: Vec<(&str, Value)> = values
            .iter()
            .map(|(t, x)| (t.as_str(), Value::Scalar(*x as f32)))
            .collect();
        self.record(&summary_event(now(), step as i64, &v))
    }

    /// A PNG file as an image summary under `tag` (its size and channels from its header).
    pub fn png_file(&mut self, tag: &str, step: u64, path: &Path) -> Result<()> {
        let png = std::fs::read(path).map_err(|source| Error::Io {
            context: format!("reading {}", path.display()),
            source,
        })?;
        let reader = image::ImageReader::with_format(
            std::io::Cursor::new(&png[..]),
            image::ImageFormat::Png,
        );
        let decoder = reader
            .into_decoder()
            .map_err(|e| Error::file(path.display(), format!("not a readable PNG: {e}")))?;
        let (width, height) = image::ImageDecoder::dimensions(&decoder);
        let colorspace = u32::from(image::ImageDecoder::color_type(&decoder).channel_count());
        let v = Value::Png {
            height,
            width,
            colorspace,
            png: &png,
        };
        self.record(&summary_event(now(), step as i64, &[(tag, v)]))
    }

    /// Pushes what is buffered to the file (after each step, so a live TensorBoard sees it).
    pub fn flush(&mut self) -> Result<()> {
        self.file.flush().map_err(|source| Error::Io {
            context: format!("writing {}", self.path.display()),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RFC 3720 (iSCSI) appendix B.4: CRC32C of 32 zero bytes is 0x8a9136aa; the mask is
    /// TensorFlow's `((crc >> 15) | (crc << 17)) + 0xa282ead8`, written out here independently.
    // The mask is spelled with shifts as TensorFlow writes it, not as our `rotate_right`.
    #[allow(clippy::manual_rotate)]
    #[test]
    fn record_framing_uses_the_masked_crc32c_of_rfc_3720() {
        let zeros = [0u8; 32];
        assert_eq!(crc32c::crc32c(&zeros), 0x8a91_36aa);
        let crc = 0x8a91_36aau32;
        let want = ((crc >> 15) | (crc << 17)).wrapping_add(0xa282_ead8);
        assert_eq!(masked_crc32c(&zeros), want);
        let rec = frame_record(&zeros);
        assert_eq!(rec.len(), 8 + 4 + 32 + 4);
        assert_eq!(&rec[..8], &32u64.to_le_bytes());
        let len_crc = crc32c::crc32c(&32u64.to_le_bytes());
        let len_mask = ((len_crc >> 15) | (len_crc << 17)).wrapping_add(0xa282_ead8);
        assert_eq!(&rec[8..12], &len_mask.to_le_bytes());
        assert_eq!(&rec[12..44], &zeros);
        assert_eq!(&rec[44..], &want.to_le_bytes());
    }

    /// The bytes of a scalar event, field by field, as protoc encodes
    /// `Event { wall_time: 1.5, step: 300, summary { value { tag: "loss", simple_value: 0.25 } } }`.
    #[test]
    fn a_scalar_event_encodes_as_protobuf() {
        let ev = summary_event(1.5, 300, &[("loss", Value::Scalar(0.25))]);
        let mut want = vec![0x09];
        want.extend_from_slice(&1.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 0xac, 0x02]); // step 300 = varint ac 02
        want.extend_from_slice(&[0x2a, 13, 0x0a, 11, 0x0a, 4]);
        want.extend_from_slice(b"loss");
        want.push(0x15);
        want.extend_from_slice(&0.25f32.to_le_bytes());
        assert_eq!(ev, want);
    }
}
