//! `torch.save` files. Two containers hold the same pickle: the zip archive of torch ≥ 1.6
//! (`<top>/data.pkl` + one stored entry `<top>/data/<key>` per storage) and the legacy stream
//! (five pickles, then each storage as an element count and its raw bytes). Both become a
//! [`Loaded`]: the unpickled nodes and the byte range of every storage in the memory map.
//! Then the training checkpoint dict (`args.model` + `model`) or a bare state dict becomes a
//! config and a [`TensorStore`] whose tensors are slices of the map.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::io::Cursor;
use std::path::Path;
use std::sync::Arc;

use memmap2::Mmap;
use zip::CompressionMethod;

use super::pickle::{self, Id, MAX_DEPTH, Node, Pickle, TensorRef, quote};
use super::{Dtype, StoredTensor, TensorStore, config_from_ctor};
use crate::config::ModelConfig;
use crate::error::{Error, Result};
use crate::tensor::HostTensor;

/// The legacy format's first pickle: the magic number 0x1950a86a20f9469cfc6c, little-endian.
const LEGACY_MAGIC: [u8; 10] = [0x6c, 0xfc, 0x9c, 0x46, 0xf9, 0x20, 0x6a, 0xa8, 0x50, 0x19];
const LEGACY_PROTOCOL: i64 = 1001;
/// Placeholder and nesting notes kept per checkpoint; the rest are counted.
const MAX_NOTES: usize = 12;
/// Strided views are copied at load; all copies together may take this many times the file.
const MAX_COPIES_PER_BYTE: usize = 4;
/// Longest path shown in a placeholder note.
const MAX_PATH: usize = 160;

pub(super) fn is_zip(map: &[u8]) -> bool {
    map.starts_with(b"PK\x03\x04") || map.starts_with(b"PK\x05\x06")
}

/// A pickle stream starts with PROTO (0x80) for every protocol torch has used.
pub(super) fn is_legacy(map: &[u8]) -> bool {
    map.first() == Some(&0x80)
}

/// An unpickled torch.save file and where its storages are.
pub(super) struct Loaded {
    pickle: Pickle,
    /// The pickle's name inside the file, for messages (`model_T/data.pkl`).
    what: String,
    map: Arc<Mmap>,
    /// Storage key → its bytes in the map, or why they are unusable.
    storages: Ranges,
    big_endian: bool,
}

pub(super) fn read(path: &Path, map: Arc<Mmap>) -> Result<Loaded> {
    if is_zip(&map) { read_zip(path, map) } else { read_legacy(path, map) }
}

fn read_zip(path: &Path, map: Arc<Mmap>) -> Result<Loaded> {
    let bad = |msg: String| Error::file(path, msg);
    let mut zip =
        zip::ZipArchive::new(Cursor::new(&map[..])).map_err(|e| bad(format!("not a readable zip archive ({e})")))?;
    let mut entries = Ranges::new();
    for i in 0..zip.len() {
        let file = zip.by_index_raw(i).map_err(|e| bad(format!("zip entry {i}: {e}")))?;
        let name = String::from_utf8_lossy(file.name_raw()).into_owned();
        let range = match (file.data_start(), file.compression(), file.encrypted()) {
            (_, _, true) => Err(format!("zip entry `{name}` is encrypted")),
            (Some(start), CompressionMethod::Stored, false) => {
                let len = file.compressed_size();
                match (usize::try_from(start), usize::try_from(len)) {
                    (Ok(s), Ok(l)) if s.checked_add(l).is_some_and(|end| end <= map.len()) => Ok((s, l)),
                    _ => Err(format!("zip entry `{name}` ({len} bytes at {start}) runs past the end of the file")),
                }
            }
            (None, _, _) => Err(format!("zip entry `{name}` has no readable data")),
            (_, method, _) => Err(format!(
                "zip entry `{name}` is compressed ({method:?}); torch.save stores entries uncompressed, \
                 re-save the checkpoint with torch.save"
            )),
        };
        entries.insert(name, range);
    }
    drop(zip);
    let mut pkls: Vec<&String> = entries
        .keys()
        .filter(|n| *n == "data.pkl" || (n.ends_with("/data.pkl") && n.matches('/').count() == 1))
        .collect();
    pkls.sort();
    let what = match pkls.as_slice() {
        [one] => one.to_string(),
        [] => return Err(bad("zip archive without a <folder>/data.pkl: not a torch.save checkpoint".into())),
        many => return Err(bad(format!("zip archive with several data.pkl ({})", join(many.iter())))),
    };
    let prefix = &what[..what.len() - "data.pkl".len()];
    let entry = |name: &str| entry_bytes(path, &map, &entries, name);
    let big_endian = match entries.contains_key(&format!("{prefix}byteorder")) {
        false => false,
        true => match entry(&format!("{prefix}byteorder"))? {
            b"little" => false,
            b"big" => true,
            other => return Err(bad(format!("{prefix}byteorder is `{}`", String::from_utf8_lossy(other)))),
        },
    };
    let (pickle, _) = pickle::load(entry(&what)?, 0).map_err(|e| bad(format!("{what}: {e}")))?;
    let data_prefix = format!("{prefix}data/");
    let storages = entries
        .iter()
        .filter_map(|(name, range)| name.strip_prefix(&data_prefix).map(|key| (key.to_string(), range.clone())))
        .collect();
    Ok(Loaded { pickle, what, map, storages, big_endian })
}

