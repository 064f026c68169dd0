//! The links and images of the README, `docs/*.md` and `reports/**/*.md` resolve: a relative target
//! names a file of the repository and, for a Markdown file, an anchor names one of its headings.
//! Also, no source file cites a design note that a clone does not have.

use std::path::{Path, PathBuf};

/// Link targets with these prefixes leave the repository and are not checked.
const EXTERNAL: [&str; 3] = ["http://", "https://", "mailto:"];

/// The repository's root: the crate's manifest folder.
fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// Pushes every `.md` file under `folder`, at any depth, onto `out`.
fn markdown_under(folder: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(folder).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            markdown_under(&path, out);
        } else if path.extension().is_some_and(|e| e == "md") {
            out.push(path);
        }
    }
}

/// The Markdown files checked: `README.md`, `docs/*.md` and `reports/**/*.md`, sorted.
fn documents() -> Vec<PathBuf> {
    let mut out = vec![root().join("README.md")];
    for entry in std::fs::read_dir(root().join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.is_file() && path.extension().is_some_and(|e| e == "md") {
            out.push(path);
        }
    }
    markdown_under(&root().join("reports"), &mut out);
    out.sort();
    out
}

/// The character and length of the code fence (three or more `` ` `` or `~`) that `line` starts
/// with, and the rest of the line after it; `None` when the line is not a fence.
fn fence_marker(line: &str) -> Option<(char, usize, &str)> {
    let trimmed = line.trim_start_matches(' ');
    if line.len() - trimmed.len() > 3 {
        return None;
    }
    let marker = trimmed.chars().next().filter(|c| *c == '`' || *c == '~')?;
    let rest = trimmed.trim_start_matches(marker);
    let length = trimmed.len() - rest.len();
    (length >= 3).then_some((marker, length, rest))
}

/// The lines of `text` outside fenced code blocks, each with its 1-based line number.
fn unfenced_lines(text: &str) -> Vec<(usize, &str)> {
    let mut out = Vec::new();
    let mut open: Option<(char, usize)> = None;
    for (index, line) in text.lines().enumerate() {
        let marker = fence_marker(line);
        match (open, marker) {
            (None, Some((c, length, _))) => open = Some((c, length)),
            (None, None) => out.push((index + 1, line)),
            (Some((c, length)), Some((closing, closing_length, rest)))
                if closing == c && closing_length >= length && rest.trim().is_empty() =>
            {
                open = None;
            }
            (Some(_), _) => {}
        }
    }
    out
}

/// Where a run of exactly `ticks` backticks starts in `text`, if one does.
fn closing_ticks(text: &str, ticks: usize) -> Option<usize> {
    let bytes = text.as_bytes();
    let mut at = 0;
    while at < bytes.len() {
        if bytes[at] == b'`' {
            let run = bytes[at..].iter().take_while(|b| **b == b'`').count();
            if run == ticks {
                return Some(at);
            }
            at += run;
        } else {
            at += 1;
        }
    }
    None
}

/// `line` without its inline code spans; a backtick run that is never closed stays as text.
fn without_code_spans(line: &str) -> String {
    let mut out = String::new();
    let mut rest = line;
    while let Some(start) = rest.find('`') {
        out.push_str(&rest[..start]);
        let from = &rest[start..];
        let ticks = from.len() - from.trim_start_matches('`').len();
        let body = &from[ticks..];
        match closing_ticks(body, ticks) {
            Some(end) => rest = &body[end + ticks..],
            None => {
                out.push_str(&from[..ticks]);
                rest = body;
            }
        }
    }
    out.push_str(rest);
    out
}

/// The target of a link whose `](` ends just before `rest`: up to the closing parenthesis (nested
/// pairs allowed), without a title or `<…>`; `None` when the parenthesis is never closed.
fn target_of(rest: &str) -> Option<&str> {
    let rest = rest.trim_start_matches(' ');
    if let Some(inner) = rest.strip_prefix('<') {
        return inner.find('>').map(|end| &inner[..end]);
    }
    let mut depth = 0;
    for (at, c) in rest.char_indices() {
        match c {
            '(' => depth += 1,
            ')' if depth == 0 => return Some(&rest[..at]),
            ')' => depth -= 1,
            ' ' | '\t' if depth == 0 => return rest[at..].contains(')').then_some(&rest[..at]),
            _ => {}
        }
    }
    None
}

/// A link or image found in a Markdown file.
#[derive(Debug)]
struct Link {
    /// The 1-based line it is on.
    line: usize,
    /// What it points at, anchor included.
    target: String,
}

/// Every `[text](target)` and `![alt](target)` of a Markdown text, outside fenced code blocks and
/// inline code spans, in order.
fn links(text: &str) -> Vec<Link> {
    let mut out = Vec::new();
    for (line, content) in unfenced_lines(text) {
        let content = without_code_spans(content);
        let mut rest = content.as_str();
        while let Some(at) = rest.find("](") {
            rest = &rest[at + 2..];
            if let Some(target) = target_of(rest) {
                let target = target.to_string();
                out.push(Link { line, target });
            }
        }
    }
    out
}

/// GitHub's anchor for a heading: lowercase, without characters other than letters, digits,
/// spaces, hyphens and underscores (Unicode letters kept), spaces turned into hyphens.
fn slug(heading: &str) -> String {
    heading
        .trim()
        .to_lowercase()
        .chars()
        .filter(|c| c.is_alphanumeric() || matches!(*c, ' ' | '-' | '_'))
        .map(|c| if c == ' ' { '-' } else { c })
        .collect()
}

