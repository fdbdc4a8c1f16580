//! The key expressions of a fleet: `tightloop/<host>/<prefix>/<topic>`.

/// The root of every key.
pub const ROOT: &str = "tightloop";

/// One loop of the fleet: a supervisor's prefix on a host.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct Loop {
    pub host: String,
    pub prefix: String,
}

impl Loop {
    pub fn new(host: &str, prefix: &str) -> Self {
        Self { host: chunk(host), prefix: chunk(prefix) }
    }

    /// `tightloop/<host>/<prefix>/<topic>`.
    pub fn key(&self, topic: &str) -> String {
        format!("{ROOT}/{}/{}/{topic}", self.host, self.prefix)
    }

    /// The loop a key names, and the topic after it.
    pub fn of_key(key: &str) -> Option<(Loop, &str)> {
        let mut parts = key.splitn(4, '/');
        if parts.next()? != ROOT {
            return None;
        }
        let (host, prefix, topic) = (parts.next()?, parts.next()?, parts.next()?);
        Some((Loop { host: host.to_owned(), prefix: prefix.to_owned() }, topic))
    }

    /// `host/prefix`, as the watcher shows it and `command --to` takes it.
    pub fn name(&self) -> String {
        format!("{}/{}", self.host, self.prefix)
    }

    /// Parses `host/prefix` as `tightloop watch` prints it (its chunks already escaped).
    pub fn parse(name: &str) -> Result<Self, String> {
        let literal = |c: &str| !c.is_empty() && !c.contains(['/', '*', '$', '?', '#']);
        match name.split_once('/') {
            Some((host, prefix)) if literal(host) && literal(prefix) => {
                Ok(Loop { host: host.to_owned(), prefix: prefix.to_owned() })
            }
            _ => Err(format!(
                "`{}`: a loop is named HOST/PREFIX, as `tightloop watch` shows it (no `*`, `$`, `?`, `#`)",
                crate::printable(name)
            )),
        }
    }
}

/// A name as one chunk of a key: the characters a key expression gives a meaning to (`/`,
/// `*`, `$`, `?`, `#`) and any outside printable ASCII are written `%XX`.
fn chunk(name: &str) -> String {
    let mut out = String::with_capacity(name.len());
    for b in name.bytes() {
        match b {
            b'/' | b'*' | b'$' | b'?' | b'#' | b'%' => out.push_str(&format!("%{b:02X}")),
            0x21..=0x7e => out.push(b as char),
            _ => out.push_str(&format!("%{b:02X}")),
        }
    }
    out
}

/// This host's name (`uname -n`).
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_owned())
        .unwrap_or_else(|_| "localhost".into())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loop_is_one_chunk_each_and_reads_back_from_its_key() {
        let l = Loop::new("arm-host", "left/arm*");
        assert_eq!(l.key("status"), "tightloop/arm-host/left%2Farm%2A/status");
        let key = l.key("command/alice");
        let (back, topic) = Loop::of_key(&key).unwrap();
        assert_eq!((back, topic), (l.clone(), "command/alice"));
        assert!(Loop::of_key("other/a/b/status").is_none());
        assert_eq!(Loop::parse("h/p").unwrap().name(), "h/p");
        assert!(Loop::parse("no-slash").unwrap_err().contains("HOST/PREFIX"));
        assert!(Loop::parse("h/*").is_err() && Loop::parse("h/p/q").is_err());
        // What watch prints goes back to --to as it is.
        assert_eq!(Loop::parse(&l.name()).unwrap(), l);
        // A name given back in an error is escaped.
        assert!(!Loop::parse("x\x1b[2J").unwrap_err().contains('\x1b'));
        // Our own chunks are printable ASCII: the watcher's escaping leaves them as they are.
        let odd = Loop::new("h\x1b]0;t\x07", "p\u{9b}");
        assert_eq!(crate::printable(&odd.name()), odd.name());
    }
}
