//! The process-level suite that `emloc bench` folds into its report:
//! latency at 1e3 and 1e4 particles, the sustained rate at 1e3, and bytes
//! per particle from the peak RSS at 1e3 and 1e6 particles, each one
//! [`run`] of the real daemon; and their rows in docs/PERFORMANCE.md.

use super::*;

/// The runs `emloc bench` adds to its report.
#[derive(Debug, Clone)]
pub struct Suite {
    /// The latency runs (4 receivers each).
    pub latency: Vec<LatencyRun>,
    /// Methods of the sustained-rate and memory runs.
    pub methods: Vec<Method>,
    /// Particles of the sustained-rate run.
    pub rate_particles: usize,
    /// Length of the sustained-rate run, s.
    pub rate_duration_s: f64,
    /// Particle counts whose peak RSS gives bytes per particle (small, large).
    pub memory_particles: [usize; 2],
    /// Ticks per memory run.
    pub memory_ticks: u64,
}

/// One latency run: 4 receivers at `rate_hz` ticks per second, slow enough
/// that the daemon is idle when a tick starts (so the figure is latency,
/// not queueing), for `ticks` ticks.
#[derive(Debug, Clone, Copy)]
pub struct LatencyRun {
    pub particles: usize,
    pub method: Method,
    pub rate_hz: f64,
    pub ticks: u64,
}

impl Suite {
    /// Both methods: 1000 ticks at 1e3 and 1e4 particles at 200 ticks/s
    /// (the rows of the target), then 200 ticks at 1e4 at 10 ticks/s (an
    /// idle machine between ticks: every hop of a tick wakes a sleeping
    /// thread); both methods' sustained rate for 10 s and memory at 1e3 and
    /// 1e6: about 2 minutes.
    pub fn full() -> Self {
        let run = |particles, method, rate_hz, ticks| LatencyRun {
            particles,
            method,
            rate_hz,
            ticks,
        };
        Self {
            latency: vec![
                run(1_000, Method::Paper, 200.0, 1_000),
                run(10_000, Method::Paper, 200.0, 1_000),
                run(1_000, Method::Default, 200.0, 1_000),
                run(10_000, Method::Default, 200.0, 1_000),
                run(10_000, Method::Paper, 10.0, 200),
                run(10_000, Method::Default, 10.0, 200),
            ],
            methods: vec![Method::Paper, Method::Default],
            rate_particles: 1_000,
            rate_duration_s: 10.0,
            memory_particles: [1_000, 1_000_000],
            memory_ticks: 5,
        }
    }

    /// `paper` only, 1000 ticks at 400/s (no idle-rate row), 3 s at full
    /// rate: about 15 s.
    pub fn quick() -> Self {
        let full = Self::full();
        Self {
            latency: full
                .latency
                .iter()
                .filter(|r| r.method == Method::Paper && r.rate_hz >= 200.0)
                .map(|&r| LatencyRun { rate_hz: 400.0, ..r })
                .collect(),
            methods: vec![Method::Paper],
            rate_duration_s: 3.0,
            ..full
        }
    }
}

/// One latency row.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct LatencyRow {
    pub particles: usize,
    pub method: Method,
    pub filter_method: String,
    pub receivers: usize,
    pub rate_hz: f64,
    pub ticks: u64,
    pub estimates: u64,
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub max_ms: f64,
    pub mean_ms: f64,
    pub over_3ms: usize,
    pub samples_not_used: u64,
    pub loadavg_1m: f64,
}

/// The sustained-rate figure.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RateRow {
    pub particles: usize,
    pub method: Method,
    pub filter_method: String,
    pub receivers: usize,
    pub duration_s: f64,
    pub samples_published: u64,
    pub published_per_s: f64,
    /// Samples per second the daemon assimilated while loaded.
    pub assimilated_per_s: f64,
    /// Daemon CPU time per sample used, microseconds.
    pub cpu_us_per_sample: f64,
    pub samples_not_used: u64,
    /// Latency under saturation: mostly queueing.
    pub p50_ms: f64,
    pub p99_ms: f64,
    pub hwm_kb: u64,
    pub loadavg_1m: f64,
}

/// Peak RSS at two particle counts and the slope between them.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MemoryRow {
    pub method: Method,
    pub filter_method: String,
    pub particles: [usize; 2],
    pub hwm_kb: [u64; 2],
    /// (HWM large - HWM small) / (large - small), bytes.
    pub bytes_per_particle: f64,
    /// HWM large / large, bytes: the slope plus the process's base.
    pub bytes_per_particle_gross: f64,
}

