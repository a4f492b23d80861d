//! PyTorch zip checkpoints (`torch.save` since 1.6: `.pt`, `.pth`, `.ckpt`, `.bin`) read without
//! Python. The archive holds `<dir>/data.pkl` (the pickled object tree) and one raw little-endian
//! blob per storage, `<dir>/data/<key>`. The pickle is parsed by the restricted unpickler of
//! `lgaa_tensor::pickle`, which knows [`TORCH_GLOBALS`] only — tensor rebuilds, storage types and
//! `OrderedDict`. Nothing is ever executed. Any other global (a Lightning callback, an
//! `argparse.Namespace` of hyper-parameters, an optimizer class) becomes an inert placeholder:
//! outside the weights it is skipped and reported ([`Listing::ignored`]); inside the weights (the
//! `state_dict` entry of a Lightning `.ckpt`, else the whole file), where only tensors and plain
//! values belong, it is an error naming the key and the global. A tensor whose rebuild goes
//! through an unknown global (a storage handed to it) is refused by name wherever it is.
//!
//! Every size in the pickle (storage lengths, offsets, shapes, strides) is checked against the
//! storage blobs actually present before anything is allocated, and the bytes materialised are
//! bounded by a multiple of the file size, so a hostile checkpoint is an error naming the file.
//!
//! A tensor is `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, requires_grad,
//! hooks[, metadata])` where `storage` is the persistent id `('storage', torch.<T>Storage, key,
//! location, numel)`; `offset`, `size` and `stride` are in elements. Nested dicts are flattened
//! with `.` (a Lightning `.ckpt` gives `state_dict.model.diffusion_model.…`; see [`state_dict`]).

use lgaa_tensor::pickle::{self, Value};
use lgaa_tensor::{DType, Error, Result, Tensor};
use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::Read;
use std::path::Path;

/// The only globals a state-dict pickle may name.
pub const TORCH_GLOBALS: &[&str] = &[
    "collections.OrderedDict",
    "torch._utils._rebuild_tensor_v2",
    "torch._utils._rebuild_parameter",
    "torch.FloatStorage",
    "torch.DoubleStorage",
    "torch.HalfStorage",
    "torch.BFloat16Storage",
    "torch.LongStorage",
    "torch.IntStorage",
    "torch.ShortStorage",
    "torch.CharStorage",
    "torch.ByteStorage",
    "torch.BoolStorage",
];

/// Element size and how elements become a tensor dtype (integer storages widen to i64).
fn storage_kind(name: &str) -> Option<(usize, StorageKind)> {
    use StorageKind::*;
    Some(match name {
        "torch.FloatStorage" => (4, Float(DType::F32)),
        "torch.DoubleStorage" => (8, Float(DType::F64)),
        "torch.HalfStorage" => (2, Float(DType::F16)),
        "torch.BFloat16Storage" => (2, Float(DType::BF16)),
        "torch.LongStorage" => (8, Float(DType::I64)),
        "torch.IntStorage" => (4, Int { signed: true }),
        "torch.ShortStorage" => (2, Int { signed: true }),
        "torch.CharStorage" => (1, Int { signed: true }),
        "torch.ByteStorage" | "torch.BoolStorage" => (1, Int { signed: false }),
        _ => return None,
    })
}

#[derive(Clone, Copy)]
enum StorageKind {
    /// Stored as this dtype exactly (the name is historical: i64 is included).
    Float(DType),
    /// Widened to i64.
    Int { signed: bool },
}

/// The storage blobs of an opened archive, read on demand: stored (uncompressed) entries, which is
/// what `torch.save` writes, are sliced out of a memory map; deflated ones are inflated.
struct Archive {
    zip: zip::ZipArchive<std::fs::File>,
    map: memmap2::Mmap,
    prefix: String,
    shown: String,
}