type Ranges = HashMap<String, std::result::Result<(usize, usize), String>>;

fn entry_bytes<'m>(path: &Path, map: &'m [u8], entries: &Ranges, name: &str) -> Result<&'m [u8]> {
    match entries.get(name) {
        Some(Ok((s, l))) => Ok(&map[*s..*s + *l]),
        Some(Err(e)) => Err(Error::file(path, e.clone())),
        None => Err(Error::file(path, format!("zip entry `{name}` is missing"))),
    }
}

fn read_legacy(path: &Path, map: Arc<Mmap>) -> Result<Loaded> {
    let bad = |msg: String| Error::file(path, msg);
    let not_torch = |why: String| {
        bad(format!("not a torch checkpoint: not a zip archive, and not a legacy torch.save stream ({why})"))
    };
    let (magic, pos) = pickle::load(&map, 0).map_err(not_torch)?;
    if !matches!(magic.node(magic.root), Node::BigInt(b) if b[..] == LEGACY_MAGIC) {
        return Err(not_torch("a pickle without torch's magic number".into()));
    }
    let legacy = |e: String| bad(format!("legacy torch.save stream: {e}"));
    let (protocol, pos) = pickle::load(&map, pos).map_err(legacy)?;
    if !matches!(protocol.node(protocol.root), Node::Int(LEGACY_PROTOCOL)) {
        return Err(legacy(format!("protocol is not {LEGACY_PROTOCOL}; re-save the checkpoint with a recent torch")));
    }
    let (sys_info, pos) = pickle::load(&map, pos).map_err(legacy)?;
    let big_endian = match sys_info.dict_get(sys_info.root, "little_endian").map(|id| sys_info.node(id)) {
        Some(Node::Bool(little)) => !little,
        _ => false,
    };
    let (pickle, pos) = pickle::load(&map, pos).map_err(legacy)?;
    let (keys, mut pos) = pickle::load(&map, pos).map_err(legacy)?;
    let Node::List(key_ids) = keys.node(keys.root) else {
        return Err(legacy("the storage key list is missing".into()));
    };
    let classes: HashMap<&str, &str> = pickle
        .nodes
        .iter()
        .filter_map(|n| match n {
            Node::Storage(s) => Some((&*s.key, &*s.class)),
            _ => None,
        })
        .collect();
    let mut storages = HashMap::new();
    for &id in key_ids {
        let key = keys.str(id).ok_or_else(|| legacy("a storage key is not a string".into()))?;
        let key_text = quote(key);
        let class = classes.get(key).ok_or_else(|| legacy(format!("storage `{key_text}` is listed but never used")))?;
        let (_, elem) = storage_kind(class)
            .ok_or_else(|| legacy(format!("storage `{key_text}` has unknown type `{}`", quote(class))))?;
        let header: [u8; 8] = map
            .get(pos..pos.saturating_add(8))
            .and_then(|b| b.try_into().ok())
            .ok_or_else(|| legacy(format!("truncated before storage `{key_text}`")))?;
        let count = if big_endian { u64::from_be_bytes(header) } else { u64::from_le_bytes(header) };
        let start = pos + 8;
        let len = usize::try_from(count)
            .ok()
            .and_then(|c| c.checked_mul(elem))
            .filter(|len| start.checked_add(*len).is_some_and(|end| end <= map.len()))
            .ok_or_else(|| legacy(format!("storage `{key_text}` declares {count} elements, past the end of the file")))?;
        // a key listed again (the same memoised string) must not be copied again
        match storages.get_mut(key) {
            Some(range) => *range = Ok((start, len)),
            None => drop(storages.insert(key.to_string(), Ok((start, len)))),
        }
        pos = start + len;
    }
    Ok(Loaded { pickle, what: "legacy pickle".into(), map, storages, big_endian })
}

