//! PyTorch checkpoints (`torch.save`, zip + pickle) read without Python.
//!
//! Written by hand: serde-pickle lacks persistent ids (BINPERSID) and candle's reader would pull in
//! 130 crates. This is a small pickle VM that knows the opcodes `torch.save` emits (protocols 2-4) and
//! exactly two callables, `collections.OrderedDict` and `torch._utils._rebuild_tensor_v2`; anything
//! else is an error naming what it met, not a guess.

use std::collections::HashMap;
use std::io::Read;
use std::path::Path;

use crate::weights::{Tensor, TensorData};
use crate::{Error, Result};

// Scalar payloads are only shown in error messages (Debug).
#[allow(dead_code)]
#[derive(Clone, Debug)]
enum Val {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Val>),
    List(Vec<Val>),
    Dict(Vec<(Val, Val)>),
    Global(String),
    Storage { dtype: String, key: String },
    Tensor(TensorRef),
    Mark,
}

#[derive(Clone, Debug)]
struct TensorRef {
    dtype: String,
    key: String,
    offset: usize,
    shape: Vec<usize>,
    stride: Vec<usize>,
}

struct Vm<'a> {
    b: &'a [u8],
    pos: usize,
    stack: Vec<Val>,
    memo: HashMap<u32, Val>,
    /// Values built so far, counted by node ([`Val::nodes_upto`]): copies out of and into the memo
    /// count whole, so a pickle that re-reads its own memo cannot grow without bound.
    nodes: usize,
}

/// Limits of the pickle VM: far above a state dict's needs (a few thousand values), far below
/// what would exhaust memory.
const MAX_NODES: usize = 4_000_000;
const MAX_STACK: usize = 100_000;
const MAX_MEMO: usize = 100_000;
/// The largest zip entry read (a checkpoint's tensors are a few MB; this is 1 GiB).
const MAX_ENTRY: u64 = 1 << 30;

impl Val {
    /// The value's node count, or `None` once it passes `limit` (so counting costs at most `limit`).
    fn nodes_upto(&self, limit: usize) -> Option<usize> {
        // a string also counts its bytes, per 64 (copies of a long one add up)
        let mut n = 1 + match self {
            Val::Str(t) | Val::Global(t) => t.len() / 64,
            Val::Storage { dtype, key } => (dtype.len() + key.len()) / 64,
            _ => 0,
        };
        if n > limit {
            return None;
        }
        let children: Box<dyn Iterator<Item = &Val>> = match self {
            Val::Tuple(v) | Val::List(v) => Box::new(v.iter()),
            Val::Dict(d) => Box::new(d.iter().flat_map(|(k, v)| [k, v])),
            _ => Box::new(std::iter::empty()),
        };
        for c in children {
            n += c.nodes_upto(limit.checked_sub(n)?)?;
            if n > limit {
                return None;
            }
        }
        Some(n)
    }
}

/// A value for an error message: its debug form, cut to a line.
fn brief(v: &impl std::fmt::Debug) -> String {
    let s = format!("{v:?}");
    match s.char_indices().nth(120) {
        Some((i, _)) => format!("{}… ({} bytes)", &s[..i], s.len()),
        None => s,
    }
}

