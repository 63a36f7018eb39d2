//! The StableHLO text writer that each primitive's lowering rule (`prims/`) writes into, one
//! equation at a time; `lower.rs` drives it over a graph and wraps the body in a module.

/// Collects the body lines of `@main` and hands out fresh SSA names.
pub struct Emitter {
    body: String,
    next_tmp: usize,
    rename: Option<String>,
}

impl Emitter {
    pub(crate) fn new() -> Emitter {
        Emitter { body: String::new(), next_tmp: 0, rename: None }
    }
    /// Append one line of the function body.
    pub fn line(&mut self, s: &str) {
        self.body.push_str("    ");
        self.body.push_str(s);
        self.body.push('\n');
    }
    /// A fresh SSA name for a temporary.
    pub fn tmp(&mut self) -> String {
        self.next_tmp += 1;
        format!("%t{}", self.next_tmp)
    }
    /// Make the current equation's output another name for `name` (identity primitives).
    pub fn alias_output(&mut self, name: &str) {
        self.rename = Some(name.to_string());
    }

    /// The name the last equation's output took through `alias_output`, if it did.
    pub(crate) fn take_alias(&mut self) -> Option<String> {
        self.rename.take()
    }

    /// The body lines emitted so far.
    pub(crate) fn body(&self) -> &str {
        &self.body
    }
}
