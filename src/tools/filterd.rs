//! `emloc-filterd`'s flags and what they mean for the daemon: which
//! scenarios (files, directories of files), their seeds and checkpoints,
//! the filter pool and declarations. [`plan`] turns the flags into the
//! daemon's configuration (unit-tested: the rules below), [`run`] runs it.
//!
//! - `--config` is repeatable; a directory stands for its `*.toml` files
//!   (sorted by name). No `--config`: the built-in paper scenario. Two
//!   scenarios of one name are an error naming both files.
//! - `--seed S` sets the seed of the one scenario; with several,
//!   `--seed NAME=S` per scenario (the others keep their file's seed), so
//!   that one flag never silently gives many scenarios the same seed.
//! - `--checkpoint PATH` is for exactly one scenario; `--checkpoint-dir
//!   DIR` gives each scenario, declared ones too, `DIR/<scenario>.ckpt`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

use anyhow::{bail, ensure, Context, Result};
use tokio_util::sync::CancellationToken;

use crate::model::scenario::{Scenario, ScenarioError};
use crate::service::daemon::failover::{self, FailoverConfig};
use crate::service::daemon::scenarios::{DEFAULT_MAX_SCENARIOS, DEFAULT_SLICE};
use crate::service::daemon::{Daemon, DaemonConfig, DeclareConfig, PoolConfig};
use crate::service::transport::{Mode, Role};
use crate::tools::cli::{self, EncodingArg, ZenohArgs};

/// The flags of `emloc-filterd`.
#[derive(Debug, Clone, clap::Args)]
pub struct FilterdArgs {
    /// Scenario file (TOML), or a directory whose *.toml files are each a
    /// scenario. Repeatable: one daemon runs every scenario given, each
    /// with its own topics, health, queue and checkpoint. Default: the
    /// built-in paper scenario.
    #[arg(long, short, value_name = "PATH")]
    pub config: Vec<PathBuf>,
    /// Run seed of the filter (the twin's run r uses the scenario seed + r):
    /// S for the one scenario, or NAME=S for scenario NAME (repeatable).
    /// Default: each scenario's own seed.
    #[arg(long, value_name = "S|NAME=S")]
    pub seed: Vec<String>,
    /// Encoding of the published estimates (samples are decoded by their own).
    #[arg(long, value_enum, default_value_t = EncodingArg::Bincode)]
    pub encoding: EncodingArg,
    /// Checkpoint file of the one scenario: restored on start when valid
    /// (else refused, with the reason, and a fresh start), written every
    /// daemon.checkpoint_every_s and on shutdown. With several scenarios:
    /// --checkpoint-dir.
    #[arg(long, value_name = "PATH", conflicts_with = "checkpoint_dir")]
    pub checkpoint: Option<PathBuf>,
    /// Directory of checkpoints: DIR/<scenario>.ckpt for each scenario,
    /// declared ones included. It must exist.
    #[arg(long, value_name = "DIR")]
    pub checkpoint_dir: Option<PathBuf>,
    /// Filter threads shared by all scenarios (default: the available
    /// parallelism). More scenarios than threads is fine: a scenario with
    /// samples queued takes them for a time slice of a few ms, then the
    /// next one's turn comes, round-robin, so a heavy scenario cannot
    /// starve a light one.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..=1024))]
    pub filter_threads: Option<u16>,
    /// Most scenarios the daemon runs, from files and declarations together.
    #[arg(long, value_name = "N", default_value_t = DEFAULT_MAX_SCENARIOS as u32,
          value_parser = clap::value_parser!(u32).range(1..=100_000))]
    pub max_scenarios: u32,
    /// Answer declarations of scenarios at run time (a zenoh get on
    /// emloc/v1/<scenario>/declare with the scenario's TOML; `emloc
    /// declare FILE`). Off by default: a declaration starts a filter, so a
    /// daemon takes them only when its operator says so (and, with TLS,
    /// only from the admins, docs/SECURITY.md).
    #[arg(long)]
    pub accept_declare: bool,
    /// Stand by: for each scenario, neither subscribe nor publish while a
    /// primary daemon of it is alive (its liveliness token
    /// emloc/v1/<scenario>/daemon/primary/<id>); take it over, from its
    /// checkpoint as the primary left it if the checkpoint file is shared
    /// (the same --checkpoint or --checkpoint-dir on shared storage), when
    /// no primary has been alive for --takeover-after-s and no live standby
    /// has a smaller --daemon-id. Give it the primary's scenario flags.
    #[arg(long)]
    pub standby: bool,
    /// Seconds without a live primary before a standby takes a scenario
    /// over (from its start, or from the primary's disappearance).
    #[arg(long, value_name = "S", default_value_t = failover::DEFAULT_TAKEOVER_AFTER.as_secs_f64())]
    pub takeover_after_s: f64,
    /// This daemon's id in its liveliness tokens (letters, digits, '-',
    /// '_'; unique among the daemons of a scenario; of several standbys the
    /// smallest takes over); default the zenoh session id.
    #[arg(long, value_name = "ID")]
    pub daemon_id: Option<String>,
    #[command(flatten)]
    pub zenoh: ZenohArgs,
}

