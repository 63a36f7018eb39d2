//! `moderate report --check-note`: every number a study's note quotes must be one the report
//! printed. A number is a standalone token of digits (thousands may be grouped by commas,
//! `40,077`), with an optional sign and decimals; it is backed when a number of `report.json` or
//! of `index.md` outside the note rounds to it at its precision (`0.29` matches `0.2904`, `-126`
//! matches `-125.9`). Numbers in code (`` `...` ``, fenced blocks) and link targets are skipped,
//! as is a token joined to letters (`v4`, `Walker2d`, `50k`, `1e6`).

/// A number as written: its value and how many decimals it shows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Quoted {
    pub value: f64,
    pub decimals: usize,
}

/// The prose of a Markdown text without its code spans, fenced blocks and link targets, line
/// by line (so that a finding can name its line).
fn prose_lines(text: &str) -> Vec<String> {
    let mut out = vec![];
    let mut fenced = false;
    for line in text.lines() {
        let fence = line.trim_start().starts_with("```");
        fenced ^= fence;
        if fence || fenced {
            out.push(String::new());
            continue;
        }
        let mut kept = String::new();
        let mut chars = line.chars();
        let mut previous = ' ';
        while let Some(c) = chars.next() {
            // A code span up to the next backtick, a link target up to its closing parenthesis.
            let end = match c {
                '`' => Some('`'),
                '(' if previous == ']' => Some(')'),
                _ => None,
            };
            if let Some(end) = end {
                chars.by_ref().find(|&d| d == end);
            }
            kept.push(if end.is_some() { ' ' } else { c });
            previous = c;
        }
        out.push(kept);
    }
    out
}

/// The numbers of one line of prose.
pub fn numbers(line: &str) -> Vec<Quoted> {
    let chars: Vec<char> = line.chars().collect();
    let joined = |c: char| c.is_alphabetic() || c == '_';
    let mut out = vec![];
    let mut i = 0;
    while i < chars.len() {
        // A hyphenated word (`AVX-512`) is a name, not a quote.
        let hyphenated = i > 1 && chars[i - 1] == '-' && joined(chars[i - 2]);
        let previous = i.checked_sub(1).map(|k| chars[k]);
        if !chars[i].is_ascii_digit() || hyphenated || previous.is_some_and(|c| joined(c) || c.is_ascii_digit()) {
            i += 1;
            continue;
        }
        // A minus sign, not the dash of a range (`0.12-0.48`).
        let negative = matches!(previous, Some('-' | '\u{2212}')) && !(i > 1 && chars[i - 2].is_ascii_alphanumeric());
        let mut digits = String::new();
        let mut j = i;
        loop {
            while j < chars.len() && chars[j].is_ascii_digit() {
                digits.push(chars[j]);
                j += 1;
            }
            // A thousands group: a comma and exactly three digits.
            let group = chars.get(j) == Some(&',')
                && (1..=3).all(|k| chars.get(j + k).is_some_and(|c| c.is_ascii_digit()))
                && !chars.get(j + 4).is_some_and(|c| c.is_ascii_digit());
            if !group {
                break;
            }
            j += 1;
        }
        let mut decimals = 0;
        if chars.get(j) == Some(&'.') && chars.get(j + 1).is_some_and(|c| c.is_ascii_digit()) {
            digits.push('.');
            j += 1;
            while j < chars.len() && chars[j].is_ascii_digit() {
                digits.push(chars[j]);
                decimals += 1;
                j += 1;
            }
        }
        let standalone = !chars.get(j).is_some_and(|&c| joined(c) || c.is_ascii_digit());
        if let (true, Ok(v)) = (standalone, digits.parse::<f64>()) {
            out.push(Quoted { value: if negative { -v } else { v }, decimals });
        }
        i = j.max(i + 1);
    }
    out
}