/// The process-level figures of `emloc bench` (issue 6, items 3 and 4).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SuiteReport {
    pub latency: Vec<LatencyRow>,
    pub sustained: Vec<RateRow>,
    pub memory: Vec<MemoryRow>,
}

/// Run the suite (blocking: it starts its own runtime). `progress` gets a
/// line per run.
///
/// # Errors
/// The first run's [`LoadError`].
pub fn run_suite(bin_dir: &Path, suite: &Suite, progress: &dyn Fn(&str)) -> Result<SuiteReport, LoadError> {
    let rt = crate::tools::cli::runtime().map_err(io("starting the runtime"))?;
    rt.block_on(run_suite_async(bin_dir, suite, &CancellationToken::new(), progress))
}

/// [`run_suite`] inside a runtime, cancellable.
///
/// # Errors
/// The first run's [`LoadError`].
pub async fn run_suite_async(
    bin_dir: &Path,
    suite: &Suite,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<SuiteReport, LoadError> {
    let quiet = |_: &str| {};
    let base = LoadConfig::new(bin_dir.to_path_buf());
    let mut latency = Vec::new();
    for &LatencyRun {
        particles: n,
        method,
        rate_hz,
        ticks,
    } in &suite.latency
    {
        let cfg = LoadConfig {
            particles: n,
            method,
            rate_hz: Some(rate_hz),
            max_ticks: Some(ticks),
            duration_s: ticks as f64 / rate_hz * 3.0 + 10.0,
            ..base.clone()
        };
        let r = run(&cfg, token, &quiet).await?;
        let row = LatencyRow {
            particles: n,
            method,
            filter_method: r.filter_method.clone(),
            receivers: r.receivers,
            rate_hz,
            ticks: r.ticks_published,
            estimates: r.estimates,
            p50_ms: r.latency.p50_ms,
            p99_ms: r.latency.p99_ms,
            max_ms: r.latency.max_ms,
            mean_ms: r.latency.mean_ms,
            over_3ms: r.latency.over_3ms,
            samples_not_used: r.samples_not_used,
            loadavg_1m: r.loadavg_1m,
        };
        progress(&format!(
            "latency: {n} particles, {}: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms over {} ticks",
            row.filter_method, row.p50_ms, row.p99_ms, row.max_ms, r.latency.ticks
        ));
        latency.push(row);
    }
    let mut sustained = Vec::new();
    for &method in &suite.methods {
        let cfg = LoadConfig {
            particles: suite.rate_particles,
            method,
            rate_hz: None,
            in_flight: Some(MAX_RATE_IN_FLIGHT),
            duration_s: suite.rate_duration_s,
            ..base.clone()
        };
        let r = run(&cfg, token, &quiet).await?;
        let row = RateRow {
            particles: r.particles,
            method,
            filter_method: r.filter_method.clone(),
            receivers: r.receivers,
            duration_s: r.publish_s,
            samples_published: r.samples_published,
            published_per_s: r.published_per_s,
            assimilated_per_s: r.assimilated_per_s,
            cpu_us_per_sample: r.daemon_cpu_us_per_sample,
            samples_not_used: r.samples_not_used,
            p50_ms: r.latency.p50_ms,
            p99_ms: r.latency.p99_ms,
            hwm_kb: r.memory.hwm_kb,
            loadavg_1m: r.loadavg_1m,
        };
        progress(&format!(
            "sustained: {} particles, {}: {:.0} samples/s assimilated ({:.0}/s published), {} not used",
            row.particles, r.filter_method, row.assimilated_per_s, row.published_per_s, row.samples_not_used
        ));
        sustained.push(row);
    }
    let mut memory = Vec::new();
    for &method in &suite.methods {
        memory.push(memory_row(&base, method, suite, token, progress).await?);
    }
    Ok(SuiteReport {
        latency,
        sustained,
        memory,
    })
}

pub(super) async fn memory_row(
    base: &LoadConfig,
    method: Method,
    suite: &Suite,
    token: &CancellationToken,
    progress: &dyn Fn(&str),
) -> Result<MemoryRow, LoadError> {
    let mut hwm = [0u64; 2];
    let mut filter_method = String::new();
    for (j, &n) in suite.memory_particles.iter().enumerate() {
        let cfg = LoadConfig {
            particles: n,
            method,
            rate_hz: Some(10.0),
            max_ticks: Some(suite.memory_ticks),
            duration_s: 600.0,
            ..base.clone()
        };
        let r = run(&cfg, token, &|_| {}).await?;
        hwm[j] = r.memory.hwm_kb;
        filter_method = r.filter_method;
    }
    let [small, large] = suite.memory_particles;
    let row = MemoryRow {
        method,
        filter_method,
        particles: suite.memory_particles,
        hwm_kb: hwm,
        bytes_per_particle: (hwm[1] as f64 - hwm[0] as f64) * 1024.0 / (large - small) as f64,
        bytes_per_particle_gross: hwm[1] as f64 * 1024.0 / large as f64,
    };
    progress(&format!(
        "memory: {}: peak RSS {:.1} MB at {small}, {:.1} MB at {large}: {:.1} bytes/particle",
        row.filter_method,
        hwm[0] as f64 / 1024.0,
        hwm[1] as f64 / 1024.0,
        row.bytes_per_particle
    ));
    Ok(row)
}

/// The directory of the running binary, where `emloc-filterd` is; from a
/// test binary in `target/*/deps`, its parent.
pub fn sibling_bin_dir() -> Option<PathBuf> {
    let exe = std::env::current_exe().ok()?;
    let dir = exe.parent()?;
    if daemon_binary(dir).is_err() && dir.ends_with("deps") {
        return dir.parent().map(Path::to_path_buf);
    }
    Some(dir.to_path_buf())
}

/// The `latency` and `memory` objects of `emloc bench --json`: [`run_suite`]
/// with the `emloc-filterd` next to the running binary. A failure becomes
/// `{"error": ...}` in both. Progress lines go to stderr.
pub fn bench_figures(suite: &Suite) -> (serde_json::Value, serde_json::Value) {
    let progress = |l: &str| eprintln!("{l}");
    let result = sibling_bin_dir()
        .ok_or_else(|| LoadError::MissingBinary("emloc-filterd (no directory for the running binary)".into()))
        .and_then(|dir| run_suite(&dir, suite, &progress));
    match result {
        Ok(r) => (
            serde_json::json!({
                "receivers": r.latency.first().map_or(4, |l| l.receivers),
                "rows": r.latency,
                "sustained": r.sustained,
            }),
            serde_json::json!({ "rows": r.memory }),
        ),
        Err(e) => {
            eprintln!("process figures not measured: {e}");
            let v = serde_json::json!({ "error": e.to_string() });
            (v.clone(), v)
        }
    }
}

/// The latency, rate and memory sections of docs/PERFORMANCE.md from the
/// objects [`bench_figures`] made (empty for `null`).
pub fn bench_markdown(latency: &serde_json::Value, memory: &serde_json::Value) -> String {
    let mut s = String::new();
    let rows = |v: &serde_json::Value, key: &str| v.get(key).cloned().unwrap_or_default();
    if let Some(e) = latency.get("error").and_then(|e| e.as_str()) {
        s.push_str(&format!("\n## End-to-end latency, rate, memory\n\nNot measured: {e}\n"));
        return s;
    }
    if let Ok(lat) = serde_json::from_value::<Vec<LatencyRow>>(rows(latency, "rows")) {
        s.push_str("\n## End-to-end latency\n\n");
        s.push_str(
            "`emloc-filterd` as a child process on loopback; one process publishes the samples of 4 receivers \
             (one zenoh publisher each) tick by tick and subscribes to the estimates. Latency of tick k: from just \
             before the put of its last sample to the arrival of its estimate, one clock (the publisher's); \
             nearest-rank percentiles over every tick. `paper` is Algorithm 1 (fixed cost per tick), `resample_move` \
             the default method (tempering and MCMC moves when the ESS falls: variable cost). \
             Target at 1e4 particles: p50 < 1 ms, p99 < 3 ms, in the rows at 200 ticks/s (both methods at the \
             same rate). Rerun one row with `emloc loadtest --particles 10000 --rate 200 --ticks 1000` \
             (`--method default` for `resample_move`).\n\n\
             What limits it: the daemon's CPU time per tick (each sample's likelihood over the cloud, each \
             sample's residual score over up to 4096 particles, the step) plus the hops of a tick: the sample \
             through zenoh to the daemon's runtime, to a filter worker, which puts the estimate itself, through \
             zenoh back to the subscriber. `resample_move` publishes a tick whose weights keep ESS >= N/4 \
             before its tempering and MCMC moves, which then run while the daemon waits for the next tick (on \
             every core once a sweep is worth it), so only the ticks that fall below N/4 (the first few) carry \
             their moves in the latency. The rows at 10 ticks/s show the machine rather than the daemon: \
             between ticks both cores go idle, and each hop then waits for a sleeping core to wake (on a \
             virtual machine an idle core halts, and waking it goes through the hypervisor), which costs \
             Algorithm 1 as much as the default. The tail is the scheduler: with other \
             work on the two cores (see the load average) a wake-up of the daemon or of a zenoh thread waits up \
             to a few ms.\n\n",
        );
        s.push_str("| particles | method | ticks/s | ticks | p50 (ms) | p99 (ms) | max (ms) | mean (ms) | ticks > 3 ms | samples not used | load average |\n|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for r in &lat {
            s.push_str(&format!(
                "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3} | {} | {} | {:.2} |\n",
                r.particles,
                r.filter_method,
                r.rate_hz,
                r.ticks,
                r.p50_ms,
                r.p99_ms,
                r.max_ms,
                r.mean_ms,
                r.over_3ms,
                r.samples_not_used,
                r.loadavg_1m
            ));
        }
    }
    if let Ok(rate) = serde_json::from_value::<Vec<RateRow>>(rows(latency, "sustained")) {
        s.push_str("\n## Sustained sample rate\n\n");
        s.push_str(
            "The same set-up publishing as fast as the daemon takes the samples: at most 256 ticks ahead of the \
             last estimate, over blocking congestion control (back-pressure, no loss). `assimilated/s` is the \
             growth of the estimates' `samples_total` over their arrival times after the first 10 % of the run; \
             the latency under saturation is the window's queueing. Target at 1e3 particles: at least 20 000 \
             samples/s. Rerun with `emloc loadtest --mode max-rate`.\n\n\
             What limits it: the daemon's one loop thread, on a core it shares with everything else: per sample \
             the decode and checks, the likelihood and the residual score (each a pass over the 1e3 particles), \
             per tick the step and the estimate's put, and, with the subscriber queue full, a wake-up of zenoh's \
             receive thread per sample taken.\n\n",
        );
        s.push_str("| particles | method | receivers | s | published/s | assimilated/s | daemon CPU (us/sample) | not used | p50 (ms) | p99 (ms) | peak RSS (MB) | load average |\n|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n");
        for r in &rate {
            s.push_str(&format!(
                "| {} | {} | {} | {:.1} | {:.0} | {:.0} | {:.1} | {} | {:.1} | {:.1} | {:.1} | {:.2} |\n",
                r.particles,
                r.filter_method,
                r.receivers,
                r.duration_s,
                r.published_per_s,
                r.assimilated_per_s,
                r.cpu_us_per_sample,
                r.samples_not_used,
                r.p50_ms,
                r.p99_ms,
                r.hwm_kb as f64 / 1024.0,
                r.loadavg_1m
            ));
        }
    }
    if let Ok(mem) = serde_json::from_value::<Vec<MemoryRow>>(rows(memory, "rows")) {
        s.push_str("\n## Memory\n\n");
        s.push_str(
            "Peak RSS (`VmHWM`) of the daemon process after a few ticks at each particle count; bytes per particle \
             is the slope between the two, gross is the large run's peak over its particles (the process's base \
             included). Target at 1e6 particles: under 100 bytes per particle. Rerun with `emloc loadtest --mode memory`.\n\n\
             What limits it: the columns the filter keeps per particle (position x, y, z; log-weight; the tick's \
             pending log-likelihood; the normalised weight; the resampling ancestor and the gather's scratch \
             column), about 7.5 f64 for `paper`; `resample_move` adds its proposal columns. The intercept is \
             the daemon's base (runtime, zenoh, buffers), about 13 MB.\n\n",
        );
        s.push_str(
            "| method | particles | peak RSS (MB) | bytes/particle | gross bytes/particle |\n|---|---|---|---:|---:|\n",
        );
        for r in &mem {
            s.push_str(&format!(
                "| {} | {} / {} | {:.1} / {:.1} | {:.1} | {:.1} |\n",
                r.filter_method,
                r.particles[0],
                r.particles[1],
                r.hwm_kb[0] as f64 / 1024.0,
                r.hwm_kb[1] as f64 / 1024.0,
                r.bytes_per_particle,
                r.bytes_per_particle_gross
            ));
        }
    }
    s
}
