//! A small parser for the two ways a config is written: the Python constructor string of a
//! `.pth` (`AsymmetricCroCo3DStereo(img_size=(512, 512), depth_mode=('exp', -inf, inf), ...)`)
//! and a hub `config.json` with bare `Infinity`. One grammar accepts both: literals (str,
//! int, float, `inf`/`Infinity`/`nan`, bools, None/null), tuples, lists, dicts and calls with
//! keyword arguments. Nothing is evaluated; names other than the constants stay names.

/// Deepest nesting of brackets accepted (configs nest three levels).
const MAX_DEPTH: usize = 64;

#[derive(Clone, Debug, PartialEq)]
pub(crate) enum Literal {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    /// A tuple or a list.
    Seq(Vec<Literal>),
    Dict(Vec<(Literal, Literal)>),
    /// A bare name we do not resolve (`L21` in a loss string).
    Name(String),
    Call {
        func: String,
        args: Vec<Literal>,
        kwargs: Vec<(String, Literal)>,
    },
}

impl Literal {
    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Literal::Int(v) => Some(*v as f64),
            Literal::Float(v) => Some(*v),
            // `float('inf')` is how a hand-written ctor may spell it
            Literal::Call { func, args, kwargs } if func == "float" && kwargs.is_empty() => match args.as_slice() {
                [Literal::Str(s)] => parse_float_text(s),
                [v] => v.as_f64(),
                _ => None,
            },
            _ => None,
        }
    }

    /// Python-like rendering for error messages.
    pub fn show(&self) -> String {
        match self {
            Literal::None => "None".into(),
            Literal::Bool(b) => if *b { "True" } else { "False" }.into(),
            Literal::Int(v) => v.to_string(),
            Literal::Float(v) => v.to_string(),
            Literal::Str(s) => format!("{s:?}"),
            Literal::Seq(items) => {
                format!("({})", items.iter().map(Literal::show).collect::<Vec<_>>().join(", "))
            }
            Literal::Dict(_) => "{...}".into(),
            Literal::Name(n) => n.clone(),
            Literal::Call { func, .. } => format!("{func}(...)"),
        }
    }
}

fn parse_float_text(s: &str) -> Option<f64> {
    match s.trim().to_ascii_lowercase().as_str() {
        "inf" | "+inf" | "infinity" => Some(f64::INFINITY),
        "-inf" | "-infinity" => Some(f64::NEG_INFINITY),
        "nan" => Some(f64::NAN),
        t => t.parse().ok(),
    }
}

/// Parse one whole expression; errors say where (character offset) and what was expected.
pub(crate) fn parse(src: &str) -> Result<Literal, String> {
    let mut p = Parser { s: src.as_bytes(), pos: 0 };
    let value = p.expr(0)?;
    p.ws();
    if p.pos != p.s.len() {
        return Err(p.err("unexpected text after the expression"));
    }
    Ok(value)
}

struct Parser<'a> {
    s: &'a [u8],
    pos: usize,
}