/// A training checkpoint: `{'args': Namespace(model=<ctor>, ...), 'model': state_dict, ...}`.
/// Only `model` and `args.model` are required; placeholders elsewhere become warnings.
pub(super) fn checkpoint(path: &Path, l: &Loaded) -> Result<(ModelConfig, TensorStore, Vec<String>)> {
    let p = &l.pickle;
    let bad = |msg: String| Error::file(path, msg);
    let root = p.root;
    let Node::Dict(items) = p.node(root) else {
        return Err(bad(format!(
            "{}: the top-level object is {}, not the dict of a training checkpoint",
            l.what,
            p.describe(root)
        )));
    };
    let top_keys = || join(items.iter().map(|(k, _)| p.str(*k).unwrap_or("?")));
    let model =
        p.dict_get(root, "model").ok_or_else(|| bad(format!("no `model` entry (top-level keys: {})", top_keys())))?;
    let args = p.dict_get(root, "args").ok_or_else(|| {
        bad(format!("no `args` entry, so no model constructor string (top-level keys: {})", top_keys()))
    })?;
    let attrs = match p.node(args) {
        Node::Namespace(Some(attrs)) => *attrs,
        Node::Dict(_) => args,
        _ => {
            return Err(bad(format!(
                "`args` is {}, expected an argparse.Namespace or a dict holding `model`",
                p.describe(args)
            )));
        }
    };
    let ctor_id =
        p.dict_get(attrs, "model").ok_or_else(|| bad("`args` has no `model` (the model constructor string)".into()))?;
    let ctor = p
        .str(ctor_id)
        .ok_or_else(|| bad(format!("`args.model` is {}, expected the constructor string", p.describe(ctor_id))))?;
    let (config, mut warnings) = config_from_ctor(ctor).map_err(|e| match e {
        Error::Config(msg) => Error::Config(format!("`args.model` of {}: {msg}", path.display())),
        other => other,
    })?;
    let mut tensors = TensorStore::default();
    state_dict(path, l, model, "model", &mut tensors, &mut warnings)?;
    warnings.extend(placeholder_notes(p, root, "model"));
    Ok((config, tensors, warnings))
}

/// A file whose top-level object is the state dict itself (hub `pytorch_model.bin`).
pub(super) fn bare_state_dict(path: &Path, l: &Loaded) -> Result<(TensorStore, Vec<String>)> {
    let mut tensors = TensorStore::default();
    let mut warnings = Vec::new();
    state_dict(path, l, l.pickle.root, "state dict", &mut tensors, &mut warnings)?;
    Ok((tensors, warnings))
}