impl Archive {
    /// The first `need` bytes of storage `key` (fewer if the blob is shorter: the caller checks).
    fn blob(&mut self, key: &str, need: usize) -> Result<Cow<'_, [u8]>> {
        let name = format!("{}data/{key}", self.prefix);
        let shown = self.shown.clone();
        let f = self
            .zip
            .by_name(&name)
            .map_err(|e| Error::file(&shown, format!("storage `{name}`: {e}")))?;
        if f.compression() == zip::CompressionMethod::Stored {
            let start = usize::try_from(f.data_start()).unwrap_or(usize::MAX);
            let len = usize::try_from(f.size()).unwrap_or(usize::MAX).min(need);
            drop(f);
            return start
                .checked_add(len)
                .and_then(|end| self.map.get(start..end))
                .map(Cow::Borrowed)
                .ok_or_else(|| {
                    Error::file(&shown, format!("storage `{name}` lies outside the file"))
                });
        }
        // Inflate no more than needed: the entry's declared size is not trusted.
        let mut v = Vec::new();
        let need = u64::try_from(need).unwrap_or(u64::MAX);
        f.take(need).read_to_end(&mut v).map_err(|e| Error::Io {
            context: format!("{shown}: inflating `{name}`"),
            source: e,
        })?;
        Ok(Cow::Owned(v))
    }
}

/// Opens the archive and parses its pickle (nothing is read from the storages yet).
fn open(path: &Path) -> Result<(Value, Archive)> {
    let shown = path.display().to_string();
    let io = |what: &str, e: std::io::Error| Error::Io {
        context: format!("{what} {shown}"),
        source: e,
    };
    let file = std::fs::File::open(path).map_err(|e| io("opening", e))?;
    // SAFETY: read-only mapping; a file truncated underneath us is the usual mmap caveat.
    let map = unsafe { memmap2::Mmap::map(&file) }.map_err(|e| io("mapping", e))?;
    if map.len() >= 2 && map[0] == 0x80 {
        return Err(Error::file(&shown, "legacy (pre-1.6, non-zip) PyTorch serialisation is not supported; re-save it with torch.save"));
    }
    let mut zip = zip::ZipArchive::new(file)
        .map_err(|e| Error::file(&shown, format!("not a PyTorch zip checkpoint: {e}")))?;
    let pkl = zip
        .file_names()
        .filter(|n| *n == "data.pkl" || (n.ends_with("/data.pkl") && n.matches('/').count() == 1))
        .min_by_key(|n| n.len())
        .map(str::to_string)
        .ok_or_else(|| {
            Error::file(
                &shown,
                "no `<dir>/data.pkl` in the archive (not a torch.save checkpoint)",
            )
        })?;
    let prefix = pkl[..pkl.len() - "data.pkl".len()].to_string();
    // torch.save stores the pickle uncompressed; a deflated one may inflate a few dozen times, but a
    // pickle far larger than its archive is a decompression bomb.
    let limit = (map.len() as u64)
        .saturating_mul(32)
        .saturating_add(1 << 20);
    let mut bytes = vec![];
    zip.by_name(&pkl)
        .map_err(|e| Error::file(&shown, format!("`{pkl}`: {e}")))?
        .take(limit + 1)
        .read_to_end(&mut bytes)
        .map_err(|e| io("reading data.pkl of", e))?;
    if bytes.len() as u64 > limit {
        return Err(Error::file(
            &shown,
            format!("`{pkl}` inflates past {limit} bytes"),
        ));
    }
    let tree = pickle::load_inert(&bytes, TORCH_GLOBALS, &format!("{shown}:{pkl}"))?;
    Ok((
        tree,
        Archive {
            zip,
            map,
            prefix,
            shown,
        },
    ))
}

