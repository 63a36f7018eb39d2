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

use std::collections::HashSet;
use std::io::Read;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{bail, Context, Result};

/// (plugin, XLA_FLAGS) pairs already found clean, so that clients after the first skip the scan.
static CHECKED: Mutex<Vec<(PathBuf, String)>> = Mutex::new(Vec::new());

/// Refuses an `XLA_FLAGS` (in the environment) that names a flag `plugin` does not know.
/// A missing plugin passes: loading it reports that.
pub(super) fn check_env(plugin: &Path) -> Result<()> {
    let Some(value) = std::env::var_os("XLA_FLAGS") else { return Ok(()) };
    if !plugin.is_file() {
        return Ok(());
    }
    let value = value.to_string_lossy().into_owned();
    let mut checked = CHECKED.lock().unwrap_or_else(|p| p.into_inner());
    if checked.iter().any(|(p, v)| p == plugin && *v == value) {
        return Ok(());
    }
    // XLA takes a value that does not start with '-' as the name of a file holding the flags.
    let flags = if value.trim_start().starts_with('-') || value.trim().is_empty() {
        value.clone()
    } else {
        match std::fs::read_to_string(value.trim()) {
            Ok(text) => text,
            // XLA reports an unreadable file itself, without aborting on a flag.
            Err(_) => return Ok(()),
        }
    };
    let names = flag_names(&flags);
    if names.is_empty() {
        return Ok(());
    }
    let wanted: HashSet<&[u8]> = names.iter().map(|n| n.as_bytes()).collect();
    let found =
        words_in(plugin, &wanted).with_context(|| format!("checking XLA_FLAGS against {}", plugin.display()))?;
    let unknown: Vec<&str> = names.iter().filter(|n| !found.contains(n.as_bytes())).map(|n| n.as_str()).collect();
    if !unknown.is_empty() {
        let list = unknown.iter().map(|n| format!("--{n}")).collect::<Vec<_>>().join(", ");
        bail!(
            "XLA_FLAGS (from the environment) sets {list}, which the PJRT plugin {} does not know; \
             XLA would abort the process on it. moderate needs no XLA_FLAGS: `unset XLA_FLAGS`, \
             or remove {list} from it",
            plugin.display()
        );
    }
    checked.push((plugin.to_path_buf(), value));
    Ok(())
}

/// The flag names in an XLA_FLAGS value: the tokens (split at whitespace outside quotes) that
/// start with `-`, without their dashes and `=value`. Other tokens are values XLA's own quoting
/// may have split differently; they are left to it.
fn flag_names(flags: &str) -> Vec<String> {
    let mut tokens = Vec::new();
    let mut token = String::new();
    let mut quote = None;
    for c in flags.chars() {
        match quote {
            Some(q) if c == q => quote = None,
            Some(_) => token.push(c),
            None if c == '"' || c == '\'' => quote = Some(c),
            None if c.is_whitespace() => tokens.push(std::mem::take(&mut token)),
            None => token.push(c),
        }
    }
    tokens.push(token);
    let mut names: Vec<String> = tokens
        .iter()
        .filter(|t| t.starts_with('-'))
        .map(|t| t.trim_start_matches('-').split('=').next().unwrap_or("").to_string())
        .filter(|n| !n.is_empty())
        .collect();
    names.dedup();
    names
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
mod tests {
    use super::*;

    #[test]
    fn names_are_the_dashed_tokens() {
        let names = flag_names(" --xla_a=1\t-xla_b --xla_dump_to='dumps/a b' value --xla_c=\"x y\" --xla_a=2 --");
        assert_eq!(names, ["xla_a", "xla_b", "xla_dump_to", "xla_c", "xla_a"]);
        assert!(flag_names("").is_empty());
    }

    #[test]
    fn words_are_whole_and_may_follow_a_length_byte() {
        let dir = std::env::temp_dir().join(format!("graphs-xla-flags-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("plugin.so");
        let mut bytes =
            b"\0xla_known\0 xla_known_longer\0--xla_in_help=1 \x0a5xla_after_a_digit\x18 axla_glued".to_vec();
        bytes.extend(vec![b'z'; 3 << 20]); // runs across read chunks
        bytes.extend(b" xla_last");
        std::fs::write(&file, &bytes).unwrap();
        let wanted: HashSet<&[u8]> =
            [&b"xla_known"[..], b"xla_in_help", b"xla_after_a_digit", b"xla_glued", b"xla_known_l", b"xla_last"].into();
        let found = words_in(&file, &wanted).unwrap();
        let mut found: Vec<String> = found.into_iter().map(|w| String::from_utf8(w).unwrap()).collect();
        found.sort();
        assert_eq!(found, ["xla_after_a_digit", "xla_in_help", "xla_known", "xla_last"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
