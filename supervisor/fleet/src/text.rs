//! Zenoh's errors made fit for a terminal; the escaping itself is the contract's, one for
//! the whole house.

pub use tightloop::contract::text::{bounded, printable};

/// A Zenoh error as the user sees it: Zenoh's errors end in ` at FILE:LINE.` (the source of
/// the build machine's copy of the crate, under `~/.cargo/registry`), and a cause after
/// ` - Caused by ` does too. Those locations are cut out, and what is left is made
/// [`printable`].
pub fn zenoh_error(e: impl std::fmt::Display) -> String {
    let text = e.to_string();
    let mut out = String::with_capacity(text.len());
    let mut rest = text.as_str();
    while let Some(i) = rest.find(" at ") {
        let after = &rest[i + 4..];
        let end = after.find(char::is_whitespace).unwrap_or(after.len());
        if is_source_location(&after[..end]) {
            out.push_str(&rest[..i]);
            rest = &after[end..];
        } else {
            out.push_str(&rest[..i + 4]);
            rest = after;
        }
    }
    out.push_str(rest);
    printable(out.trim_end()).into_owned()
}

/// `…/file.rs:123` or `…/file.rs:123.` (a Rust source file and a line).
fn is_source_location(token: &str) -> bool {
    let token = token.strip_suffix('.').unwrap_or(token);
    let Some((file, line)) = token.rsplit_once(':') else { return false };
    !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit()) && file.ends_with(".rs")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenoh_errors_lose_the_build_machines_paths() {
        let e = "Invalid endpoint: tcp/x at /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-protocol-1.10.2/src/core/endpoint.rs:611. - Caused by invalid port at /root/.cargo/registry/src/x/zenoh-link-1.10.2/src/lib.rs:12.";
        assert_eq!(zenoh_error(e), "Invalid endpoint: tcp/x - Caused by invalid port");
        // " at " that is not a location is kept.
        assert_eq!(zenoh_error("look at this at noon"), "look at this at noon");
        assert_eq!(zenoh_error("bad\x1b[2J at src/x.rs:9."), "bad\\x1b[2J");
    }
}
