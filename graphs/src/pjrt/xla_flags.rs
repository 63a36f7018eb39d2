//! `XLA_FLAGS` from the environment, checked before a plugin is loaded. XLA reads that variable
//! itself, inside the plugin, and ends the process with a fatal log line on any flag it does
//! not know (doc §7.1): the error cannot be caught, only prevented. This layer never sets the
//! variable, but a user's environment may hold one, e.g. written for another XLA version.
//!
//! The names a plugin knows are strings in its binary: each flag's C string, and the field name
//! in the embedded `DebugOptions` descriptor. A flag whose name occurs nowhere in the file as a
//! whole word is certainly unknown and is refused here by name. The converse is not proven (a
//! word in the file need not be a flag), so a flag let through may still abort; the check
//! catches the common case, a misspelt or retired flag, at the cost of one read of the plugin,
//! made only when `XLA_FLAGS` is set.
//!
//! Values abort too (`--xla_cpu_enable_fast_math=notabool` ends in XLA's "Check failed"), so the
//! value of each flag whose field the descriptor describes is checked as XLA's flag parser
//! (`tsl/util/command_line_flags.cc`, `SetterForRepeatedEnum`) would read it: a bool is bare or
//! `true`/`false` (any case) or `1`/`0`; an integer or float must be one, whole; an enum value
//! is one of the enum's names (any case, its common prefix optional; a repeated enum takes a
//! comma list, all or none of the items signed `+`/`-`); every other kind needs `=value`. That
//! is a second read of the plugin, for the descriptor's bytes. Also refused before XLA sees
//! them: `--flagfile=F`, which XLA does not read (flags from a file come through `XLA_FLAGS=F`
//! itself, a value not starting with `-`), and an `XLA_FLAGS=F` whose file cannot be read.

use std::collections::{HashMap, HashSet};
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{anyhow, bail, Context, Result};

/// (plugin, XLA_FLAGS) pairs already found clean, so that clients after the first skip the scan.
static CHECKED: Mutex<Vec<(PathBuf, String)>> = Mutex::new(Vec::new());

/// Refuses an `XLA_FLAGS` (in the environment) on which XLA inside `plugin` would abort: a flag
/// it does not know, a value its flag cannot take, `--flagfile`, a file of flags that cannot be
/// read (this module's doc). A missing plugin passes: loading it reports that.
pub(super) fn check_env(plugin: &Path) -> Result<()> {
    let Some(value) = std::env::var_os("XLA_FLAGS") else { return Ok(()) };
    if !plugin.is_file() {
        return Ok(());
    }
    check_value(plugin, &value.to_string_lossy())
}

/// [`check_env`] of an `XLA_FLAGS` of `value`.
fn check_value(plugin: &Path, value: &str) -> Result<()> {
    let value = value.to_string();
    let mut checked = CHECKED.lock().unwrap_or_else(|p| p.into_inner());
    if checked.iter().any(|(p, v)| p == plugin && *v == value) {
        return Ok(());
    }
    // XLA takes a value that does not start with '-' as the name of a file holding the flags
    // (the whole value, as getenv gives it), and ends the process when it cannot read it.
    let flags = if value.trim_start_matches(WHITESPACE).starts_with('-') || value.is_empty() {
        value.clone()
    } else {
        std::fs::read_to_string(&value).map_err(|e| {
            anyhow!(
                "XLA_FLAGS (from the environment) is `{value}`, which XLA reads as the name of a file of flags (it does not \
                 start with `-`), but that file cannot be read ({e}); XLA would abort the process on it. moderate needs \
                 no XLA_FLAGS: `unset XLA_FLAGS`, or give the flags themselves"
            )
        })?
    };
    let flags = parse_flags(&flags);
    // XLA matches `--` and then a flag's name: a token with one dash or three, or no name after
    // the dashes, is a flag it does not know.
    if let Some(f) = flags.iter().find(|f| f.dashes != 2 || f.name.is_empty()) {
        bail!(
            "XLA_FLAGS (from the environment) holds `{}`, which is no flag of XLA's: each is `--name` or `--name=value`, \
             two dashes and then the name, and XLA would abort the process on it. moderate needs no XLA_FLAGS: \
             `unset XLA_FLAGS`, or write the flag as `--name=value`",
            f.token
        );
    }
    if let Some(f) = flags.iter().find(|f| f.name == "flagfile") {
        bail!(
            "XLA_FLAGS (from the environment) sets {}: XLA reads no --flagfile (it would abort the process on it as an \
             unknown flag). To read flags from a file, set XLA_FLAGS to the file's path itself, or `unset XLA_FLAGS`",
            f.token
        );
    }
    let mut names: Vec<&str> = flags.iter().map(|f| f.name.as_str()).collect();
    names.sort();
    names.dedup();
    if names.is_empty() {
        return Ok(());
    }
    let wanted: HashSet<&[u8]> = names.iter().map(|n| n.as_bytes()).collect();
    let found =
        words_in(plugin, &wanted).with_context(|| format!("checking XLA_FLAGS against {}", plugin.display()))?;
    let unknown: Vec<&str> = names.iter().filter(|n| !found.contains(n.as_bytes())).copied().collect();
    if !unknown.is_empty() {
        let list = unknown.iter().map(|n| format!("--{n}")).collect::<Vec<_>>().join(", ");
        bail!(
            "XLA_FLAGS (from the environment) sets {list}, which the PJRT plugin {} does not know; \
             XLA would abort the process on it. moderate needs no XLA_FLAGS: `unset XLA_FLAGS`, \
             or remove {list} from it",
            plugin.display()
        );
    }
    let kinds =
        field_kinds(plugin, &names).with_context(|| format!("checking XLA_FLAGS against {}", plugin.display()))?;
    for f in &flags {
        if let Some(kind) = kinds.get(&f.name) {
            if let Err(expected) = kind.check(f.value.as_deref()) {
                bail!(
                    "XLA_FLAGS (from the environment) sets {}, but --{} takes {expected}; XLA would abort the process \
                     on it. moderate needs no XLA_FLAGS: `unset XLA_FLAGS`, or correct the value",
                    f.token,
                    f.name
                );
            }
        }
    }
    checked.push((plugin.to_path_buf(), value));
    Ok(())
}

