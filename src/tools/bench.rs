//! `emloc bench`: the speed of the filter's inner loop, measured against a
//! plain scalar reference in the same run.
//!
//! For each particle count, likelihood and thread count it times (medians):
//! - the likelihood pass alone (4 receivers, [`crate::filter::Filter::assimilate_batch`]);
//! - a whole filter step of Algorithm 1 (predict, weight 4 receivers,
//!   normalise, ESS, systematic resampling, estimate);
//! - the scalar reference: the straightforward per-particle loop over
//!   [`EmitterModel::log_likelihood_one`] (libm `sin_cos`, `ln`), one thread.
//!
//! End-to-end latency and the daemon's memory are measured over real
//! processes by [`crate::tools::loadtest`] and folded into the same report.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::Context;
use clap::Args;

use serde::{Deserialize, Serialize};

use crate::eval::twin;
use crate::model::measurement::{EmitterModel, MeasurementModel, Observation};
use crate::model::scenario::{LikelihoodKind, MethodKind, ResamplingKind, Scenario};
use crate::model::simulate::SimulatedReceiver;

/// One row of the table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Row {
    /// `"paper"`: Algorithm 1 (systematic resampling); `"default"`: the
    /// method a scenario without a `method` line runs (`resample_move`).
    #[serde(default = "paper_method")]
    pub method: String,
    pub particles: usize,
    pub likelihood: String,
    pub threads: usize,
    /// Likelihood pass over 4 receivers, ms (median).
    pub pass_ms: f64,
    /// Whole filter step, ms: the median of single steps for `paper`; for
    /// `default` the amortised figure, [`Self::run_step_ms`].
    pub step_ms: f64,
    /// The mean step over a whole 100-step twin run of the paper scenario
    /// (data simulated beforehand, not timed; median over repeated runs),
    /// ms: resampling, tempering and MCMC moves amortised as they fall.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub run_step_ms: Option<f64>,
    /// Scalar reference pass over 4 receivers, ms (median, one thread).
    pub scalar_pass_ms: f64,
    /// Particle-receiver evaluations per second in the fast pass.
    pub evals_per_s: f64,
    /// scalar_pass_ms / step_ms.
    pub step_speedup_vs_scalar_pass: f64,
    pub reps: usize,
}

fn paper_method() -> String {
    "paper".into()
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Machine {
    pub cpu: String,
    pub cores: usize,
    pub simd: String,
}

/// The whole report (`emloc bench --json`).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct BenchReport {
    pub machine: Machine,
    pub rows: Vec<Row>,
    /// Whether 1 and 2 threads gave bit-identical estimates.
    pub threads_identical: bool,
    pub latency: serde_json::Value,
    pub memory: serde_json::Value,
    /// The phase stages' cost (default method on complex data).
    #[serde(default)]
    pub phase: Vec<PhaseRow>,
    /// The self-check's cost (silence test and dispersion windows).
    #[serde(default)]
    pub check: Vec<CheckRow>,
}

/// The default method's whole 100-step run on the paper scenario with the
/// filter's check of itself (`silence_test`, `consistency_window`: the
/// defaults) and without it, runs alternating, one thread: what the check
/// costs a step.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckRow {
    pub particles: usize,
    /// `amplitude`, or `phase stages` (complex data, unknown phase offsets).
    pub data: String,
    pub threads: usize,
    /// Mean step with the check, ms (median over runs).
    pub step_ms: f64,
    /// The same without it, ms.
    pub unchecked_step_ms: f64,
    pub runs: usize,
}

/// Time one [`CheckRow`] for about `budget_s` (at least 3 runs of each).
pub fn measure_check(n: usize, phase: bool, budget_s: f64) -> CheckRow {
    let mut s = if phase {
        phase_scenario("bench, check")
    } else {
        method_scenario("default", n, LikelihoodKind::Amplitude)
    };
    s.filter.particles = n;
    let mut unchecked = s.clone();
    unchecked.filter.consistency_window = 0;
    unchecked.filter.silence_test = false;
    let data = twin::simulate(&s, s.seed);
    let (step_ms, unchecked_step_ms, runs) = alternating_steps_ms([&s, &unchecked], &data, 1, budget_s);
    CheckRow {
        particles: n,
        data: if phase { "phase stages" } else { "amplitude" }.into(),
        threads: 1,
        step_ms,
        unchecked_step_ms,
        runs,
    }
}