/// What the daemon runs.
#[derive(Debug, Clone)]
pub struct Plan {
    pub scenarios: Vec<DaemonConfig>,
    pub pool: PoolConfig,
    pub max_scenarios: usize,
    /// `Some` when declarations are accepted.
    pub declare: Option<DeclareConfig>,
    /// Failover of the scenarios given at start (declared ones have none).
    pub failover: FailoverConfig,
}

/// Every scenario of `paths` (a directory: its `*.toml` files, sorted), with
/// the file it came from; none given: the built-in paper scenario.
///
/// # Errors
/// A file's [`ScenarioError`] (exit status 2), an unreadable or empty
/// directory, two scenarios of one name (naming both files).
pub fn load_scenarios(paths: &[PathBuf]) -> Result<Vec<(Scenario, Option<PathBuf>)>> {
    if paths.is_empty() {
        return Ok(vec![(cli::load_scenario(None)?, None)]);
    }
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut in_dir: Vec<PathBuf> = std::fs::read_dir(p)
                .with_context(|| format!("reading the directory {}", p.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "toml") && f.is_file())
                .collect();
            in_dir.sort();
            ensure!(
                !in_dir.is_empty(),
                "{}: no *.toml scenario file in this directory",
                p.display()
            );
            files.extend(in_dir);
        } else {
            files.push(p.clone());
        }
    }
    let mut out: Vec<(Scenario, Option<PathBuf>)> = Vec::new();
    let mut by_name: BTreeMap<String, PathBuf> = BTreeMap::new();
    for f in files {
        let s = cli::load_scenario(Some(&f))?;
        if let Some(first) = by_name.get(&s.name) {
            return Err(ScenarioError::Invalid {
                origin: f.display().to_string(),
                field: "name".into(),
                message: format!(
                    "scenario {:?} is also in {}: scenario names must be unique in a daemon",
                    s.name,
                    first.display()
                ),
            }
            .into());
        }
        by_name.insert(s.name.clone(), f.clone());
        out.push((s, Some(f)));
    }
    Ok(out)
}

/// The seeds of `--seed`: one for the single scenario, or by name.
fn seeds(flags: &[String], names: &[&str]) -> Result<BTreeMap<String, u64>> {
    let mut out = BTreeMap::new();
    for f in flags {
        let (name, value) = match f.split_once('=') {
            Some((n, v)) => (n.to_string(), v),
            None => {
                ensure!(
                    names.len() == 1,
                    "--seed {f}: the daemon runs {} scenarios; give each its seed with --seed NAME=S \
                     (without, each keeps its file's seed)",
                    names.len()
                );
                (names[0].to_string(), f.as_str())
            }
        };
        let seed: u64 = value
            .parse()
            .with_context(|| format!("--seed {f}: {value:?} is not a whole number from 0 to 2^64-1"))?;
        ensure!(
            names.contains(&name.as_str()),
            "--seed {f}: no scenario {name:?} (scenarios: {})",
            names.join(", ")
        );
        if out.insert(name.clone(), seed).is_some() {
            bail!("--seed: scenario {name:?} is given two seeds");
        }
    }
    Ok(out)
}

fn ensure_dir_of(path: &Path, what: &str) -> Result<()> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    ensure!(
        dir.is_none_or(|d| d.is_dir()),
        "{what} {}: its directory does not exist",
        path.display()
    );
    Ok(())
}