impl Parser<'_> {
    fn err(&self, what: &str) -> String {
        let ctx: String = String::from_utf8_lossy(&self.s[self.pos.min(self.s.len())..]).chars().take(24).collect();
        if ctx.is_empty() {
            format!("{what} at the end")
        } else {
            format!("{what} at character {} (`{ctx}`)", self.pos)
        }
    }

    fn ws(&mut self) {
        while self.pos < self.s.len() && self.s[self.pos].is_ascii_whitespace() {
            self.pos += 1;
        }
    }

    fn peek(&mut self) -> Option<u8> {
        self.ws();
        self.s.get(self.pos).copied()
    }

    fn eat(&mut self, c: u8) -> bool {
        if self.peek() == Some(c) {
            self.pos += 1;
            true
        } else {
            false
        }
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        if self.eat(c) { Ok(()) } else { Err(self.err(&format!("expected `{}`", c as char))) }
    }

    fn comma_or(&mut self, close: u8) -> Result<(), String> {
        if self.eat(b',') { Ok(()) } else { Err(self.err(&format!("expected `,` or `{}`", close as char))) }
    }

    fn expr(&mut self, depth: usize) -> Result<Literal, String> {
        if depth > MAX_DEPTH {
            return Err(self.err(&format!("nesting deeper than {MAX_DEPTH}")));
        }
        match self.peek() {
            None => Err(self.err("expected a value")),
            Some(b'-' | b'+') => {
                let neg = self.s[self.pos] == b'-';
                self.pos += 1;
                match self.expr(depth + 1)? {
                    Literal::Int(v) if neg => {
                        v.checked_neg().map(Literal::Int).ok_or_else(|| self.err("integer overflow"))
                    }
                    Literal::Float(v) if neg => Ok(Literal::Float(-v)),
                    v @ (Literal::Int(_) | Literal::Float(_)) => Ok(v),
                    _ => Err(self.err("a sign before something that is not a number")),
                }
            }
            Some(b'(') => {
                self.pos += 1;
                let (items, trailing_comma) = self.items(b')', depth)?;
                // `(x)` is a parenthesised value, `(x,)` a 1-tuple
                if items.len() == 1 && !trailing_comma {
                    Ok(items.into_iter().next().unwrap_or(Literal::None))
                } else {
                    Ok(Literal::Seq(items))
                }
            }
            Some(b'[') => {
                self.pos += 1;
                Ok(Literal::Seq(self.items(b']', depth)?.0))
            }
            Some(b'{') => {
                self.pos += 1;
                self.dict(depth)
            }
            Some(b'\'' | b'"') => {
                let mut text = self.string()?;
                // adjacent literals concatenate, as in Python
                while matches!(self.peek(), Some(b'\'' | b'"')) {
                    text.push_str(&self.string()?);
                }
                Ok(Literal::Str(text))
            }
            Some(c) if c.is_ascii_digit() || c == b'.' => self.number(),
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => {
                let name = self.name();
                if self.peek() == Some(b'(') {
                    self.pos += 1;
                    return self.call(name, depth);
                }
                Ok(match name.as_str() {
                    "True" | "true" => Literal::Bool(true),
                    "False" | "false" => Literal::Bool(false),
                    "None" | "null" => Literal::None,
                    "inf" | "Infinity" => Literal::Float(f64::INFINITY),
                    "nan" | "NaN" => Literal::Float(f64::NAN),
                    _ => Literal::Name(name),
                })
            }
            Some(_) => Err(self.err("unexpected character")),
        }
    }

    /// Comma-separated values up to `close`; also says whether a trailing comma was present.
    fn items(&mut self, close: u8, depth: usize) -> Result<(Vec<Literal>, bool), String> {
        let mut items = Vec::new();
        loop {
            if self.eat(close) {
                return Ok((items, true));
            }
            items.push(self.expr(depth + 1)?);
            if self.eat(close) {
                return Ok((items, false));
            }
            self.comma_or(close)?;
        }
    }

    fn dict(&mut self, depth: usize) -> Result<Literal, String> {
        let mut items = Vec::new();
        loop {
            if self.eat(b'}') {
                return Ok(Literal::Dict(items));
            }
            let key = self.expr(depth + 1)?;
            self.expect(b':')?;
            items.push((key, self.expr(depth + 1)?));
            if self.eat(b'}') {
                return Ok(Literal::Dict(items));
            }
            self.comma_or(b'}')?;
        }
    }

    fn call(&mut self, func: String, depth: usize) -> Result<Literal, String> {
        let mut args = Vec::new();
        let mut kwargs: Vec<(String, Literal)> = Vec::new();
        let mut seen = std::collections::HashSet::new();
        loop {
            if self.eat(b')') {
                return Ok(Literal::Call { func, args, kwargs });
            }
            let start = self.pos;
            let keyword = match self.peek() {
                Some(c) if c.is_ascii_alphabetic() || c == b'_' => {
                    let name = self.name();
                    // `name=` but not `name==`
                    if self.peek() == Some(b'=') && self.s.get(self.pos + 1) != Some(&b'=') {
                        self.pos += 1;
                        Some(name)
                    } else {
                        self.pos = start;
                        None
                    }
                }
                _ => None,
            };
            let value = self.expr(depth + 1)?;
            match keyword {
                Some(k) => {
                    if !seen.insert(k.clone()) {
                        return Err(format!("keyword argument `{k}` repeated in `{func}(...)`"));
                    }
                    kwargs.push((k, value));
                }
                None if !kwargs.is_empty() => {
                    return Err(self.err("positional argument after keyword arguments"));
                }
                None => args.push(value),
            }
            if self.eat(b')') {
                return Ok(Literal::Call { func, args, kwargs });
            }
            self.comma_or(b')')?;
        }
    }

    fn name(&mut self) -> String {
        let start = self.pos;
        while self.pos < self.s.len() && (self.s[self.pos].is_ascii_alphanumeric() || b"_.".contains(&self.s[self.pos]))
        {
            self.pos += 1;
        }
        String::from_utf8_lossy(&self.s[start..self.pos]).into_owned()
    }

    fn number(&mut self) -> Result<Literal, String> {
        let start = self.pos;
        let mut is_float = false;
        while let Some(&c) = self.s.get(self.pos) {
            match c {
                b'0'..=b'9' | b'_' => {}
                b'.' => is_float = true,
                b'e' | b'E' => {
                    is_float = true;
                    if matches!(self.s.get(self.pos + 1), Some(b'+' | b'-')) {
                        self.pos += 1;
                    }
                }
                _ => break,
            }
            self.pos += 1;
        }
        let text: String = String::from_utf8_lossy(&self.s[start..self.pos]).replace('_', "");
        if is_float {
            text.parse().map(Literal::Float).map_err(|_| self.err(&format!("bad number `{text}`")))
        } else {
            text.parse().map(Literal::Int).map_err(|_| self.err(&format!("bad or too large integer `{text}`")))
        }
    }

    fn string(&mut self) -> Result<String, String> {
        let quote = self.s[self.pos];
        self.pos += 1;
        let mut out: Vec<u8> = Vec::new();
        loop {
            let Some(&c) = self.s.get(self.pos) else {
                return Err(self.err("unterminated string"));
            };
            self.pos += 1;
            if c == quote {
                break;
            }
            if c != b'\\' {
                out.push(c);
                continue;
            }
            let Some(&e) = self.s.get(self.pos) else {
                return Err(self.err("unterminated string"));
            };
            self.pos += 1;
            let simple = match e {
                b'n' => Some(b'\n'),
                b't' => Some(b'\t'),
                b'r' => Some(b'\r'),
                b'0' => Some(0),
                b'b' => Some(8),
                b'f' => Some(12),
                b'\\' | b'\'' | b'"' | b'/' => Some(e),
                _ => None,
            };
            if let Some(b) = simple {
                out.push(b);
                continue;
            }
            let digits = match e {
                b'x' => 2,
                b'u' => 4,
                b'U' => 8,
                _ => return Err(self.err(&format!("unknown escape `\\{}`", e as char))),
            };
            let mut code = self.hex(digits)?;
            // a JSON surrogate pair \uD83D\uDE00
            if (0xD800..0xDC00).contains(&code) && self.s.get(self.pos..self.pos + 2) == Some(b"\\u") {
                self.pos += 2;
                let low = self.hex(4)?;
                code = 0x10000 + ((code - 0xD800) << 10) + (low.wrapping_sub(0xDC00) & 0x3FF);
            }
            let ch = char::from_u32(code).ok_or_else(|| self.err("invalid unicode escape"))?;
            out.extend_from_slice(ch.encode_utf8(&mut [0; 4]).as_bytes());
        }
        String::from_utf8(out).map_err(|_| self.err("string is not UTF-8"))
    }

    fn hex(&mut self, digits: usize) -> Result<u32, String> {
        let text = self.s.get(self.pos..self.pos + digits).ok_or_else(|| self.err("short escape"))?;
        let text = std::str::from_utf8(text).map_err(|_| self.err("bad escape"))?;
        let v = u32::from_str_radix(text, 16).map_err(|_| self.err("bad hex escape"))?;
        self.pos += digits;
        Ok(v)
    }
}
