//! Generator of Rust code from LCM type definitions (`.lcm` files).
//!
//! Upstream lcm-gen has no Rust backend, so the testbench carries this small one. It parses
//! the LCM type language ([`parse`]), checks a package as a whole ([`Package::new`]), computes
//! fingerprints exactly like lcm-gen ([`hash`]) and emits Rust that uses the runtime in
//! `lcmtypes::rt` ([`rust`]).
//!
//! Supported: `package`, `struct`, `const` (integer and float types), every primitive type
//! (`int8_t`..`int64_t`, `byte`, `float`, `double`, `string`, `boolean`), fixed and variable
//! dimensions (several arrays may share one length member), multi-dimensional arrays, members
//! whose type is another struct of the same package (also recursive via variable arrays),
//! `//` and `/* */` comments (kept as doc comments). Not supported, with a clear error: enums,
//! types from other packages, const names as array sizes.

pub mod hash;
pub mod parse;
pub mod rust;

use parse::{Dim, LcmFile, PRIMITIVES, Struct};
use std::collections::HashMap;
use std::fmt;
use std::path::{Path, PathBuf};

/// A generation error, located in a `.lcm` file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Error {
    pub path: PathBuf,
    /// 1-based; 0 when the error concerns the whole file.
    pub line: usize,
    pub col: usize,
    pub message: String,
}

impl Error {
    pub(crate) fn at(path: &Path, line: usize, col: usize, message: impl Into<String>) -> Self {
        Error {
            path: path.to_path_buf(),
            line,
            col,
            message: message.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.line == 0 {
            write!(f, "{}: {}", self.path.display(), self.message)
        } else {
            write!(
                f,
                "{}:{}:{}: {}",
                self.path.display(),
                self.line,
                self.col,
                self.message
            )
        }
    }
}

impl std::error::Error for Error {}

/// Options for the Rust backend.
#[derive(Debug, Clone)]
pub struct Options {
    /// Path of the crate that provides `Message`, `EncodeError`, `DecodeError` and `rt`.
    pub runtime: String,
}

impl Default for Options {
    fn default() -> Self {
        Options {
            runtime: "::lcmtypes".into(),
        }
    }
}

/// All structs of one package, checked: every member type resolves, Rust names do not clash,
/// and no type contains itself except through a variable-length array.
#[derive(Debug, Clone)]
pub struct Package {
    pub name: String,
    pub files: Vec<LcmFile>,
}

/// A resolved struct with the numbers the backend needs.
#[derive(Debug, Clone)]
pub struct TypeInfo<'a> {
    pub file: &'a LcmFile,
    pub def: &'a Struct,
    pub rust_name: String,
    pub base_hash: u64,
    pub fingerprint: u64,
    /// Smallest encoded size of the body (no fingerprint), with every variable array empty.
    pub min_len: usize,
    /// The type can contain itself (through variable arrays), so decoding it must bound
    /// the nesting depth.
    pub recursive: bool,
}

impl Package {
    /// Checks parsed files that together form one package.
    pub fn new(files: Vec<LcmFile>) -> Result<Package, Error> {
        let Some(first) = files.first() else {
            return Err(Error::at(Path::new("<input>"), 0, 0, "no .lcm files given"));
        };
        let name = first.package.clone();
        let mut owner: HashMap<&str, (&LcmFile, &Struct)> = HashMap::new();
        let mut rust_names: HashMap<String, &str> = HashMap::new();
        for f in &files {
            if f.package != name {
                return Err(Error::at(
                    &f.path,
                    0,
                    0,
                    format!(
                        "package `{}` differs from `{name}` of {}",
                        f.package,
                        first.path.display()
                    ),
                ));
            }
            for s in &f.structs {
                if let Some((prev, _)) = owner.get(s.name.as_str()) {
                    let msg = format!(
                        "struct `{}` already defined in {}",
                        s.name,
                        prev.path.display()
                    );
                    return Err(Error::at(&f.path, s.line, 1, msg));
                }
                let rn = rust::camel(&s.name);
                if rust::RESERVED_TYPES.contains(&rn.as_str()) {
                    let msg = format!(
                        "struct `{}` would become Rust type `{rn}`, a name the generated code needs; rename it",
                        s.name
                    );
                    return Err(Error::at(&f.path, s.line, 1, msg));
                }
                if let Some(other) = rust_names.get(&rn) {
                    let msg = format!(
                        "struct `{}` and `{other}` both become Rust type `{rn}`",
                        s.name
                    );
                    return Err(Error::at(&f.path, s.line, 1, msg));
                }
                rust_names.insert(rn, &s.name);
                owner.insert(&s.name, (f, s));
            }
        }
        for f in &files {
            for s in &f.structs {
                for m in &s.members {
                    if !PRIMITIVES.contains(&m.ty.as_str()) && !owner.contains_key(m.ty.as_str()) {
                        let msg = format!(
                            "unknown type `{}` (not a primitive or a struct of package `{name}`)",
                            m.ty
                        );
                        return Err(Error::at(&f.path, m.ty_line, m.ty_col, msg));
                    }
                    rust::check_member_name(&f.path, m)?;
                }
                for c in &s.consts {
                    // Inherent consts with these names would shadow `Message`'s in `T::NAME`.
                    if ["FINGERPRINT_BASE", "FINGERPRINT", "NAME", "MIN_LEN"]
                        .contains(&c.name.as_str())
                    {
                        let msg = format!("const name `{}` is reserved by the generator", c.name);
                        return Err(Error::at(&f.path, c.line, 1, msg));
                    }
                }
            }
        }
        let pkg = Package { name, files };
        // Infinite-size check (and min_len) over every struct.
        let structs = pkg.struct_map();
        for f in &pkg.files {
            for s in &f.structs {
                min_len(s, &structs, &mut Vec::new()).map_err(|cycle| {
                    let msg = format!(
                        "struct `{}` contains itself ({}) without a variable-length array: infinite size",
                        s.name,
                        cycle.join(" -> ")
                    );
                    Error::at(&f.path, s.line, 1, msg)
                })?;
            }
        }
        Ok(pkg)
    }

