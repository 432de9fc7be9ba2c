//! The doc check (issue 12): the documentation cannot rot unnoticed.
//!
//! The rules are written for authors at the top of `docs/README.md`:
//! - every relative link of every `.md` file of the repository reaches a file
//!   of the repository (and an anchor a heading of that page), and every
//!   `.md` path named in backticks exists;
//! - every `trackbus ...` / `trackbus-<name> ...` command in a `sh`, `bash`,
//!   `shell` or `console` block of README.md and `docs/*.md` parses against
//!   the real binary (run with `--help` appended: an unknown subcommand or
//!   option, or a value that does not parse, fails);
//! - every line of a ```` ```sh run ```` block runs, and exits 0 (or the `# exit N`
//!   it names), in a scratch lab directory next to a running demo lab;
//! - the driver of `docs/writing-a-driver.md` works as the page says;
//! - every ```` ```toml ```` block that is a lab file or a piece of one
//!   (its first table is a lab file's) passes the real lab parser, a piece
//!   made whole as the rules say.

#![allow(clippy::unwrap_used, clippy::expect_used)] // tests unwrap: a failure is the report

use std::collections::{BTreeSet, HashMap};
use std::net::UdpSocket;
use std::path::{Component, Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use trackbus_tests::{TestBus, bin, wait_for};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// Every `.md` file of the repository, outside build output and hidden
/// directories (virtual environments, `.git`).
fn markdown_files() -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let path = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with('.') || name == "target" || name == "node_modules" {
                continue;
            }
            match e.file_type() {
                Ok(t) if t.is_dir() => walk(&path, out),
                Ok(t) if t.is_file() && name.ends_with(".md") => out.push(path),
                _ => {}
            }
        }
    }
    let mut out = Vec::new();
    walk(&root(), &mut out);
    out.sort();
    out
}

/// The pages whose commands are checked: README.md and docs/**.md.
fn command_pages() -> Vec<PathBuf> {
    let docs = root().join("docs");
    markdown_files()
        .into_iter()
        .filter(|p| p == &root().join("README.md") || p.starts_with(&docs))
        .collect()
}

fn rel(p: &Path) -> String {
    p.strip_prefix(root()).unwrap_or(p).display().to_string()
}

/// A fenced block: its info string, and its lines with their line numbers.
struct Block {
    info: String,
    lines: Vec<(usize, String)>,
}

/// Splits a page into the lines outside fences (with line numbers) and its
/// fenced blocks.
fn parse_page(text: &str) -> (Vec<(usize, String)>, Vec<Block>) {
    let mut prose = Vec::new();
    let mut blocks = Vec::new();
    let mut open: Option<(String, Block)> = None;
    for (i, line) in text.lines().enumerate() {
        let n = i + 1;
        let trimmed = line.trim_start();
        let fence = ["```", "~~~"].into_iter().find(|f| trimmed.starts_with(f));
        match (&mut open, fence) {
            (None, Some(f)) => {
                let marker: String = trimmed.chars().take_while(|c| f.starts_with(*c)).collect();
                let info = trimmed[marker.len()..].trim().to_owned();
                open = Some((
                    marker,
                    Block {
                        info,
                        lines: Vec::new(),
                    },
                ));
            }
            (Some((marker, _)), Some(_))
                if trimmed.starts_with(marker.as_str())
                    && trimmed[marker.len()..].trim().is_empty() =>
            {
                blocks.push(open.take().unwrap().1);
            }
            (Some((_, block)), _) => block.lines.push((n, line.to_owned())),
            (None, None) => prose.push((n, line.to_owned())),
        }
    }
    (prose, blocks)
}

/// A line with its inline code spans removed (links in code are not links).
fn without_code(line: &str) -> String {
    let mut out = String::new();
    let mut in_code = false;
    for c in line.chars() {
        if c == '`' {
            in_code = !in_code;
        } else if !in_code {
            out.push(c);
        }
    }
    out
}