/// The daemon's configuration from its flags (the rules of the module
/// docs).
///
/// # Errors
/// A bad scenario file (a [`ScenarioError`] in the chain: exit status 2),
/// a flag that does not fit the scenarios given, a missing directory.
pub fn plan(a: &FilterdArgs) -> Result<Plan> {
    let loaded = load_scenarios(&a.config)?;
    let max_scenarios = a.max_scenarios as usize;
    ensure!(
        loaded.len() <= max_scenarios,
        "{} scenarios given, more than --max-scenarios {max_scenarios}",
        loaded.len()
    );
    let names: Vec<&str> = loaded.iter().map(|(s, _)| s.name.as_str()).collect();
    let seeds = seeds(&a.seed, &names)?;
    if let Some(path) = &a.checkpoint {
        ensure!(
            loaded.len() == 1,
            "--checkpoint {} is for one scenario, and the daemon runs {}: use --checkpoint-dir DIR \
             (DIR/<scenario>.ckpt each)",
            path.display(),
            loaded.len()
        );
        ensure_dir_of(path, "--checkpoint")?;
    }
    if let Some(dir) = &a.checkpoint_dir {
        ensure!(dir.is_dir(), "--checkpoint-dir {}: no such directory", dir.display());
    }
    let format = a.encoding.into();
    let scenarios = loaded
        .into_iter()
        .map(|(s, _)| {
            let mut cfg = DaemonConfig::new(s);
            cfg.seed = seeds.get(&cfg.scenario.name).copied().unwrap_or(cfg.seed);
            cfg.format = format;
            cfg.checkpoint = a.checkpoint.clone().or_else(|| {
                a.checkpoint_dir
                    .as_ref()
                    .map(|d| d.join(format!("{}.ckpt", cfg.scenario.name)))
            });
            cfg
        })
        .collect();
    let pool = PoolConfig {
        filter_threads: a
            .filter_threads
            .map_or_else(|| PoolConfig::default().filter_threads, usize::from),
        slice: DEFAULT_SLICE,
    };
    ensure!(
        a.takeover_after_s.is_finite() && a.takeover_after_s >= 0.0,
        "--takeover-after-s {}: not a number of seconds >= 0",
        a.takeover_after_s
    );
    if let Some(id) = &a.daemon_id {
        crate::model::scenario::check_key_chunk(id)
            .map_err(|reason| anyhow::anyhow!("--daemon-id {id:?}: {reason}"))?;
    }
    let z = &a.zenoh;
    let failover = FailoverConfig {
        daemon_id: a.daemon_id.clone(),
        standby: a.standby,
        takeover_after: Duration::from_secs_f64(a.takeover_after_s),
        // somewhere to connect to: another daemon may be found there
        discover: if z.connect.is_empty() && z.zenoh_config.is_none() && z.mode != Some(Mode::Client) {
            Duration::ZERO
        } else {
            failover::DISCOVERY
        },
    };
    Ok(Plan {
        failover,
        scenarios,
        pool,
        max_scenarios,
        declare: a.accept_declare.then(|| DeclareConfig {
            format,
            checkpoint_dir: a.checkpoint_dir.clone(),
        }),
    })
}