impl<'a> Vm<'a> {
    fn take(&mut self, n: usize) -> std::result::Result<&'a [u8], String> {
        let s = self.b.get(self.pos..self.pos + n).ok_or_else(|| format!("pickle ends early at byte {}", self.pos))?;
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> std::result::Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> std::result::Result<u32, String> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn line(&mut self) -> std::result::Result<String, String> {
        let start = self.pos;
        while self.pos < self.b.len() && self.b[self.pos] != b'\n' {
            self.pos += 1;
        }
        let s = String::from_utf8_lossy(&self.b[start..self.pos]).into_owned();
        self.pos += 1;
        Ok(s)
    }
    fn pop(&mut self) -> std::result::Result<Val, String> {
        self.stack.pop().ok_or_else(|| "pickle stack underflow".to_string())
    }
    fn pop_mark(&mut self) -> std::result::Result<Vec<Val>, String> {
        let m = self.stack.iter().rposition(|v| matches!(v, Val::Mark)).ok_or("pickle MARK missing")?;
        let items = self.stack.split_off(m + 1);
        self.stack.pop();
        Ok(items)
    }
    fn top(&mut self) -> std::result::Result<&mut Val, String> {
        self.stack.last_mut().ok_or_else(|| "pickle stack underflow".to_string())
    }
    /// Counts a copy of `v` against [`MAX_NODES`].
    fn charge(&mut self, v: &Val) -> std::result::Result<(), String> {
        let left = MAX_NODES.saturating_sub(self.nodes);
        let n = v.nodes_upto(left).ok_or_else(|| {
            format!("pickle builds more than {MAX_NODES} values (at byte {}): not a state dict", self.pos)
        })?;
        self.nodes += n;
        Ok(())
    }
    fn memo_put(&mut self, k: u32) -> std::result::Result<(), String> {
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&k) {
            return Err(format!("pickle memo holds more than {MAX_MEMO} entries"));
        }
        let v = self.top()?.clone();
        self.charge(&v)?;
        self.memo.insert(k, v);
        Ok(())
    }

    fn run(&mut self) -> std::result::Result<Val, String> {
        loop {
            if self.stack.len() > MAX_STACK {
                return Err(format!("pickle stack deeper than {MAX_STACK}"));
            }
            self.nodes += 1;
            if self.nodes > MAX_NODES {
                return Err(format!("pickle builds more than {MAX_NODES} values: not a state dict"));
            }
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?; // PROTO
                }
                0x95 => {
                    self.take(8)?; // FRAME
                }
                b'}' => self.stack.push(Val::Dict(Vec::new())),
                b']' => self.stack.push(Val::List(Vec::new())),
                b')' => self.stack.push(Val::Tuple(Vec::new())),
                b'(' => self.stack.push(Val::Mark),
                b'N' => self.stack.push(Val::None),
                0x88 => self.stack.push(Val::Bool(true)),
                0x89 => self.stack.push(Val::Bool(false)),
                b'K' => {
                    let v = self.u8()?;
                    self.stack.push(Val::Int(v.into()))
                }
                b'M' => {
                    let s = self.take(2)?;
                    self.stack.push(Val::Int(u16::from_le_bytes([s[0], s[1]]).into()))
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    self.stack.push(Val::Int(v.into()))
                }
                0x8a => {
                    let n = self.u8()? as usize; // LONG1
                    let s = self.take(n)?;
                    if n > 8 {
                        return Err("pickle LONG1 wider than 64 bits".into());
                    }
                    let mut a = [if s.last().is_some_and(|b| b & 0x80 != 0) { 0xff } else { 0 }; 8];
                    a[..n].copy_from_slice(s);
                    self.stack.push(Val::Int(i64::from_le_bytes(a)))
                }
                b'G' => {
                    let s = self.take(8)?;
                    let mut a = [0u8; 8];
                    a.copy_from_slice(s);
                    self.stack.push(Val::Float(f64::from_be_bytes(a)))
                }
                b'X' | 0x8c | b'U' | b'T' => {
                    let n = match op {
                        b'X' | b'T' => self.u32()? as usize,
                        _ => self.u8()? as usize,
                    };
                    let s = self.take(n)?;
                    self.stack.push(Val::Str(String::from_utf8_lossy(s).into_owned()))
                }
                b'c' => {
                    let module = self.line()?;
                    let name = self.line()?;
                    self.stack.push(Val::Global(format!("{module}.{name}")))
                }
                0x93 => {
                    // STACK_GLOBAL
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (module, name) {
                        (Val::Str(m), Val::Str(n)) => self.stack.push(Val::Global(format!("{m}.{n}"))),
                        _ => return Err("pickle STACK_GLOBAL without strings".into()),
                    }
                }
                b'q' => {
                    let k = self.u8()?.into();
                    self.memo_put(k)?;
                }
                b'r' => {
                    let k = self.u32()?;
                    self.memo_put(k)?;
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    self.memo_put(k)?;
                }
                b'h' | b'j' => {
                    let k = if op == b'h' { self.u8()?.into() } else { self.u32()? };
                    let v = self.memo.get(&k).cloned().ok_or_else(|| format!("pickle memo {k} unset"))?;
                    self.charge(&v)?;
                    self.stack.push(v)
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Val::Tuple(items))
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err("pickle stack underflow in TUPLEn".into());
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Val::Tuple(items))
                }
                b'a' => {
                    let v = self.pop()?;
                    match self.top()? {
                        Val::List(l) => l.push(v),
                        _ => return Err("pickle APPEND to a non-list".into()),
                    }
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    match self.top()? {
                        Val::List(l) => l.extend(items),
                        _ => return Err("pickle APPENDS to a non-list".into()),
                    }
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    match self.top()? {
                        Val::Dict(d) => d.push((k, v)),
                        _ => return Err("pickle SETITEM on a non-dict".into()),
                    }
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    let Val::Dict(d) = self.top()? else {
                        return Err("pickle SETITEMS on a non-dict".into());
                    };
                    let mut it = items.into_iter();
                    while let (Some(k), Some(v)) = (it.next(), it.next()) {
                        d.push((k, v));
                    }
                }
                b'b' => {
                    // BUILD: state for the object below (OrderedDict `_metadata`): dropped.
                    self.pop()?;
                }
                b'Q' => {
                    let pid = self.pop()?;
                    self.stack.push(persistent(pid)?);
                }
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    self.stack.push(reduce(f, args)?);
                }
                b'.' => return self.pop(),
                other => {
                    return Err(format!("unsupported pickle opcode 0x{other:02x} at byte {}", self.pos - 1));
                }
            }
        }
    }
}