    fn struct_map(&self) -> HashMap<&str, &Struct> {
        self.files
            .iter()
            .flat_map(|f| f.structs.iter())
            .map(|s| (s.name.as_str(), s))
            .collect()
    }

    /// Every struct with its fingerprint and sizes, in file order.
    pub fn types(&self) -> Vec<TypeInfo<'_>> {
        let map = self.struct_map();
        let mut out = Vec::new();
        for f in &self.files {
            for s in &f.structs {
                out.push(TypeInfo {
                    file: f,
                    def: s,
                    rust_name: rust::camel(&s.name),
                    base_hash: hash::base_hash(s),
                    fingerprint: hash::fingerprint(&s.name, &map),
                    // Checked in `new`.
                    min_len: min_len(s, &map, &mut Vec::new()).unwrap_or(0),
                    recursive: reaches(&s.name, &s.name, &map, &mut Vec::new()),
                });
            }
        }
        out
    }
}

/// Encoded size of one primitive value (strings: the empty string).
pub(crate) fn primitive_len(ty: &str) -> usize {
    match ty {
        "int8_t" | "byte" | "boolean" => 1,
        "int16_t" => 2,
        "int32_t" | "float" => 4,
        "int64_t" | "double" => 8,
        "string" => 5,
        _ => 0,
    }
}

fn min_len<'a>(
    s: &'a Struct,
    map: &HashMap<&str, &'a Struct>,
    path: &mut Vec<&'a str>,
) -> Result<usize, Vec<String>> {
    if path.contains(&s.name.as_str()) {
        let mut cycle: Vec<String> = path.iter().map(|x| x.to_string()).collect();
        cycle.push(s.name.clone());
        return Err(cycle);
    }
    path.push(&s.name);
    let mut total = 0usize;
    for m in &s.members {
        if m.dims.iter().any(|d| matches!(d, Dim::Var(_))) {
            continue;
        }
        let count: usize = m
            .dims
            .iter()
            .map(|d| {
                if let Dim::Fixed { len, .. } = d {
                    *len
                } else {
                    0
                }
            })
            .product();
        let one = match map.get(m.ty.as_str()) {
            Some(inner) => min_len(inner, map, path)?,
            None => primitive_len(&m.ty),
        };
        total = total.saturating_add(count.saturating_mul(one));
    }
    path.pop();
    Ok(total)
}

/// Whether `from`'s members lead to `target`.
fn reaches<'a>(
    from: &'a str,
    target: &str,
    map: &HashMap<&str, &'a Struct>,
    seen: &mut Vec<&'a str>,
) -> bool {
    let Some(s) = map.get(from) else { return false };
    for m in &s.members {
        if m.ty == target {
            return true;
        }
        if !seen.contains(&m.ty.as_str()) {
            seen.push(&m.ty);
            if reaches(&m.ty, target, map, seen) {
                return true;
            }
        }
    }
    false
}

/// Reads and parses `.lcm` files; directories are expanded to their `*.lcm` files, sorted.
pub fn load(inputs: &[PathBuf]) -> Result<Package, Error> {
    let mut paths = Vec::new();
    for input in inputs {
        if input.is_dir() {
            let rd = std::fs::read_dir(input)
                .map_err(|e| Error::at(input, 0, 0, format!("cannot read directory: {e}")))?;
            let mut found: Vec<PathBuf> = rd
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| p.extension().is_some_and(|x| x == "lcm"))
                .collect();
            found.sort();
            if found.is_empty() {
                return Err(Error::at(input, 0, 0, "directory holds no .lcm files"));
            }
            paths.extend(found);
        } else {
            paths.push(input.clone());
        }
    }
    let mut files = Vec::new();
    for p in &paths {
        let src = std::fs::read_to_string(p)
            .map_err(|e| Error::at(p, 0, 0, format!("cannot read: {e}")))?;
        files.push(parse::parse(p, &src)?);
    }
    Package::new(files)
}

/// Parses, checks and generates in one step from in-memory sources `(path, text)`.
pub fn generate_sources(sources: &[(&str, &str)], opts: &Options) -> Result<String, Error> {
    let files = sources
        .iter()
        .map(|(p, s)| parse::parse(Path::new(p), s))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(rust::generate(&Package::new(files)?, opts))
}