/// The paper scenario with complex data, unknown phase offsets and the
/// default method (no `method` line): what the phase stages run on.
fn phase_scenario(name: &str) -> Scenario {
    let text = crate::model::scenario::PAPER_TOML
        .replace("method = \"paper\"", "")
        .replace("likelihood = \"amplitude\"", "likelihood = \"complex\"");
    let mut s = Scenario::from_toml_str(&text, name).expect("the paper scenario parses");
    s.noise.phase_offset = crate::model::scenario::PhaseOffset::Random;
    s
}

/// The mean step of whole twin runs of `runs[0]` and `runs[1]` on the same
/// `data` (simulated beforehand, not timed) on `threads` threads, runs
/// alternating so that whatever else the machine does falls on both
/// alike, repeated for about `budget_s` each (at least 3, at most 500):
/// the two medians, ms per step, and how many runs each.
fn alternating_steps_ms(
    runs: [&Scenario; 2],
    data: &[Vec<Observation>],
    threads: usize,
    budget_s: f64,
) -> (f64, f64, usize) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    let (mut a, mut b) = (Vec::new(), Vec::new());
    let start = Instant::now();
    pool.install(|| {
        while a.len() < 3 || (start.elapsed().as_secs_f64() < 2.0 * budget_s && a.len() < 500) {
            for (s, out) in [(runs[0], &mut a), (runs[1], &mut b)] {
                let t = Instant::now();
                std::hint::black_box(twin::run_on_data(s, s.seed, data));
                out.push(t.elapsed().as_secs_f64() * 1e3 / f64::from(s.steps));
            }
        }
    });
    let median = crate::service::daemon::health::median;
    (median(&a), median(&b), a.len())
}

/// The default method's whole 100-step run on the paper scenario with
/// complex data and unknown offsets, one thread: the mean step with the
/// phase stages and with the modulus only (`use_phase = false`), same run.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PhaseRow {
    pub particles: usize,
    pub nuisances: String,
    pub threads: usize,
    /// Mean wall time per step over the run, phase stages, ms.
    pub step_ms: f64,
    /// The same with the modulus only, ms.
    pub modulus_step_ms: f64,
    /// The stage in force at the end.
    pub final_stage: String,
    /// Final error, m (x, y), and the final stage's bound.
    pub final_error_m: [f64; 2],
    pub bound_m: [f64; 2],
}

/// Time one [`PhaseRow`]: the medians of 3 runs each, alternating.
pub fn measure_phase(n: usize, frequency_offset_hz: f64) -> PhaseRow {
    let mut s = phase_scenario("bench, phase");
    s.filter.particles = n;
    s.noise.frequency_offset_hz = frequency_offset_hz;
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .expect("thread pool");
    let data = twin::simulate(&s, s.seed);
    let r = pool.install(|| twin::run_on_data(&s, s.seed, &data));
    let mut m = s.clone();
    m.filter.use_phase = Some(false);
    // medians of at least 3 runs each, alternating
    let (step_ms, modulus_step_ms, _) = alternating_steps_ms([&s, &m], &data, 1, 0.0);
    let stage = r.estimates.last().and_then(|e| e.stage);
    let bound = stage.map(|st| crate::eval::crlb::stage_bound(&s, st));
    PhaseRow {
        particles: n,
        nuisances: if frequency_offset_hz > 0.0 {
            format!("phase + {frequency_offset_hz} Hz frequency offset")
        } else {
            "phase offset".into()
        },
        threads: 1,
        step_ms,
        modulus_step_ms,
        final_stage: stage.map_or("none".into(), |st| st.name().to_string()),
        final_error_m: [r.final_error_x_m, r.final_error_y_m],
        bound_m: bound.map_or([f64::NAN; 2], |b| [b.x_m, b.y_m]),
    }
}