/// The whitespace XLA splits flags at (`parse_flags_from_env.cc`'s `kWS`).
const WHITESPACE: &[char] = &[' ', '\t', '\r', '\n'];

/// One flag of an XLA_FLAGS value as XLA's parser splits it.
#[derive(Clone, Debug, PartialEq)]
struct Flag {
    /// As written, for messages (`--xla_a=1`).
    token: String,
    /// Without the dashes and the value.
    name: String,
    /// The dashes it starts with (XLA knows only flags with two).
    dashes: usize,
    /// After `=`, quotes removed; None for a bare `--name`.
    value: Option<String>,
}

/// The flags of an XLA_FLAGS value, split as `ParseArgvFromString` (`parse_flags_from_env.cc`)
/// does: each starts with `-` (XLA stops at the first token that does not), its name runs over
/// `[-_A-Za-z0-9]` after the dashes (counted: only two make a flag XLA can know; a name may be
/// empty, as in `--` or `--=1`), then `="quoted value"` (backslash escapes inside double
/// quotes) or the rest up to whitespace.
fn parse_flags(text: &str) -> Vec<Flag> {
    let chars: Vec<char> = text.chars().collect();
    let is_ws = |c: char| WHITESPACE.contains(&c);
    let mut flags = vec![];
    let mut b = chars.iter().position(|&c| !is_ws(c)).unwrap_or(chars.len());
    while b < chars.len() && chars[b] == '-' {
        let mut e = b;
        while e < chars.len() && (chars[e] == '-' || chars[e] == '_' || chars[e].is_ascii_alphanumeric()) {
            e += 1;
        }
        let dashed: String = chars[b..e].iter().collect();
        let mut name = dashed.trim_start_matches('-').to_string();
        let dashes = dashed.len() - name.len();
        let (value, end) = if e + 1 < chars.len() && chars[e] == '=' && (chars[e + 1] == '"' || chars[e + 1] == '\'') {
            let quote = chars[e + 1];
            let (mut value, mut i) = (String::new(), e + 2);
            while i < chars.len() && chars[i] != quote {
                if quote == '"' && chars[i] == '\\' && i + 1 < chars.len() {
                    i += 1;
                }
                value.push(chars[i]);
                i += 1;
            }
            (Some(value), (i + 1).min(chars.len()))
        } else {
            let end = (e..chars.len()).find(|&i| is_ws(chars[i])).unwrap_or(chars.len());
            let rest: String = chars[e..end].iter().collect();
            if !rest.is_empty() && !rest.starts_with('=') {
                // `--xla_a:1` is no flag of XLA's: the whole token is the name it does not know.
                name.push_str(&rest);
            }
            (rest.strip_prefix('=').map(String::from), end)
        };
        let token: String = chars[b..end].iter().collect();
        flags.push(Flag { token, name, dashes, value });
        b = (end..chars.len()).find(|&i| !is_ws(chars[i])).unwrap_or(chars.len());
    }
    flags
}