fn state_dict(
    path: &Path,
    l: &Loaded,
    dict: Id,
    name: &str,
    tensors: &mut TensorStore,
    warnings: &mut Vec<String>,
) -> Result<()> {
    let p = &l.pickle;
    let bad = |msg: String| Error::file(path, msg);
    let Node::Dict(items) = p.node(dict) else {
        let hint = if p.placeholder_name(dict).is_some() {
            " (a pickled module? save model.state_dict() instead)"
        } else {
            ""
        };
        return Err(bad(format!("`{name}` is {}, expected a state dict of tensors{hint}", p.describe(dict))));
    };
    // One tensor node listed under many keys is resolved once and shared; strided copies are
    // bounded in all by the file's size (a view's copy is at most its storage).
    let mut resolved: HashMap<Id, Option<StoredTensor>> = HashMap::new();
    let mut copied = 0usize;
    let copy_budget = l.map.len().saturating_mul(MAX_COPIES_PER_BYTE);
    let mut skipped = 0usize;
    // A key node listed again replaces its value (Python's dict); comparing a huge memoised
    // key with itself at every listing would cost its length each time.
    let mut last: HashMap<Id, Id> = HashMap::new();
    let mut order = Vec::new();
    for &(k, v) in items {
        if last.insert(k, v).is_none() {
            order.push(k);
        }
    }
    for k in order {
        let Some(&v) = last.get(&k) else { continue };
        let key = p.str(k).ok_or_else(|| bad(format!("`{name}` has a key that is {}, not a string", p.describe(k))))?;
        let Node::Tensor(t) = p.node(v) else {
            return Err(bad(format!("key `{}`: {} where a tensor is expected", quote(key), p.describe(v))));
        };
        let stored = match resolved.get(&v) {
            Some(s) => s.clone(),
            None => {
                let s = tensor(l, t).map_err(|e| bad(format!("key `{}`: {e}", quote(key))))?;
                if let Some(st) = s.as_ref().filter(|st| !st.is_mapped()) {
                    copied = copied.saturating_add(st.shape().iter().product::<usize>().saturating_mul(4));
                    if copied > copy_budget {
                        return Err(bad(format!(
                            "key `{}`: strided views copy more than {MAX_COPIES_PER_BYTE}× the file's {} bytes",
                            quote(key),
                            l.map.len()
                        )));
                    }
                }
                resolved.insert(v, s.clone());
                s
            }
        };
        match stored {
            Some(stored) => tensors.set(key, stored),
            None => {
                skipped += 1;
                if skipped <= MAX_NOTES {
                    warnings.push(format!(
                        "key `{}`: {} tensor skipped (the network reads floating-point weights only)",
                        quote(key),
                        storage_kind(&t.storage.class).map_or("non-float", |(kind, _)| match kind {
                            Kind::Float(_) => "float",
                            Kind::Other(name) => name,
                        })
                    ))
                }
            }
        }
    }
    if skipped > MAX_NOTES {
        warnings.push(format!("... and {} more non-float tensors skipped", skipped - MAX_NOTES));
    }
    Ok(())
}