/// What to run.
#[derive(Debug, Clone)]
pub struct BenchOptions {
    pub sizes: Vec<usize>,
    pub threads: Vec<usize>,
    /// Target wall time per measurement, s (reps adapt to it).
    pub budget_s: f64,
    /// The phase stages' table ([`PhaseRow`]).
    pub phase: bool,
    /// The filter's rows (likelihood pass, step, the self-check); without
    /// them only the phase table and the process-level runs.
    pub filter_rows: bool,
    /// The process-level runs (latency, sustained rate, memory of the real
    /// daemon, [`crate::tools::loadtest`]); `None` skips them.
    pub processes: Option<crate::tools::loadtest::Suite>,
}

impl BenchOptions {
    pub fn full() -> Self {
        Self {
            sizes: vec![1_000, 10_000, 100_000, 1_000_000],
            threads: vec![1, 2],
            budget_s: 1.5,
            phase: true,
            filter_rows: true,
            processes: Some(crate::tools::loadtest::Suite::full()),
        }
    }

    pub fn quick() -> Self {
        Self {
            budget_s: 0.3,
            processes: Some(crate::tools::loadtest::Suite::quick()),
            ..Self::full()
        }
    }
}

/// The paper scenario with `n` particles, Algorithm 1, systematic
/// resampling and the given likelihood.
pub fn bench_scenario(n: usize, kind: LikelihoodKind) -> Scenario {
    let mut s = Scenario::paper();
    s.filter.particles = n;
    s.filter.likelihood = kind;
    s.filter.method = Some(MethodKind::Paper);
    s.filter.resampling = ResamplingKind::Systematic;
    s
}

/// The paper scenario as a row's method runs it: [`bench_scenario`] for
/// `paper`; for `default` the built-in file without its `method` line
/// (`resample_move`, still emitter), as `emloc twin --method resample-move`.
pub fn method_scenario(method: &str, n: usize, kind: LikelihoodKind) -> Scenario {
    if method == "paper" {
        return bench_scenario(n, kind);
    }
    let text = crate::model::scenario::PAPER_TOML.replace("method = \"paper\"", "");
    let mut s = Scenario::from_toml_str(&text, "bench, default method").expect("the paper scenario parses");
    s.filter.particles = n;
    s.filter.likelihood = kind;
    s
}

/// The mean step of whole twin runs of the paper scenario (data simulated
/// once, outside the timing) on `threads` threads, for Algorithm 1 and for
/// the default method, runs alternating so that whatever else the machine
/// does falls on both alike: the medians over runs repeated for about
/// `budget_s` each (at least 3), ms per step, (paper, default).
pub fn run_steps_ms(n: usize, threads: usize, budget_s: f64) -> (f64, f64) {
    let paper = method_scenario("paper", n, LikelihoodKind::Amplitude);
    let default = method_scenario("default", n, LikelihoodKind::Amplitude);
    let data = twin::simulate(&paper, paper.seed);
    let (p, d, _) = alternating_steps_ms([&paper, &default], &data, threads, budget_s);
    (p, d)
}

fn data(s: &Scenario, steps: u32) -> Vec<Vec<Observation>> {
    let mut rxs: Vec<SimulatedReceiver> = (0..s.receivers.len())
        .map(|i| SimulatedReceiver::new(s, i, 1))
        .collect();
    (1..=steps)
        .map(|k| rxs.iter_mut().map(|r| r.sample(k)).collect())
        .collect()
}

