//! The invariants of ARCHITECTURE.md that can be checked from the source,
//! in the manner of rust-analyzer's `tidy`: each check is a pure function of
//! a file's path and text (unit-tested on fixtures below, so each is seen to
//! fail), and one test per invariant runs it over the tracked files.

use serde_json::Value;
use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("the workspace root")
        .to_owned()
}

/// The tracked Rust files, as (path relative to the root, text).
fn sources() -> Vec<(String, String)> {
    let out = Command::new("git")
        .args([
            "ls-files",
            "--cached",
            "--others",
            "--exclude-standard",
            "*.rs",
        ])
        .current_dir(root())
        .output()
        .expect("git ls-files");
    assert!(out.status.success(), "git ls-files failed");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|p| {
            let text = std::fs::read_to_string(root().join(p)).ok()?;
            Some((p.to_owned(), text))
        })
        .collect()
}

/// The code of a line: without a line comment, and `None` for doc and
/// comment lines. (A `//` inside a string cuts it short; the checks below
/// look for tokens a URL never holds.)
fn code(line: &str) -> Option<&str> {
    let t = line.trim_start();
    if t.starts_with("//") {
        return None;
    }
    Some(match line.find("//") {
        Some(i) if !line[..i].contains('"') => &line[..i],
        _ => line,
    })
}

/// Lines of `text` whose code holds one of `needles`, as `path:line: text`.
fn offending(path: &str, text: &str, needles: &[&str]) -> Vec<String> {
    text.lines()
        .enumerate()
        .filter(|(_, l)| code(l).is_some_and(|c| needles.iter().any(|n| c.contains(n))))
        .map(|(i, l)| format!("{path}:{}: {}", i + 1, l.trim()))
        .collect()
}

/// Key strings (the prefix, by value or by name) outside `proto::keys`.
fn key_strings(path: &str, text: &str) -> Vec<String> {
    if path == "proto/src/keys.rs" || path == "proto/src/tests.rs" || path == "tests/it/tidy.rs" {
        return Vec::new();
    }
    offending(path, text, &["\"asor/", "@v3/", "keys::PREFIX"])
}

/// The files that may hold `unsafe`, and why.
const UNSAFE_ALLOWED: [(&str, &str); 2] = [
    (
        "crates/kernels/src/gemm.rs",
        "the bounds-checked wrapper around the raw-pointer `gemm` crate",
    ),
    (
        "crates/cli/src/policy.rs",
        "`std::env::set_var` (unsafe since edition 2024) before `asor eval` or `asor train` starts a thread",
    ),
];

/// `unsafe` outside the files of [`UNSAFE_ALLOWED`].
fn unsafe_code(path: &str, text: &str) -> Vec<String> {
    if UNSAFE_ALLOWED.iter().any(|(p, _)| *p == path) || path == "tests/it/tidy.rs" {
        return Vec::new();
    }
    offending(path, text, &["unsafe {", "unsafe fn", "unsafe impl"])
}

/// Clock reads in the service crates (their cores and declarations: the
/// shell in `asor-runtime` reads the one clock) and in `asor-world`.
fn clock_reads(path: &str, text: &str) -> Vec<String> {
    let in_scope = (path.starts_with("services/") || path.starts_with("crates/world/src/"))
        && !path.ends_with("/tests.rs");
    if !in_scope {
        return Vec::new();
    }
    offending(
        path,
        text,
        &["Instant::now", "SystemTime::now", "UNIX_EPOCH", "Utc::now"],
    )
}

/// Draws of randomness that bypass `asor_world::Rng`: candle's generator
/// (which cannot be seeded), the `rand` family, the standard library's
/// hasher seeds.
const RANDOM: [&str; 10] = [
    "Tensor::rand(",
    "Tensor::randn(",
    ".rand_like(",
    ".randn_like(",
    "Init::Randn",
    "Init::Uniform",
    "rand::",
    "thread_rng",
    "RandomState::new",
    "getrandom",
];

/// The files that may draw from candle's generator, and why.
const RANDOM_ALLOWED: [(&str, &str); 1] = [(
    "crates/model/src/layers.rs",
    "the initialisers of a fresh VarMap, which the trainer redraws from the run's seed",
)];

