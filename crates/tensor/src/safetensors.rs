//! safetensors load (memory-mapped; zero-copy when a tensor's bytes are aligned for its dtype) and
//! save, all dtypes. Format: u64 little-endian header length, JSON header
//! `{name: {dtype, shape, data_offsets: [begin, end]}, "__metadata__": {…}}`, then the data.

use crate::storage::CpuStorage;
use crate::{DType, Error, Result, Tensor};
use std::collections::BTreeMap;
use std::io::Write;
use std::path::Path;
use std::sync::Arc;

/// Tensors of a safetensors file, in name order.
pub struct SafeTensors {
    pub tensors: BTreeMap<String, Tensor>,
    pub metadata: BTreeMap<String, String>,
}

impl SafeTensors {
    pub fn get(&self, name: &str) -> Result<&Tensor> {
        self.tensors
            .get(name)
            .ok_or_else(|| Error::arg("safetensors", format!("no tensor named `{name}`")))
    }
}

pub fn load(path: impl AsRef<Path>) -> Result<SafeTensors> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::Io {
        context: format!("opening {shown}"),
        source: e,
    })?;
    // SAFETY: the mapping is read-only; a file truncated underneath us is the usual mmap caveat.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| Error::Io {
        context: format!("mapping {shown}"),
        source: e,
    })?;
    let map = Arc::new(map);
    parse(map, &shown)
}

fn parse(map: Arc<memmap2::Mmap>, shown: &str) -> Result<SafeTensors> {
    let bad = |d: String| Error::file(shown, d);
    if map.len() < 8 {
        return Err(bad(format!("not a safetensors file: {} bytes", map.len())));
    }
    let hlen = u64::from_le_bytes(map[..8].try_into().unwrap()) as usize; // invariant: 8 bytes checked
    if hlen > map.len() - 8 || hlen > 100 << 20 {
        return Err(bad(format!(
            "header length {hlen} exceeds the file size {}",
            map.len()
        )));
    }
    let header: serde_json::Value = serde_json::from_slice(&map[8..8 + hlen])
        .map_err(|e| bad(format!("header is not JSON: {e}")))?;
    let obj = header
        .as_object()
        .ok_or_else(|| bad("header is not a JSON object".into()))?;
    let data_start = 8 + hlen;
    let mut tensors = BTreeMap::new();
    let mut metadata = BTreeMap::new();
    for (name, info) in obj {
        if name == "__metadata__" {
            if let Some(m) = info.as_object() {
                for (k, v) in m {
                    metadata.insert(k.clone(), v.as_str().unwrap_or_default().to_string());
                }
            }
            continue;
        }
        let field = |f: &str| {
            info.get(f)
                .ok_or_else(|| bad(format!("tensor `{name}`: missing `{f}`")))
        };
        let dts = field("dtype")?.as_str().unwrap_or("");
        let dtype = DType::from_safetensors_name(dts)
            .ok_or_else(|| bad(format!("tensor `{name}`: unsupported dtype `{dts}`")))?;
        let shape: Vec<usize> = field("shape")?
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_u64().map(|x| x as usize)).collect())
            .ok_or_else(|| bad(format!("tensor `{name}`: bad shape")))?;
        let offs: Vec<usize> = field("data_offsets")?
            .as_array()
            .and_then(|a| a.iter().map(|v| v.as_u64().map(|x| x as usize)).collect())
            .ok_or_else(|| bad(format!("tensor `{name}`: bad data_offsets")))?;
        // Sizes from the header are checked, not trusted: a product that overflows or offsets past
        // the end of the file are errors before anything is mapped or copied.
        let n = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .filter(|n| n.checked_mul(dtype.size_in_bytes()).is_some())
            .ok_or_else(|| bad(format!("tensor `{name}`: shape {shape:?} overflows")))?;
        let data_len = map.len() - data_start;
        if offs.len() != 2
            || offs[1] < offs[0]
            || offs[1] - offs[0] != n * dtype.size_in_bytes()
            || offs[1] > data_len
        {
            return Err(bad(format!("tensor `{name}`: data_offsets {offs:?} do not hold {shape:?} {dtype} within the {data_len} data bytes of the file")));
        }
        let start = data_start + offs[0];
        let storage = match CpuStorage::mapped(map.clone(), start, n, dtype) {
            Ok(s) => s,
            Err(_) => {
                // Unaligned: copy into an owned, aligned vector.
                let bytes = &map[start..start + n * dtype.size_in_bytes()];
                crate::with_dtype!(dtype, T => {
                    let mut v: Vec<T> = vec![<T as crate::Element>::zero_elem(); n];
                    bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(bytes);
                    CpuStorage::from_vec(v)
                })
            }
        };
        tensors.insert(name.clone(), Tensor::from_cpu(storage, &shape));
    }
    Ok(SafeTensors { tensors, metadata })
}