/// Every tensor of a PyTorch zip checkpoint, keyed by its (flattened) state-dict name.
pub fn load_torch(path: impl AsRef<Path>) -> Result<BTreeMap<String, Tensor>> {
    let (tree, mut ar) = open(path.as_ref())?;
    let shown = ar.shown.clone();
    let mut out = BTreeMap::new();
    // Tensors may share storages (views), so the bytes materialised are bounded by a multiple of
    // the file rather than by each storage alone.
    let mut budget = ar.map.len().saturating_mul(8).saturating_add(64 << 20);
    let mut ignored = vec![];
    walk_tree(&tree, &shown, &mut ignored, &mut |key, args| {
        let t = rebuild_tensor(args, key, &mut ar, &mut budget)?;
        if out.insert(key.to_string(), t).is_some() {
            return Err(duplicate(&shown, key));
        }
        Ok(())
    })?;
    Ok(out)
}

/// The name, stored element type and shape of one tensor of a checkpoint file.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TensorInfo {
    pub name: String,
    /// As stored: `f32`, `f16`, `bf16`, `f64`, `i64`, `i32`, `i16`, `i8`, `u8`, `bool`, … (the
    /// safetensors names lower-cased).
    pub dtype: String,
    pub shape: Vec<usize>,
}

impl TensorInfo {
    /// Element count; readers only list shapes whose product fits a `usize`.
    pub fn numel(&self) -> usize {
        self.shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .unwrap_or(usize::MAX)
    }
}

/// An object of a class the reader does not know, skipped (never constructed).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct IgnoredObject {
    /// Where it sits in the file's object tree (`callbacks.ModelCheckpoint…`, `hyper_parameters`).
    pub key: String,
    /// Its class or callable, `module.name`.
    pub global: String,
}

/// What a checkpoint holds: its tensors and the objects skipped as inert placeholders.
#[derive(Clone, Debug, Default)]
pub struct Listing {
    pub tensors: Vec<TensorInfo>,
    pub ignored: Vec<IgnoredObject>,
}

/// The tensors of a PyTorch zip checkpoint without reading their data (only the pickle is parsed),
/// in file order.
pub fn list_torch(path: impl AsRef<Path>) -> Result<Vec<TensorInfo>> {
    Ok(list_torch_objects(path)?.tensors)
}

/// The tensors (as [`list_torch`]) and the ignored objects of a PyTorch zip checkpoint.
pub fn list_torch_objects(path: impl AsRef<Path>) -> Result<Listing> {
    let (tree, ar) = open(path.as_ref())?;
    let mut out = Listing::default();
    let mut tensors = vec![];
    let mut seen = std::collections::HashSet::new();
    walk_tree(&tree, &ar.shown, &mut out.ignored, &mut |key, args| {
        let r = parse_rebuild(args, key, &ar.shown)?;
        if !seen.insert(key.to_string()) {
            return Err(duplicate(&ar.shown, key));
        }
        tensors.push(TensorInfo {
            name: key.to_string(),
            dtype: storage_dtype_name(&r.stype).to_string(),
            shape: r.size,
        });
        Ok(())
    })?;
    out.tensors = tensors;
    Ok(out)
}

/// Two tensors under one flattened name (`{"a.b": x, "a": {"b": y}}`, or a corrupt key): which
/// one is meant cannot be known.
fn duplicate(shown: &str, key: &str) -> Error {
    Error::file(shown, format!("tensor `{key}` appears twice"))
}

fn storage_dtype_name(stype: &str) -> &'static str {
    match stype {
        "torch.FloatStorage" => "f32",
        "torch.DoubleStorage" => "f64",
        "torch.HalfStorage" => "f16",
        "torch.BFloat16Storage" => "bf16",
        "torch.LongStorage" => "i64",
        "torch.IntStorage" => "i32",
        "torch.ShortStorage" => "i16",
        "torch.CharStorage" => "i8",
        "torch.ByteStorage" => "u8",
        "torch.BoolStorage" => "bool",
        _ => "?",
    }
}

