//! A restricted unpickler for `torch.save` files.
//!
//! How it works: the pickle opcodes are a stack machine. We run that machine over an arena of
//! inert [`Node`]s instead of Python objects: containers hold arena ids, the memo maps to ids,
//! so shared objects stay shared and cycles cost nothing. GLOBAL only records a name; REDUCE,
//! NEWOBJ and BUILD interpret the few callables torch checkpoints need (tensor and parameter
//! rebuilds, `OrderedDict`, `argparse.Namespace`, `_codecs.encode`) with our own code and turn
//! every other call into a [`Node::Call`] placeholder. Nothing in the file is ever executed.
//!
//! Memory is bounded by the pickle's length (at most one node per opcode, every length field is
//! checked against the bytes left) and nesting by [`MAX_DEPTH`], so hostile input can't recurse.

use std::collections::HashMap;

/// Deepest MARK nesting accepted, and deepest walk over the result. Python's own pickler stops
/// near 1000 levels (its recursion limit); torch checkpoints nest fewer than ten.
pub(crate) const MAX_DEPTH: usize = 512;

pub(crate) type Id = usize;

/// What a storage's persistent id declares: the storage class and its element count.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct StorageRef {
    /// The storage class, e.g. `torch.FloatStorage`.
    pub class: String,
    /// The archive key of the storage data (`data/<key>` in a zip, the key list in legacy files).
    pub key: String,
    /// Elements of the whole storage.
    pub numel: u64,
    /// Legacy view storages: (element offset, elements) inside the root storage.
    pub view: Option<(u64, u64)>,
}

/// A tensor as `_rebuild_tensor_v2` describes it, all in elements of its storage.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct TensorRef {
    pub storage: StorageRef,
    pub offset: u64,
    pub size: Vec<u64>,
    pub stride: Vec<u64>,
}

#[derive(Debug)]
pub(crate) enum Node {
    None,
    Bool(bool),
    Int(i64),
    /// An integer beyond i64 (LONG1/LONG4): little-endian two's complement bytes.
    BigInt(Vec<u8>),
    /// A float (its value is never needed).
    Float,
    Str(String),
    /// Bytes (their content is never needed).
    Bytes,
    List(Vec<Id>),
    Tuple(Vec<Id>),
    /// `dict` or `OrderedDict`, items in pickle order (see [`Pickle::dict_get`]).
    Dict(Vec<(Id, Id)>),
    /// An `argparse.Namespace`; BUILD sets its attribute dict.
    Namespace(Option<Id>),
    /// A class or function reference (`module.name`), never called.
    Global(String),
    /// A call we did not make: `func(*args)` kept inert (its arguments are never looked at).
    Call {
        func: Id,
    },
    /// A persistent id that is not a storage.
    PersistentId,
    Storage(StorageRef),
    Tensor(TensorRef),
    /// A known callable given arguments we cannot use (why).
    Invalid(String),
}

pub(crate) struct Pickle {
    pub nodes: Vec<Node>,
    pub root: Id,
}

impl Pickle {
    pub fn node(&self, id: Id) -> &Node {
        &self.nodes[id]
    }

    pub fn str(&self, id: Id) -> Option<&str> {
        match self.node(id) {
            Node::Str(s) => Some(s),
            _ => None,
        }
    }

    /// The value of string key `key` in a dict node (the last one wins, as in Python).
    pub fn dict_get(&self, dict: Id, key: &str) -> Option<Id> {
        match self.node(dict) {
            Node::Dict(items) => items.iter().rev().find(|(k, _)| self.str(*k) == Some(key)).map(|&(_, v)| v),
            _ => None,
        }
    }

    /// The global a placeholder stands for: `os.system` for `Call{Global(os.system), ..}`.
    pub fn placeholder_name(&self, id: Id) -> Option<&str> {
        let mut id = id;
        for _ in 0..MAX_DEPTH {
            match self.node(id) {
                Node::Global(name) => return Some(name),
                Node::Call { func, .. } => id = *func,
                _ => return None,
            }
        }
        None
    }

