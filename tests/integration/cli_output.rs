//! What the CLI tests ask of a finished `moderate` process: its stderr, success, and a refusal
//! that names what is wrong without a panic.

use std::process::Output;

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

pub fn ok(o: &Output) {
    assert!(o.status.success(), "exit {:?}:\n{}", o.status, stderr(o));
}

/// Fails (no panic) with an error that contains every needle.
pub fn refused(o: &Output, needles: &[&str]) {
    let err = stderr(o);
    assert!(!o.status.success(), "succeeded:\n{err}");
    assert!(!err.contains("panicked"), "panicked:\n{err}");
    for n in needles {
        assert!(err.contains(n), "the error does not mention `{n}`:\n{err}");
    }
}