enum Kind {
    Float(Dtype),
    /// A type the network has no use for (integers, bools, complex), by torch name.
    Other(&'static str),
}

/// What a storage class holds, with its element size.
fn storage_kind(class: &str) -> Option<(Kind, usize)> {
    Some(match class.strip_prefix("torch.")? {
        "FloatStorage" => (Kind::Float(Dtype::F32), 4),
        "HalfStorage" => (Kind::Float(Dtype::F16), 2),
        "BFloat16Storage" => (Kind::Float(Dtype::BF16), 2),
        "DoubleStorage" => (Kind::Float(Dtype::F64), 8),
        "LongStorage" => (Kind::Other("int64"), 8),
        "IntStorage" => (Kind::Other("int32"), 4),
        "ShortStorage" => (Kind::Other("int16"), 2),
        "CharStorage" => (Kind::Other("int8"), 1),
        "ByteStorage" => (Kind::Other("uint8"), 1),
        "BoolStorage" => (Kind::Other("bool"), 1),
        "ComplexFloatStorage" => (Kind::Other("complex64"), 8),
        "ComplexDoubleStorage" => (Kind::Other("complex128"), 16),
        _ => return None,
    })
}

/// One tensor as a slice of its storage: mapped when contiguous, gathered when strided.
/// `None` for a non-float tensor. Every size is checked against the storage's bytes first.
fn tensor(l: &Loaded, t: &TensorRef) -> std::result::Result<Option<StoredTensor>, String> {
    let s = &t.storage;
    let (dtype, elem) = match storage_kind(&s.class) {
        Some((Kind::Float(d), size)) => (d, size),
        Some((Kind::Other(_), _)) => return Ok(None),
        None => return Err(format!("unsupported storage type `{}`", quote(&s.class))),
    };
    let (start, bytes) = match l.storages.get(&*s.key) {
        Some(Ok(range)) => *range,
        Some(Err(e)) => return Err(e.clone()),
        None => return Err(format!("storage `{}` is missing from the file", quote(&s.key))),
    };
    let available = bytes / elem;
    let numel_ok = usize::try_from(s.numel).ok().filter(|&n| n <= available);
    let Some(storage_numel) = numel_ok else {
        return Err(format!(
            "storage `{}` declares {} elements ({} bytes each) but holds only {bytes} bytes",
            quote(&s.key),
            s.numel,
            elem
        ));
    };
    let (base, len) = match s.view {
        None => (0, storage_numel),
        Some((off, n)) => match (usize::try_from(off), usize::try_from(n)) {
            (Ok(off), Ok(n)) if off.checked_add(n).is_some_and(|end| end <= storage_numel) => (off, n),
            _ => return Err(format!("view of storage `{}` runs past its {storage_numel} elements", quote(&s.key))),
        },
    };
    let to_usize = |v: &[u64]| v.iter().map(|&x| usize::try_from(x).ok()).collect::<Option<Vec<usize>>>();
    let (Some(shape), Some(stride), Ok(offset)) = (to_usize(&t.size), to_usize(&t.stride), usize::try_from(t.offset))
    else {
        return Err(format!("shape {:?} / strides {:?} / offset {} do not fit in memory", t.size, t.stride, t.offset));
    };
    let numel = crate::tensor::checked_numel(&shape).map_err(|e| e.to_string())?;
    if numel == 0 {
        return Ok(Some(StoredTensor::owned(HostTensor { shape, data: Vec::new() })));
    }
    // the last element the tensor touches, in storage elements
    let last = shape
        .iter()
        .zip(&stride)
        .try_fold(offset, |acc, (&n, &st)| (n - 1).checked_mul(st).and_then(|x| x.checked_add(acc)));
    if last.is_none_or(|last| last >= len) {
        return Err(format!(
            "shape {shape:?} with strides {stride:?} at offset {offset} runs past the {len} elements of storage `{}`",
            quote(&s.key)
        ));
    }
    let first_byte = start + (base + offset) * elem;
    if is_contiguous(&shape, &stride) {
        return StoredTensor::mapped(shape, l.map.clone(), first_byte, dtype, l.big_endian).map(Some);
    }
    // A strided view is copied; overlapping strides (expand) could ask for far more values
    // than the file holds, so they are refused.
    if numel > len {
        return Err(format!(
            "shape {shape:?} with strides {stride:?} overlaps itself ({numel} values from {len} stored); \
             re-save with .contiguous()"
        ));
    }
    let region = &l.map[start + base * elem..start + (base + len) * elem];
    let data = gather(region, dtype, elem, l.big_endian, offset, &shape, &stride, numel);
    Ok(Some(StoredTensor::owned(HostTensor { shape, data })))
}

fn is_contiguous(shape: &[usize], stride: &[usize]) -> bool {
    let mut expected = 1;
    for (&n, &s) in shape.iter().zip(stride).rev() {
        if n != 1 && s != expected {
            return false;
        }
        expected *= n;
    }
    true
}

/// The elements of a strided view in row-major order (bounds checked by the caller).
#[allow(clippy::too_many_arguments)]
fn gather(
    region: &[u8],
    dtype: Dtype,
    elem: usize,
    big_endian: bool,
    offset: usize,
    shape: &[usize],
    stride: &[usize],
    numel: usize,
) -> Vec<f32> {
    let mut out = Vec::with_capacity(numel);
    let mut index = vec![0usize; shape.len()];
    for _ in 0..numel {
        let e = offset + index.iter().zip(stride).map(|(i, s)| i * s).sum::<usize>();
        out.push(dtype.decode(&region[e * elem..(e + 1) * elem], big_endian));
        for d in (0..shape.len()).rev() {
            index[d] += 1;
            if index[d] < shape[d] {
                break;
            }
            index[d] = 0;
        }
    }
    out
}

/// One line per uninterpreted global found outside `skip` (the state dict), naming where it
/// sits, plus notes on ignored odd values. Walks at most [`MAX_DEPTH`] levels, each node once.
fn placeholder_notes(p: &Pickle, root: Id, skip: &str) -> Vec<String> {
    let mut walk = Walk { p, seen: HashSet::new(), globals: BTreeMap::new(), notes: Vec::new(), more_notes: 0 };
    if let Node::Dict(items) = p.node(root) {
        for &(k, v) in items {
            let key = p.str(k).unwrap_or("?");
            if key != skip {
                walk.visit(v, key.to_string(), 0);
            }
        }
    }
    let globals = walk.globals.len();
    let mut out: Vec<String> = walk
        .globals
        .into_iter()
        .take(MAX_NOTES)
        .map(|(global, (first, count))| {
            let more = if count > 1 { format!(" and {} more places", count - 1) } else { String::new() };
            format!("`{first}`{more}: pickle global `{global}` not interpreted, kept as an inert placeholder")
        })
        .collect();
    if globals > MAX_NOTES {
        out.push(format!("... and {} more uninterpreted pickle globals", globals - MAX_NOTES));
    }
    let extra = walk.more_notes;
    out.extend(walk.notes);
    if extra > 0 {
        out.push(format!("... and {extra} more ignored values"));
    }
    out
}

struct Walk<'a> {
    p: &'a Pickle,
    seen: HashSet<Id>,
    /// global name → (first path, count)
    globals: BTreeMap<String, (String, usize)>,
    /// The first [`MAX_NOTES`] notes; the rest are only counted.
    notes: Vec<String>,
    more_notes: usize,
}