    /// A short description of a node for error messages.
    pub fn describe(&self, id: Id) -> String {
        if let Some(name) = self.placeholder_name(id) {
            return match self.node(id) {
                Node::Global(_) => format!("a reference to `{name}` (not interpreted)"),
                _ => format!("an uninterpreted call to `{name}`"),
            };
        }
        match self.node(id) {
            Node::None => "None".into(),
            Node::Bool(_) => "a bool".into(),
            Node::Int(_) | Node::BigInt(_) => "an int".into(),
            Node::Float => "a float".into(),
            Node::Str(_) => "a string".into(),
            Node::Bytes => "bytes".into(),
            Node::List(_) => "a list".into(),
            Node::Tuple(_) => "a tuple".into(),
            Node::Dict(_) => "a dict".into(),
            Node::Namespace(_) => "an argparse.Namespace".into(),
            Node::PersistentId => "a non-storage persistent id".into(),
            Node::Storage(_) => "a bare storage".into(),
            Node::Tensor(_) => "a tensor".into(),
            Node::Invalid(why) => why.clone(),
            Node::Global(name) => format!("a reference to `{name}`"),
            Node::Call { .. } => "an uninterpreted call".into(),
        }
    }
}

/// Run one pickle starting at `start`; returns it and the offset just past its STOP.
/// Errors are messages to be prefixed with the file name.
pub(crate) fn load(data: &[u8], start: usize) -> Result<(Pickle, usize), String> {
    let mut m =
        Machine { data, pos: start, nodes: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: HashMap::new() };
    let root = m.run().map_err(|e| format!("pickle byte {}: {e}", m.pos))?;
    Ok((Pickle { nodes: m.nodes, root }, m.pos))
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    nodes: Vec<Node>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
}

type Step<T = ()> = Result<T, String>;