/// The inline code spans of a line.
fn code_spans(line: &str) -> Vec<String> {
    line.split('`')
        .enumerate()
        .filter(|(i, _)| i % 2 == 1)
        .map(|(_, s)| s.to_owned())
        .collect()
}

/// Link destinations of a prose line: `[text](dest)`, `![alt](dest)` and
/// reference definitions `[label]: dest`.
fn links(line: &str) -> Vec<String> {
    let line = without_code(line);
    let mut out = Vec::new();
    let bytes = line.as_bytes();
    let mut i = 0;
    while let Some(at) = line[i..].find("](") {
        let start = i + at + 2;
        let mut depth = 1;
        let mut end = start;
        while end < bytes.len() {
            match bytes[end] {
                b'(' => depth += 1,
                b')' => {
                    depth -= 1;
                    if depth == 0 {
                        break;
                    }
                }
                _ => {}
            }
            end += 1;
        }
        let dest = line[start..end.min(line.len())].trim();
        // `[text](dest "title")`
        let dest = dest.split_whitespace().next().unwrap_or("");
        let dest = dest.trim_start_matches('<').trim_end_matches('>');
        if !dest.is_empty() {
            out.push(dest.to_owned());
        }
        i = end.min(line.len());
    }
    let t = line.trim_start();
    if t.starts_with('[')
        && let Some(close) = t.find("]:")
        && !t[..close].contains('(')
        && let Some(dest) = t[close + 2..].split_whitespace().next()
    {
        out.push(dest.to_owned());
    }
    out
}

/// GitHub's anchor of a heading: lower case, punctuation dropped, spaces
/// to `-`; a repeated heading gets `-1`, `-2`, ...
fn anchors(text: &str) -> BTreeSet<String> {
    let (prose, _) = parse_page(text);
    let mut seen: HashMap<String, usize> = HashMap::new();
    let mut out = BTreeSet::new();
    for (_, line) in prose {
        let t = line.trim_start();
        let hashes = t.chars().take_while(|c| *c == '#').count();
        if !(1..=6).contains(&hashes) || !t[hashes..].starts_with(' ') {
            continue;
        }
        let title = t[hashes..].trim().trim_end_matches('#').trim();
        // Link text only: `[text](dest)` → `text`.
        let mut plain = String::new();
        let mut rest = title;
        while let Some(open) = rest.find('[') {
            match rest[open..].find("](") {
                Some(mid) => {
                    let close = rest[open + mid..].find(')').map(|c| open + mid + c);
                    plain.push_str(&rest[..open]);
                    plain.push_str(&rest[open + 1..open + mid]);
                    rest = close.map_or("", |c| &rest[c + 1..]);
                }
                None => break,
            }
        }
        plain.push_str(rest);
        let slug: String = plain
            .to_lowercase()
            .chars()
            .filter_map(|c| match c {
                ' ' => Some('-'),
                c if c.is_alphanumeric() || c == '-' || c == '_' => Some(c),
                _ => None,
            })
            .collect();
        let n = seen.entry(slug.clone()).or_insert(0);
        out.insert(if *n == 0 {
            slug.clone()
        } else {
            format!("{slug}-{n}")
        });
        *n += 1;
    }
    out
}

/// `path` with `.` and `..` resolved, without touching the file system.
fn normalize(path: &Path) -> PathBuf {
    let mut out = PathBuf::new();
    for c in path.components() {
        match c {
            Component::ParentDir => {
                out.pop();
            }
            Component::CurDir => {}
            c => out.push(c),
        }
    }
    out
}