/// The text of an ATX heading (`#` to `######`, then a space), without a closing run of `#`.
fn heading_text(line: &str) -> Option<&str> {
    let trimmed = line.trim_start_matches(' ');
    if line.len() - trimmed.len() > 3 {
        return None;
    }
    let text = trimmed.trim_start_matches('#');
    let level = trimmed.len() - text.len();
    let spaced = text.is_empty() || text.starts_with([' ', '\t']);
    if !(1..=6).contains(&level) || !spaced {
        return None;
    }
    let text = text.trim();
    let open = text.trim_end_matches('#');
    if open.is_empty() || open.ends_with([' ', '\t']) {
        Some(open.trim_end())
    } else {
        Some(text)
    }
}

/// The anchors of the headings of a Markdown text, in order; a repeated one gets `-1`, `-2`, … as
/// on GitHub.
fn anchors(text: &str) -> Vec<String> {
    let mut out: Vec<String> = Vec::new();
    for (_, line) in unfenced_lines(text) {
        if let Some(heading) = heading_text(line) {
            let base = slug(heading);
            let mut anchor = base.clone();
            let mut repeat = 0;
            while out.contains(&anchor) {
                repeat += 1;
                anchor = format!("{base}-{repeat}");
            }
            out.push(anchor);
        }
    }
    out
}

/// Whether `target`, a link of `document`, resolves inside `root` (canonical): `Ok` for an
/// external link, an existing file or folder, and an anchor that one of a Markdown file's headings
/// has; otherwise why not.
fn check(document: &Path, target: &str, root: &Path) -> Result<(), String> {
    let external = EXTERNAL
        .into_iter()
        .any(|scheme| target.starts_with(scheme));
    if external {
        return Ok(());
    }
    let (path, anchor) = match target.split_once('#') {
        Some((path, anchor)) => (path, Some(anchor)),
        None => (target, None),
    };
    let file = if path.is_empty() {
        document.to_path_buf()
    } else {
        document.parent().unwrap().join(path)
    };
    let file = file
        .canonicalize()
        .map_err(|_| "no such file".to_string())?;
    if !file.starts_with(root) {
        return Err("outside the repository".to_string());
    }
    match anchor {
        Some(anchor) if file.extension().is_some_and(|e| e == "md") => {
            let text = std::fs::read_to_string(&file).map_err(|e| e.to_string())?;
            if anchors(&text).iter().any(|a| a == anchor) {
                Ok(())
            } else {
                Err(format!("no heading with anchor #{anchor}"))
            }
        }
        _ => Ok(()),
    }
}

#[test]
fn slugs_follow_githubs_rule() {
    assert_eq!(
        slug("Open Inference Protocol (KServe v2)"),
        "open-inference-protocol-kserve-v2"
    );
    assert_eq!(
        slug("Results on cans (`reports/can/`)"),
        "results-on-cans-reportscan"
    );
    assert_eq!(
        slug("Evaluation: the paper's experiments"),
        "evaluation-the-papers-experiments"
    );
    assert_eq!(slug("snake_case and Überblick"), "snake_case-and-überblick");
}

#[test]
fn repeated_headings_get_numbered_anchors() {
    let text = "# A\n## A\n```\n# not a heading\n```\n### A ###\n#hashtag\n";
    assert_eq!(anchors(text), ["a", "a-1", "a-2"]);
}

#[test]
fn links_in_code_are_ignored_and_every_link_of_a_line_is_found() {
    let text = "see [a](docs/a.md#part) and ![b](img/b.png \"title\")\n\
                ```sh\n[c](fenced.md)\n```\n\
                `[d](inline.md)` then [e](#top), [f](https://x.org/f) and [g](<a b.md>)\n";
    let found = links(text);
    let found: Vec<(usize, &str)> = found.iter().map(|l| (l.line, l.target.as_str())).collect();
    assert_eq!(
        found,
        [
            (1, "docs/a.md#part"),
            (1, "img/b.png"),
            (5, "#top"),
            (5, "https://x.org/f"),
            (5, "a b.md"),
        ]
    );
}

#[test]
fn every_link_of_the_readme_the_docs_and_the_reports_resolves() {
    let canonical_root = root().canonicalize().unwrap();
    let documents = documents();
    assert!(documents.iter().any(|d| d.ends_with("docs/design.md")));
    assert!(documents.iter().any(|d| d.ends_with("reports/summary.md")));
    let mut broken = Vec::new();
    for document in &documents {
        let text = std::fs::read_to_string(document).unwrap();
        let name = document.strip_prefix(root()).unwrap_or(document.as_path());
        for link in links(&text) {
            if let Err(why) = check(document, &link.target, &canonical_root) {
                let (line, target) = (link.line, &link.target);
                broken.push(format!("{}:{line}: {target} ({why})", name.display()));
            }
        }
    }
    assert!(broken.is_empty(), "broken links:\n{}", broken.join("\n"));
}

#[test]
fn sources_cite_the_design_notes_in_the_repository() {
    // The conventions live in docs/design.md; a citation of a DESIGN.md outside the repository
    // would send a reader of a clone nowhere.
    fn visit(dir: &Path, found: &mut Vec<String>) {
        for entry in std::fs::read_dir(dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                visit(&path, found);
            } else if path.extension().is_some_and(|e| e == "rs" || e == "proto") {
                let text = std::fs::read_to_string(&path).unwrap();
                if text.contains("DESIGN.md") {
                    found.push(path.display().to_string());
                }
            }
        }
    }
    let mut found = Vec::new();
    for folder in ["src", "proto"] {
        visit(&root().join(folder), &mut found);
    }
    assert!(
        found.is_empty(),
        "cite docs/design.md instead in: {found:?}"
    );
}