/// Time `f` repeatedly for about `budget_s` (at least 3 and at most 500
/// times) and return the median in ms and the count.
fn time_it(budget_s: f64, mut f: impl FnMut()) -> (f64, usize) {
    let start = Instant::now();
    let mut times = Vec::new();
    while times.len() < 3 || (start.elapsed().as_secs_f64() < budget_s && times.len() < 500) {
        let t = Instant::now();
        f();
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    let n = times.len();
    (crate::service::daemon::health::median(&times), n)
}

/// The scalar reference pass: per particle, per receiver, libm math.
pub fn scalar_pass(
    model: &EmitterModel,
    prepared: &[<EmitterModel as MeasurementModel>::Prepared],
    pos: &[Vec<f64>; 3],
    out: &mut [f64],
) {
    for s in prepared {
        for i in 0..out.len() {
            out[i] += model.log_likelihood_one(s, [pos[0][i], pos[1][i], pos[2][i]], None);
        }
    }
}

fn measure(method: &str, n: usize, kind: LikelihoodKind, threads: usize, budget_s: f64) -> Row {
    let s = method_scenario(method, n, kind);
    let obs = data(&s, 400);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("thread pool");
    pool.install(|| {
        let mut filter = crate::eval::setup::build_filter(&s, 1);
        // warm up: converge a little so the cloud is realistic
        for (k, o) in obs.iter().take(3).enumerate() {
            filter.step((k + 1) as f64, o);
        }
        let tick = &obs[3];
        let (pass_ms, _) = time_it(budget_s, || {
            filter.assimilate_batch(tick);
            filter.discard_pending();
        });
        let mut k = 3usize;
        let (step_ms, reps) = time_it(budget_s, || {
            let o = &obs[k % obs.len()];
            k += 1;
            filter.step(k as f64, o);
        });
        let model = *filter.model();
        let prepared: Vec<_> = tick.iter().map(|o| model.prepare(o)).collect();
        let mut out = vec![0.0; n];
        let pos = filter.state().particles.pos.clone();
        let (scalar_pass_ms, _) = time_it(budget_s, || {
            out.iter_mut().for_each(|x| *x = 0.0);
            scalar_pass(&model, &prepared, &pos, &mut out);
            std::hint::black_box(&out);
        });
        let evals = (n * tick.len()) as f64;
        Row {
            method: method.to_string(),
            particles: n,
            likelihood: twin::serde_name(&kind),
            threads,
            pass_ms,
            step_ms,
            run_step_ms: None,
            scalar_pass_ms,
            evals_per_s: evals / (pass_ms * 1e-3),
            step_speedup_vs_scalar_pass: scalar_pass_ms / step_ms,
            reps,
        }
    })
}

/// Run a short filter with 1 and with 2 threads and compare every estimate
/// bit for bit.
pub fn threads_identical(n: usize) -> bool {
    let run = |threads: usize| {
        let s = bench_scenario(n, LikelihoodKind::Amplitude);
        let obs = data(&s, 5);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("thread pool");
        pool.install(|| {
            let mut f = crate::eval::setup::build_filter(&s, 9);
            obs.iter()
                .enumerate()
                .map(|(k, o)| serde_json::to_string(&f.step((k + 1) as f64, o)).expect("estimate serialises"))
                .collect::<Vec<_>>()
        })
    };
    run(1) == run(2)
}

/// Which instruction set the kernels dispatch to on this machine.
pub fn simd_level() -> String {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx512f")
            && std::is_x86_feature_detected!("avx512dq")
            && std::is_x86_feature_detected!("avx512vl")
            && std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
        {
            return "x86_64+avx512f+avx512dq+avx512vl+avx2+fma".into();
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            return "x86_64+avx2+fma".into();
        }
        if std::is_x86_feature_detected!("sse4.1") {
            return "x86_64+sse4.1".into();
        }
    }
    "baseline".into()
}

pub fn machine() -> Machine {
    let cpu = crate::tools::procfs::cpu_model();
    Machine {
        cpu,
        cores: std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1),
        simd: simd_level(),
    }
}

