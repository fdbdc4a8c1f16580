//! Words that came from a file or a peer, made fit for a terminal: a scenario's name, a
//! peer's key or a library's error can never retitle, clear or rewrite the screen through
//! them.

use std::borrow::Cow;
use std::fmt::Write as _;

/// `s` as it may reach a terminal: every control character (C0, DEL and the C1 controls
/// U+0080 to U+009F, ESC among them), the bidirectional overrides and isolates, and the line
/// and paragraph separators are written as visible escapes (`\x1b`, `\n`, `\u{9b}`,
/// `\u{202e}`); printable Unicode is kept as it is. Borrowed when nothing needs escaping.
///
/// A peer's text never moves the cursor, clears the screen, sets a window title, turns text
/// around or starts a new line through it.
pub fn printable(s: &str) -> Cow<'_, str> {
    if !s.chars().any(needs_escape) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        push_escaped(&mut out, c);
    }
    Cow::Owned(out)
}

/// Reads `reader` line by line, each line at most `max` bytes (the rest of a longer line is
/// read and dropped, never held), handing each, without its end and lossily decoded, to
/// `each` until it returns false or the input ends: how the supervisor reads a child's
/// output, whatever the child writes.
pub fn for_each_line(reader: impl std::io::BufRead, max: usize, mut each: impl FnMut(String) -> bool) {
    use std::io::BufRead as _;
    let mut reader = reader;
    let mut buf = Vec::with_capacity(256);
    loop {
        buf.clear();
        let Ok(n) = std::io::Read::take(&mut reader, max as u64).read_until(b'\n', &mut buf) else { return };
        if n == 0 {
            return;
        }
        if buf.last() != Some(&b'\n') && n == max {
            // Too long: the rest of it, to its end, goes unread into a small buffer.
            let mut rest = Vec::with_capacity(256);
            loop {
                rest.clear();
                match std::io::Read::take(&mut reader, 4096).read_until(b'\n', &mut rest) {
                    Ok(0) | Err(_) => break,
                    Ok(_) if rest.last() == Some(&b'\n') => break,
                    Ok(_) => {}
                }
            }
        }
        while matches!(buf.last(), Some(b'\n' | b'\r')) {
            buf.pop();
        }
        if !each(String::from_utf8_lossy(&buf).into_owned()) {
            return;
        }
    }
}

/// [`printable`], cut to at most `max` characters of the original (an ellipsis says it was
/// cut): what the watcher keeps and prints of a peer's field.
pub fn bounded(s: &str, max: usize) -> String {
    let mut out = String::with_capacity(s.len().min(max * 2) + 4);
    for (i, c) in s.chars().enumerate() {
        if i == max {
            out.push('…');
            break;
        }
        push_escaped(&mut out, c);
    }
    out
}

fn needs_escape(c: char) -> bool {
    c.is_control()
        || matches!(c, '\u{061c}' | '\u{200e}' | '\u{200f}' | '\u{2028}' | '\u{2029}')
        || ('\u{202a}'..='\u{202e}').contains(&c)
        || ('\u{2066}'..='\u{2069}').contains(&c)
}

fn push_escaped(out: &mut String, c: char) {
    if !needs_escape(c) {
        out.push(c);
        return;
    }
    match c {
        '\n' => out.push_str("\\n"),
        '\r' => out.push_str("\\r"),
        '\t' => out.push_str("\\t"),
        c if (c as u32) < 0x80 => {
            let _ = write!(out, "\\x{:02x}", c as u32);
        }
        c => {
            let _ = write!(out, "\\u{{{:x}}}", c as u32);
        }
    }
}

/// A text of several lines (a summary, an error with its causes) with each line made
/// [`printable`] and the line ends kept.
pub fn printable_lines(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for line in s.split_inclusive('\n') {
        let (body, end) = line.strip_suffix('\n').map_or((line, ""), |b| (b, "\n"));
        out.push_str(&printable(body));
        out.push_str(end);
    }
    out
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_line_longer_than_the_bound_is_cut_and_the_next_one_read() {
        let input = format!("first\n{}\nthird\r\nlast", "x".repeat(10_000));
        let mut lines = Vec::new();
        super::for_each_line(input.as_bytes(), 100, |l| {
            lines.push(l);
            true
        });
        assert_eq!(lines.len(), 4, "{lines:?}");
        assert_eq!(
            (lines[0].as_str(), lines[1].len(), lines[2].as_str(), lines[3].as_str()),
            ("first", 100, "third", "last")
        );
    }

    use super::*;

    #[test]
    fn control_characters_are_shown_escaped_and_printable_text_is_kept() {
        // An OSC window title, a screen clear, a C1 CSI, DEL and a bidi override.
        let hostile = "h\x1b]0;owned\x07\x1b[2J\u{9b}31m\x7fé→\u{202e}x\ny";
        let shown = printable(hostile);
        assert_eq!(shown, "h\\x1b]0;owned\\x07\\x1b[2J\\u{9b}31m\\x7fé→\\u{202e}x\\ny");
        assert!(!shown.chars().any(needs_escape), "{shown}");
        assert!(matches!(printable("plain/ascii and ünïcödé"), Cow::Borrowed(_)));
        assert_eq!(printable_lines("a\x1b\nb\n"), "a\\x1b\nb\n");
    }

    #[test]
    fn bounded_cuts_at_characters_and_says_so() {
        assert_eq!(bounded("abcdef", 3), "abc…");
        assert_eq!(bounded("abc", 3), "abc");
        assert_eq!(bounded("\x1b\x1b\x1b\x1b", 2), "\\x1b\\x1b…");
        assert_eq!(bounded("ééééé", 4), "éééé…");
    }
}
