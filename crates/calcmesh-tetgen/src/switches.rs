//! TetGen switch strings: a parser that consumes each switch's numeric argument exactly as
//! TetGen 1.5's `tetgenbehavior::parse_commandline` does, so that letters inside numbers
//! (`a1e-3`) are not taken for switches, and the effective string we pass on.

/// One switch letter with its (possibly empty) argument text, as TetGen reads it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub(crate) struct Switch {
    pub letter: char,
    pub arg: String,
}

/// A parsed switch string.
#[derive(Clone, Debug)]
pub(crate) struct Switches {
    /// The caller's string without a leading `-`.
    pub text: String,
    pub list: Vec<Switch>,
}

impl Switches {
    /// Whether `letter` appears (with any argument).
    pub fn has(&self, letter: char) -> bool {
        self.list.iter().any(|s| s.letter == letter)
    }

    /// Whether `letter` appears without an argument (e.g. a bare `a`: per-region volumes).
    pub fn has_bare(&self, letter: char) -> bool {
        self.list.iter().any(|s| s.letter == letter && s.arg.is_empty())
    }

    /// The string handed to TetGen: the caller's switches plus `Q` (quiet, unless `Q` or `V`
    /// is given), `J` (keep every input point, so input points come first, in order), `i`
    /// when there are extra points, and a bare `a` when a region carries a volume bound.
    pub fn effective(&self, has_extra_points: bool, has_region_volumes: bool) -> String {
        let mut s = self.text.clone();
        if !self.has('Q') && !self.has('V') {
            s.push('Q');
        }
        if !self.has('J') {
            s.push('J');
        }
        if has_extra_points && !self.has('i') {
            s.push('i');
        }
        if has_region_volumes && !self.has_bare('a') {
            s.push('a');
        }
        s
    }
}

fn is_digit(c: Option<char>) -> bool {
    c.is_some_and(|c| c.is_ascii_digit())
}

fn starts_number(c: Option<char>) -> bool {
    c.is_some_and(|c| c.is_ascii_digit() || c == '.')
}

struct Cursor<'a> {
    chars: &'a [char],
    pos: usize,
}

impl Cursor<'_> {
    fn peek(&self) -> Option<char> {
        self.chars.get(self.pos).copied()
    }

    fn take(&mut self, arg: &mut String) {
        if let Some(c) = self.peek() {
            arg.push(c);
            self.pos += 1;
        }
    }

    /// `[0-9.]+` when the next char starts a number.
    fn plain_number(&mut self, arg: &mut String) {
        if starts_number(self.peek()) {
            while starts_number(self.peek()) {
                self.take(arg);
            }
        }
    }

    /// `[0-9.e+-]+` when the next char starts a number (TetGen's -a, -S, -T, -x).
    fn exp_number(&mut self, arg: &mut String) {
        if starts_number(self.peek()) {
            while self.peek().is_some_and(|c| c.is_ascii_digit() || matches!(c, '.' | 'e' | '+' | '-')) {
                self.take(arg);
            }
        }
    }

    fn digit_in(&mut self, lo: char, hi: char, arg: &mut String) {
        if self.peek().is_some_and(|c| c >= lo && c <= hi) {
            self.take(arg);
        }
    }

    fn slash(&mut self, arg: &mut String) -> bool {
        if matches!(self.peek(), Some('/') | Some(',')) {
            self.take(arg);
            true
        } else {
            false
        }
    }
}

/// Letters TetGen 1.5 knows that take no argument.
const PLAIN: &str = "sAidcmlLzfenvgkJBNEFICQVrb";