/// What is wrong with link `dest` of `page`, if anything.
fn check_link(page: &Path, page_text: &str, dest: &str) -> Option<String> {
    if dest.contains("://") || dest.starts_with("mailto:") {
        return None;
    }
    let (path, anchor) = match dest.split_once('#') {
        Some((p, a)) => (p, Some(a)),
        None => (dest, None),
    };
    let (target, text) = if path.is_empty() {
        (page.to_path_buf(), page_text.to_owned())
    } else {
        if path.starts_with('/') {
            return Some(format!(
                "{dest}: an absolute path is outside the repository"
            ));
        }
        let target = normalize(&page.parent().unwrap().join(path));
        if !target.starts_with(root()) {
            return Some(format!("{dest}: points outside the repository"));
        }
        if !target.exists() {
            return Some(format!("{dest}: no such file {}", rel(&target)));
        }
        let text = if target.is_file() && path.ends_with(".md") {
            std::fs::read_to_string(&target).unwrap_or_default()
        } else {
            String::new()
        };
        (target, text)
    };
    match anchor {
        Some(a) if target.extension().is_some_and(|e| e == "md") => {
            let known = anchors(&text);
            (!known.contains(a)).then(|| {
                format!(
                    "{dest}: {} has no heading with anchor #{a} (it has: {})",
                    rel(&target),
                    known.into_iter().collect::<Vec<_>>().join(", ")
                )
            })
        }
        _ => None,
    }
}

#[test]
fn every_link_in_every_markdown_file_resolves_inside_the_repository() {
    let files = markdown_files();
    assert!(files.len() > 10, "found only {files:?}");
    let mut problems = Vec::new();
    let mut checked = 0;
    for page in &files {
        let text = std::fs::read_to_string(page).unwrap();
        let (prose, _) = parse_page(&text);
        for (n, line) in &prose {
            for dest in links(line) {
                checked += 1;
                if let Some(p) = check_link(page, &text, &dest) {
                    problems.push(format!("{}:{n}: {p}", rel(page)));
                }
            }
            // A file named in backticks, like `docs/lab.md`, must exist too
            // (next to the page, or from the repository's root).
            for span in code_spans(line) {
                if span.ends_with(".md") && span.contains('/') && !span.contains(' ') {
                    let here = normalize(&page.parent().unwrap().join(&span));
                    let from_root = normalize(&root().join(&span));
                    let inside = |p: &Path| p.starts_with(root()) && p.exists();
                    if !inside(&here) && !inside(&from_root) {
                        problems.push(format!(
                            "{}:{n}: `{span}` names a file the repository does not have",
                            rel(page)
                        ));
                    }
                }
            }
        }
    }
    assert!(
        checked > 50,
        "only {checked} links found: is the parser right?"
    );
    assert!(
        problems.is_empty(),
        "{} broken links (rules: docs/README.md):\n{}",
        problems.len(),
        problems.join("\n")
    );
}

/// One command of a page.
#[derive(Debug, Clone)]
struct DocCommand {
    /// `page:line`.
    at: String,
    /// The whole line, for `sh -c`.
    line: String,
    /// The `trackbus*` invocations in it: program name and arguments.
    invocations: Vec<(String, Vec<String>)>,
    /// From a ```` ```sh run ```` block.
    run: bool,
    /// `# exit N`; 0 without.
    expect_exit: i32,
}

/// Shell words of `s`: whitespace-separated, with '…' and "…" quoting and
/// `#` comments; operators (`&&`, `||`, `;`, `|`, redirections) as words of
/// their own.
fn shell_words(s: &str) -> Vec<String> {
    let mut words = Vec::new();
    let mut cur = String::new();
    let mut has = false;
    let mut chars = s.chars().peekable();
    while let Some(c) = chars.next() {
        match c {
            '\'' | '"' => {
                has = true;
                for q in chars.by_ref() {
                    if q == c {
                        break;
                    }
                    cur.push(q);
                }
            }
            '\\' => {
                if let Some(n) = chars.next() {
                    cur.push(n);
                    has = true;
                }
            }
            '#' if !has => break,
            c if c.is_whitespace() => {
                if has {
                    words.push(std::mem::take(&mut cur));
                    has = false;
                }
            }
            ';' | '|' | '&' | '>' | '<' => {
                // `2>&1`, `2>file`: the digits belong to the redirection.
                let fd = (c == '>' || c == '<') && has && cur.chars().all(|d| d.is_ascii_digit());
                let mut op = if fd {
                    has = false;
                    std::mem::take(&mut cur)
                } else {
                    if has {
                        words.push(std::mem::take(&mut cur));
                        has = false;
                    }
                    String::new()
                };
                op.push(c);
                while let Some(&n) = chars.peek() {
                    if matches!(n, '|' | '&' | '>') {
                        op.push(n);
                        chars.next();
                    } else {
                        break;
                    }
                }
                words.push(op);
            }
            c => {
                cur.push(c);
                has = true;
            }
        }
    }
    if has {
        words.push(cur);
    }
    words
}