/// Randomness outside `asor_world::Rng` (and the files of [`RANDOM_ALLOWED`]).
fn randomness(path: &str, text: &str) -> Vec<String> {
    if RANDOM_ALLOWED.iter().any(|(p, _)| *p == path) || path == "tests/it/tidy.rs" {
        return Vec::new();
    }
    // A needle that starts a name must not end another one (`operand::`).
    let starts_a_name = |c: &str, n: &str| {
        c.match_indices(n).any(|(i, _)| {
            !n.starts_with(|ch: char| ch.is_alphanumeric())
                || !c[..i]
                    .chars()
                    .next_back()
                    .is_some_and(|ch| ch.is_alphanumeric() || ch == '_')
        })
    };
    text.lines()
        .enumerate()
        .filter(|(_, l)| code(l).is_some_and(|c| RANDOM.iter().any(|n| starts_a_name(c, n))))
        .map(|(i, l)| format!("{path}:{}: {}", i + 1, l.trim()))
        .collect()
}

/// The model's networks and layers, by type name.
const NETWORKS: [&str; 8] = [
    "Attention",
    "Encoder",
    "Generator",
    "Discriminator",
    "Motor",
    "Mixture",
    "Lstm",
    "Mdn",
];

/// A network of the model defined outside `crates/model` (a copy that can
/// drift from the one the trainer and the services run). The wire's message
/// types in `proto` share some names (`Attention`) and are not networks.
fn network_copies(path: &str, text: &str) -> Vec<String> {
    if path.starts_with("crates/model/") || path.starts_with("proto/") || path == "tests/it/tidy.rs"
    {
        return Vec::new();
    }
    text.lines()
        .enumerate()
        .filter(|(_, l)| {
            code(l).is_some_and(|c| {
                let c = c
                    .trim_start()
                    .trim_start_matches("pub ")
                    .trim_start_matches("pub(crate) ");
                NETWORKS.iter().any(|n| {
                    c.strip_prefix("struct ")
                        .and_then(|r| r.strip_prefix(n))
                        .is_some_and(|r| r.starts_with([' ', '{', '<', '(', ';']))
                })
            })
        })
        .map(|(i, l)| format!("{path}:{}: {}", i + 1, l.trim()))
        .collect()
}

fn check(what: &str, f: fn(&str, &str) -> Vec<String>) {
    let bad: Vec<String> = sources().iter().flat_map(|(p, t)| f(p, t)).collect();
    assert!(bad.is_empty(), "{what}:\n{}", bad.join("\n"));
}

#[test]
fn no_network_of_the_model_is_defined_outside_it() {
    check(
        "networks of the model defined outside crates/model",
        network_copies,
    );
}

#[test]
fn a_copied_network_is_caught() {
    let src = "/// a copy\npub struct Encoder {\n    fc: Lin,\n}\nstruct EncoderArgs;\n";
    assert_eq!(network_copies("crates/bench/src/nets.rs", src).len(), 1);
    assert!(network_copies("crates/model/src/nets.rs", src).is_empty());
    assert!(network_copies("crates/x/src/lib.rs", "// struct Lstm {").is_empty());
}

#[test]
fn no_key_string_outside_proto_keys() {
    check("key strings outside proto::keys", key_strings);
}

#[test]
fn no_unsafe_outside_the_gemm_wrapper() {
    check("unsafe outside the allowed files", unsafe_code);
}

#[test]
fn no_randomness_outside_the_world_rng() {
    check("randomness outside asor_world::Rng", randomness);
}

#[test]
fn no_clock_read_in_services_or_the_world() {
    check("clock reads in services/ or asor-world", clock_reads);
}

/// The host's target triple.
fn host() -> String {
    let out = Command::new("rustc")
        .arg("-vV")
        .output()
        .expect("rustc -vV");
    String::from_utf8_lossy(&out.stdout)
        .lines()
        .find_map(|l| l.strip_prefix("host: "))
        .expect("rustc -vV names the host")
        .to_owned()
}

