//! docker-compose.yml cannot run here (no Docker engine), so it is checked
//! instead: it parses; the router is zenoh's image; every emloc service is
//! a zenoh client of the router; every command names a binary the
//! Dockerfile installs, and the binary itself accepts the command's flags
//! and values (the command is run with `--help` appended: clap refuses an
//! unknown flag or a bad value before it prints help).

use std::collections::BTreeMap;
use std::process::Command;

use serde_yaml::Value;

const COMPOSE: &str = include_str!("../docker-compose.yml");
const DOCKERFILE: &str = include_str!("../Dockerfile");

fn binary(name: &str) -> &'static str {
    match name {
        "emloc" => env!("CARGO_BIN_EXE_emloc"),
        "emloc-rx" => env!("CARGO_BIN_EXE_emloc-rx"),
        "emloc-filterd" => env!("CARGO_BIN_EXE_emloc-filterd"),
        other => panic!("docker-compose.yml runs {other:?}, which is not an emloc binary"),
    }
}

fn services() -> BTreeMap<String, Value> {
    let doc: Value = serde_yaml::from_str(COMPOSE).expect("docker-compose.yml parses");
    let services = doc
        .get("services")
        .and_then(Value::as_mapping)
        .expect("a services mapping");
    services
        .iter()
        .map(|(k, v)| (k.as_str().expect("service names are strings").to_string(), v.clone()))
        .collect()
}

fn command(service: &Value) -> Vec<String> {
    service
        .get("command")
        .and_then(Value::as_sequence)
        .expect("command is a list")
        .iter()
        .map(|v| v.as_str().expect("command items are strings").to_string())
        .collect()
}

#[test]
fn compose_services_run_real_binaries_with_real_flags() {
    let services = services();
    let router = services.get("router").expect("a router service");
    assert!(router["image"].as_str().unwrap().starts_with("eclipse/zenoh"));
    let paper = emloc::model::scenario::Scenario::paper();

    let mut receivers = Vec::new();
    let mut kinds = BTreeMap::new();
    for (name, svc) in services.iter().filter(|(n, _)| *n != "router") {
        let cmd = command(svc);
        let (bin, args) = cmd.split_first().expect("a non-empty command");
        assert!(
            DOCKERFILE.contains(&format!("/release/{bin}")),
            "{name}: the Dockerfile does not install {bin}"
        );
        let kind = if bin == "emloc" {
            format!("emloc {}", args[0])
        } else {
            bin.clone()
        };
        *kinds.entry(kind).or_insert(0) += 1;
        // a zenoh client of the router
        let arg = |flag: &str| args.iter().position(|a| a == flag).map(|i| args[i + 1].as_str());
        assert_eq!(arg("--mode"), Some("client"), "{name}");
        assert_eq!(arg("--connect"), Some("tcp/router:7447"), "{name}");
        if let Some(id) = arg("--receiver") {
            assert!(
                paper.receivers.iter().any(|r| r.id == id),
                "{name}: no receiver {id} in the paper scenario"
            );
            receivers.push(id.to_string());
        }
        // the binary accepts exactly these flags and values
        let out = Command::new(binary(bin))
            .args(args)
            .arg("--help")
            .output()
            .expect("run the binary");
        assert!(
            out.status.success(),
            "{name}: `{} --help` is refused: {}",
            cmd.join(" "),
            String::from_utf8_lossy(&out.stderr)
        );
        let help = String::from_utf8_lossy(&out.stdout);
        for flag in args.iter().filter(|a| a.starts_with("--")) {
            assert!(help.contains(flag.as_str()), "{name}: {flag} not in the help of {bin}");
        }
    }
    receivers.sort();
    assert_eq!(receivers, vec!["drone1", "drone2", "drone3", "drone4"]);
    assert_eq!(kinds.get("emloc-filterd"), Some(&1));
    assert_eq!(kinds.get("emloc-rx"), Some(&4));
    assert_eq!(kinds.get("emloc watch"), Some(&1));
}

#[test]
fn a_wrong_flag_would_be_caught() {
    // the check above relies on clap refusing unknown flags before --help
    let out = Command::new(binary("emloc-rx"))
        .args(["--receiver", "drone1", "--no-such-flag", "--help"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let out = Command::new(binary("emloc-rx"))
        .args(["--receiver", "drone1", "--mode", "bogus", "--help"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}
