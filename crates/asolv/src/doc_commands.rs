//! Docs that cannot rot: every `asolv ...` command line in the code blocks of README.md and
//! the Markdown files under docs/ must parse with this CLI (no run), so a renamed or removed flag fails the tests
//! until the docs follow. `cargo run ... -p asolv -- ARGS` lines count as `asolv ARGS`.

use std::path::{Path, PathBuf};

use clap::Parser;

use crate::Cli;

/// Words of a shell command line: whitespace-separated, single and double quotes grouping, a
/// word starting with `#` beginning a comment.
fn shell_words(line: &str) -> Vec<String> {
    let (mut words, mut word, mut quote, mut in_word) = (Vec::new(), String::new(), None, false);
    for c in line.chars() {
        match (quote, c) {
            (Some(q), c) if c == q => quote = None,
            (Some(_), c) => word.push(c),
            (None, '"' | '\'') => {
                quote = Some(c);
                in_word = true;
            }
            (None, c) if c.is_whitespace() => {
                if in_word {
                    words.push(std::mem::take(&mut word));
                    in_word = false;
                }
            }
            (None, '#') if !in_word => break,
            (None, c) => {
                word.push(c);
                in_word = true;
            }
        }
    }
    if in_word {
        words.push(word);
    }
    words
}

/// The asolv invocations of a Markdown text: (line number, argv starting with "asolv").
fn commands(markdown: &str) -> Vec<(usize, Vec<String>)> {
    let mut out = Vec::new();
    let (mut in_block, mut pending): (bool, Option<(usize, String)>) = (false, None);
    for (i, line) in markdown.lines().enumerate() {
        if line.trim_start().starts_with("```") {
            in_block = !in_block;
            continue;
        }
        if !in_block {
            continue;
        }
        let (start, mut text) = pending.take().unwrap_or((i + 1, String::new()));
        text.push_str(line.trim());
        if let Some(continued) = text.strip_suffix('\\') {
            pending = Some((start, format!("{continued} ")));
            continue;
        }
        let words = shell_words(&text);
        let argv = match words.first().map(String::as_str) {
            Some("asolv") => Some(words),
            Some("cargo") if words.windows(2).any(|w| w == ["-p", "asolv"]) => {
                words.iter().position(|w| w == "--").map(|dash| std::iter::once("asolv".to_string()).chain(words[dash + 1..].iter().cloned()).collect())
            }
            _ => None,
        };
        out.extend(argv.map(|a| (start, a)));
    }
    out
}

/// README.md, then every `.md` under docs/ (the result folders' READMEs hold the commands
/// that made each table, so they are checked too).
fn documentation() -> Vec<PathBuf> {
    fn markdown_under(dir: &Path, files: &mut Vec<PathBuf>) {
        for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
            let path = entry.unwrap().path();
            if path.is_dir() {
                markdown_under(&path, files);
            } else if path.extension().is_some_and(|x| x == "md") {
                files.push(path);
            }
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let mut files = Vec::new();
    markdown_under(&root.join("docs"), &mut files);
    files.sort();
    files.insert(0, root.join("README.md"));
    files
}

#[test]
fn every_documented_command_parses() {
    let mut failures = Vec::new();
    let mut checked = 0;
    for file in documentation() {
        let text = std::fs::read_to_string(&file).unwrap_or_else(|e| panic!("{}: {e}", file.display()));
        for (line, argv) in commands(&text) {
            checked += 1;
            if let Err(e) = Cli::try_parse_from(&argv) {
                let first = e.to_string().lines().next().unwrap_or_default().to_string();
                failures.push(format!("{}:{line}: {}\n    {first}", file.display(), argv.join(" ")));
            }
        }
    }
    assert!(failures.is_empty(), "{} of {checked} documented commands do not parse:\n{}", failures.len(), failures.join("\n"));
    // The docs show every command at least once, and the extraction found them.
    assert!(checked >= 40, "only {checked} commands found in the docs");
}

#[test]
fn command_lines_are_read_as_a_shell_would() {
    assert_eq!(shell_words(r#"asolv bench --only "encoder vitb14" --json   # a comment"#), ["asolv", "bench", "--only", "encoder vitb14", "--json"]);
    assert_eq!(shell_words("a 'b c'd x#y #e"), ["a", "b cd", "x#y"]);
    let md = "text asolv no\n```sh\nasolv encode a \\\n    --out b\ncargo run --release -p asolv -- demo --json\ncargo test\n```\nasolv outside\n";
    let found = commands(md);
    assert_eq!(found, [(3, vec!["asolv", "encode", "a", "--out", "b"].into_iter().map(String::from).collect()), (5, ["asolv", "demo", "--json"].map(String::from).to_vec())]);
    // A renamed flag is caught.
    assert!(Cli::try_parse_from(["asolv", "encode", "a", "--output", "b"]).is_err());
    assert!(Cli::try_parse_from(["asolv", "encode", "a", "--out", "b"]).is_ok());
}