/// The model weights of a checkpoint: the `state_dict` entry of a Lightning `.ckpt` when there is
/// one (prefix removed), else everything.
pub fn state_dict(tensors: BTreeMap<String, Tensor>) -> BTreeMap<String, Tensor> {
    if tensors.keys().any(|k| k.starts_with("state_dict.")) {
        crate::params::strip_prefix(&tensors, "state_dict.")
    } else {
        tensors
    }
}

fn is_global(v: &Value, name: &str) -> bool {
    matches!(v, Value::Global(g) if g == name)
}

fn join(prefix: &str, k: &str) -> String {
    if prefix.is_empty() {
        k.to_string()
    } else {
        format!("{prefix}.{k}")
    }
}

/// Calls `f(key, args)` for every `_rebuild_tensor_v2` call of the tree. The weights — the
/// `state_dict` entry of a top-level dict that has one, else the whole tree — admit no placeholder;
/// elsewhere placeholders are collected into `ignored`.
fn walk_tree(
    tree: &Value,
    shown: &str,
    ignored: &mut Vec<IgnoredObject>,
    f: &mut dyn FnMut(&str, &Value) -> Result<()>,
) -> Result<()> {
    let lightning = matches!(tree, Value::Dict(pairs)
        if pairs.iter().any(|(k, _)| k.as_str() == Some("state_dict")));
    if !lightning {
        return walk(tree, "", shown, None, f);
    }
    let Value::Dict(pairs) = tree else {
        unreachable!("checked above") // invariant: `lightning` matched a dict
    };
    for (k, v) in pairs {
        let Some(k) = dict_key(k) else { continue };
        let lenient = (k != "state_dict").then_some(&mut *ignored);
        walk(v, &k, shown, lenient, f)?;
    }
    Ok(())
}

fn dict_key(k: &Value) -> Option<String> {
    match k {
        Value::Str(s) => Some(s.clone()),
        Value::Int(i) => Some(i.to_string()),
        _ => None,
    }
}

/// Walks the object tree (see [`walk_tree`]); plain values (epochs, names) are skipped.
/// `ignored` is `None` inside the weights, where a placeholder is an error.
fn walk(
    v: &Value,
    path: &str,
    shown: &str,
    mut ignored: Option<&mut Vec<IgnoredObject>>,
    f: &mut dyn FnMut(&str, &Value) -> Result<()>,
) -> Result<()> {
    match v {
        Value::Dict(pairs) => {
            for (k, v) in pairs {
                let Some(k) = dict_key(k) else { continue };
                walk(v, &join(path, &k), shown, ignored.as_deref_mut(), f)?;
            }
        }
        // An OrderedDict with attributes (`state_dict._metadata`): the attributes are not weights.
        Value::Build { obj, .. } => walk(obj, path, shown, ignored, f)?,
        Value::List(items) | Value::Tuple(items) => {
            for (i, v) in items.iter().enumerate() {
                walk(
                    v,
                    &join(path, &i.to_string()),
                    shown,
                    ignored.as_deref_mut(),
                    f,
                )?;
            }
        }
        Value::Placeholder(g) => match ignored {
            Some(list) => list.push(IgnoredObject {
                key: path.to_string(),
                global: g.clone(),
            }),
            None => {
                return Err(Error::file(
                    shown,
                    format!(
                        "`{path}`: an object of the unknown global `{g}` among the weights \
                         (only tensors and plain values are read there)"
                    ),
                ))
            }
        },
        Value::Call { func, .. } if matches!(&**func, Value::Placeholder(_)) => {
            let g = func.placeholder().unwrap_or_default();
            return Err(Error::file(
                shown,
                format!("tensor `{path}`: rebuilt through the unknown global `{g}` (refused)"),
            ));
        }
        Value::Call { func, args } if is_global(func, "torch._utils._rebuild_parameter") => {
            let inner = args.items().and_then(|a| a.first()).ok_or_else(|| {
                Error::file(shown, format!("`{path}`: parameter without a tensor"))
            })?;
            walk(inner, path, shown, ignored, f)?;
        }
        Value::Call { func, args } if is_global(func, "torch._utils._rebuild_tensor_v2") => {
            f(path, args)?;
        }
        _ => {}
    }
    Ok(())
}