fn persistent(pid: Val) -> std::result::Result<Val, String> {
    let Val::Tuple(t) = pid else {
        return Err("persistent id is not a tuple".into());
    };
    match t.as_slice() {
        [Val::Str(kind), Val::Global(cls), Val::Str(key), _location, ..] if kind == "storage" => {
            Ok(Val::Storage { dtype: cls.rsplit('.').next().unwrap_or_default().to_string(), key: key.clone() })
        }
        _ => Err(format!("unsupported persistent id {}", brief(&t))),
    }
}

fn ints(v: &Val) -> std::result::Result<Vec<usize>, String> {
    match v {
        Val::Tuple(t) | Val::List(t) => t
            .iter()
            .map(|x| match x {
                Val::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err(format!("expected a non-negative integer, got {}", brief(x))),
            })
            .collect(),
        _ => Err(format!("expected a tuple of integers, got {}", brief(v))),
    }
}

fn reduce(f: Val, args: Val) -> std::result::Result<Val, String> {
    let Val::Global(name) = f else {
        return Err(format!("REDUCE on a non-callable {}", brief(&f)));
    };
    let Val::Tuple(a) = args else {
        return Err(format!("REDUCE arguments for {name} are not a tuple"));
    };
    match name.as_str() {
        "collections.OrderedDict" => Ok(Val::Dict(Vec::new())),
        "torch._utils._rebuild_tensor_v2" | "torch._utils._rebuild_tensor" => {
            let [Val::Storage { dtype, key }, Val::Int(offset), size, stride, ..] = a.as_slice() else {
                return Err(format!("unexpected _rebuild_tensor_v2 arguments {}", brief(&a)));
            };
            Ok(Val::Tensor(TensorRef {
                dtype: dtype.clone(),
                key: key.clone(),
                offset: (*offset).max(0) as usize,
                shape: ints(size)?,
                stride: ints(stride)?,
            }))
        }
        _ => Err(format!("unsupported callable `{name}` in checkpoint")),
    }
}

