//! The README's and the docs' relative links resolve to files of the repository, and no source
//! file cites a design note that a clone does not have.

use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The Markdown files a reader starts from: the README and everything in `docs/`.
fn documents() -> Vec<PathBuf> {
    let mut out = vec![root().join("README.md")];
    for entry in std::fs::read_dir(root().join("docs")).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "md") {
            out.push(path);
        }
    }
    out
}

/// The targets of `[text](target)` and `![alt](target)` links in `text` that are relative paths
/// (no scheme, not an in-page anchor), without any `#fragment`.
fn relative_links(text: &str) -> Vec<String> {
    let mut links = Vec::new();
    let mut rest = text;
    while let Some(at) = rest.find("](") {
        rest = &rest[at + 2..];
        let Some(end) = rest.find(')') else { break };
        let target = rest[..end].split('#').next().unwrap_or("").trim();
        if !target.is_empty() && !target.contains("://") && !target.starts_with("mailto:") {
            links.push(target.to_string());
        }
        rest = &rest[end..];
    }
    links
}

#[test]
fn link_extraction_finds_relative_targets_only() {
    let text = "see [a](docs/a.md#part), ![b](img/b.png), [c](https://x.org/c) and [d](#top)";
    assert_eq!(relative_links(text), ["docs/a.md", "img/b.png"]);
}

#[test]
fn every_relative_link_of_the_readme_and_the_docs_resolves() {
    let mut broken = Vec::new();
    let documents = documents();
    assert!(documents.iter().any(|d| d.ends_with("docs/design.md")));
    for document in documents {
        let text = std::fs::read_to_string(&document).unwrap();
        let folder = document.parent().unwrap();
        for link in relative_links(&text) {
            if !folder.join(&link).exists() {
                broken.push(format!("{}: {link}", document.display()));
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
