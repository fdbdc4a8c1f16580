//! Words that came from a file or a peer, made safe for a terminal: control characters (the
//! escape that starts a terminal's sequences, C1 controls, DEL) are shown as `\x1b`, `\u{9b}`,
//! so that a scenario's name or a peer's key cannot retitle, clear or rewrite the screen.

use std::borrow::Cow;

/// `s` with every control character escaped (printable Unicode kept as it is); at most
/// `max_chars` characters of it, the rest said as "… (N more)".
pub fn printable_within(s: &str, max_chars: usize) -> Cow<'_, str> {
    let count = s.chars().count();
    if count <= max_chars && !s.chars().any(char::is_control) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len().min(max_chars * 4));
    for c in s.chars().take(max_chars) {
        match c {
            c if (c as u32) < 0x80 && c.is_control() => out.push_str(&format!("\\x{:02x}", c as u32)),
            c if c.is_control() => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
            c => out.push(c),
        }
    }
    if count > max_chars {
        out.push_str(&format!("… ({} more)", count - max_chars));
    }
    Cow::Owned(out)
}

/// As [`printable_within`], up to 200 characters: a name, a key, a reason.
pub fn printable(s: &str) -> Cow<'_, str> {
    printable_within(s, 200)
}

/// A text of several lines (a summary, a report) with each line made printable and the
/// line ends kept.
pub fn printable_lines(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for line in s.split_inclusive('\n') {
        let (body, end) = line.strip_suffix('\n').map_or((line, ""), |b| (b, "\n"));
        out.push_str(&printable_within(body, 100_000));
        out.push_str(end);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn control_characters_are_shown_not_sent_and_long_words_are_cut() {
        assert_eq!(printable("arm 1 — ok"), "arm 1 — ok");
        let hostile = "\x1b]0;owned\x07\x1b[2Jname\u{9b}31m\x7f";
        let shown = printable(hostile);
        assert!(!shown.chars().any(char::is_control), "{shown}");
        assert_eq!(shown, "\\x1b]0;owned\\x07\\x1b[2Jname\\u{9b}31m\\x7f");
        let long = "x".repeat(1000);
        assert_eq!(printable(&long), format!("{}… (800 more)", "x".repeat(200)));
        assert_eq!(printable_lines("a\x1b\nb\n"), "a\\x1b\nb\n");
    }
}