/// What a `DebugOptions` field's flag takes, from the field's descriptor.
#[derive(Clone, Debug, PartialEq)]
enum Kind {
    Bool,
    /// Signed, of this many bits (unsigned fields are read as 64-bit ones).
    Int(u32),
    Float,
    /// A string, bytes or message (map) field: any `=value`.
    Text,
    /// The enum's value names, and whether the field is repeated (a comma list).
    Enum {
        names: Vec<String>,
        repeated: bool,
    },
    /// A repeated scalar: any `=value`.
    List,
}

impl Kind {
    /// Ok, or what the flag takes instead, in words.
    fn check(&self, value: Option<&str>) -> std::result::Result<(), String> {
        let Some(v) = value else {
            return match self {
                Kind::Bool => Ok(()),
                _ => Err(format!("a value (--flag=VALUE): {}", self.takes())),
            };
        };
        let ok = match self {
            Kind::Bool => v.eq_ignore_ascii_case("true") || v.eq_ignore_ascii_case("false") || v == "1" || v == "0",
            // sscanf("%d%c") == 1: leading whitespace, a sign, digits, nothing after.
            Kind::Int(bits) => {
                let n = v.trim_start_matches(|c: char| c.is_ascii_whitespace());
                let digits = n.strip_prefix(['+', '-']).unwrap_or(n);
                !digits.is_empty()
                    && digits.bytes().all(|b| b.is_ascii_digit())
                    && (*bits == 64 && n.parse::<i64>().is_ok() || n.parse::<i32>().is_ok())
            }
            Kind::Float => {
                let n = v.trim_start_matches(|c: char| c.is_ascii_whitespace());
                let unsigned = n.strip_prefix(['+', '-']).unwrap_or(n);
                n.parse::<f64>().is_ok() || unsigned.starts_with("0x") || unsigned.starts_with("0X")
            }
            Kind::Text | Kind::List => true,
            Kind::Enum { names, repeated: false } => enum_value(names, v),
            Kind::Enum { names, repeated: true } => {
                let items: Vec<&str> = v.split(',').map(str::trim).filter(|i| !i.is_empty()).collect();
                let signed = items.iter().filter(|i| i.starts_with(['+', '-'])).count();
                (signed == 0 || signed == items.len())
                    && items.iter().all(|i| enum_value(names, i.trim_start_matches(['+', '-'])))
            }
        };
        if ok {
            Ok(())
        } else {
            Err(self.takes())
        }
    }

    fn takes(&self) -> String {
        match self {
            Kind::Bool => "true or false (or 1 or 0, or the bare flag for true)".into(),
            Kind::Int(bits) => format!("a whole number (int{bits})"),
            Kind::Float => "a number".into(),
            Kind::Text | Kind::List => "a value".into(),
            Kind::Enum { names, repeated } => {
                let list = names.join(", ");
                match repeated {
                    false => format!("one of {list}"),
                    true => format!("a comma-separated list of {list} (all or none of them signed + or -)"),
                }
            }
        }
    }
}

/// Whether `v` names a value of the enum: any case, with or without the names' common prefix.
fn enum_value(names: &[String], v: &str) -> bool {
    let prefix = common_prefix(names);
    let v = v.to_ascii_uppercase();
    names
        .iter()
        .any(|n| n.to_ascii_uppercase() == v || n.to_ascii_uppercase() == format!("{}{v}", prefix.to_ascii_uppercase()))
}

/// The longest prefix of every name that ends with `_` (`LIBRARY_FUSION_TYPE_`).
fn common_prefix(names: &[String]) -> &str {
    let Some(first) = names.first() else { return "" };
    let mut len = first.len();
    for n in &names[1..] {
        len = len.min(first.bytes().zip(n.bytes()).take_while(|(a, b)| a == b).count());
    }
    first[..len].rfind('_').map_or("", |i| &first[..=i])
}