/// Run the filter benchmarks; `progress` gets a line per row.
pub fn run(opts: &BenchOptions, progress: &dyn Fn(&Row)) -> BenchReport {
    let mut rows = Vec::new();
    for &n in opts.sizes.iter().filter(|_| opts.filter_rows) {
        for kind in [LikelihoodKind::Complex, LikelihoodKind::Amplitude] {
            for &t in &opts.threads {
                let row = measure("paper", n, kind, t, opts.budget_s);
                progress(&row);
                rows.push(row);
            }
        }
        if n <= 100_000 {
            for &t in &opts.threads {
                // the amortised steps of whole runs (the amplitude
                // likelihood: the paper's; Eq. 8 as written collapses the
                // cloud), both methods side by side
                let (paper_ms, default_ms) = run_steps_ms(n, t, opts.budget_s);
                if let Some(p) = rows
                    .iter_mut()
                    .find(|r| r.method == "paper" && r.particles == n && r.threads == t && r.likelihood == "amplitude")
                {
                    p.run_step_ms = Some(paper_ms);
                }
                let mut row = measure("default", n, LikelihoodKind::Amplitude, t, opts.budget_s);
                row.step_ms = default_ms;
                row.run_step_ms = Some(default_ms);
                row.step_speedup_vs_scalar_pass = row.scalar_pass_ms / default_ms;
                progress(&row);
                rows.push(row);
            }
        }
    }
    let mut phase = Vec::new();
    for &n in opts.sizes.iter().filter(|n| opts.phase && **n <= 10_000) {
        for df in [0.0, 20.0] {
            phase.push(measure_phase(n, df));
        }
    }
    let mut check = Vec::new();
    for &n in opts.sizes.iter().filter(|n| opts.filter_rows && **n <= 10_000) {
        check.push(measure_check(n, false, opts.budget_s));
        if opts.phase && n <= 1_000 {
            check.push(measure_check(n, true, opts.budget_s));
        }
    }
    let (latency, memory) = match &opts.processes {
        Some(suite) => crate::tools::loadtest::bench_figures(suite),
        None => (serde_json::Value::Null, serde_json::Value::Null),
    };
    BenchReport {
        machine: machine(),
        rows,
        threads_identical: threads_identical(50_000),
        latency,
        memory,
        phase,
        check,
    }
}