impl<'a> Machine<'a> {
    fn run(&mut self) -> Step<Id> {
        loop {
            let op = self.u8().map_err(|_| "truncated pickle (no STOP opcode)".to_string())?;
            match op {
                0x80 => {
                    let proto = self.u8()?;
                    if proto > 5 {
                        return Err(format!("unsupported pickle protocol {proto}"));
                    }
                }
                0x95 => {
                    self.take(8)?; // FRAME: a length hint only
                }
                b'.' => return self.pop(),
                b'(' => {
                    if self.marks.len() >= MAX_DEPTH {
                        return Err(format!("nesting deeper than {MAX_DEPTH} levels"));
                    }
                    self.marks.push(self.stack.len());
                }
                b'0' => {
                    self.pop()?;
                }
                b'1' => {
                    self.pop_mark()?;
                }
                b'2' => {
                    let top = *self.stack.last().ok_or("DUP on an empty stack")?;
                    self.stack.push(top);
                }
                b'N' => self.push(Node::None),
                0x88 => self.push(Node::Bool(true)),
                0x89 => self.push(Node::Bool(false)),
                b'J' => {
                    let v = i32::from_le_bytes(self.array()?);
                    self.push(Node::Int(v.into()))
                }
                b'K' => {
                    let v = self.u8()?;
                    self.push(Node::Int(v.into()))
                }
                b'M' => {
                    let v = u16::from_le_bytes(self.array()?);
                    self.push(Node::Int(v.into()))
                }
                0x8a => {
                    let n = usize::from(self.u8()?);
                    let bytes = self.take(n)?;
                    self.push_long(bytes)
                }
                0x8b => {
                    let n = self.len32()?;
                    let bytes = self.take(n)?;
                    self.push_long(bytes)
                }
                b'G' => {
                    self.take(8)?;
                    self.push(Node::Float)
                }
                b'X' => {
                    let n = self.len32()?;
                    self.push_str(n)?
                }
                0x8c => {
                    let n = usize::from(self.u8()?);
                    self.push_str(n)?
                }
                0x8d => {
                    let n = self.len64()?;
                    self.push_str(n)?
                }
                // py2 str (BINSTRING, SHORT_BINSTRING): bytes, read as latin-1 text
                b'T' | b'U' => {
                    let n = if op == b'T' { self.len32()? } else { usize::from(self.u8()?) };
                    let text = self.take(n)?.iter().map(|&b| char::from(b)).collect();
                    self.push(Node::Str(text))
                }
                b'B' | b'C' | 0x8e | 0x96 => {
                    let n = match op {
                        b'B' => self.len32()?,
                        b'C' => usize::from(self.u8()?),
                        _ => self.len64()?,
                    };
                    self.take(n)?;
                    self.push(Node::Bytes)
                }
                b'}' => self.push(Node::Dict(Vec::new())),
                b']' | 0x8f => self.push(Node::List(Vec::new())),
                b')' => self.push(Node::Tuple(Vec::new())),
                b't' => {
                    let items = self.pop_mark()?;
                    self.push(Node::Tuple(items))
                }
                0x85..=0x87 => {
                    let n = usize::from(op - 0x84);
                    if self.stack.len() < n + self.marks.last().copied().unwrap_or(0) {
                        return Err("TUPLE on a short stack".into());
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.push(Node::Tuple(items))
                }
                b'l' | 0x91 => {
                    let items = self.pop_mark()?;
                    self.push(Node::List(items))
                }
                b'd' => {
                    let items = self.pop_mark()?;
                    let pairs = pairs(items)?;
                    self.push(Node::Dict(pairs))
                }
                b'a' => {
                    let v = self.pop()?;
                    self.extend_list(vec![v])?;
                }
                b'e' | 0x90 => {
                    let items = self.pop_mark()?;
                    self.extend_list(items)?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    self.extend_dict(vec![(k, v)])?;
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    self.extend_dict(pairs(items)?)?;
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.push(Node::Global(format!("{module}.{name}")))
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (&self.nodes[module], &self.nodes[name]) {
                        (Node::Str(m), Node::Str(n)) => {
                            let g = format!("{m}.{n}");
                            self.push(Node::Global(g))
                        }
                        _ => return Err("STACK_GLOBAL needs two strings".into()),
                    }
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let node = self.persistent(pid);
                    self.push(node)
                }
                b'P' => {
                    self.line()?;
                    self.push(Node::PersistentId)
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let id = self.reduce(func, args, 0);
                    self.stack.push(id);
                }
                0x81 | 0x92 => {
                    if op == 0x92 {
                        self.pop()?; // NEWOBJ_EX kwargs
                    }
                    self.pop()?; // the constructor arguments, never used
                    let cls = self.pop()?;
                    let node = match &self.nodes[cls] {
                        Node::Global(g) if g == "argparse.Namespace" => Node::Namespace(None),
                        Node::Global(g) if g == "collections.OrderedDict" => Node::Dict(Vec::new()),
                        _ => Node::Call { func: cls },
                    };
                    self.push(node)
                }
                b'b' => {
                    let state = self.pop()?;
                    let obj = *self.stack.last().ok_or("BUILD on an empty stack")?;
                    // Only a Namespace keeps its state; for a placeholder it stays inert, and
                    // an OrderedDict's state is the state dict's `_metadata` (unused).
                    if let Node::Namespace(attrs) = &mut self.nodes[obj] {
                        *attrs = Some(state);
                    }
                }
                b'q' => {
                    let i = self.u8()?;
                    self.put(i.into())?
                }
                b'r' => {
                    let i = u32::from_le_bytes(self.array()?);
                    self.put(i.into())?
                }
                0x94 => {
                    let i = self.memo.len() as u64;
                    self.put(i)?
                }
                b'h' => {
                    let i = self.u8()?;
                    self.get(i.into())?
                }
                b'j' => {
                    let i = u32::from_le_bytes(self.array()?);
                    self.get(i.into())?
                }
                other => return Err(format!("unsupported pickle opcode 0x{other:02x}")),
            }
        }
    }

    fn add(&mut self, node: Node) -> Id {
        self.nodes.push(node);
        self.nodes.len() - 1
    }

    fn push(&mut self, node: Node) {
        let id = self.add(node);
        self.stack.push(id);
    }

    fn pop(&mut self) -> Step<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("pop from an empty stack".into());
        }
        Ok(self.stack.pop().unwrap_or_default())
    }

    fn pop_mark(&mut self) -> Step<Vec<Id>> {
        let mark = self.marks.pop().ok_or("no MARK to pop to")?;
        Ok(self.stack.split_off(mark))
    }

    fn put(&mut self, i: u64) -> Step {
        let top = *self.stack.last().ok_or("memo PUT on an empty stack")?;
        self.memo.insert(i, top);
        Ok(())
    }

    fn get(&mut self, i: u64) -> Step {
        let id = *self.memo.get(&i).ok_or_else(|| format!("memo GET of unset slot {i}"))?;
        self.stack.push(id);
        Ok(())
    }

    fn extend_list(&mut self, items: Vec<Id>) -> Step {
        let top = *self.stack.last().ok_or("APPEND on an empty stack")?;
        match &mut self.nodes[top] {
            Node::List(list) => list.extend(items),
            Node::Call { .. } => {} // a placeholder list subclass: stays inert
            _ => return Err("APPEND to something that is not a list".into()),
        }
        Ok(())
    }

    fn extend_dict(&mut self, items: Vec<(Id, Id)>) -> Step {
        let top = *self.stack.last().ok_or("SETITEM on an empty stack")?;
        match &mut self.nodes[top] {
            Node::Dict(dict) => dict.extend(items),
            Node::Call { .. } => {}
            _ => return Err("SETITEM on something that is not a dict".into()),
        }
        Ok(())
    }

    fn u8(&mut self) -> Step<u8> {
        Ok(self.take(1)?[0])
    }

    fn array<const N: usize>(&mut self) -> Step<[u8; N]> {
        let mut out = [0; N];
        out.copy_from_slice(self.take(N)?);
        Ok(out)
    }

    fn len32(&mut self) -> Step<usize> {
        Ok(u32::from_le_bytes(self.array()?) as usize)
    }

    fn len64(&mut self) -> Step<usize> {
        usize::try_from(u64::from_le_bytes(self.array()?)).map_err(|_| "length field overflows".into())
    }

    /// The next `n` bytes; a length field larger than what is left is an error, never a read.
    fn take(&mut self, n: usize) -> Step<&'a [u8]> {
        let data: &'a [u8] = self.data;
        let left = data.len().saturating_sub(self.pos);
        if n > left {
            return Err(format!("truncated pickle: needs {n} bytes, {left} left"));
        }
        let start = self.pos;
        self.pos += n;
        Ok(&data[start..start + n])
    }

    fn line(&mut self) -> Step<&'a str> {
        let data: &'a [u8] = self.data;
        let rest = &data[self.pos.min(data.len())..];
        let n = rest.iter().position(|&b| b == b'\n').ok_or("truncated pickle: unterminated line")?;
        let line = self.take(n + 1)?;
        std::str::from_utf8(&line[..n]).map_err(|_| "GLOBAL name is not UTF-8".into())
    }

    fn push_str(&mut self, n: usize) -> Step {
        let bytes = self.take(n)?;
        let text = std::str::from_utf8(bytes).map_err(|_| "string is not UTF-8")?.to_string();
        self.push(Node::Str(text));
        Ok(())
    }

    fn push_long(&mut self, bytes: &[u8]) {
        let node = if bytes.is_empty() {
            Node::Int(0)
        } else if bytes.len() <= 8 {
            // sign-extend the little-endian two's complement value
            let fill = if bytes[bytes.len() - 1] & 0x80 != 0 { 0xff } else { 0 };
            let mut le = [fill; 8];
            le[..bytes.len()].copy_from_slice(bytes);
            Node::Int(i64::from_le_bytes(le))
        } else {
            Node::BigInt(bytes.to_vec())
        };
        self.push(node)
    }

    /// torch's persistent ids: `('storage', storage_class, key, location, numel[, view_metadata])`.
    fn persistent(&self, pid: Id) -> Node {
        let Node::Tuple(items) = &self.nodes[pid] else {
            return Node::PersistentId;
        };
        let str_at = |i: usize| match items.get(i).map(|&id| &self.nodes[id]) {
            Some(Node::Str(s)) => Some(s.as_str()),
            _ => None,
        };
        if str_at(0) != Some("storage") || !(5..=6).contains(&items.len()) {
            return Node::PersistentId;
        }
        let Node::Global(class) = &self.nodes[items[1]] else {
            return Node::Invalid("a storage whose type is not a class reference".into());
        };
        let Some(key) = str_at(2) else {
            return Node::Invalid("a storage whose key is not a string".into());
        };
        let Some(numel) = self.uint(items[4]) else {
            return Node::Invalid(format!("storage `{key}` with a bad element count"));
        };
        let view = match items.get(5).map(|&id| &self.nodes[id]) {
            None | Some(Node::None) => None,
            Some(Node::Tuple(v)) if v.len() == 3 => match (self.uint(v[1]), self.uint(v[2])) {
                (Some(off), Some(len)) => Some((off, len)),
                _ => return Node::Invalid(format!("storage `{key}` with a bad view")),
            },
            Some(_) => return Node::Invalid(format!("storage `{key}` with a bad view")),
        };
        Node::Storage(StorageRef { class: class.clone(), key: key.to_string(), numel, view })
    }

    fn uint(&self, id: Id) -> Option<u64> {
        match self.nodes[id] {
            Node::Int(v) => u64::try_from(v).ok(),
            _ => None,
        }
    }

    fn uints(&self, id: Id) -> Option<Vec<u64>> {
        match &self.nodes[id] {
            Node::Tuple(items) | Node::List(items) => items.iter().map(|&i| self.uint(i)).collect(),
            _ => None,
        }
    }

    /// REDUCE: the known callables, interpreted by us; anything else becomes a placeholder.
    fn reduce(&mut self, func: Id, args: Id, depth: usize) -> Id {
        let Node::Global(name) = &self.nodes[func] else {
            return self.add(Node::Call { func });
        };
        let name = name.clone();
        let items = match &self.nodes[args] {
            Node::Tuple(items) => items.clone(),
            _ => Vec::new(),
        };
        let node = match name.as_str() {
            "collections.OrderedDict" if items.is_empty() => Node::Dict(Vec::new()),
            "argparse.Namespace" if items.is_empty() => Node::Namespace(None),
            "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor" => self.rebuild_tensor(&items),
            "torch._utils._rebuild_parameter" | "torch._utils._rebuild_parameter_with_state" => match items.first() {
                Some(&data) if matches!(self.nodes[data], Node::Tensor(_)) => return data,
                _ => Node::Invalid("a parameter without tensor data".into()),
            },
            // tensor subclasses: `_rebuild_from_type_v2(func, type, args, state)`; the type only
            // changes the Python class, the data comes from `func(*args)`
            "torch._tensor._rebuild_from_type_v2" if items.len() >= 3 && depth < 4 => {
                return self.reduce(items[0], items[2], depth + 1);
            }
            // protocol 2 pickles `bytes` as `_codecs.encode(text, 'latin1')`: plain data
            "_codecs.encode" => Node::Bytes,
            _ => Node::Call { func },
        };
        self.add(node)
    }

    fn rebuild_tensor(&self, items: &[Id]) -> Node {
        if items.len() < 4 {
            return Node::Invalid("_rebuild_tensor_v2 with fewer than 4 arguments".into());
        }
        let storage = match &self.nodes[items[0]] {
            Node::Storage(s) => s.clone(),
            _ => return Node::Invalid("_rebuild_tensor_v2 without a storage".into()),
        };
        let (Some(offset), Some(size), Some(stride)) =
            (self.uint(items[1]), self.uints(items[2]), self.uints(items[3]))
        else {
            return Node::Invalid(format!(
                "_rebuild_tensor_v2 on storage `{}` with a bad offset, size or stride",
                storage.key
            ));
        };
        if size.len() != stride.len() {
            return Node::Invalid(format!(
                "_rebuild_tensor_v2 on storage `{}`: {} sizes but {} strides",
                storage.key,
                size.len(),
                stride.len()
            ));
        }
        Node::Tensor(TensorRef { storage, offset, size, stride })
    }
}

fn pairs(items: Vec<Id>) -> Step<Vec<(Id, Id)>> {
    if !items.len().is_multiple_of(2) {
        return Err("odd number of items for a dict".into());
    }
    Ok(items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect())
}