/// Writes atomically: to `<path>.tmp`, then renamed over `path`.
pub fn save(
    path: impl AsRef<Path>,
    tensors: &[(&str, &Tensor)],
    metadata: &BTreeMap<String, String>,
) -> Result<()> {
    let path = path.as_ref();
    let shown = path.display().to_string();
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert(
            "__metadata__".into(),
            serde_json::to_value(metadata).unwrap(),
        ); // invariant: strings serialise
    }
    let mut blobs = Vec::with_capacity(tensors.len());
    let mut offset = 0usize;
    let mut sorted: Vec<_> = tensors.to_vec();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    for (name, t) in &sorted {
        let t = t.to_device(&crate::Device::Cpu)?.contiguous()?;
        let bytes = crate::with_dtype!(t.dtype(), T => bytemuck::cast_slice::<T, u8>(&t.cpu_data::<T>("safetensors::save")?).to_vec());
        header.insert(
            name.to_string(),
            serde_json::json!({"dtype": t.dtype().safetensors_name(), "shape": t.shape(), "data_offsets": [offset, offset + bytes.len()]}),
        );
        offset += bytes.len();
        blobs.push(bytes);
    }
    let mut h = serde_json::to_vec(&serde_json::Value::Object(header)).unwrap(); // invariant: JSON values serialise
                                                                                 // Pad the header with spaces so the data section starts 8-byte aligned (zero-copy loads).
    while (8 + h.len()) % 8 != 0 {
        h.push(b' ');
    }
    let tmp = path.with_extension("safetensors.tmp");
    let io = |e: std::io::Error| Error::Io {
        context: format!("writing {shown}"),
        source: e,
    };
    {
        let mut f = std::io::BufWriter::new(std::fs::File::create(&tmp).map_err(io)?);
        f.write_all(&(h.len() as u64).to_le_bytes()).map_err(io)?;
        f.write_all(&h).map_err(io)?;
        for b in &blobs {
            f.write_all(b).map_err(io)?;
        }
        f.into_inner()
            .map_err(|e| io(e.into_error()))?
            .sync_all()
            .map_err(io)?;
    }
    std::fs::rename(&tmp, path).map_err(io)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use half::{bf16, f16};

    #[test]
    fn save_load_round_trips_every_dtype_and_maps_aligned_data() {
        let dir = std::env::temp_dir().join(format!("lgaa-st-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("t.safetensors");
        let a = Tensor::from_vec(vec![1.5f32, -2.0, 3.25, 4.0, 5.0, 6.0], &[2, 3]).unwrap();
        let b = Tensor::from_vec(vec![1e-300f64, 2.0], &[2]).unwrap();
        let c = Tensor::from_vec(vec![f16::from_f32(0.5), f16::from_f32(-1.0)], &[2, 1]).unwrap();
        let d = Tensor::from_vec(vec![bf16::from_f32(3.0)], &[1]).unwrap();
        let e = Tensor::from_vec(vec![7u32, 8, 9], &[3]).unwrap();
        let f = Tensor::from_vec(vec![-5i64], &[1]).unwrap();
        let at = a.t().unwrap();
        save(
            &p,
            &[
                ("a", &at),
                ("b", &b),
                ("c", &c),
                ("d", &d),
                ("e", &e),
                ("f", &f),
            ],
            &BTreeMap::new(),
        )
        .unwrap();
        let st = load(&p).unwrap();
        assert_eq!(
            st.get("a").unwrap().to_vec::<f32>().unwrap(),
            at.to_vec::<f32>().unwrap()
        );
        assert_eq!(st.get("a").unwrap().shape(), &[3, 2]);
        assert_eq!(
            st.get("b").unwrap().to_vec::<f64>().unwrap(),
            vec![1e-300, 2.0]
        );
        assert_eq!(
            st.get("c").unwrap().to_vec::<f32>().unwrap(),
            vec![0.5, -1.0]
        );
        assert_eq!(st.get("d").unwrap().to_vec::<f32>().unwrap(), vec![3.0]);
        assert_eq!(st.get("e").unwrap().to_vec::<u32>().unwrap(), vec![7, 8, 9]);
        assert_eq!(st.get("f").unwrap().to_vec::<i64>().unwrap(), vec![-5]);
        let mapped = |n: &str| matches!(&**st.get(n).unwrap().storage(), crate::Storage::Cpu(s) if s.is_mapped());
        assert!(
            mapped("a") && mapped("b"),
            "aligned tensors are memory-mapped"
        );
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn corrupt_files_name_the_problem() {
        let dir = std::env::temp_dir().join(format!("lgaa-st-bad-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("bad.safetensors");
        std::fs::write(&p, b"\x10\0\0\0\0\0\0\0{not json}      ").unwrap();
        let e = load(&p).err().unwrap().to_string();
        assert!(e.contains("bad.safetensors") && e.contains("JSON"), "{e}");
        let h = br#"{"x":{"dtype":"F32","shape":[4],"data_offsets":[0,16]}}"#;
        let mut bytes = (h.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(h);
        bytes.extend_from_slice(&[0u8; 8]); // only 8 of the 16 data bytes
        std::fs::write(&p, bytes).unwrap();
        let e = load(&p).err().unwrap().to_string();
        assert!(e.contains("`x`") && e.contains("data_offsets"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
