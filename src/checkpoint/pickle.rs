//! A restricted unpickler for `torch.save` files.
//!
//! How it works: the pickle opcodes are a stack machine. We run that machine over an arena of
//! inert [`Node`]s instead of Python objects: containers hold arena ids, the memo maps to ids,
//! so shared objects stay shared and cycles cost nothing. GLOBAL only records a name; REDUCE,
//! NEWOBJ and BUILD interpret the few callables torch checkpoints need (tensor and parameter
//! rebuilds, `OrderedDict`, `argparse.Namespace`, `_codecs.encode`) with our own code and turn
//! every other call into a [`Node::Call`] placeholder. Nothing in the file is ever executed.
//!
//! Memory is bounded by the pickle's length, however its memo is reused: at most one node per
//! opcode (constants are shared), every length field is checked against the bytes left, strings
//! and storages are shared (`Arc`) instead of copied when a memoised value is used again, and
//! what a memoised value can make us build over and over (tensor dimensions, joined global
//! names, messages) is charged to a budget of [`BUILT_PER_BYTE`] values per pickle byte. A tensor
//! is checked as it is rebuilt: at most [`MAX_RANK`] dimensions and an element count that fits.
//! Nesting is bounded by [`MAX_DEPTH`], so hostile input can't
//! recurse either.

use std::collections::HashMap;
use std::sync::Arc;

/// Deepest MARK nesting accepted, and deepest walk over the result. Python's own pickler stops
/// near 1000 levels (its recursion limit); torch checkpoints nest fewer than ten.
pub(crate) const MAX_DEPTH: usize = 512;

/// Most dimensions a rebuilt tensor may have (torch itself stops at 64 in most kernels).
pub(crate) const MAX_RANK: usize = 64;
/// Derived values (tensor dimensions, bytes of joined names and messages) one pickle byte may
/// pay for, plus [`BUILT_SLACK`]: a real checkpoint needs well under one per byte.
pub(crate) const BUILT_PER_BYTE: usize = 1;
const BUILT_SLACK: usize = 1 << 16;
/// Longest piece of a file-supplied string quoted in a message.
const QUOTE: usize = 64;

pub(crate) type Id = usize;

/// What a storage's persistent id declares: the storage class and its element count.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct StorageRef {
    /// The storage class, e.g. `torch.FloatStorage`.
    pub class: Arc<str>,
    /// The archive key of the storage data (`data/<key>` in a zip, the key list in legacy files).
    pub key: Arc<str>,
    /// Elements of the whole storage.
    pub numel: u64,
    /// Legacy view storages: (element offset, elements) inside the root storage.
    pub view: Option<(u64, u64)>,
}

/// A tensor as `_rebuild_tensor_v2` describes it, all in elements of its storage.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct TensorRef {
    pub storage: Arc<StorageRef>,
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
    Str(Arc<str>),
    /// Bytes (their content is never needed).
    Bytes,
    List(Vec<Id>),
    Tuple(Vec<Id>),
    /// `dict` or `OrderedDict`, items in pickle order (see [`Pickle::dict_get`]).
    Dict(Vec<(Id, Id)>),
    /// An `argparse.Namespace`; BUILD sets its attribute dict.
    Namespace(Option<Id>),
    /// A class or function reference (`module.name`), never called.
    Global(Arc<str>),
    /// A call we did not make: `func(*args)` kept inert (its arguments are never looked at).
    Call {
        func: Id,
    },
    /// A persistent id that is not a storage.
    PersistentId,
    Storage(Arc<StorageRef>),
    Tensor(Box<TensorRef>),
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
    let budget = data.len().saturating_sub(start).saturating_mul(BUILT_PER_BYTE).saturating_add(BUILT_SLACK);
    let mut m = Machine {
        data,
        pos: start,
        nodes: vec![Node::None, Node::Bool(false), Node::Bool(true), Node::Tuple(Vec::new())],
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        small_ints: [None; 256],
        budget,
    };
    let root = m.run().map_err(|e| format!("pickle byte {}: {e}", m.pos))?;
    Ok((Pickle { nodes: m.nodes, root }, m.pos))
}