/// The arguments of one `_rebuild_tensor_v2` call.
struct Rebuild {
    stype: String,
    skey: String,
    snumel: usize,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

fn parse_rebuild(args: &Value, key: &str, shown: &str) -> Result<Rebuild> {
    let bad = |d: String| Error::file(shown, format!("tensor `{key}`: {d}"));
    let a = args
        .items()
        .filter(|a| a.len() >= 4)
        .ok_or_else(|| bad("malformed _rebuild_tensor_v2 arguments".into()))?;
    let Value::PersId(pid) = &a[0] else {
        return Err(bad("storage is not a persistent id".into()));
    };
    let pid = pid
        .items()
        .filter(|p| p.len() >= 5)
        .ok_or_else(|| bad("malformed storage id".into()))?;
    if pid[0].as_str() != Some("storage") {
        return Err(bad("persistent id of a kind other than 'storage'".into()));
    }
    let stype = match &pid[1] {
        Value::Global(g) => g.clone(),
        Value::Placeholder(g) => {
            return Err(bad(format!(
                "storage of the unknown global `{g}` (refused)"
            )))
        }
        _ => return Err(bad("storage type is not a global".into())),
    };
    if storage_kind(&stype).is_none() {
        return Err(bad(format!("unsupported storage type `{stype}`")));
    }
    let skey = pid[2]
        .as_str()
        .map(str::to_string)
        .or_else(|| pid[2].as_int().map(|i| i.to_string()))
        .ok_or_else(|| bad("storage key".into()))?;
    let snumel = pid[4]
        .as_int()
        .and_then(|n| usize::try_from(n).ok())
        .ok_or_else(|| bad("storage size".into()))?;
    let ints = |v: &Value, what: &str| -> Result<Vec<usize>> {
        v.items()
            .ok_or_else(|| bad(format!("{what} is not a tuple")))?
            .iter()
            .map(|d| d.as_int().and_then(|x| usize::try_from(x).ok()))
            .collect::<Option<Vec<_>>>()
            .ok_or_else(|| bad(format!("{what} has a negative or non-integer entry")))
    };
    let offset = a[1]
        .as_int()
        .and_then(|x| usize::try_from(x).ok())
        .ok_or_else(|| bad("storage offset".into()))?;
    let size = ints(&a[2], "size")?;
    let stride = ints(&a[3], "stride")?;
    if size.len() != stride.len() {
        return Err(bad(format!(
            "size {size:?} and stride {stride:?} differ in rank"
        )));
    }
    if size
        .iter()
        .try_fold(1usize, |n, &d| n.checked_mul(d))
        .is_none()
    {
        return Err(bad(format!("size {size:?} overflows")));
    }
    Ok(Rebuild {
        stype,
        skey,
        snumel,
        offset,
        size,
        stride,
    })
}

/// The element index one past the last one a view reads (0 for an empty view), or `None` on
/// overflow.
fn view_end(offset: usize, size: &[usize], stride: &[usize]) -> Option<usize> {
    if size.contains(&0) {
        return Some(0);
    }
    size.iter()
        .zip(stride)
        .try_fold(offset, |e, (&s, &st)| {
            e.checked_add((s - 1).checked_mul(st)?)
        })?
        .checked_add(1)
}

fn rebuild_tensor(args: &Value, key: &str, ar: &mut Archive, budget: &mut usize) -> Result<Tensor> {
    let shown = ar.shown.clone();
    let bad = |d: String| Error::file(&shown, format!("tensor `{key}`: {d}"));
    let Rebuild {
        stype,
        skey,
        snumel,
        offset,
        size,
        stride,
    } = parse_rebuild(args, key, &shown)?;
    // invariant: parse_rebuild accepted only known storage types
    let (esize, kind) = storage_kind(&stype).unwrap();
    // invariant: parse_rebuild checked that the size's product fits
    let numel: usize = size.iter().product();
    let storage_bytes = snumel
        .checked_mul(esize)
        .ok_or_else(|| bad(format!("storage of {snumel} elements overflows")))?;
    let end = view_end(offset, &size, &stride).ok_or_else(|| {
        bad(format!(
            "offset {offset}, size {size:?}, stride {stride:?} overflow"
        ))
    })?;
    if end > snumel {
        return Err(bad(format!("offset {offset}, size {size:?}, stride {stride:?} reach past the storage's {snumel} elements")));
    }
    // numel ≤ end ≤ snumel, so this cannot overflow.
    let bytes_out = numel * esize;
    if bytes_out > *budget {
        return Err(bad(
            "the tensors reuse their storages more than a checkpoint of this size can hold".into(),
        ));
    }
    *budget -= bytes_out;
    let blob = ar.blob(&skey, storage_bytes)?;
    if blob.len() < storage_bytes {
        return Err(bad(format!(
            "storage `data/{skey}` has {} bytes, {snumel} elements of {esize} bytes expected",
            blob.len()
        )));
    }
    // Gather the elements in row-major order (a slice copy when the view is contiguous).
    let mut bytes = Vec::with_capacity(bytes_out);
    let contiguous = {
        let mut expect = 1;
        let mut ok = true;
        for (s, st) in size.iter().zip(&stride).rev() {
            if *s != 1 && *st != expect {
                ok = false;
            }
            expect *= s;
        }
        ok
    };
    if contiguous {
        bytes.extend_from_slice(&blob[offset * esize..(offset + numel) * esize]);
    } else if numel > 0 {
        let mut idx = vec![0usize; size.len()];
        for _ in 0..numel {
            // Below `end` (checked above), so no overflow.
            let e = offset + idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
            bytes.extend_from_slice(&blob[e * esize..(e + 1) * esize]);
            for d in (0..size.len()).rev() {
                idx[d] += 1;
                if idx[d] < size[d] {
                    break;
                }
                idx[d] = 0;
            }
        }
    }
    match kind {
        StorageKind::Float(dt) => lgaa_tensor::with_dtype!(dt, T => {
            let mut v: Vec<T> = vec![<T as lgaa_tensor::Element>::zero_elem(); numel];
            bytemuck::cast_slice_mut::<T, u8>(&mut v).copy_from_slice(&bytes);
            Tensor::from_vec(v, &size)
        }),
        StorageKind::Int { signed } => {
            let v: Vec<i64> = bytes
                .chunks_exact(esize)
                .map(|c| {
                    let mut b = [0u8; 8];
                    b[..esize].copy_from_slice(c);
                    let u = u64::from_le_bytes(b);
                    let sh = 64 - 8 * esize as u32;
                    if signed {
                        ((u << sh) as i64) >> sh
                    } else {
                        u as i64
                    }
                })
                .collect();
            Tensor::from_vec(v, &size)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_non_checkpoints_by_name() {
        let dir = std::env::temp_dir().join(format!("lgaa-ckpt-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let p = dir.join("legacy.pt");
        std::fs::write(&p, b"\x80\x02cos\nsystem\n.").unwrap();
        let e = load_torch(&p).unwrap_err().to_string();
        assert!(e.contains("legacy.pt") && e.contains("legacy"), "{e}");
        let p = dir.join("junk.pt");
        std::fs::write(&p, b"PK not really").unwrap();
        let e = load_torch(&p).unwrap_err().to_string();
        assert!(e.contains("junk.pt") && e.contains("zip"), "{e}");
        std::fs::remove_dir_all(&dir).ok();
    }
}