/// `path` + `tail`, cut at [`MAX_PATH`] bytes (a deep or long-keyed path stays one short line).
fn child_path(path: &str, tail: std::fmt::Arguments<'_>) -> String {
    if path.len() >= MAX_PATH {
        return path.to_string();
    }
    let mut out = format!("{path}{tail}");
    if out.len() > MAX_PATH {
        let mut end = MAX_PATH;
        while !out.is_char_boundary(end) {
            end -= 1;
        }
        out.truncate(end);
        out.push('…');
    }
    out
}

impl Walk<'_> {
    fn note(&mut self, text: impl FnOnce() -> String) {
        if self.notes.len() < MAX_NOTES {
            self.notes.push(text());
        } else {
            self.more_notes += 1;
        }
    }

    fn visit(&mut self, id: Id, path: String, depth: usize) {
        if depth >= MAX_DEPTH {
            self.note(|| format!("`{path}`: nested deeper than {MAX_DEPTH} levels, not inspected"));
            return;
        }
        if !self.seen.insert(id) {
            return;
        }
        let p = self.p;
        match p.node(id) {
            Node::Global(_) | Node::Call { .. } => {
                let name = p.placeholder_name(id).unwrap_or("an uninterpreted call");
                let name = quote(name);
                match self.globals.get_mut(&*name) {
                    Some((_, count)) => *count += 1,
                    None => drop(self.globals.insert(name.into_owned(), (path, 1))),
                }
            }
            Node::List(items) | Node::Tuple(items) => {
                for (i, &c) in items.iter().enumerate() {
                    if !self.seen.contains(&c) {
                        self.visit(c, child_path(&path, format_args!("[{i}]")), depth + 1);
                    }
                }
            }
            Node::Dict(items) => {
                for &(k, v) in items {
                    if self.seen.contains(&v) {
                        continue;
                    }
                    let child = match p.node(k) {
                        Node::Str(s) => child_path(&path, format_args!(".{}", quote(s))),
                        Node::Int(i) => child_path(&path, format_args!("[{i}]")),
                        _ => child_path(&path, format_args!("[..]")),
                    };
                    self.visit(v, child, depth + 1);
                }
            }
            Node::Namespace(Some(attrs)) => self.visit(*attrs, path, depth + 1),
            Node::Invalid(why) => self.note(|| format!("`{path}`: {why}; ignored")),
            Node::PersistentId => self.note(|| format!("`{path}`: a non-storage persistent id; ignored")),
            _ => {}
        }
    }
}

fn join<S: AsRef<str>>(items: impl Iterator<Item = S>) -> String {
    items.map(|s| format!("`{}`", s.as_ref())).collect::<Vec<_>>().join(", ")
}