/// Shared immutable constants, the first nodes of every pickle.
const NONE: Id = 0;
const FALSE: Id = 1;
const TRUE: Id = 2;
const EMPTY_TUPLE: Id = 3;

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    nodes: Vec<Node>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    /// BININT1 values seen so far, shared like the constants.
    small_ints: [Option<Id>; 256],
    /// Derived values left to build (see [`BUILT_PER_BYTE`]).
    budget: usize,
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
                b'N' => self.stack.push(NONE),
                0x88 => self.stack.push(TRUE),
                0x89 => self.stack.push(FALSE),
                b'J' => {
                    let v = i32::from_le_bytes(self.array()?);
                    self.push(Node::Int(v.into()))
                }
                b'K' => {
                    let v = self.u8()?;
                    let id = match self.small_ints[usize::from(v)] {
                        Some(id) => id,
                        None => {
                            let id = self.add(Node::Int(v.into()));
                            self.small_ints[usize::from(v)] = Some(id);
                            id
                        }
                    };
                    self.stack.push(id)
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
                    let text: String = self.take(n)?.iter().map(|&b| char::from(b)).collect();
                    self.push(Node::Str(text.into()))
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
                b')' => self.stack.push(EMPTY_TUPLE),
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
                    self.push(Node::Global(format!("{module}.{name}").into()))
                }
                0x93 => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    let g = match (&self.nodes[module], &self.nodes[name]) {
                        (Node::Str(m), Node::Str(n)) => format!("{m}.{n}"),
                        _ => return Err("STACK_GLOBAL needs two strings".into()),
                    };
                    // memoised strings can be joined again and again: a built value
                    self.charge(g.len())?;
                    self.push(Node::Global(g.into()))
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let node = self.persistent(pid)?;
                    self.push(node)
                }
                b'P' => {
                    self.line()?;
                    self.push(Node::PersistentId)
                }
                b'R' => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let id = self.reduce(func, args, 0)?;
                    self.stack.push(id);
                }
                0x81 | 0x92 => {
                    if op == 0x92 {
                        self.pop()?; // NEWOBJ_EX kwargs
                    }
                    self.pop()?; // the constructor arguments, never used
                    let cls = self.pop()?;
                    let node = match &self.nodes[cls] {
                        Node::Global(g) if &**g == "argparse.Namespace" => Node::Namespace(None),
                        Node::Global(g) if &**g == "collections.OrderedDict" => Node::Dict(Vec::new()),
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

    /// Pay for `n` derived values; an error once the pickle asks for more than its size allows.
    fn charge(&mut self, n: usize) -> Step {
        match self.budget.checked_sub(n) {
            Some(left) => {
                self.budget = left;
                Ok(())
            }
            None => Err(format!(
                "the pickle rebuilds more than {} values from its {} bytes (a memoised value used over and over?)",
                self.data.len().saturating_mul(BUILT_PER_BYTE).saturating_add(BUILT_SLACK),
                self.data.len()
            )),
        }
    }

    /// `Node::Invalid(why)`, its message paid for.
    fn invalid(&mut self, why: String) -> Step<Node> {
        self.charge(why.len())?;
        Ok(Node::Invalid(why))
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
        let text = std::str::from_utf8(bytes).map_err(|_| "string is not UTF-8")?;
        self.push(Node::Str(text.into()));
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
    /// The class and key strings are shared with their nodes, never copied.
    fn persistent(&mut self, pid: Id) -> Step<Node> {
        let Node::Tuple(items) = &self.nodes[pid] else {
            return Ok(Node::PersistentId);
        };
        let str_at = |i: usize| match items.get(i).map(|&id| &self.nodes[id]) {
            Some(Node::Str(s)) => Some(s.clone()),
            _ => None,
        };
        if str_at(0).as_deref() != Some("storage") || !(5..=6).contains(&items.len()) {
            return Ok(Node::PersistentId);
        }
        let Node::Global(class) = &self.nodes[items[1]] else {
            return self.invalid("a storage whose type is not a class reference".into());
        };
        let class = class.clone();
        let Some(key) = str_at(2) else {
            return self.invalid("a storage whose key is not a string".into());
        };
        let (numel, view) = (self.uint(items[4]), items.get(5).copied());
        let Some(numel) = numel else {
            return self.invalid(format!("storage `{}` with a bad element count", quote(&key)));
        };
        let view = match view.map(|id| &self.nodes[id]) {
            None | Some(Node::None) => None,
            Some(Node::Tuple(v)) if v.len() == 3 => match (self.uint(v[1]), self.uint(v[2])) {
                (Some(off), Some(len)) => Some((off, len)),
                _ => return self.invalid(format!("storage `{}` with a bad view", quote(&key))),
            },
            Some(_) => return self.invalid(format!("storage `{}` with a bad view", quote(&key))),
        };
        Ok(Node::Storage(Arc::new(StorageRef { class, key, numel, view })))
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
    /// Only the first few arguments are looked at, so a huge memoised argument tuple costs nothing.
    fn reduce(&mut self, func: Id, args: Id, depth: usize) -> Step<Id> {
        enum Known {
            OrderedDict,
            Namespace,
            RebuildTensor,
            RebuildParameter,
            FromType,
            CodecsEncode,
            Other,
        }
        let known = match &self.nodes[func] {
            Node::Global(name) => match &**name {
                "collections.OrderedDict" => Known::OrderedDict,
                "argparse.Namespace" => Known::Namespace,
                "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor" => Known::RebuildTensor,
                "torch._utils._rebuild_parameter" | "torch._utils._rebuild_parameter_with_state" => Known::RebuildParameter,
                "torch._tensor._rebuild_from_type_v2" => Known::FromType,
                "_codecs.encode" => Known::CodecsEncode,
                _ => Known::Other,
            },
            _ => return Ok(self.add(Node::Call { func })),
        };
        let (count, first) = match &self.nodes[args] {
            Node::Tuple(items) => {
                let mut first = [None; 4];
                first.iter_mut().zip(items).for_each(|(f, &id)| *f = Some(id));
                (items.len(), first)
            }
            _ => (0, [None; 4]),
        };
        let node = match known {
            Known::OrderedDict if count == 0 => Node::Dict(Vec::new()),
            Known::Namespace if count == 0 => Node::Namespace(None),
            Known::RebuildTensor => self.rebuild_tensor(first)?,
            Known::RebuildParameter => match first[0] {
                Some(data) if matches!(self.nodes[data], Node::Tensor(_)) => return Ok(data),
                _ => self.invalid("a parameter without tensor data".into())?,
            },
            // tensor subclasses: `_rebuild_from_type_v2(func, type, args, state)`; the type only
            // changes the Python class, the data comes from `func(*args)`
            Known::FromType if depth < 4 => match (first[0], first[2]) {
                (Some(f), Some(a)) => return self.reduce(f, a, depth + 1),
                _ => Node::Call { func },
            },
            // protocol 2 pickles `bytes` as `_codecs.encode(text, 'latin1')`: plain data
            Known::CodecsEncode => Node::Bytes,
            _ => Node::Call { func },
        };
        Ok(self.add(node))
    }

    /// `_rebuild_tensor_v2(storage, offset, size, stride, ...)`, checked as it is rebuilt: rank
    /// at most [`MAX_RANK`] (else the whole load fails), an element count that fits in 64 bits.
    /// A size or stride tuple is copied, so its length is charged to the budget. Whether the
    /// tensor fits its storage is checked where it is used (`pth::tensor`, naming its key).
    fn rebuild_tensor(&mut self, args: [Option<Id>; 4]) -> Step<Node> {
        let [Some(storage), Some(offset), Some(size), Some(stride)] = args else {
            return self.invalid("_rebuild_tensor_v2 with fewer than 4 arguments".into());
        };
        let storage = match &self.nodes[storage] {
            Node::Storage(s) => s.clone(),
            _ => return self.invalid("_rebuild_tensor_v2 without a storage".into()),
        };
        let key = quote(&storage.key);
        let rank = |id: Id| match &self.nodes[id] {
            Node::Tuple(items) | Node::List(items) => Some(items.len()),
            _ => None,
        };
        if let Some(r) = rank(size).filter(|&r| r > MAX_RANK) {
            return Err(format!("a tensor on storage `{key}` with {r} dimensions (at most {MAX_RANK})"));
        }
        if let Some(r) = rank(stride).filter(|&r| r > MAX_RANK) {
            return Err(format!("a tensor on storage `{key}` with {r} strides (at most {MAX_RANK})"));
        }
        self.charge(rank(size).unwrap_or(0) + rank(stride).unwrap_or(0))?;
        let (Some(offset), Some(size), Some(stride)) = (self.uint(offset), self.uints(size), self.uints(stride)) else {
            return self.invalid(format!("_rebuild_tensor_v2 on storage `{key}` with a bad offset, size or stride"));
        };
        if size.len() != stride.len() {
            return self.invalid(format!(
                "_rebuild_tensor_v2 on storage `{key}`: {} sizes but {} strides",
                size.len(),
                stride.len()
            ));
        }
        if size.iter().try_fold(1u64, |acc, &n| acc.checked_mul(n)).is_none() {
            return self.invalid(format!("a tensor on storage `{key}` of shape {size:?}: its element count overflows"));
        }
        Ok(Node::Tensor(Box::new(TensorRef { storage, offset, size, stride })))
    }
}

/// A file-supplied string for a message: at most [`QUOTE`] characters.
pub(crate) fn quote(s: &str) -> std::borrow::Cow<'_, str> {
    match s.char_indices().nth(QUOTE) {
        None => s.into(),
        Some((end, _)) => format!("{}…", &s[..end]).into(),
    }
}

fn pairs(items: Vec<Id>) -> Step<Vec<(Id, Id)>> {
    if !items.len().is_multiple_of(2) {
        return Err("odd number of items for a dict".into());
    }
    Ok(items.chunks_exact(2).map(|kv| (kv[0], kv[1])).collect())
}
