//! Every file under `deploy/` parses: profiles with the profile parser (and
//! name only real pipeline binaries), Zenoh configs with Zenoh, systemd
//! units with a small INI check. A file of another kind fails the test, so
//! nothing lands there unchecked.

use super::profile::{Bin, Profile, service_bins};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            files(&p, out);
        } else {
            out.push(p);
        }
    }
}

/// Binary names of the crates under `services/`: `[[bin]] name`s, or the
/// package name for a `src/main.rs`.
fn workspace_service_bins() -> BTreeSet<String> {
    let mut bins = BTreeSet::new();
    let Ok(dirs) = std::fs::read_dir(root().join("services")) else {
        return bins;
    };
    for d in dirs {
        let d = d.unwrap().path();
        let Ok(text) = std::fs::read_to_string(d.join("Cargo.toml")) else {
            continue;
        };
        let mut section = String::new();
        let mut package = None;
        let mut explicit = false;
        for line in text.lines().map(str::trim) {
            if line.starts_with('[') {
                section = line.to_owned();
                continue;
            }
            let Some(v) = line
                .strip_prefix("name")
                .map(str::trim_start)
                .and_then(|l| l.strip_prefix('='))
            else {
                continue;
            };
            let v = v.trim().trim_matches('"').to_owned();
            match section.as_str() {
                "[package]" => package = Some(v),
                "[[bin]]" => {
                    explicit = true;
                    bins.insert(v);
                }
                _ => {}
            }
        }
        if !explicit
            && d.join("src/main.rs").is_file()
            && let Some(p) = package
        {
            bins.insert(p);
        }
    }
    bins
}

fn check_unit(path: &Path, text: &str) -> Result<(), String> {
    let mut sections = BTreeSet::new();
    let mut section = String::new();
    let mut exec = None;
    for (n, raw) in text.lines().enumerate() {
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') || line.starts_with(';') {
            continue;
        }
        if let Some(s) = line.strip_prefix('[') {
            let s = s
                .strip_suffix(']')
                .ok_or_else(|| format!("line {}: unclosed section", n + 1))?;
            section = s.to_owned();
            sections.insert(section.clone());
            continue;
        }
        let (k, v) = line
            .split_once('=')
            .ok_or_else(|| format!("line {}: not KEY=VALUE: {line:?}", n + 1))?;
        if section.is_empty() {
            return Err(format!("line {}: key outside a section", n + 1));
        }
        if section == "Service" && k.trim() == "ExecStart" {
            exec = Some(v.trim().to_owned());
        }
    }
    let is_target = path.extension().is_some_and(|e| e == "target");
    let needed: &[&str] = if is_target {
        &["Unit", "Install"]
    } else {
        &["Unit", "Service", "Install"]
    };
    for s in needed {
        if !sections.contains(*s) {
            return Err(format!("no [{s}] section"));
        }
    }
    if is_target {
        return match sections.contains("Service") {
            true => Err("a target has no [Service] section".into()),
            false => Ok(()),
        };
    }
    let exec = exec.ok_or("no ExecStart in [Service]")?;
    let program = exec.split_whitespace().next().unwrap_or_default();
    let name = Path::new(program.trim_start_matches(['-', '@', '+', '!']))
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default()
        .to_owned();
    let known: Vec<&str> = service_bins().collect();
    if !known.contains(&name.as_str()) && name != "asor" {
        return Err(format!("ExecStart runs {name:?}, not an asor binary"));
    }
    let unit = path
        .file_name()
        .and_then(|n| n.to_str())
        .unwrap_or_default();
    if name != "asor" && !unit.starts_with(&format!("{name}@")) {
        return Err(format!("unit {unit} runs {name}: name it {name}@.service"));
    }
    Ok(())
}

#[test]
fn every_deploy_file_parses() {
    let mut all = Vec::new();
    files(&root().join("deploy"), &mut all);
    all.sort();
    let known: BTreeSet<String> = service_bins().map(str::to_owned).collect();
    let workspace = workspace_service_bins();
    let mut failures = Vec::new();
    let mut profiles = 0;
    let mut named = BTreeSet::new();
    for path in &all {
        let rel = path
            .strip_prefix(root())
            .unwrap_or(path)
            .display()
            .to_string();
        let name = path
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or_default();
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .unwrap_or_default();
        let r: Result<(), String> = if name == "README.md" || name.ends_with(".env.example") {
            Ok(())
        } else if rel.contains("/profiles/") && ext == "json5" {
            profiles += 1;
            Profile::load(path).map_err(|e| e.to_string()).and_then(|p| {
                for s in &p.services {
                    match &s.bin {
                        Bin::Service(b) => {
                            named.insert(b.clone());
                        }
                        Bin::Path(b) => {
                            return Err(format!(
                                "service `{}` runs a path ({}); shipped profiles name pipeline binaries",
                                s.name,
                                b.display()
                            ));
                        }
                    }
                }
                if let Some(z) = &p.zenoh_config {
                    let z = root().join(z);
                    zenoh::Config::from_file(&z)
                        .map_err(|e| format!("zenoh_config {}: {e}", z.display()))?;
                }
                Ok(())
            })
        } else if rel.contains("/zenoh/") && ext == "json5" {
            zenoh::Config::from_file(path)
                .map(|_| ())
                .map_err(|e| e.to_string())
        } else if rel.contains("/systemd/") && (ext == "service" || ext == "target") {
            std::fs::read_to_string(path)
                .map_err(|e| e.to_string())
                .and_then(|t| check_unit(path, &t))
        } else {
            Err("a file of no known kind (profile, zenoh config, systemd unit, README)".into())
        };
        if let Err(e) = r {
            failures.push(format!("{rel}: {e}"));
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(
        profiles >= 3,
        "expected the three shipped profiles, found {profiles}"
    );
    assert!(named.is_subset(&known));
    // Every binary the parser accepts (and so every one a profile names) is
    // a real workspace binary, once the service crates exist.
    if workspace.is_empty() {
        eprintln!(
            "no service crates under services/ yet: binary names checked against the contract list only"
        );
    } else {
        let missing: Vec<&String> = known.difference(&workspace).collect();
        assert!(
            missing.is_empty(),
            "pipeline binaries the profiles may name but services/ does not build: {missing:?}"
        );
    }
}

#[test]
fn unit_check_refuses_broken_units() {
    let p = Path::new("asor-motor@.service");
    let ok = "[Unit]\nDescription=x\n[Service]\nExecStart=/usr/local/bin/asor-motor --robot %i\n[Install]\nWantedBy=multi-user.target\n";
    check_unit(p, ok).unwrap();
    assert!(check_unit(p, &ok.replace("asor-motor --", "bash --")).is_err());
    assert!(check_unit(p, &ok.replace("[Install]\n", "")).is_err());
    assert!(check_unit(p, &ok.replace("Description=x", "Description")).is_err());
    assert!(check_unit(Path::new("asor-vision@.service"), ok).is_err());
    let target = "[Unit]\nDescription=x\n[Install]\nWantedBy=multi-user.target\n";
    check_unit(Path::new("asor@.target"), target).unwrap();
    assert!(check_unit(Path::new("asor@.target"), ok).is_err());
}