/// The report as Markdown (docs/PERFORMANCE.md).
pub fn markdown(r: &BenchReport) -> String {
    let mut s = String::new();
    s.push_str("# Performance\n\nRegenerate with `cargo run --release -- bench --write-doc docs/PERFORMANCE.md` (about 3 minutes; `--quick` for a shorter run).\n\n");
    s.push_str(&format!(
        "Machine: {}, {} cores, kernels dispatched to `{}`.\n\n",
        r.machine.cpu, r.machine.cores, r.machine.simd
    ));
    s.push_str("Medians, 4 receivers, paper scenario. `pass` is the likelihood pass alone; `step` a whole step of Algorithm 1 (predict, weight, normalise, ESS, systematic resampling, estimate); `scalar` the plain per-particle loop with libm `sin_cos`/`ln`, one thread, same run.\n\n");
    s.push_str("| particles | method | likelihood | threads | pass (ms) | step (ms) | scalar pass (ms) | evals/s | scalar pass / step |\n|---:|---|---|---:|---:|---:|---:|---:|---:|\n");
    for row in &r.rows {
        s.push_str(&format!(
            "| {} | {} | {} | {} | {:.3} | {:.3} | {:.3} | {:.3e} | {:.1}x |\n",
            row.particles,
            row.method,
            row.likelihood,
            row.threads,
            row.pass_ms,
            row.step_ms,
            row.scalar_pass_ms,
            row.evals_per_s,
            row.step_speedup_vs_scalar_pass
        ));
    }
    s.push_str(&format!(
        "\n1 and 2 threads give bit-identical estimates: **{}**.\n",
        r.threads_identical
    ));
    let amortised: Vec<(&Row, &Row)> = r
        .rows
        .iter()
        .filter(|d| d.method == "default")
        .filter_map(|d| {
            let p = r.rows.iter().find(|p| {
                p.method == "paper"
                    && p.particles == d.particles
                    && p.threads == d.threads
                    && p.likelihood == d.likelihood
            })?;
            Some((d, p))
        })
        .collect();
    if !amortised.is_empty() {
        s.push_str("\n## The default method against Algorithm 1\n\nThe mean step over a whole 100-step twin run of the paper scenario (amplitude likelihood; the data simulated beforehand), median over repeated runs, same run of the benchmark, runs of the two methods alternating: `default` is `resample_move` (adaptive tempering, resampling and MCMC moves only when the ESS falls below half the cloud, the history folded into its Taylor summary, proposals screened by delayed acceptance once the cloud is concentrated), `paper` Algorithm 1 with systematic resampling. Target: default at most 2x Algorithm 1 at 1e4, one thread.\n\n| particles | threads | default (ms/step) | Algorithm 1 (ms/step) | ratio |\n|---:|---:|---:|---:|---:|\n");
        for (d, p) in amortised {
            let (dm, pm) = (d.step_ms, p.run_step_ms.unwrap_or(f64::NAN));
            s.push_str(&format!(
                "| {} | {} | {:.3} | {:.3} | {:.2}x |\n",
                d.particles,
                d.threads,
                dm,
                pm,
                dm / pm
            ));
        }
    }
    if !r.phase.is_empty() {
        s.push_str("\n## Phase stages\n\nThe default method (`resample_move`) on the paper scenario with complex data and unknown offsets per receiver, one thread: the mean step over a whole 100-step run (amortised: stage switches, tempering and MCMC moves included), median of 3 runs, next to the same run weighing the modulus only (`use_phase = false`), runs alternating. `emloc bench --phase-only --sizes 1000,10000` reruns this table alone.\n\n| particles | nuisances | step, phase stages (ms) | step, modulus only (ms) | ratio | final stage | final error x / y (m) | its bound x / y (m) |\n|---:|---|---:|---:|---:|---|---:|---:|\n");
        for p in &r.phase {
            s.push_str(&format!(
                "| {} | {} | {:.2} | {:.2} | {:.1}x | {} | {:.3} / {:.3} | {:.3} / {:.3} |\n",
                p.particles,
                p.nuisances,
                p.step_ms,
                p.modulus_step_ms,
                p.step_ms / p.modulus_step_ms,
                p.final_stage,
                p.final_error_m[0],
                p.final_error_m[1],
                p.bound_m[0],
                p.bound_m[1]
            ));
        }
    }
    if !r.check.is_empty() {
        s.push_str("\n## The filter's check of itself\n\nThe default method on the paper scenario, a whole 100-step run, one thread, with the check (the silence test of each sample over up to 512 particles of the cloud, the dispersion windows of 128 samples per receiver judged at the best of 64 particles) and without it (`silence_test = false`, `consistency_window = 0`); runs alternating, medians, same run of the benchmark. The check costs about the same per tick at every particle count (its walks read at most 512 and 65 particles), so it weighs most where the step is cheapest; most of it is the best-fit search, 65 candidates over every sample of the windows (comparing them on a strided subset made the amplitude's fit, and so the check, too poor: false alarms on the model's own data).\n\n| particles | data | step, checked (ms) | step, unchecked (ms) | ratio | runs |\n|---:|---|---:|---:|---:|---:|\n");
        for c in &r.check {
            s.push_str(&format!(
                "| {} | {} | {:.3} | {:.3} | {:.2}x | {} |\n",
                c.particles,
                c.data,
                c.step_ms,
                c.unchecked_step_ms,
                c.step_ms / c.unchecked_step_ms,
                c.runs
            ));
        }
    }
    s.push_str(&crate::tools::loadtest::bench_markdown(&r.latency, &r.memory));
    s
}