/// Reads every tensor of a `.pth` state dict, in file order. A checkpoint whose top level holds the
/// state dict under `state_dict` or `model` is accepted too.
pub fn read_pth(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let f = std::fs::File::open(path).map_err(|e| Error::Io { path: path.into(), source: e })?;
    read_pth_from(path, std::io::BufReader::new(f))
}

/// [`read_pth`] of a checkpoint's bytes in memory (`path` names it in errors).
pub fn read_pth_bytes(path: &Path, bytes: &[u8]) -> Result<Vec<(String, Tensor)>> {
    read_pth_from(path, std::io::Cursor::new(bytes))
}

fn read_pth_from<R: std::io::Read + std::io::Seek>(path: &Path, reader: R) -> Result<Vec<(String, Tensor)>> {
    let bad = |what: String| Error::file(path, what);
    let mut zip = zip::ZipArchive::new(reader).map_err(|e| bad(format!("not a PyTorch zip checkpoint ({e})")))?;
    let pkl = zip
        .file_names()
        .filter_map(|n| n.ok().map(|n| n.to_string()))
        .find(|n| n.ends_with("data.pkl"))
        .ok_or_else(|| bad("no data.pkl inside: not a torch.save checkpoint".into()))?;
    let prefix = pkl.trim_end_matches("data.pkl").to_string();
    let mut read_entry = |name: &str| -> Result<Vec<u8>> {
        let e = zip.by_name(name).map_err(|err| bad(format!("entry `{name}`: {err}")))?;
        // the declared size is the archive's word, not a fact: allocate for at most what a
        // checkpoint holds, and read no more than that
        let declared = e.size();
        if declared > MAX_ENTRY {
            return Err(bad(format!("entry `{name}` declares {declared} bytes, more than {MAX_ENTRY}")));
        }
        let mut v = Vec::with_capacity((declared as usize).min(1 << 26));
        e.take(MAX_ENTRY + 1).read_to_end(&mut v).map_err(|err| bad(format!("entry `{name}`: {err}")))?;
        if v.len() as u64 > MAX_ENTRY {
            return Err(bad(format!("entry `{name}` holds more than {MAX_ENTRY} bytes")));
        }
        Ok(v)
    };
    let pickle = read_entry(&pkl)?;
    let mut vm = Vm { b: &pickle, pos: 0, stack: Vec::new(), memo: HashMap::new(), nodes: 0 };
    let root = vm.run().map_err(|e| bad(format!("data.pkl: {e}")))?;
    let dict = match root {
        Val::Dict(d) => {
            let nested = d.iter().find_map(|(k, v)| match (k, v) {
                (Val::Str(k), Val::Dict(inner)) if k == "state_dict" || k == "model" => Some(inner.clone()),
                _ => None,
            });
            nested.unwrap_or(d)
        }
        other => return Err(bad(format!("checkpoint root is not a dict but {}", brief(&other)))),
    };
    let mut out = Vec::with_capacity(dict.len());
    for (k, v) in dict {
        let (Val::Str(name), Val::Tensor(t)) = (k, v) else {
            continue; // non-tensor entries (epoch counters, ...) are not weights
        };
        let numel: usize = t.shape.iter().product();
        let mut expect = 1;
        for d in (0..t.shape.len()).rev() {
            if t.shape[d] > 1 && t.stride[d] != expect {
                return Err(Error::tensor(
                    &name,
                    format!("is not contiguous (shape {:?}, stride {:?})", t.shape, t.stride),
                ));
            }
            expect *= t.shape[d];
        }
        let (esize, data_kind) = match t.dtype.as_str() {
            "FloatStorage" => (4, 'f'),
            "DoubleStorage" => (8, 'd'),
            "HalfStorage" => (2, 'h'),
            "LongStorage" => (8, 'l'),
            "IntStorage" => (4, 'i'),
            other => {
                return Err(Error::tensor(&name, format!("unsupported storage type {other}")));
            }
        };
        let raw = read_entry(&format!("{prefix}data/{}", t.key))?;
        let lo = t.offset * esize;
        let bytes = raw.get(lo..lo + numel * esize).ok_or_else(|| {
            Error::tensor(
                &name,
                format!("storage {} holds {} bytes, tensor needs {}", t.key, raw.len(), lo + numel * esize),
            )
        })?;
        let data = match data_kind {
            'f' => {
                TensorData::F32(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
            }
            'd' => TensorData::F32(
                bytes.chunks_exact(8).map(|c| f64::from_le_bytes(std::array::from_fn(|i| c[i])) as f32).collect(),
            ),
            'h' => {
                TensorData::F32(bytes.chunks_exact(2).map(|c| f16_to_f32(u16::from_le_bytes([c[0], c[1]]))).collect())
            }
            'l' => TensorData::I64(
                bytes.chunks_exact(8).map(|c| i64::from_le_bytes(std::array::from_fn(|i| c[i]))).collect(),
            ),
            _ => TensorData::I64(
                bytes.chunks_exact(4).map(|c| i64::from(i32::from_le_bytes([c[0], c[1], c[2], c[3]]))).collect(),
            ),
        };
        out.push((name, Tensor { shape: t.shape, data }));
    }
    Ok(out)
}

/// IEEE half → single.
pub(crate) fn f16_to_f32(h: u16) -> f32 {
    let sign = u32::from(h >> 15) << 31;
    let exp = u32::from((h >> 10) & 0x1f);
    let man = u32::from(h & 0x3ff);
    let bits = match (exp, man) {
        (0, 0) => sign,
        (0, m) => {
            // subnormal: normalise
            let mut e = 127 - 15 + 1;
            let mut m = m;
            while m & 0x400 == 0 {
                m <<= 1;
                e -= 1;
            }
            sign | (e << 23) | ((m & 0x3ff) << 13)
        }
        (31, m) => sign | 0x7f80_0000 | (m << 13),
        (e, m) => sign | ((e + 127 - 15) << 23) | (m << 13),
    };
    f32::from_bits(bits)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn half_conversion() {
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7e00).is_nan());
    }

    fn vm_run(pickle: &[u8]) -> std::result::Result<Val, String> {
        Vm { b: pickle, pos: 0, stack: Vec::new(), memo: HashMap::new(), nodes: 0 }.run()
    }

    /// A pickle that appends a copy of its own memo to itself, doubling at each step (a few hundred
    /// bytes for 2⁶⁰ values), stops at the VM's node limit with a short error instead of exhausting
    /// memory. The node limit bounds the work too; how long that takes is not asserted here.
    #[test]
    fn memo_bomb_stops_at_the_limit_with_a_short_error() {
        let mut p = vec![0x80, 2, b']', b'q', 0];
        for _ in 0..60 {
            p.extend_from_slice(&[b'h', 0, b'a', b'q', 0]);
        }
        p.push(b'.');
        let e = vm_run(&p).err().unwrap_or_default();
        assert!(e.contains("more than"), "{e}");
        assert!(e.len() < 200, "a short error: {} bytes", e.len());
        // a deep stack and an overfull memo are refused too
        let mut deep = vec![0x80, 2];
        deep.extend(std::iter::repeat_n(b'N', MAX_STACK + 2));
        assert!(vm_run(&deep).is_err_and(|e| e.contains("stack deeper")));
        let mut memo = vec![0x80, 2, b'N'];
        for k in 0..=MAX_MEMO as u32 {
            memo.push(b'r');
            memo.extend_from_slice(&k.to_le_bytes());
        }
        assert!(vm_run(&memo).is_err_and(|e| e.contains("memo holds")));
        // an ordinary nested value still reads
        let ok = [0x80, 2, b'}', b'q', 0, b'X', 1, 0, 0, 0, b'a', b'K', 7, b's', b'.'];
        assert!(vm_run(&ok).is_ok_and(|v| matches!(v, Val::Dict(d) if d.len() == 1)));
    }
}
