//! Guest output in sections. A vcan test boots one guest for several programs (a boot costs
//! seconds) and asserts on each program's output on its own, so the guest script brackets
//! each program:
//!
//! ```text
//! echo '== functional'      # opens section `functional`
//! test-master functional ...
//! echo "status=$?"          # closes it with the program's exit status
//! ```
//!
//! [`Sections::parse`] splits the guest's stdout back into those sections. Lines outside any
//! section (before the first `== ` line, or between a `status=` line and the next `== `) are
//! not kept.

use std::collections::BTreeMap;

/// The output of one program of a guest script.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Section {
    /// Every line between the `== NAME` line and the `status=` line, each ending in `\n`.
    pub body: String,
    /// The exit status on the `status=` line: `None` when the section never closed (the
    /// program hung or the guest died), -1 when the value is not a number.
    pub status: Option<i32>,
}

impl Section {
    /// Whether the program ran to its end and exited 0.
    pub fn succeeded(&self) -> bool {
        self.status == Some(0)
    }
}

/// The sections of one guest run, by name. A name used twice keeps its last section.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub struct Sections(BTreeMap<String, Section>);

impl Sections {
    /// Splits `stdout` at its `== NAME` and `status=N` lines.
    pub fn parse(stdout: &str) -> Self {
        let mut map = BTreeMap::new();
        let mut open: Option<(String, Section)> = None;
        for line in stdout.lines() {
            if let Some(name) = line.strip_prefix("== ") {
                if let Some((n, s)) = open.take() {
                    map.insert(n, s);
                }
                open = Some((name.to_string(), Section::default()));
            } else if let Some(status) = line.strip_prefix("status=") {
                if let Some((n, mut s)) = open.take() {
                    s.status = Some(status.trim().parse().unwrap_or(-1));
                    map.insert(n, s);
                }
            } else if let Some((_, s)) = &mut open {
                s.body.push_str(line);
                s.body.push('\n');
            }
        }
        if let Some((n, s)) = open {
            map.insert(n, s);
        }
        Sections(map)
    }

    /// The section `name`, if the output opened it.
    pub fn get(&self, name: &str) -> Option<&Section> {
        self.0.get(name)
    }

    /// The names of the sections, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.0.keys().map(String::as_str)
    }

    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splits_programs_and_keeps_their_status() {
        let out = "boot noise\n\
                   == functional\nsdo_read node=1\nstate node=1 to=OE\nstatus=0\n\
                   stray line\n\
                   == faults\nfault node=1\nstatus=3\n\
                   == timing\non_time=0.999\n";
        let s = Sections::parse(out);
        assert_eq!(
            s.names().collect::<Vec<_>>(),
            ["faults", "functional", "timing"]
        );
        let f = s.get("functional").unwrap();
        assert_eq!(f.body, "sdo_read node=1\nstate node=1 to=OE\n");
        assert!(f.succeeded());
        let faults = s.get("faults").unwrap();
        assert_eq!(
            (faults.body.as_str(), faults.status),
            ("fault node=1\n", Some(3))
        );
        assert!(!faults.succeeded());
        // Never closed: the output up to where it stopped, no status.
        let t = s.get("timing").unwrap();
        assert_eq!((t.body.as_str(), t.status), ("on_time=0.999\n", None));
        assert!(s.get("boot noise").is_none());
    }

    #[test]
    fn odd_status_and_prefixed_status_lines() {
        let s = Sections::parse("== a\nprobe_status=0\nstatus=x\n== b\nstatus= 7 \n");
        let a = s.get("a").unwrap();
        // `probe_status=` is body; only a line starting `status=` closes.
        assert_eq!((a.body.as_str(), a.status), ("probe_status=0\n", Some(-1)));
        assert_eq!(s.get("b").unwrap().status, Some(7));
        assert!(Sections::parse("").is_empty());
        assert!(Sections::parse("status=0\nno section\n").is_empty());
    }
}