/// The kinds of the fields named `names` in the plugin's embedded descriptors, where one is
/// found (and every occurrence agrees); a name without one keeps only the word check.
fn field_kinds(plugin: &Path, names: &[&str]) -> Result<HashMap<String, Kind>> {
    // A serialised FieldDescriptorProto: name (field 1), number (3), label (4), type (5),
    // type_name (6), each as tag byte + value, in field order, as protoc writes them.
    let patterns: Vec<Vec<u8>> = names.iter().map(|n| length_delimited(1, n.as_bytes())).collect();
    let found = after_patterns(plugin, &patterns, 256)?;
    let mut kinds: HashMap<String, Option<Kind>> = HashMap::new();
    let mut enums: Vec<(String, String, bool)> = vec![];
    for (name, tails) in names.iter().zip(&found) {
        for tail in tails {
            let Some((label, ty, type_name)) = field_descriptor(tail) else { continue };
            let repeated = label == 3;
            let kind = match ty {
                8 if !repeated => Some(Kind::Bool),
                5 | 15 | 17 | 7 | 13 if !repeated => Some(Kind::Int(32)),
                3 | 16 | 18 | 6 | 4 if !repeated => Some(Kind::Int(64)),
                1 | 2 if !repeated => Some(Kind::Float),
                9 | 12 | 11 => Some(Kind::Text),
                14 => {
                    let short = type_name.rsplit('.').next().unwrap_or("").to_string();
                    enums.push((name.to_string(), short, repeated));
                    // Filled in below from the enum's own descriptor.
                    Some(Kind::Enum { names: vec![], repeated })
                }
                _ if repeated => Some(Kind::List),
                _ => None,
            };
            let entry = kinds.entry(name.to_string()).or_insert(kind.clone());
            if *entry != kind {
                // Two descriptors of that name disagree: no typed check.
                *entry = None;
            }
        }
    }
    if !enums.is_empty() {
        let patterns: Vec<Vec<u8>> = enums.iter().map(|(_, e, _)| length_delimited(1, e.as_bytes())).collect();
        let found = after_patterns(plugin, &patterns, 4096)?;
        for ((field, _, repeated), tails) in enums.iter().zip(&found) {
            let values: Vec<Vec<String>> = tails.iter().map(|t| enum_values(t)).filter(|v| !v.is_empty()).collect();
            let kind = match values.first() {
                Some(v) if values.iter().all(|w| w == v) => Some(Kind::Enum { names: v.clone(), repeated: *repeated }),
                _ => None,
            };
            kinds.insert(field.clone(), kind);
        }
    }
    Ok(kinds.into_iter().filter_map(|(n, k)| Some((n, k?))).collect())
}

/// `tag(field, length-delimited) varint(len) bytes`.
fn length_delimited(field: u8, bytes: &[u8]) -> Vec<u8> {
    let mut out = vec![field << 3 | 2];
    let mut n = bytes.len();
    loop {
        let b = (n & 0x7f) as u8;
        n >>= 7;
        if n == 0 {
            out.push(b);
            break;
        }
        out.push(b | 0x80);
    }
    out.extend_from_slice(bytes);
    out
}

/// A protobuf varint at the start of `b`, and the rest.
fn varint(b: &[u8]) -> Option<(u64, &[u8])> {
    let mut v = 0u64;
    for (i, &byte) in b.iter().enumerate().take(10) {
        v |= u64::from(byte & 0x7f) << (7 * i);
        if byte & 0x80 == 0 {
            return Some((v, &b[i + 1..]));
        }
    }
    None
}

/// (label, type, type_name) of the FieldDescriptorProto whose name field ended where `tail`
/// starts; None when the bytes are not one (the name was found elsewhere in the binary).
fn field_descriptor(tail: &[u8]) -> Option<(u64, u64, String)> {
    let rest = tail.strip_prefix(&[3 << 3])?;
    let (_number, rest) = varint(rest)?;
    let (label, rest) = varint(rest.strip_prefix(&[4 << 3])?)?;
    let (ty, rest) = varint(rest.strip_prefix(&[5 << 3])?)?;
    let type_name = match rest.strip_prefix(&[6 << 3 | 2]).and_then(varint) {
        Some((n, rest)) => String::from_utf8(rest.get(..n as usize)?.to_vec()).ok()?,
        None => String::new(),
    };
    ((1..=3).contains(&label) && (1..=18).contains(&ty)).then_some((label, ty, type_name))
}