/// Every number of a report's tables, in full precision: report.json without its figures (the
/// thousands of points drawn, which would back almost any number) and without the note, and
/// the Markdown shown.
pub fn report_numbers(report_json: &str, index_md_without_note: &str) -> Vec<f64> {
    let mut all = vec![];
    fn walk(v: &serde_json::Value, all: &mut Vec<f64>) {
        match v {
            serde_json::Value::Number(n) => all.extend(n.as_f64()),
            serde_json::Value::Array(a) => a.iter().for_each(|x| walk(x, all)),
            serde_json::Value::Object(o) => {
                o.iter().filter(|(k, _)| *k != "figures" && *k != "note").for_each(|(_, x)| walk(x, all))
            }
            // Strings of the report (its notes, titles) hold numbers too, as printed.
            serde_json::Value::String(s) => all.extend(numbers(s).iter().map(|q| q.value)),
            _ => {}
        }
    }
    if let Ok(v) = serde_json::from_str::<serde_json::Value>(report_json) {
        walk(&v, &mut all);
    }
    for line in index_md_without_note.lines() {
        all.extend(numbers(line).iter().map(|q| q.value));
    }
    all
}

/// Whether `printed` shows as `q` at `q`'s precision.
fn rounds_to(printed: f64, q: &Quoted) -> bool {
    let scale = 10f64.powi(q.decimals as i32);
    ((printed * scale).round() - q.value * scale).abs() < 0.5 || (printed - q.value).abs() < 1e-9
}

/// The numbers of `note` that no printed number rounds to: `(line, number as written)`.
pub fn unbacked(note: &str, printed: &[f64]) -> Vec<(usize, String)> {
    let mut out = vec![];
    for (k, line) in prose_lines(note).iter().enumerate() {
        for q in numbers(line) {
            if !printed.iter().any(|&p| rounds_to(p, &q)) {
                out.push((k + 1, format!("{:.*}", q.decimals, q.value)));
            }
        }
    }
    out
}

/// `index.md` without its "About this study" section (the note's own text).
pub fn without_note(index_md: &str) -> String {
    let mut out = String::new();
    let mut in_note = false;
    for line in index_md.lines() {
        if line.starts_with("## ") {
            in_note = line == "## About this study";
        }
        if !in_note {
            out.push_str(line);
            out.push('\n');
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numbers_are_standalone_tokens_with_signs_groups_and_decimals() {
        let got: Vec<(f64, usize)> =
            numbers("P = 0.29 [0.12, 0.48] over 40,077 s, bias -126 ± 37, Walker2d v4 50k 1e6 AVX-512 (3)")
                .iter()
                .map(|q| (q.value, q.decimals))
                .collect();
        assert_eq!(got, [(0.29, 2), (0.12, 2), (0.48, 2), (40077.0, 0), (-126.0, 0), (37.0, 0), (3.0, 0)]);
        assert_eq!(numbers("1,2 and 12,3456")[0].value, 1.0);
    }

    #[test]
    fn code_spans_fences_and_link_targets_are_not_quotes() {
        let note = "A 0.5 `train --steps 99`\n```\nmoderate report 77\n```\n[runs](../x/3/) and 0.25";
        let lines = prose_lines(note);
        let all: Vec<f64> = lines.iter().flat_map(|l| numbers(l)).map(|q| q.value).collect();
        assert_eq!(all, [0.5, 0.25]);
    }

    #[test]
    fn a_number_is_backed_when_a_printed_one_rounds_to_it_and_named_when_not() {
        let printed = report_numbers(
            r#"{"p": 0.2904, "rows": [{"bias": -125.9}], "notes": ["at step 50000"], "figures": [0.3], "note": "0.30"}"#,
            "| MPG | 46.2 ± 26.4 |",
        );
        let note = "P = 0.29, bias -126 at 50000; MPG 46 ± 26.\nBut 0.30 and 3,933 s are not printed.";
        assert_eq!(unbacked(note, &printed), [(2, "0.30".to_string()), (2, "3933".to_string())]);
    }

    #[test]
    fn the_note_section_is_cut_from_index_md() {
        let md = "# r\n## About this study\n\nsays 0.3\n## Table 1\n| 0.29 |\n";
        assert_eq!(without_note(md), "# r\n## Table 1\n| 0.29 |\n");
    }
}