/// `cargo metadata` of the workspace, resolved for the host (the lock file
/// names packages of other platforms that are not downloaded).
fn metadata() -> Value {
    let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
    let out = Command::new(cargo)
        .args(["metadata", "--format-version", "1", "--offline"])
        .args(["--filter-platform", &host()])
        .current_dir(root())
        .output()
        .expect("cargo metadata");
    assert!(
        out.status.success(),
        "cargo metadata: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("cargo metadata's JSON")
}

/// The workspace's packages: name → folder relative to the root.
fn workspace_crates(meta: &Value) -> BTreeMap<String, String> {
    let members: BTreeSet<&str> = meta["workspace_members"]
        .as_array()
        .into_iter()
        .flatten()
        .filter_map(Value::as_str)
        .collect();
    let root = root();
    meta["packages"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|p| p["id"].as_str().is_some_and(|id| members.contains(id)))
        .map(|p| {
            let manifest = Path::new(p["manifest_path"].as_str().unwrap_or_default());
            let dir = manifest.parent().unwrap_or(manifest);
            let rel = dir.strip_prefix(&root).unwrap_or(dir);
            (
                p["name"].as_str().unwrap_or_default().to_owned(),
                rel.to_string_lossy().into_owned(),
            )
        })
        .collect()
}

/// The names of every package `name` depends on, directly or not (normal
/// and build dependencies; dev-dependencies do not ship).
fn closure(meta: &Value, name: &str) -> BTreeSet<String> {
    let nodes = meta["resolve"]["nodes"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    let name_of = |id: &str| -> String {
        meta["packages"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|p| p["id"] == id)
            .and_then(|p| p["name"].as_str())
            .unwrap_or_default()
            .to_owned()
    };
    let start = nodes
        .iter()
        .find(|n| n["id"].as_str().is_some_and(|id| name_of(id) == name))
        .and_then(|n| n["id"].as_str())
        .expect("the package in the resolve graph")
        .to_owned();
    let mut seen = BTreeSet::new();
    let mut todo = vec![start];
    while let Some(id) = todo.pop() {
        let Some(node) = nodes.iter().find(|n| n["id"] == id.as_str()) else {
            continue;
        };
        for dep in node["deps"].as_array().into_iter().flatten() {
            let shipped = dep["dep_kinds"]
                .as_array()
                .into_iter()
                .flatten()
                .any(|k| k["kind"].as_str() != Some("dev"));
            let Some(pkg) = dep["pkg"].as_str() else {
                continue;
            };
            if shipped && seen.insert(pkg.to_owned()) {
                todo.push(pkg.to_owned());
            }
        }
    }
    seen.iter().map(|id| name_of(id)).collect()
}

/// The members of `forbidden` in a dependency closure.
fn forbidden_deps(deps: &BTreeSet<String>, forbidden: &[&str]) -> Vec<String> {
    deps.iter()
        .filter(|d| {
            forbidden
                .iter()
                .any(|f| d.as_str() == *f || d.starts_with(&format!("{f}-")))
        })
        .cloned()
        .collect()
}

#[test]
fn proto_and_the_candle_free_crates_keep_their_dependencies() {
    let meta = metadata();
    let workspace: Vec<String> = workspace_crates(&meta)
        .into_keys()
        .filter(|n| n != "asor-proto")
        .collect();
    let proto = closure(&meta, "asor-proto");
    let mut bad = forbidden_deps(&proto, &["candle", "tokio", "zenoh"]);
    bad.extend(proto.iter().filter(|d| workspace.contains(d)).cloned());
    assert!(bad.is_empty(), "asor-proto depends on {bad:?}");
    for name in ["asor-augment", "asor-eval"] {
        let bad = forbidden_deps(&closure(&meta, name), &["candle"]);
        assert!(bad.is_empty(), "{name} depends on {bad:?}");
    }
}

/// The crates the codemap of ARCHITECTURE.md names: `### `folder/` (`crate`…)`
/// headings and, under `services/`, `- `folder` (`crate`…)` items, as
/// crate → folder.
fn codemap(text: &str) -> BTreeMap<String, String> {
    let map = text
        .split("## Codemap")
        .nth(1)
        .and_then(|s| s.split("\n## ").next())
        .unwrap_or_default();
    let ticked =
        |s: &str| -> Vec<String> { s.split('`').skip(1).step_by(2).map(str::to_owned).collect() };
    let mut out = BTreeMap::new();
    let mut parent = String::new();
    for line in map.lines() {
        if let Some(h) = line.strip_prefix("### ") {
            let t = ticked(h);
            let folder = t.first().cloned().unwrap_or_default();
            parent = folder.trim_end_matches('/').to_owned();
            if let Some(name) = t.get(1) {
                out.insert(name.clone(), parent.clone());
            }
        } else if let Some(item) = line.strip_prefix("- ")
            && parent == "services"
        {
            // `a`, `b`, `c` (`asor-a`, `asor-b`, `asor-c`): folders, then crates.
            let (folders, names) = item.split_once('(').unwrap_or((item, ""));
            let names = names.split(')').next().unwrap_or_default();
            for (f, n) in ticked(folders).iter().zip(ticked(names)) {
                out.insert(n, format!("services/{f}"));
            }
        }
    }
    out
}

#[test]
fn the_codemap_names_every_workspace_crate_and_no_other() {
    let text = std::fs::read_to_string(root().join("ARCHITECTURE.md")).expect("ARCHITECTURE.md");
    let map = codemap(&text);
    let crates = workspace_crates(&metadata());
    let mut bad = Vec::new();
    for (name, dir) in &crates {
        match map.get(name) {
            None => bad.push(format!("{name} ({dir}) is not in the codemap")),
            Some(d) if d != dir => bad.push(format!("{name} is in {dir}, the codemap says {d}")),
            Some(_) => {}
        }
    }
    for name in map.keys().filter(|n| !crates.contains_key(*n)) {
        bad.push(format!(
            "the codemap names {name}, which is no workspace crate"
        ));
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

// The checks themselves, on fixtures: each must catch a broken invariant.

#[test]
fn a_key_formatted_outside_proto_keys_is_caught() {
    let src = "fn k(r: &str) -> String {\n    format!(\"asor/@v3/{r}/raw/frame\")\n}\n";
    assert_eq!(
        key_strings("crates/runtime/src/bin/b.rs", src),
        ["crates/runtime/src/bin/b.rs:2: format!(\"asor/@v3/{r}/raw/frame\")"]
    );
    let by_name = "let p = asor_proto::keys::PREFIX;";
    assert_eq!(key_strings("crates/x/src/lib.rs", by_name).len(), 1);
    assert!(key_strings("proto/src/keys.rs", src).is_empty());
    assert!(key_strings("crates/x/src/lib.rs", "/// keys look like `asor/@v3/...`").is_empty());
}

#[test]
fn unsafe_outside_gemm_is_caught() {
    let src = "fn f() {\n    // unsafe { is fine in a comment }\n    unsafe { g() }\n}\n";
    assert_eq!(unsafe_code("crates/kernels/src/cpu.rs", src).len(), 1);
    assert!(unsafe_code("crates/kernels/src/gemm.rs", src).is_empty());
    assert!(unsafe_code("crates/x/src/lib.rs", "let dropped_unsafe = 1;").is_empty());
}

#[test]
fn a_clock_read_in_a_core_or_the_world_is_caught() {
    let src = "let t = std::time::Instant::now();";
    assert_eq!(clock_reads("services/motor/src/lib.rs", src).len(), 1);
    assert_eq!(clock_reads("crates/world/src/sim.rs", src).len(), 1);
    assert!(clock_reads("crates/runtime/src/clock.rs", src).is_empty());
    assert!(clock_reads("services/arm-bridge/src/tests.rs", src).is_empty());
}

#[test]
fn randomness_outside_the_world_rng_is_caught() {
    let src = "fn f() {\n    // Tensor::randn( in a comment is fine\n    let x = Tensor::randn(0f32, 1f32, 8, &dev)?;\n}\n";
    assert_eq!(randomness("crates/kernels/examples/p.rs", src).len(), 1);
    assert_eq!(
        randomness("crates/x/src/lib.rs", "let r = rand::thread_rng();").len(),
        1
    );
    assert!(randomness("crates/model/src/layers.rs", "Init::Randn { mean, stdev }").is_empty());
    assert!(randomness("crates/x/src/lib.rs", "let o = operand::new();").is_empty());
    assert!(randomness("crates/x/src/lib.rs", "let mut r = Rng::new(seed);").is_empty());
}

#[test]
fn forbidden_dependencies_are_caught() {
    let deps: BTreeSet<String> = ["serde", "candle-core", "tokio", "zenoh-codec"]
        .map(str::to_owned)
        .into();
    assert_eq!(
        forbidden_deps(&deps, &["candle", "tokio", "zenoh"]),
        ["candle-core", "tokio", "zenoh-codec"]
    );
    assert!(forbidden_deps(&deps, &["rerun"]).is_empty());
}

#[test]
fn the_codemap_parser_reads_headings_and_service_items() {
    let text = "# A\n## Codemap\n### `proto/` (`asor-proto`)\nThe wire.\n\
                ### `services/`\n- `simulator` (`asor-sim`): the sim.\n\
                - `attention`, `vision` (`asor-attention`, `asor-vision`): stages.\n\
                ## Invariants\n### `ghost/` (`asor-ghost`)\n";
    let map = codemap(text);
    let want: BTreeMap<String, String> = [
        ("asor-proto", "proto"),
        ("asor-sim", "services/simulator"),
        ("asor-attention", "services/attention"),
        ("asor-vision", "services/vision"),
    ]
    .map(|(a, b)| (a.to_owned(), b.to_owned()))
    .into();
    assert_eq!(map, want);
}