/// Parses a switch string. Errors name the offending character and its position.
pub(crate) fn parse(input: &str) -> Result<Switches, String> {
    let text = input.strip_prefix('-').unwrap_or(input).to_string();
    if text.len() > 500 {
        return Err(format!("the switch string is {} characters long; TetGen accepts at most 500", text.len()));
    }
    let chars: Vec<char> = text.chars().collect();
    let mut cur = Cursor { chars: &chars, pos: 0 };
    let mut list = Vec::new();
    while let Some(letter) = cur.peek() {
        let at = cur.pos;
        cur.pos += 1;
        let mut arg = String::new();
        match letter {
            'p' => cur.plain_number(&mut arg),
            'Y' => {
                if is_digit(cur.peek()) {
                    cur.take(&mut arg);
                }
                if cur.slash(&mut arg) && is_digit(cur.peek()) {
                    cur.take(&mut arg);
                }
            }
            'q' => {
                cur.plain_number(&mut arg);
                for _ in 0..2 {
                    if cur.slash(&mut arg) {
                        cur.plain_number(&mut arg);
                    }
                }
            }
            'R' => {
                if is_digit(cur.peek()) {
                    cur.take(&mut arg);
                }
                if cur.slash(&mut arg) {
                    cur.plain_number(&mut arg);
                }
            }
            'w' => {
                if is_digit(cur.peek()) {
                    cur.take(&mut arg);
                }
            }
            'a' | 'S' | 'T' | 'x' => cur.exp_number(&mut arg),
            'D' => cur.digit_in('1', '3', &mut arg),
            'M' => {
                cur.digit_in('0', '1', &mut arg);
                if cur.slash(&mut arg) {
                    cur.digit_in('0', '1', &mut arg);
                }
            }
            'X' => {
                if cur.peek() == Some('1') {
                    cur.take(&mut arg);
                }
            }
            'o' => {
                if cur.peek() == Some('2') {
                    cur.take(&mut arg);
                }
                if cur.slash(&mut arg) {
                    cur.plain_number(&mut arg);
                }
            }
            'O' => {
                if is_digit(cur.peek()) {
                    cur.take(&mut arg);
                }
                if cur.slash(&mut arg) {
                    cur.digit_in('0', '7', &mut arg);
                }
            }
            c if PLAIN.contains(c) => {}
            c => {
                return Err(format!(
                    "unknown TetGen switch '{c}' at position {at} of \"{text}\" (TetGen 1.5 switches: \
                     p Y q a A r R i m S T d c M X O o w z f e n k g v J B N E F I C Q V x D s l L)"
                ));
            }
        }
        list.push(Switch { letter, arg });
    }
    let switches = Switches { text, list };
    check_supported(&switches)?;
    Ok(switches)
}

/// Switches this binding cannot honour: they need inputs it does not pass, write files, or
/// suppress the output it returns.
fn check_supported(s: &Switches) -> Result<(), String> {
    for sw in &s.list {
        let why = match sw.letter {
            'r' => Some("-r refines an existing tetrahedral mesh, which this binding does not pass"),
            'm' => Some("-m needs a background mesh or point metrics, which this binding does not pass"),
            'w' => Some("-w needs point weights, which this binding does not pass"),
            'g' | 'k' => {
                Some("-g / -k write Medit / VTK files into the working folder; write the returned mesh instead")
            }
            'N' | 'E' | 'I' => Some("-N / -E / -I suppress the points or tetrahedra that this binding returns"),
            'o' if sw.arg.starts_with('2') => {
                Some("-o2 (10-node tetrahedra) is not supported: tets are returned with 4 corners")
            }
            'b' => Some("-b is disabled in the packaged TetGen 1.5 sources"),
            _ => None,
        };
        if let Some(why) = why {
            return Err(format!("switch '{}' in \"{}\": {why}", sw.letter, s.text));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn letters(s: &str) -> String {
        parse(s).unwrap().list.iter().map(|s| s.letter).collect()
    }

    #[test]
    fn numbers_are_arguments_not_switches() {
        assert_eq!(letters("pYq1.4a0.5AQ"), "pYqaAQ");
        let sw = parse("pq1.2/15a1e-3e").unwrap();
        // TetGen's -a consumes 'e', '+', '-': "1e-3e" is all argument.
        assert_eq!(sw.list[1], Switch { letter: 'q', arg: "1.2/15".into() });
        assert_eq!(sw.list[2], Switch { letter: 'a', arg: "1e-3e".into() });
        assert_eq!(sw.list.len(), 3);
        // -q's argument has no exponent: the 'e' after it is the edges switch.
        assert_eq!(letters("q1.4e"), "qe");
        assert_eq!(letters("-pYO2/7T1e-10"), "pYOT");
    }

    #[test]
    fn bare_and_numbered_a_are_told_apart() {
        let sw = parse("pa0.1").unwrap();
        assert!(sw.has('a') && !sw.has_bare('a'));
        assert!(parse("pAa").unwrap().has_bare('a'));
    }

    #[test]
    fn effective_adds_quiet_keep_points_and_needed_switches() {
        assert_eq!(parse("pq").unwrap().effective(false, false), "pqQJ");
        assert_eq!(parse("pqV").unwrap().effective(false, false), "pqVJ");
        assert_eq!(parse("-pQJ").unwrap().effective(true, true), "pQJia");
        assert_eq!(parse("pia").unwrap().effective(true, true), "piaQJ");
        assert_eq!(parse("pa2").unwrap().effective(false, true), "pa2QJa");
    }

    #[test]
    fn unknown_and_unsupported_switches_are_refused_with_reason() {
        let e = parse("pq1.4u").unwrap_err();
        assert!(e.contains("'u'") && e.contains("position 5"), "{e}");
        assert!(parse("p q").unwrap_err().contains("' '"));
        assert!(parse("pr").unwrap_err().contains("-r"));
        assert!(parse("po2").unwrap_err().contains("-o2"));
        assert!(parse("pk").unwrap_err().contains("VTK"));
        assert!(parse("pO2").is_ok(), "-O2 (optimisation level) is fine");
        assert!(parse(&"p".repeat(600)).is_err());
    }
}
