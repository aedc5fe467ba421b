//! Tokenizer and parser for the LCM type language, following lcm-gen 1.3's grammar:
//! `package`, `struct`, `const`, members with fixed (`[3]`) and variable (`[n]`) dimensions,
//! `//` and `/* */` comments. Enums (deprecated upstream) are rejected.

use crate::Error;
use std::path::{Path, PathBuf};

/// The primitive types of LCM, by their `.lcm` spelling.
pub const PRIMITIVES: &[&str] = &[
    "int8_t", "int16_t", "int32_t", "int64_t", "byte", "float", "double", "string", "boolean",
];
const DIMENSION_TYPES: &[&str] = &["int8_t", "int16_t", "int32_t", "int64_t"];
const CONST_TYPES: &[&str] = &["int8_t", "int16_t", "int32_t", "int64_t", "float", "double"];

/// One parsed `.lcm` file.
#[derive(Debug, Clone, PartialEq)]
pub struct LcmFile {
    pub path: PathBuf,
    /// Package name (`""` when the file has no `package` line).
    pub package: String,
    pub structs: Vec<Struct>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Struct {
    pub name: String,
    pub line: usize,
    pub doc: Vec<String>,
    pub consts: Vec<Const>,
    pub members: Vec<Member>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Const {
    pub name: String,
    /// One of the `CONST_TYPES`.
    pub ty: String,
    pub value: ConstValue,
    pub line: usize,
    pub doc: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConstValue {
    Int(i64),
    Float(f64),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Member {
    pub name: String,
    /// Primitive name, or the short name of a struct of the same package.
    pub ty: String,
    pub dims: Vec<Dim>,
    /// Position of the member name.
    pub line: usize,
    pub col: usize,
    /// Position of the type name.
    pub ty_line: usize,
    pub ty_col: usize,
    pub doc: Vec<String>,
}

/// An array dimension. The string is what lcm-gen hashes: the literal as written, or the
/// name of the length member.
#[derive(Debug, Clone, PartialEq)]
pub enum Dim {
    Fixed { literal: String, len: usize },
    Var(String),
}

#[derive(Debug, Clone, PartialEq)]
enum Tok {
    Word(String),
    Punct(char),
    Comment(String),
}

#[derive(Debug, Clone)]
struct Token {
    tok: Tok,
    line: usize,
    col: usize,
}

const PUNCT: &[char] = &['{', '}', '[', ']', ';', ',', '=', '(', ')', '"', '\'', ':'];

fn tokenize(path: &Path, src: &str) -> Result<Vec<Token>, Error> {
    let chars: Vec<char> = src.chars().collect();
    let mut out = Vec::new();
    let (mut i, mut line, mut col) = (0usize, 1usize, 1usize);
    let bump = |i: &mut usize, line: &mut usize, col: &mut usize, c: char| {
        *i += 1;
        if c == '\n' {
            *line += 1;
            *col = 1;
        } else {
            *col += 1;
        }
    };
    while i < chars.len() {
        let c = chars[i];
        let (tl, tc) = (line, col);
        if c.is_whitespace() {
            bump(&mut i, &mut line, &mut col, c);
        } else if c == '/' && chars.get(i + 1) == Some(&'/') {
            let mut text = String::new();
            while i < chars.len() && chars[i] != '\n' {
                let ch = chars[i];
                text.push(ch);
                bump(&mut i, &mut line, &mut col, ch);
            }
            let text = text.trim_start_matches('/').trim().to_string();
            out.push(Token {
                tok: Tok::Comment(text),
                line: tl,
                col: tc,
            });
        } else if c == '/' && chars.get(i + 1) == Some(&'*') {
            let mut text = String::new();
            bump(&mut i, &mut line, &mut col, '/');
            bump(&mut i, &mut line, &mut col, '*');
            loop {
                if i >= chars.len() {
                    return Err(Error::at(path, tl, tc, "unterminated /* comment"));
                }
                if chars[i] == '*' && chars.get(i + 1) == Some(&'/') {
                    bump(&mut i, &mut line, &mut col, '*');
                    bump(&mut i, &mut line, &mut col, '/');
                    break;
                }
                let ch = chars[i];
                text.push(ch);
                bump(&mut i, &mut line, &mut col, ch);
            }
            // One doc line per comment line, without the leading `*` decoration.
            let body: Vec<&str> = text
                .lines()
                .map(|l| l.trim().trim_start_matches('*').trim())
                .collect();
            let joined = body.join("\n");
            out.push(Token {
                tok: Tok::Comment(joined.trim().to_string()),
                line: tl,
                col: tc,
            });
        } else if PUNCT.contains(&c) {
            bump(&mut i, &mut line, &mut col, c);
            out.push(Token {
                tok: Tok::Punct(c),
                line: tl,
                col: tc,
            });
        } else if c.is_ascii() && !c.is_ascii_control() {
            let mut word = String::new();
            while i < chars.len() {
                let d = chars[i];
                let comment_start = d == '/' && matches!(chars.get(i + 1), Some('/' | '*'));
                if d.is_whitespace() || PUNCT.contains(&d) || comment_start || !d.is_ascii() {
                    break;
                }
                word.push(d);
                bump(&mut i, &mut line, &mut col, d);
            }
            out.push(Token {
                tok: Tok::Word(word),
                line: tl,
                col: tc,
            });
        } else {
            return Err(Error::at(
                path,
                tl,
                tc,
                format!("unexpected character {c:?}"),
            ));
        }
    }
    Ok(out)
}

struct Parser<'a> {
    path: &'a Path,
    toks: Vec<Token>,
    pos: usize,
    /// Comments seen since the last item; they document the next item.
    pending_doc: Vec<String>,
    /// Line of the last completed item, so that a comment on the same line documents it.
    last_item_line: usize,
    eof_line: usize,
}

/// Where the trailing comment of the most recent item goes.
enum DocTarget {
    Const,
    Member,
}

impl<'a> Parser<'a> {
    fn err(&self, line: usize, col: usize, msg: impl Into<String>) -> Error {
        Error::at(self.path, line, col, msg)
    }

    /// Next non-comment token; comments are collected as docs.
    fn next(&mut self, what: &str) -> Result<Token, Error> {
        loop {
            let Some(t) = self.toks.get(self.pos).cloned() else {
                return Err(self.err(self.eof_line, 1, format!("end of file, expected {what}")));
            };
            self.pos += 1;
            match t.tok {
                Tok::Comment(c) => self.pending_doc.push(c),
                _ => return Ok(t),
            }
        }
    }

    /// Peeks at the next non-comment token without consuming comments' effect.
    fn peek_is(&self, p: char) -> bool {
        self.toks[self.pos..]
            .iter()
            .find(|t| !matches!(t.tok, Tok::Comment(_)))
            .is_some_and(|t| t.tok == Tok::Punct(p))
    }

    fn at_eof(&self) -> bool {
        self.toks[self.pos..]
            .iter()
            .all(|t| matches!(t.tok, Tok::Comment(_)))
    }

    fn expect_punct(&mut self, p: char) -> Result<Token, Error> {
        let t = self.next(&format!("`{p}`"))?;
        if t.tok == Tok::Punct(p) {
            Ok(t)
        } else {
            Err(self.err(
                t.line,
                t.col,
                format!("expected `{p}`, found {}", show(&t.tok)),
            ))
        }
    }

    fn word(&mut self, what: &str) -> Result<(String, usize, usize), Error> {
        let t = self.next(what)?;
        match t.tok {
            Tok::Word(w) => Ok((w, t.line, t.col)),
            other => Err(self.err(
                t.line,
                t.col,
                format!("expected {what}, found {}", show(&other)),
            )),
        }
    }

    fn ident(&mut self, what: &str) -> Result<(String, usize, usize), Error> {
        let (w, l, c) = self.word(what)?;
        if !is_ident(&w) {
            return Err(self.err(
                l,
                c,
                format!("invalid {what} `{w}`: must match [A-Za-z_][A-Za-z0-9_]*"),
            ));
        }
        Ok((w, l, c))
    }

    fn take_doc(&mut self) -> Vec<String> {
        std::mem::take(&mut self.pending_doc)
    }

    /// Attaches comments that sit on the line of the item just finished to that item.
    fn trailing_comments(&mut self) -> Vec<String> {
        let mut out = Vec::new();
        while let Some(Token {
            tok: Tok::Comment(c),
            line,
            ..
        }) = self.toks.get(self.pos)
        {
            if *line != self.last_item_line {
                break;
            }
            out.push(c.clone());
            self.pos += 1;
        }
        out
    }
}

fn show(t: &Tok) -> String {
    match t {
        Tok::Word(w) => format!("`{w}`"),
        Tok::Punct(p) => format!("`{p}`"),
        Tok::Comment(_) => "a comment".into(),
    }
}

pub(crate) fn is_ident(s: &str) -> bool {
    let mut c = s.chars();
    c.next()
        .is_some_and(|f| f.is_ascii_alphabetic() || f == '_')
        && c.all(|x| x.is_ascii_alphanumeric() || x == '_')
}

/// Parses an integer the way C's `strtoll(s, _, 0)` does: optional sign, `0x` hex, leading-`0`
/// octal, else decimal; the whole string must be consumed.
pub(crate) fn parse_c_int(s: &str) -> Option<i64> {
    let (neg, body) = match s.as_bytes().first()? {
        b'-' => (true, &s[1..]),
        b'+' => (false, &s[1..]),
        _ => (false, s),
    };
    let (radix, digits) =
        if let Some(h) = body.strip_prefix("0x").or_else(|| body.strip_prefix("0X")) {
            (16, h)
        } else if body.len() > 1 && body.starts_with('0') {
            (8, &body[1..])
        } else {
            (10, body)
        };
    if digits.is_empty() || !digits.chars().all(|c| c.is_digit(radix)) {
        return None;
    }
    let mag = i128::from_str_radix(digits, radix).ok()?;
    let v = if neg { -mag } else { mag };
    i64::try_from(v).ok()
}

/// Parses one `.lcm` source. `path` is used in error messages only.
pub fn parse(path: &Path, src: &str) -> Result<LcmFile, Error> {
    let toks = tokenize(path, src)?;
    let eof_line = src.lines().count().max(1);
    let mut p = Parser {
        path,
        toks,
        pos: 0,
        pending_doc: Vec::new(),
        last_item_line: 0,
        eof_line,
    };
    let mut file = LcmFile {
        path: path.to_path_buf(),
        package: String::new(),
        structs: Vec::new(),
    };
    let mut seen_package = false;
    while !p.at_eof() {
        let (kw, line, col) = p.word("`package` or `struct`")?;
        match kw.as_str() {
            "package" => {
                if seen_package {
                    return Err(p.err(line, col, "second `package` declaration"));
                }
                if !file.structs.is_empty() {
                    return Err(p.err(line, col, "`package` must come before the first struct"));
                }
                let (name, l, c) = p.word("package name")?;
                if !name.split('.').all(is_ident) {
                    return Err(p.err(l, c, format!("invalid package name `{name}`")));
                }
                p.expect_punct(';')?;
                p.take_doc();
                file.package = name;
                seen_package = true;
            }
            "struct" => {
                let s = parse_struct(&mut p, line)?;
                if file.structs.iter().any(|o| o.name == s.name) {
                    return Err(p.err(s.line, 1, format!("struct `{}` defined twice", s.name)));
                }
                file.structs.push(s);
            }
            "enum" => {
                return Err(p.err(
                    line,
                    col,
                    "`enum` is not supported (deprecated in LCM); use `const` members",
                ));
            }
            other => {
                return Err(p.err(
                    line,
                    col,
                    format!("expected `package` or `struct`, found `{other}`"),
                ));
            }
        }
    }
    Ok(file)
}

fn parse_struct(p: &mut Parser<'_>, line: usize) -> Result<Struct, Error> {
    let doc = p.take_doc();
    let (name, l, c) = p.word("struct name")?;
    if !is_ident(&name) {
        let msg = if name.contains('.') {
            format!("struct name `{name}` must not contain a package; use a `package` line")
        } else {
            format!("invalid struct name `{name}`")
        };
        return Err(p.err(l, c, msg));
    }
    p.expect_punct('{')?;
    p.take_doc();
    let mut s = Struct {
        name,
        line,
        doc,
        consts: Vec::new(),
        members: Vec::new(),
    };
    loop {
        if p.peek_is('}') {
            p.next("`}`")?;
            p.take_doc();
            return Ok(s);
        }
        let doc = p.take_doc();
        let (w, l, c) = p.word("member type, `const` or `}`")?;
        let doc = [doc, p.take_doc()].concat();
        let target = match w.as_str() {
            "const" => {
                parse_const(p, &mut s, doc)?;
                DocTarget::Const
            }
            "struct" | "enum" => {
                return Err(p.err(l, c, format!("nested `{w}` declarations are not supported")));
            }
            _ => {
                parse_members(p, &mut s, w, l, c, doc)?;
                DocTarget::Member
            }
        };
        let trailing = p.trailing_comments();
        match target {
            DocTarget::Const => s.consts.last_mut().map(|x| x.doc.extend(trailing)),
            DocTarget::Member => s.members.last_mut().map(|x| x.doc.extend(trailing)),
        };
    }
}

fn check_new_name(p: &Parser<'_>, s: &Struct, name: &str, l: usize, c: usize) -> Result<(), Error> {
    if s.members.iter().any(|m| m.name == name) || s.consts.iter().any(|k| k.name == name) {
        return Err(p.err(
            l,
            c,
            format!("duplicate member name `{name}` in struct `{}`", s.name),
        ));
    }
    Ok(())
}

fn parse_const(p: &mut Parser<'_>, s: &mut Struct, mut doc: Vec<String>) -> Result<(), Error> {
    let (ty, l, c) = p.word("const type")?;
    if !CONST_TYPES.contains(&ty.as_str()) {
        return Err(p.err(
            l,
            c,
            format!(
                "invalid type `{ty}` for const (allowed: {})",
                CONST_TYPES.join(", ")
            ),
        ));
    }
    loop {
        doc.extend(p.take_doc());
        let (name, l, c) = p.ident("const name")?;
        check_new_name(p, s, &name, l, c)?;
        p.expect_punct('=')?;
        let (lit, vl, vc) = p.word("constant value")?;
        let value = const_value(&ty, &lit).map_err(|m| p.err(vl, vc, m))?;
        s.consts.push(Const {
            name,
            ty: ty.clone(),
            value,
            line: l,
            doc: std::mem::take(&mut doc),
        });
        let t = p.next("`,` or `;`")?;
        p.last_item_line = t.line;
        match t.tok {
            Tok::Punct(',') => continue,
            Tok::Punct(';') => return Ok(()),
            other => {
                return Err(p.err(
                    t.line,
                    t.col,
                    format!("expected `,` or `;`, found {}", show(&other)),
                ));
            }
        }
    }
}

fn const_value(ty: &str, lit: &str) -> Result<ConstValue, String> {
    let range = match ty {
        "int8_t" => Some((i64::from(i8::MIN), i64::from(i8::MAX))),
        "int16_t" => Some((i64::from(i16::MIN), i64::from(i16::MAX))),
        "int32_t" => Some((i64::from(i32::MIN), i64::from(i32::MAX))),
        "int64_t" => Some((i64::MIN, i64::MAX)),
        _ => None,
    };
    if let Some((lo, hi)) = range {
        let v =
            parse_c_int(lit).ok_or_else(|| format!("expected an integer value, found `{lit}`"))?;
        if v < lo || v > hi {
            return Err(format!("value {v} out of range for {ty}"));
        }
        return Ok(ConstValue::Int(v));
    }
    let v: f64 = lit
        .parse()
        .map_err(|_| format!("expected a floating point value, found `{lit}`"))?;
    if !v.is_finite() || (ty == "float" && v.abs() > f64::from(f32::MAX)) {
        return Err(format!("value `{lit}` out of range for {ty}"));
    }
    Ok(ConstValue::Float(v))
}

fn parse_members(
    p: &mut Parser<'_>,
    s: &mut Struct,
    ty: String,
    tl: usize,
    tc: usize,
    mut doc: Vec<String>,
) -> Result<(), Error> {
    if ty.contains('.') {
        return Err(p.err(
            tl,
            tc,
            format!("type `{ty}` names another package; only types of this package are supported"),
        ));
    }
    if !is_ident(&ty) {
        return Err(p.err(tl, tc, format!("invalid type name `{ty}`")));
    }
    if ty == "int" {
        return Err(p.err(
            tl,
            tc,
            "unknown type `int`; use int8_t, int16_t, int32_t or int64_t",
        ));
    }
    loop {
        doc.extend(p.take_doc());
        let (name, l, c) = p.ident("member name")?;
        check_new_name(p, s, &name, l, c)?;
        let mut dims = Vec::new();
        let mut t = p.next("`[`, `,` or `;`")?;
        while t.tok == Tok::Punct('[') {
            let d = p.next("array size")?;
            let Tok::Word(w) = d.tok else {
                return Err(p.err(
                    d.line,
                    d.col,
                    "array size must be a positive integer or an earlier integer member",
                ));
            };
            if w.starts_with(|ch: char| ch.is_ascii_digit()) {
                match parse_c_int(&w) {
                    Some(n) if n > 0 => dims.push(Dim::Fixed {
                        literal: w,
                        len: n as usize,
                    }),
                    _ => {
                        return Err(p.err(
                            d.line,
                            d.col,
                            format!("array size `{w}` must be an integer > 0"),
                        ));
                    }
                }
            } else if !is_ident(&w) {
                let msg = format!(
                    "array size `{w}` must be a positive integer or an earlier integer member"
                );
                return Err(p.err(d.line, d.col, msg));
            } else {
                let Some(len_member) = s.members.iter().find(|m| m.name == w) else {
                    let why = if s.consts.iter().any(|k| k.name == w) {
                        "a const cannot size an array in lcm-gen 1.3; write the number"
                    } else {
                        "length members must be declared before the array"
                    };
                    return Err(p.err(d.line, d.col, format!("unknown array size `{w}`: {why}")));
                };
                if !len_member.dims.is_empty() || !DIMENSION_TYPES.contains(&len_member.ty.as_str())
                {
                    return Err(p.err(d.line, d.col, format!("array size `{w}` must be a scalar of type int8_t, int16_t, int32_t or int64_t")));
                }
                dims.push(Dim::Var(w));
            }
            p.expect_punct(']')?;
            t = p.next("`[`, `,` or `;`")?;
        }
        s.members.push(Member {
            name,
            ty: ty.clone(),
            dims,
            line: l,
            col: c,
            ty_line: tl,
            ty_col: tc,
            doc: std::mem::take(&mut doc),
        });
        p.last_item_line = t.line;
        match t.tok {
            Tok::Punct(',') => continue,
            Tok::Punct(';') => return Ok(()),
            other => {
                return Err(p.err(
                    t.line,
                    t.col,
                    format!("expected `[`, `,` or `;`, found {}", show(&other)),
                ));
            }
        }
    }
}