/// The `trackbus*` invocations of a shell line.
fn invocations(line: &str) -> Vec<(String, Vec<String>)> {
    let words = shell_words(line);
    let mut out = Vec::new();
    let mut segment: Vec<String> = Vec::new();
    let mut flush = |segment: &mut Vec<String>| {
        let mut words = std::mem::take(segment).into_iter();
        if let Some(program) = words.next() {
            let name = Path::new(&program)
                .file_name()
                .map(|n| n.to_string_lossy().into_owned())
                .unwrap_or_default();
            if name == "trackbus" || name.starts_with("trackbus-") {
                out.push((name, words.collect()));
            }
        }
    };
    let mut skip_next = false;
    for w in words {
        if skip_next {
            skip_next = false;
            continue;
        }
        match w.as_str() {
            "&&" | "||" | ";" | "|" | "&" => flush(&mut segment),
            // A redirection (`>`, `>>`, `2>`, `2>&`, `<`) and its file or fd.
            w if w
                .trim_start_matches(|c: char| c.is_ascii_digit())
                .starts_with(['>', '<']) =>
            {
                skip_next = true;
            }
            _ => segment.push(w),
        }
    }
    flush(&mut segment);
    out
}

/// Every checked command of README.md and docs/*.md.
fn doc_commands() -> Vec<DocCommand> {
    let mut out = Vec::new();
    for page in command_pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        let (_, blocks) = parse_page(&text);
        for b in blocks {
            let mut info = b.info.split_whitespace();
            let lang = info.next().unwrap_or("");
            if !matches!(lang, "sh" | "bash" | "shell" | "console") {
                continue;
            }
            let run = info.any(|w| w == "run");
            let mut pending: Option<(usize, String)> = None;
            for (n, raw) in b.lines {
                let (start, mut line) = match pending.take() {
                    Some((s, acc)) => (s, format!("{acc} {}", raw.trim())),
                    None => (n, raw.trim().to_owned()),
                };
                if let Some(cont) = line.strip_suffix('\\') {
                    pending = Some((start, cont.trim_end().to_owned()));
                    continue;
                }
                if let Some(l) = line.strip_prefix("$ ") {
                    line = l.to_owned();
                }
                if line.is_empty() || line.starts_with('#') || line.ends_with("# not checked") {
                    continue;
                }
                let expect_exit = line
                    .rsplit_once("# exit ")
                    .and_then(|(_, n)| n.trim().parse().ok())
                    .unwrap_or(0);
                let inv = invocations(&line);
                if inv.is_empty() && !run {
                    continue;
                }
                out.push(DocCommand {
                    at: format!("{}:{start}", rel(&page)),
                    line,
                    invocations: inv,
                    run,
                    expect_exit,
                });
            }
        }
    }
    out
}