/// Run the daemon of `plan` until `token` is cancelled.
///
/// # Errors
/// The session, a scenario or the declare queryable that cannot start
/// (what started is stopped).
pub async fn run(plan: Plan, zenoh: &ZenohArgs, token: CancellationToken) -> Result<()> {
    let session = crate::tools::cli::open_session(zenoh, Role::Listener).await?;
    let daemon = Daemon::new(session, plan.pool, plan.max_scenarios, token).await?;
    for cfg in plan.scenarios {
        let name = cfg.scenario.name.clone();
        if let Err(e) = daemon.add_scenario_with_failover(cfg, plan.failover.clone()).await {
            daemon.close().await;
            return Err(e).with_context(|| format!("starting scenario {name}"));
        }
    }
    if let Some(d) = plan.declare {
        if let Err(e) = daemon.accept_declarations(d).await {
            daemon.close().await;
            return Err(e).context("declaring the declare queryable");
        }
    }
    daemon.wait().await;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct T {
        #[command(flatten)]
        a: FilterdArgs,
    }

    fn parse(args: &[&str]) -> FilterdArgs {
        T::try_parse_from(std::iter::once("t").chain(args.iter().copied()))
            .unwrap()
            .a
    }

    fn scenario_file(dir: &Path, file: &str, name: &str, seed: u64) -> PathBuf {
        let mut s = Scenario::paper();
        s.name = name.into();
        s.seed = seed;
        let p = dir.join(file);
        std::fs::write(&p, s.to_toml_string()).unwrap();
        p
    }

    #[test]
    fn no_config_is_the_paper_scenario_with_its_seed() {
        let p = plan(&parse(&[])).unwrap();
        assert_eq!(p.scenarios.len(), 1);
        assert_eq!(p.scenarios[0].scenario.name, "paper");
        assert_eq!(p.scenarios[0].seed, Scenario::paper().seed);
        assert!(p.declare.is_none(), "declarations are off by default");
        assert_eq!(p.max_scenarios, DEFAULT_MAX_SCENARIOS);
        let p = plan(&parse(&["--seed", "9", "--checkpoint", "x.ckpt"])).unwrap();
        assert_eq!(p.scenarios[0].seed, 9);
        assert_eq!(p.scenarios[0].checkpoint.as_deref(), Some(Path::new("x.ckpt")));
    }

    #[test]
    fn a_directory_and_files_give_every_scenario_with_its_own_seed_and_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let sub = dir.path().join("more");
        std::fs::create_dir(&sub).unwrap();
        scenario_file(&sub, "b.toml", "beta", 5);
        scenario_file(&sub, "a.toml", "alpha", 4);
        std::fs::write(sub.join("notes.txt"), "not a scenario").unwrap();
        let one = scenario_file(dir.path(), "g.toml", "gamma", 6);
        let ck = dir.path().join("ck");
        std::fs::create_dir(&ck).unwrap();
        let a = parse(&[
            "-c",
            one.to_str().unwrap(),
            "-c",
            sub.to_str().unwrap(),
            "--seed",
            "beta=77",
            "--checkpoint-dir",
            ck.to_str().unwrap(),
            "--filter-threads",
            "1",
            "--accept-declare",
        ]);
        let p = plan(&a).unwrap();
        let got: Vec<(&str, u64)> = p.scenarios.iter().map(|c| (c.scenario.name.as_str(), c.seed)).collect();
        assert_eq!(got, [("gamma", 6), ("alpha", 4), ("beta", 77)]);
        for c in &p.scenarios {
            assert_eq!(c.checkpoint, Some(ck.join(format!("{}.ckpt", c.scenario.name))));
        }
        assert_eq!(p.pool.filter_threads, 1);
        assert_eq!(p.declare.unwrap().checkpoint_dir, Some(ck));
    }

    #[test]
    fn flags_that_do_not_fit_many_scenarios_are_refused_with_the_way_out() {
        let dir = tempfile::tempdir().unwrap();
        let a = scenario_file(dir.path(), "a.toml", "alpha", 1);
        let b = scenario_file(dir.path(), "b.toml", "beta", 2);
        let two = |extra: &[&str]| {
            let mut v = vec!["-c", a.to_str().unwrap(), "-c", b.to_str().unwrap()];
            v.extend_from_slice(extra);
            plan(&parse(&v)).unwrap_err().to_string()
        };
        assert!(
            two(&["--seed", "3"]).contains("--seed NAME=S"),
            "{}",
            two(&["--seed", "3"])
        );
        assert!(two(&["--seed", "zeta=3"]).contains("no scenario \"zeta\""));
        assert!(two(&["--seed", "alpha=x"]).contains("not a whole number"));
        assert!(two(&["--seed", "alpha=1", "--seed", "alpha=2"]).contains("two seeds"));
        assert!(two(&["--checkpoint", "x.ckpt"]).contains("--checkpoint-dir"));
        assert!(two(&["--checkpoint-dir", "/nonexistent/dir"]).contains("no such directory"));
        assert!(two(&["--max-scenarios", "1"]).contains("--max-scenarios 1"));
        // the same name twice: an error naming both files, exit status 2
        let dup = scenario_file(dir.path(), "c.toml", "alpha", 3);
        let e = plan(&parse(&["-c", a.to_str().unwrap(), "-c", dup.to_str().unwrap()])).unwrap_err();
        let msg = e.to_string();
        assert!(
            msg.contains("c.toml") && msg.contains("a.toml") && msg.contains("unique"),
            "{msg}"
        );
        assert_eq!(crate::tools::exit::code(&e), 2);
        let empty = dir.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        let e = plan(&parse(&["-c", empty.to_str().unwrap()])).unwrap_err().to_string();
        assert!(e.contains("no *.toml"), "{e}");
    }
}