#[derive(Args)]
pub struct BenchArgs {
    /// Shorter measurements (under a minute in all).
    #[arg(long)]
    pub quick: bool,
    /// Print one JSON object instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Particle counts to measure (comma-separated); default 1e3,1e4,1e5,1e6.
    #[arg(long, value_delimiter = ',')]
    pub sizes: Option<Vec<usize>>,
    /// Also write the report as Markdown to this file (docs/PERFORMANCE.md).
    #[arg(long)]
    pub write_doc: Option<PathBuf>,
    /// Only the in-process filter rows (paper and default methods): no
    /// phase-stage table, no daemon processes (latency, rate, memory).
    #[arg(long)]
    pub filter_only: bool,
    /// Only the phase stages' table (mean step with the phase stages
    /// against the modulus only, 1e3 and 1e4 particles of --sizes).
    #[arg(long, conflicts_with = "filter_only")]
    pub phase_only: bool,
    /// Thread counts for the rows (comma-separated); default 1,2.
    #[arg(long, value_delimiter = ',')]
    pub threads: Option<Vec<usize>>,
}

/// `emloc bench`: the table (or `--json`) on stdout, `--write-doc` to a file.
///
/// # Errors
/// A bad flag, a failed measurement, a file that cannot be written.
pub fn command(a: BenchArgs) -> anyhow::Result<()> {
    let mut opts = if a.quick {
        BenchOptions::quick()
    } else {
        BenchOptions::full()
    };
    if let Some(sizes) = a.sizes {
        anyhow::ensure!(
            sizes.iter().all(|&n| (2..=50_000_000).contains(&n)),
            "--sizes must be in 2..=50000000"
        );
        opts.sizes = sizes;
    }
    if let Some(threads) = a.threads {
        anyhow::ensure!(
            threads.iter().all(|&t| (1..=1024).contains(&t)),
            "--threads must be in 1..=1024"
        );
        opts.threads = threads;
    }
    if a.filter_only {
        opts.phase = false;
        opts.processes = None;
    }
    if a.phase_only {
        opts.filter_rows = false;
        opts.processes = None;
    }
    let json = a.json;
    if !json {
        println!(
            "{:>7} {:>9} {:>10} {:>3} {:>10} {:>10} {:>11} {:>12} {:>12} {:>9}",
            "method",
            "particles",
            "likelihood",
            "thr",
            "pass_ms",
            "step_ms",
            "run_step_ms",
            "scalar_ms",
            "evals/s",
            "scalar/step"
        );
    }
    let report = run(&opts, &|r| {
        let line = format!(
            "{:>7} {:>9} {:>10} {:>3} {:>10.3} {:>10.3} {:>11} {:>12.3} {:>12.3e} {:>9.1}x",
            r.method,
            r.particles,
            r.likelihood,
            r.threads,
            r.pass_ms,
            r.step_ms,
            r.run_step_ms.map_or("-".to_string(), |v| format!("{v:.3}")),
            r.scalar_pass_ms,
            r.evals_per_s,
            r.step_speedup_vs_scalar_pass
        );
        if json {
            eprintln!("{line}")
        } else {
            println!("{line}")
        }
    });
    if json {
        println!("{}", serde_json::to_string(&report)?);
    } else {
        println!(
            "machine: {} ({} cores, kernels: {})",
            report.machine.cpu, report.machine.cores, report.machine.simd
        );
        println!("1 and 2 threads give identical estimates: {}", report.threads_identical);
        for p in &report.phase {
            println!(
                "phase stages: {} particles, {}: {:.2} ms/step against {:.2} modulus only ({:.1}x), final stage {}",
                p.particles,
                p.nuisances,
                p.step_ms,
                p.modulus_step_ms,
                p.step_ms / p.modulus_step_ms,
                p.final_stage
            );
        }
        for c in &report.check {
            println!(
                "self-check: {} particles, {}: {:.3} ms/step checked, {:.3} unchecked ({:.2}x, {} runs each)",
                c.particles,
                c.data,
                c.step_ms,
                c.unchecked_step_ms,
                c.step_ms / c.unchecked_step_ms,
                c.runs
            );
        }
    }
    if let Some(path) = a.write_doc {
        std::fs::write(&path, markdown(&report)).with_context(|| format!("writing {}", path.display()))?;
    }
    Ok(())
}