/// Runs `cmd` (killed after `deadline`: a hang is a failure, not a wait);
/// returns its exit code (None: killed) and its output.
fn run_with_deadline(cmd: &mut Command, deadline: Duration) -> (Option<i32>, String) {
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn");
    let end = Instant::now() + deadline;
    let code = loop {
        match child.try_wait() {
            Ok(Some(s)) => break s.code(),
            Ok(None) if Instant::now() < end => std::thread::sleep(Duration::from_millis(20)),
            _ => {
                let _ = child.kill();
                let _ = child.wait();
                break None;
            }
        }
    };
    let out = child.wait_with_output().expect("output");
    (
        code,
        format!(
            "{}{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        ),
    )
}

#[test]
fn the_extractor_finds_commands_in_chains_pipes_and_redirections() {
    assert_eq!(
        invocations("cargo build --release && ./target/release/trackbus up"),
        vec![("trackbus".to_owned(), vec!["up".to_owned()])]
    );
    assert_eq!(
        invocations("trackbus up --print-demo > lab.toml   # the demo lab"),
        vec![(
            "trackbus".to_owned(),
            vec!["up".to_owned(), "--print-demo".to_owned()]
        )]
    );
    assert_eq!(
        invocations("trackbus status --json 2>&1 | head -3 || echo 'trackbus failed'"),
        vec![(
            "trackbus".to_owned(),
            vec!["status".to_owned(), "--json".to_owned()]
        )]
    );
    assert_eq!(
        invocations(r#"trackbus-vrpn --tracker "Rigid 0@host" --rate 240"#),
        vec![(
            "trackbus-vrpn".to_owned(),
            vec![
                "--tracker".into(),
                "Rigid 0@host".into(),
                "--rate".into(),
                "240".into()
            ]
        )]
    );
    assert!(invocations("echo trackbus").is_empty());
    let page = "# A page\n\n## The `exec` contract\n\n## Units, axes: the order\n\n## A\n\n## A\n";
    let a = anchors(page);
    for want in [
        "a-page",
        "the-exec-contract",
        "units-axes-the-order",
        "a",
        "a-1",
    ] {
        assert!(a.contains(want), "{want} not in {a:?}");
    }
    assert_eq!(
        links("see [lab](lab.md#queues) and `[not](a link)` and [x](<y.md>)"),
        vec!["lab.md#queues".to_owned(), "y.md".to_owned()]
    );
}

#[test]
fn every_command_in_the_docs_parses_against_the_real_binaries() {
    let commands = doc_commands();
    let total: usize = commands.iter().map(|c| c.invocations.len()).sum();
    assert!(
        total > 20,
        "only {total} commands found: is the extractor right?"
    );
    let dir = std::env::temp_dir().join(format!("trackbus-docs-parse-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut problems = Vec::new();
    let mut programs = BTreeSet::new();
    for c in &commands {
        for (program, args) in &c.invocations {
            programs.insert(program.clone());
            let path = bin(program);
            let (code, out) = run_with_deadline(
                Command::new(&path)
                    .args(args)
                    .arg("--help")
                    .current_dir(&dir)
                    .env_remove("TRACKBUS_BUS"),
                Duration::from_secs(60),
            );
            if code != Some(0) {
                let first: Vec<&str> = out.lines().take(3).collect();
                problems.push(format!(
                    "{}: `{program} {}` does not parse: {}",
                    c.at,
                    args.join(" "),
                    first.join(" / ")
                ));
            }
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
    assert!(programs.contains("trackbus"), "{programs:?}");
    assert!(
        problems.is_empty(),
        "{} of {total} commands do not parse (rules: docs/README.md):\n{}",
        problems.len(),
        problems.join("\n")
    );
}

#[test]
fn the_commands_marked_run_run_next_to_a_running_demo_lab() {
    let commands: Vec<DocCommand> = doc_commands().into_iter().filter(|c| c.run).collect();
    assert!(
        commands.len() >= 5,
        "only {} runnable commands",
        commands.len()
    );
    let bus = TestBus::new("docs-run");
    let lab = bus.write("lab.toml", trackbus_support::lab::DEMO_LAB);
    bus.write(
        "registration.toml",
        trackbus_support::lab::DEMO_REGISTRATION,
    );
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    let client = bus.client();
    let mut head = wait_for(
        Duration::from_secs(60),
        "the demo lab's head target",
        || client.target("head").ok(),
    );
    wait_for(Duration::from_secs(30), "a fresh head pose", || {
        head.latest()
            .filter(|r| r.state() == trackbus_schema::PoseState::Ok)
    });
    let bin_dir = bin("trackbus").parent().unwrap().to_path_buf();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    // The status snapshot flows (the fusion service publishes it a moment
    // after its first poses).
    wait_for(Duration::from_secs(60), "trackbus status to answer", || {
        let (code, _) = run_with_deadline(
            Command::new(bin("trackbus"))
                .args(["status", "--json", "--bus", &bus.name])
                .current_dir(&bus.dir),
            Duration::from_secs(30),
        );
        (code == Some(0)).then_some(())
    });
    let mut problems = Vec::new();
    for c in &commands {
        let (code, out) = run_with_deadline(
            Command::new("sh")
                .arg("-c")
                .arg(&c.line)
                .current_dir(&bus.dir)
                .env("PATH", &path)
                .env("TRACKBUS_BUS", &bus.name),
            Duration::from_secs(120),
        );
        if code != Some(c.expect_exit) {
            let tail: Vec<&str> = out.lines().rev().take(30).collect();
            problems.push(format!(
                "{}: `{}` exited {code:?}, not {}:\n    {}",
                c.at,
                c.line,
                c.expect_exit,
                tail.into_iter().rev().collect::<Vec<_>>().join("\n    ")
            ));
        }
    }
    drop(head);
    drop(client);
    let (status, in_time) = up.terminate(Duration::from_secs(20));
    assert!(in_time, "trackbus up did not stop: {}", up.stderr());
    assert!(status.is_some_and(|s| s.success()), "{}", up.stderr());
    assert!(
        problems.is_empty(),
        "{} of {} runnable commands failed (rules: docs/README.md):\n{}",
        problems.len(),
        commands.len(),
        problems.join("\n")
    );
    bus.assert_clean();
}

/// docs/writing-a-driver.md: the example driver, run by `trackbus up` as an
/// `exec` device, publishes what it is sent over UDP and refuses what is
/// not a pose.
#[test]
fn the_example_driver_of_the_guide_runs_as_an_exec_device() {
    let driver = bin("trackbus")
        .parent()
        .unwrap()
        .join("examples/udp_pose_driver");
    assert!(
        driver.is_file(),
        "{} is not built: `cargo test --workspace` builds it (or `cargo build -p trackbus_support --examples`)",
        driver.display()
    );
    let port = UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let bus = TestBus::new("docs-exec");
    let lab = bus.write(
        "lab.toml",
        &format!(
            "[devices.my-tracker]\ndriver = \"exec\"\ncommand = {:?}\nargs = [\"--listen\", \"127.0.0.1:{port}\"]\nrate_hz = 100\n\n[targets.my-thing]\ndevice = \"my-tracker\"\nsensor = 0\n",
            driver.display().to_string()
        ),
    );
    let mut up = bus.spawn(
        "trackbus",
        &["up", "--no-ui", "--bus", &bus.name, lab.to_str().unwrap()],
    );
    let client = bus.client();
    let mut thing = wait_for(Duration::from_secs(60), "the target my-thing", || {
        client.target("my-thing").ok()
    });
    let sender = UdpSocket::bind("127.0.0.1:0").unwrap();
    let to = format!("127.0.0.1:{port}");
    // Good lines and bad ones in turn: a non-unit quaternion, NaN, too few
    // numbers, a sensor beyond 31. Only the good pose may come out.
    let bad = [
        "0 5 5 5 2 0 0 0",
        "0 nan 5 5 1 0 0 0",
        "0 5 5",
        "40 5 5 5 1 0 0 0",
    ];
    let mut sent_bad = 0;
    let r = wait_for(Duration::from_secs(60), "the pose sent over UDP", || {
        let _ = sender.send_to(b"0 0.1 0.2 0.5 1 0 0 0", &to);
        let _ = sender.send_to(bad[sent_bad % bad.len()].as_bytes(), &to);
        sent_bad += 1;
        let r = thing.latest()?;
        assert!(
            (r.pose.pos_m[0] - 5.0).abs() > 1.0,
            "a refused line was published: {r:?}"
        );
        (r.state() == trackbus_schema::PoseState::Ok).then_some(r)
    });
    for (got, want) in r.pose.pos_m.iter().zip([0.1, 0.2, 0.5]) {
        assert!((got - want).abs() < 1e-9, "{:?}", r.pose.pos_m);
    }
    drop(thing);
    drop(client);
    let (status, in_time) = up.terminate(Duration::from_secs(20));
    assert!(in_time, "trackbus up did not stop: {}", up.stderr());
    assert!(status.is_some_and(|s| s.success()), "{}", up.stderr());
    bus.assert_clean();
}

/// The first table header of a TOML block (`[lab]`, `[devices.cam.blob]`,
/// `[[photodiode]]`), comments and keys before it skipped.
fn first_table(lines: &[(usize, String)]) -> Option<String> {
    lines.iter().map(|(_, l)| l.trim()).find_map(|l| {
        l.starts_with('[')
            .then(|| l.split('#').next().unwrap_or(l).trim().to_owned())
    })
}

/// Whether a ```toml block is a lab file or a piece of one: its first table
/// is one of the lab file's own (`[lab]`, `[fusion]`, `[restart]`,
/// `[devices.…]`, `[targets.…]`, `[outputs.…]`, `[bridge]`). Other TOML
/// (`[dependencies]` of a Cargo.toml, `[systems.…]` of a registration file,
/// `[[photodiode]]` of a photodiode layout) is another file's.
fn is_lab_block(lines: &[(usize, String)]) -> bool {
    let Some(t) = first_table(lines) else {
        return false;
    };
    let name = t.trim_start_matches('[').trim_end_matches(']').trim();
    let top = name.split('.').next().unwrap_or("").trim();
    !t.starts_with("[[")
        && matches!(
            top,
            "lab" | "fusion" | "restart" | "devices" | "targets" | "outputs" | "bridge"
        )
}

/// A lab fragment made a whole lab: a device whose `driver` the block does
/// not set takes the driver its section names (`[devices.cam.blob.v4l2]` is a
/// `blob` device); a device a target, an output or the bridge names that
/// the block does not define is added as a simulated one (`driver =
/// "sim"`), and so is a target an output names.
fn complete_lab(text: &str) -> Result<String, String> {
    const DRIVERS: [&str; 6] = ["sim", "fastrak", "marg", "vrpn", "lighthouse", "blob"];
    let mut doc: toml::Table = text.parse().map_err(|e| format!("not TOML: {e}"))?;
    let devices = doc
        .entry("devices")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(devices) = devices.as_table_mut() {
        for (id, device) in devices.iter_mut() {
            let Some(device) = device.as_table_mut() else {
                continue;
            };
            if device.contains_key("driver") {
                continue;
            }
            let named: Vec<&str> = DRIVERS
                .into_iter()
                .filter(|d| device.get(*d).is_some_and(toml::Value::is_table))
                .collect();
            match named.as_slice() {
                [d] => {
                    device.insert("driver".into(), (*d).into());
                }
                _ => {
                    return Err(format!(
                        "device {id} has no driver and no one driver section"
                    ));
                }
            }
        }
    }
    // Devices and targets named but not defined by the block.
    let mut named_devices = BTreeSet::new();
    let mut named_targets = BTreeSet::new();
    let strings = |v: Option<&toml::Value>| -> Vec<String> {
        match v {
            Some(toml::Value::String(s)) => vec![s.clone()],
            Some(toml::Value::Array(a)) => a
                .iter()
                .filter_map(|x| x.as_str().map(str::to_owned))
                .collect(),
            _ => Vec::new(),
        }
    };
    if let Some(targets) = doc.get("targets").and_then(toml::Value::as_table) {
        for t in targets.values() {
            named_devices.extend(strings(t.get("device")));
            named_devices.extend(strings(t.get("devices")));
            if let Some(optical) = t.get("optical") {
                named_devices.extend(strings(optical.get("device")));
            }
        }
    }
    if let Some(outputs) = doc.get("outputs").and_then(toml::Value::as_table) {
        for o in outputs.values().filter_map(toml::Value::as_table) {
            named_targets.extend(strings(o.get("targets")));
            for sender in o.values().filter_map(toml::Value::as_table) {
                named_targets.extend(strings(sender.get("targets")));
            }
        }
    }
    if let Some(bridge) = doc.get("bridge") {
        named_devices.extend(strings(bridge.get("devices")));
        named_targets.extend(strings(bridge.get("targets")));
    }
    let targets = doc
        .entry("targets")
        .or_insert_with(|| toml::Value::Table(toml::Table::new()));
    if let Some(targets) = targets.as_table_mut() {
        for t in named_targets {
            if !targets.contains_key(&t) {
                let mut target = toml::Table::new();
                target.insert("device".into(), "doc-check-sim".into());
                targets.insert(t, toml::Value::Table(target));
                named_devices.insert("doc-check-sim".into());
            }
        }
    }
    if let Some(devices) = doc.get_mut("devices").and_then(toml::Value::as_table_mut) {
        for d in named_devices {
            if !devices.contains_key(&d) {
                let mut device = toml::Table::new();
                device.insert("driver".into(), "sim".into());
                devices.insert(d, toml::Value::Table(device));
            }
        }
    }
    toml::to_string(&doc).map_err(|e| e.to_string())
}

#[test]
fn fragments_are_completed_into_a_lab() {
    let lines = |s: &str| -> Vec<(usize, String)> {
        s.lines()
            .enumerate()
            .map(|(i, l)| (i + 1, l.to_owned()))
            .collect()
    };
    assert!(is_lab_block(&lines("# a lab\n[devices.cam.blob]\nx = 1")));
    assert!(is_lab_block(&lines("[lab]\nname = \"x\"")));
    assert!(!is_lab_block(&lines("[dependencies]\ntrackbus = \"1\"")));
    assert!(!is_lab_block(&lines("[systems.fastrak]")));
    assert!(!is_lab_block(&lines("[[photodiode]]")));
    assert!(!is_lab_block(&lines("filter = 1")));
    let lab = complete_lab("[devices.cam.blob.sim]\n[targets.t]\ndevice = \"other\"\n").unwrap();
    let doc: toml::Table = lab.parse().unwrap();
    assert_eq!(
        doc["devices"]["cam"]["driver"].as_str(),
        Some("blob"),
        "{lab}"
    );
    assert_eq!(
        doc["devices"]["other"]["driver"].as_str(),
        Some("sim"),
        "{lab}"
    );
    // A wrong key is still wrong once completed: the check can fail.
    let wrong = complete_lab("[devices.tracker.sim]\nno_such_key = 1\n").unwrap();
    assert!(trackbus_support::lab::Lab::parse(&wrong, None).is_err());
}

#[test]
fn every_lab_block_in_the_docs_parses_with_the_lab_parser() {
    let mut checked = 0;
    let mut problems = Vec::new();
    for page in command_pages() {
        let text = std::fs::read_to_string(&page).unwrap();
        let (_, blocks) = parse_page(&text);
        for b in blocks {
            let lang = b.info.split_whitespace().next().unwrap_or("");
            if lang != "toml" || !is_lab_block(&b.lines) {
                continue;
            }
            let at = format!("{}:{}", rel(&page), b.lines.first().map_or(0, |l| l.0));
            let skipped = b.info.contains("not checked")
                || b.lines
                    .first()
                    .is_some_and(|(_, l)| l.trim_end().ends_with("# not checked"));
            if skipped {
                continue;
            }
            checked += 1;
            let body: Vec<&str> = b.lines.iter().map(|(_, l)| l.as_str()).collect();
            let body = body.join("\n");
            let result = complete_lab(&body).and_then(|lab| {
                trackbus_support::lab::Lab::parse(&lab, None)
                    .map(|_| ())
                    .map_err(|e| format!("{e}\n--- completed as ---\n{lab}"))
            });
            if let Err(e) = result {
                problems.push(format!("{at}: the lab parser refuses this block: {e}"));
            }
        }
    }
    assert!(
        checked > 10,
        "only {checked} lab blocks found: is the rule right?"
    );
    assert!(
        problems.is_empty(),
        "{} of {checked} lab blocks do not parse (rules: docs/README.md):\n{}",
        problems.len(),
        problems.join("\n\n")
    );
}