/// The value names of the EnumDescriptorProto whose name field ended where `tail` starts: its
/// `value` fields (2), each an EnumValueDescriptorProto with a name (1).
fn enum_values(mut tail: &[u8]) -> Vec<String> {
    let mut names = vec![];
    while let Some(rest) = tail.strip_prefix(&[2 << 3 | 2]) {
        let Some((len, rest)) = varint(rest) else { break };
        let Some(value) = rest.get(..len as usize) else { break };
        let name = value.strip_prefix(&[1 << 3 | 2]).and_then(varint).and_then(|(n, r)| r.get(..n as usize));
        match name.and_then(|n| String::from_utf8(n.to_vec()).ok()) {
            Some(n) => names.push(n),
            None => break,
        }
        tail = &rest[len as usize..];
    }
    names
}

/// For each pattern, the `len` bytes after each of its occurrences in the file (fewer at its
/// end), in one streaming read.
fn after_patterns(path: &Path, patterns: &[Vec<u8>], len: usize) -> Result<Vec<Vec<Vec<u8>>>> {
    let longest = patterns.iter().map(Vec::len).max().unwrap_or(0);
    let keep = longest + len;
    let mut out = vec![vec![]; patterns.len()];
    let mut starts = [false; 256];
    for p in patterns.iter().filter(|p| !p.is_empty()) {
        starts[p[0] as usize] = true;
    }
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    let mut buf = vec![0u8; (1 << 20) + keep];
    let mut filled = 0;
    loop {
        let n = file.read(&mut buf[filled..]).with_context(|| format!("cannot read {}", path.display()))?;
        let end = filled + n;
        let at_eof = n == 0;
        // Matches starting in the last `keep` bytes wait for the next read, which has them whole.
        let scan_to = if at_eof { end } else { end.saturating_sub(keep) };
        let data = &buf[..end];
        for i in 0..scan_to {
            if !starts[data[i] as usize] {
                continue;
            }
            for (k, p) in patterns.iter().enumerate() {
                if data[i..].starts_with(p) {
                    let from = i + p.len();
                    out[k].push(data[from..(from + len).min(end)].to_vec());
                }
            }
        }
        if at_eof {
            break;
        }
        buf.copy_within(scan_to..end, 0);
        filled = end - scan_to;
    }
    Ok(out)
}

/// Which of `wanted` occur in the file as whole words: maximal runs of `[A-Za-z0-9_]`, also
/// with any of their leading digits and capitals dropped, because in the protobuf descriptor a name follows
/// its length byte, which can be one of those (a name of 48 to 57 bytes follows '0' to '9').
fn words_in(path: &Path, wanted: &HashSet<&[u8]>) -> Result<HashSet<Vec<u8>>> {
    let longest = wanted.iter().map(|w| w.len()).max().unwrap_or(0);
    let mut word = [false; 256];
    for b in (b'0'..=b'9').chain(b'A'..=b'Z').chain(b'a'..=b'z').chain([b'_']) {
        word[b as usize] = true;
    }
    // Most runs in a binary are a few bytes long: their length alone rules them out.
    let mut length = vec![false; longest + 1];
    for w in wanted {
        length[w.len()] = true;
    }
    let mut found = HashSet::new();
    let mut see = |run: &[u8]| {
        let mut w = run;
        loop {
            if w.len() <= longest && length[w.len()] && wanted.contains(w) {
                found.insert(w.to_vec());
            }
            match w.first() {
                Some(b) if b.is_ascii_digit() || b.is_ascii_uppercase() => w = &w[1..],
                _ => break,
            }
        }
    };
    let mut file = std::fs::File::open(path).with_context(|| format!("cannot open {}", path.display()))?;
    // The buffer starts with the unfinished run of the previous read.
    let mut buf = vec![0u8; 1 << 20];
    let mut carried = 0;
    // The previous read ended inside a run too long to be a candidate: its rest is none either.
    let mut skipping = false;
    loop {
        let n = file.read(&mut buf[carried..]).with_context(|| format!("cannot read {}", path.display()))?;
        let end = carried + n;
        let data = &buf[..end];
        let mut start = 0;
        for (i, &b) in data.iter().enumerate() {
            if !word[b as usize] {
                if i > start && !skipping {
                    see(&data[start..i]);
                }
                skipping = false;
                start = i + 1;
            }
        }
        if n == 0 {
            if end > start && !skipping {
                see(&data[start..end]);
            }
            break;
        }
        // Keep the unfinished run, unless it is already too long to matter.
        let tail = end - start;
        (carried, skipping) = if skipping || tail > longest + 8 { (0, true) } else { (tail, false) };
        buf.copy_within(end - carried..end, 0);
    }
    Ok(found)
}

#[cfg(test)]
mod tests;
