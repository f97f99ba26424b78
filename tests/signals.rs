//! Real signals in (issue 24): SigMF recordings made into tick samples.
//!
//! - the project's own recordings (`emloc twin --sigmf`'s writer) read
//!   back as the physical model's tick samples: the complex envelope at
//!   t_k with the twin's relative noise, measured as such, cf32 and ci16;
//! - the filter on those samples localises as the twin does on its own.

use std::path::Path;

use num_complex::Complex64;

use emloc::eval::twin;
use emloc::model::measurement::Observation;
use emloc::model::scenario::Scenario;
use emloc::model::simulate::Nuisances;
use emloc::service::iq::{IqConfig, IqSource};
use emloc::service::sigmf::DataType;
use emloc::service::sigmf_twin::{self, SigmfTwinConfig};

fn iq_scenario() -> Scenario {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/iq.toml");
    Scenario::from_file(Path::new(path)).expect("config/scenarios/iq.toml")
}

/// Every receiver's tick samples from the recordings in `dir`, by step.
fn tick_samples(s: &Scenario, dir: &Path, cfg: &IqConfig) -> Vec<Vec<Observation>> {
    let data = sigmf_twin::read_back(s, dir, s.steps, cfg).unwrap();
    assert!(data.iter().all(|t| t.len() == s.receivers.len()), "every tick recorded");
    data
}

/// The recording's tick samples are the model's: over the 400 samples of
/// a run, the complex ratio to the noise-free envelope at t_k (with the
/// receiver's phase offset) has mean 1 within its standard error and a
/// spread of the scenario's relative noise; the noise each fit measured
/// is r A within a few per cent; the positions are the track's to a
/// millimetre. Both for cf32 and for ci16 data.
#[test]
fn project_recordings_read_back_as_the_models_tick_samples() {
    let s = iq_scenario();
    let truth = s.truth();
    for datatype in ["cf32_le", "ci16_le"] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = SigmfTwinConfig {
            datatype: DataType::parse(datatype).unwrap(),
            ..SigmfTwinConfig::default()
        };
        let written = sigmf_twin::write(&s, s.seed, dir.path(), &cfg).unwrap();
        assert_eq!(written.clipped, 0, "{datatype}: nothing clipped");
        assert_eq!(written.samples_per_receiver, 960 * 101);
        let size = std::fs::metadata(dir.path().join("drone1.sigmf-data")).unwrap().len();
        assert_eq!(
            size,
            960 * 101 * DataType::parse(datatype).unwrap().sample_bytes() as u64
        );
        let mut ratios = Vec::new();
        let mut noise_ratio = Vec::new();
        let mut worst_position = 0f64;
        for (i, r) in s.receivers.iter().enumerate() {
            let nuisance = Nuisances::draw(&s, s.seed, &r.id);
            let mut src = IqSource::open(
                &s,
                &r.id,
                &sigmf_twin::meta_path(dir.path(), &r.id),
                None,
                IqConfig::default(),
            )
            .unwrap();
            assert_eq!(src.last_step(), s.steps);
            for k in 1..=s.steps {
                let t = f64::from(k);
                let got = src.sample(k).unwrap().expect("a window per tick");
                assert_eq!(got.fit.samples, 960, "tick {k}: the whole window");
                let (rx, clean) = truth.received(i, t);
                let want = Complex64::from_polar(
                    clean.amplitude,
                    std::f64::consts::TAU * (clean.phase_turns + nuisance.phase_turns(t)),
                );
                ratios.push(got.obs.value / want);
                noise_ratio.push(got.noise_sigma / (s.noise.relative_sigma * clean.amplitude));
                for a in 0..3 {
                    worst_position = worst_position.max((got.obs.rx.position_m[a] - rx.position_m[a]).abs());
                }
                assert_eq!(got.obs.t_s, t);
                assert_eq!(got.obs.rx.center_frequency_hz, r.center_frequency_hz);
            }
        }
        let n = ratios.len() as f64;
        let mean = ratios.iter().sum::<Complex64>() / n;
        let sd = (ratios.iter().map(|z| (z - mean).norm_sqr()).sum::<f64>() / (2.0 * (n - 1.0))).sqrt();
        let r = s.noise.relative_sigma;
        let se = r / n.sqrt();
        eprintln!(
            "{datatype}: mean ratio {mean:.5}, sd per part {sd:.5} (r = {r}), measured noise / r A {:.4}, worst \
             position error {worst_position:.2e} m",
            noise_ratio.iter().sum::<f64>() / n
        );
        assert!(
            (mean.re - 1.0).abs() < 4.0 * se && mean.im.abs() < 4.0 * se,
            "{datatype}: biased: {mean}"
        );
        assert!((sd / r - 1.0).abs() < 0.1, "{datatype}: spread {sd} vs {r}");
        let measured = noise_ratio.iter().sum::<f64>() / n;
        assert!(
            (measured - 1.0).abs() < 0.03,
            "{datatype}: measured noise {measured} of r A"
        );
        assert!(worst_position < 1e-3, "{datatype}: positions off by {worst_position} m");
    }
}

/// The filter on the recordings' tick samples: over 8 seeds its final
/// error is that of the twin on its own samples over the same seeds, to
/// seed noise: the RMS over the 16 axis errors, each over its bound, is
/// within 1.5 of the twin's.
#[test]
fn recordings_localise_like_the_twin() {
    let s = iq_scenario();
    let seeds: Vec<u64> = (0..8).map(|r| s.seed + r).collect();
    let mut iq_err = Vec::new();
    let mut twin_err = Vec::new();
    let bound = emloc::eval::crlb::stage_bound(&s, emloc::filter::Stage::FirstDifference);
    for &seed in &seeds {
        let dir = tempfile::tempdir().unwrap();
        sigmf_twin::write(&s, seed, dir.path(), &SigmfTwinConfig::default()).unwrap();
        let data = tick_samples(&s, dir.path(), &IqConfig::default());
        let iq = twin::run_on_data(&s, seed, &data);
        let tw = twin::run_once(&s, seed);
        for (run, out) in [(&iq, &mut iq_err), (&tw, &mut twin_err)] {
            out.push([run.final_error_x_m / bound.x_m, run.final_error_y_m / bound.y_m]);
        }
    }
    let rms = |v: &[[f64; 2]]| (v.iter().map(|e| e[0] * e[0] + e[1] * e[1]).sum::<f64>() / (2 * v.len()) as f64).sqrt();
    let (iq, tw) = (rms(&iq_err), rms(&twin_err));
    eprintln!("final error over the bound, RMS over 8 seeds and both axes: recordings {iq:.3}, twin {tw:.3}");
    assert!(iq < 1.5 * tw.max(1.0), "recordings {iq} vs twin {tw} (bound units)");
}

mod common;

use std::process::{Command, Stdio};
use std::time::Duration;

use common::{free_endpoint, lines, spawn, Children};
use emloc::service::wire::EstimateMsg;

fn emloc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("run emloc")
}

/// `emloc twin --sigmf` writes recordings that the `sigmf` package's own
/// validator accepts (schema, capture order, checksum-free data size), in
/// cf32 and in ci16.
#[test]
fn the_projects_sigmf_passes_the_sigmf_validator() {
    if !common::python_imports("sigmf", "sigmf") {
        return;
    }
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/iq.toml");
    for datatype in ["cf32_le", "ci16_le"] {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path().to_str().unwrap();
        let out = emloc(&[
            "twin",
            "--config",
            config,
            "--no-baselines",
            "--sigmf",
            d,
            "--sigmf-datatype",
            datatype,
        ]);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(out.status.success(), "emloc twin --sigmf: {err}");
        assert!(err.contains("wrote 4 SigMF recordings"), "{err}");
        let metas: Vec<String> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .filter(|p| p.extension().is_some_and(|e| e == "sigmf-meta"))
            .map(|p| p.display().to_string())
            .collect();
        assert_eq!(metas.len(), 4);
        let v = Command::new("python3")
            .args(["-m", "sigmf.validate", "-v"])
            .args(&metas)
            .output()
            .unwrap();
        let verr = String::from_utf8_lossy(&v.stderr);
        assert!(v.status.success(), "sigmf validator on {datatype}: {verr}");
        assert!(verr.contains("Validated all 4 files OK"), "{verr}");
        assert!(
            !verr.contains("undeclared"),
            "no undeclared extension namespaces: {verr}"
        );
        // and the package reads our samples as we wrote them
        let py = format!(
            "import sigmf, numpy as np; f = sigmf.fromfile('{}'); x = f.read_samples(); \
             print(len(x), f.get_global_field('core:datatype'), len(f.get_captures()))",
            metas[0]
        );
        let r = Command::new("python3").args(["-c", &py]).output().unwrap();
        let line = String::from_utf8_lossy(&r.stdout);
        assert_eq!(
            line.trim(),
            format!("96960 {datatype} 101"),
            "{}",
            String::from_utf8_lossy(&r.stderr)
        );
    }
}

/// The scenario's geometry as the independent generator reads it.
fn geometry_json(s: &Scenario) -> String {
    serde_json::json!({
        "origin_lat_deg": s.origin_lat_deg, "origin_lon_deg": s.origin_lon_deg,
        "origin_alt_m": s.origin_alt_m.unwrap_or(0.0),
        "dt_s": s.dt_s, "steps": s.steps, "relative_sigma": s.noise.relative_sigma,
        "emitter": {"position_m": s.emitter.position_m, "frequency_hz": s.emitter.frequency_hz,
                    "amplitude": s.emitter.amplitude},
        "receivers": s.receivers.iter().map(|r| serde_json::json!({
            "id": r.id, "position_m": r.position_m, "velocity_mps": r.velocity_mps,
            "lna_gain_db": r.lna_gain_db, "center_frequency_hz": r.center_frequency_hz})).collect::<Vec<_>>(),
    })
    .to_string()
}

/// Run the independent generator into `dir`.
fn generate(s: &Scenario, dir: &Path, seed: u64, datatype: &str) {
    use std::io::Write;
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/sigmf_generate.py");
    let mut child = Command::new("python3")
        .args([
            script,
            "--out",
            dir.to_str().unwrap(),
            "--seed",
            &seed.to_string(),
            "--datatype",
            datatype,
        ])
        .stdin(Stdio::piped())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python3");
    child
        .stdin
        .take()
        .unwrap()
        .write_all(geometry_json(s).as_bytes())
        .unwrap();
    let out = child.wait_with_output().unwrap();
    assert!(
        out.status.success(),
        "generator: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The tick samples of the generator's recordings as emloc-rx reads them:
/// drone1 and drone3 from their GPX tracks, the others from the captures.
fn read_generated(s: &Scenario, dir: &Path) -> Vec<Vec<Observation>> {
    let mut sources: Vec<IqSource> = s
        .receivers
        .iter()
        .enumerate()
        .map(|(i, r)| {
            let gpx = dir.join(format!("{}.gpx", r.id));
            let track = (i % 2 == 0).then_some(gpx.as_path());
            IqSource::open(
                s,
                &r.id,
                &dir.join(format!("{}.sigmf-meta", r.id)),
                track,
                IqConfig::default(),
            )
            .unwrap()
        })
        .collect();
    (1..=s.steps)
        .map(|k| {
            sources
                .iter_mut()
                .map(|src| src.sample(k).unwrap().expect("every tick").obs)
                .collect()
        })
        .collect()
}

/// A daemon (`emloc-filterd` with `daemon_args`) and `emloc watch --json`
/// (with `watch_args`) on a fresh loopback endpoint, the watcher
/// subscribed: receivers then connect to `endpoint`, and `estimates` reads
/// what the watcher prints.
struct Pipeline {
    endpoint: String,
    children: Children,
    out: std::sync::mpsc::Receiver<String>,
}

impl Pipeline {
    fn start(daemon_args: &[&str], watch_args: &[&str]) -> Self {
        let endpoint = free_endpoint();
        let mut children = Children::default();
        let mut args = vec!["--listen", endpoint.as_str()];
        args.extend(daemon_args);
        children.0.push((
            "emloc-filterd".into(),
            spawn(
                env!("CARGO_BIN_EXE_emloc-filterd"),
                &args,
                "warn",
                Stdio::null(),
                Stdio::inherit(),
            ),
        ));
        let mut args = vec!["watch", "--json", "--timeout-s", "120", "--connect", endpoint.as_str()];
        args.extend(watch_args);
        let mut watch = spawn(
            env!("CARGO_BIN_EXE_emloc"),
            &args,
            "info",
            Stdio::piped(),
            Stdio::piped(),
        );
        let out = lines(watch.stdout.take().unwrap());
        let err = lines(watch.stderr.take().unwrap());
        children.0.push(("emloc watch".into(), watch));
        while !err
            .recv_timeout(Duration::from_secs(30))
            .expect("emloc watch starts within 30 s")
            .contains("watching")
        {}
        // Keep draining the watcher's stderr: a dropped receiver would end
        // the reading thread, close the pipe, and the watcher's next log
        // line would kill it by SIGPIPE (it restores the default action).
        std::thread::spawn(move || err.iter().for_each(|line| eprintln!("emloc watch: {line}")));
        Self {
            endpoint,
            children,
            out,
        }
    }

    /// Start an `emloc-rx` with `args` (`--connect` added).
    fn receiver(&mut self, name: &str, args: &[&str]) {
        let mut args = args.to_vec();
        args.extend(["--connect", self.endpoint.as_str()]);
        let rx = spawn(
            env!("CARGO_BIN_EXE_emloc-rx"),
            &args,
            "warn",
            Stdio::null(),
            Stdio::inherit(),
        );
        self.children.0.push((format!("emloc-rx {name}"), rx));
    }

    /// The next `n` estimates the watcher prints.
    fn estimates(&self, n: usize) -> Vec<EstimateMsg> {
        (0..n)
            .map(|_| {
                let line = self
                    .out
                    .recv_timeout(Duration::from_secs(60))
                    .expect("an estimate line within 60 s");
                serde_json::from_str::<EstimateMsg>(&line).unwrap_or_else(|e| panic!("{e}: {line}"))
            })
            .collect()
    }
}

/// The estimates of the filter daemon fed by four `emloc-rx --sigmf`
/// processes on the recordings in `dir` (GPX tracks as [`read_generated`]).
fn streamed(s_file: &str, dir: &Path, seed: u64, steps: u32) -> Vec<EstimateMsg> {
    let seed = seed.to_string();
    let count = steps.to_string();
    let mut p = Pipeline::start(
        &["--config", s_file, "--seed", &seed],
        &["--config", s_file, "--count", &count],
    );
    for (i, id) in ["drone1", "drone2", "drone3", "drone4"].into_iter().enumerate() {
        let meta = dir.join(format!("{id}.sigmf-meta")).display().to_string();
        let gpx = dir.join(format!("{id}.gpx")).display().to_string();
        let mut args = vec![
            "--config",
            s_file,
            "--receiver",
            id,
            "--seed",
            &seed,
            "--rate",
            "8", // a pace the loaded daemon keeps up with (behind, it merges ticks)
            "--steps",
            &count,
            "--sigmf",
            &meta,
        ];
        if i % 2 == 0 {
            args.extend(["--track", &gpx]);
        }
        p.receiver(id, &args);
    }
    p.estimates(steps as usize)
}

/// Issue 24's test: recordings made by the test's own generator (the
/// `sigmf` package and numpy; 4 moving receivers, a CW emitter, 48 kS/s,
/// cf32 and ci16, the physical model with unknown phase offsets, tracks in
/// the captures and in GPX files) are localised by `emloc-filterd` with
/// four `emloc-rx --sigmf`, phase stages included:
/// - the daemon's stream is the filter's offline run on the same tick
///   samples (to 1e-9);
/// - over 8 generated datasets the final error, over the bound and RMS over
///   both axes, is within 1.5 of the twin's on its own tick samples for the
///   same truth and receivers (the same 8 seeds).
#[test]
fn independent_recordings_are_localised_like_the_twins_samples() {
    if !common::python_imports("sigmf, numpy", "sigmf numpy") {
        return;
    }
    let s = iq_scenario();
    let s_file = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/iq.toml");
    let bound = emloc::eval::crlb::stage_bound(&s, emloc::filter::Stage::FirstDifference);
    let (mut iq, mut tw) = (Vec::new(), Vec::new());
    for r in 0..8u64 {
        let seed = s.seed + r;
        let datatype = if r % 2 == 0 { "cf32_le" } else { "ci16_le" };
        let dir = tempfile::tempdir().unwrap();
        generate(&s, dir.path(), 1000 + seed, datatype);
        let data = read_generated(&s, dir.path());
        let run = twin::run_on_data(&s, seed, &data);
        assert_eq!(
            run.estimates.last().and_then(|e| e.stage),
            Some(emloc::filter::Stage::FirstDifference),
            "seed {seed}: the phase stages ran to first differences"
        );
        if r == 0 {
            let got = streamed(s_file, dir.path(), seed, s.steps);
            let mut worst = 0f64;
            for (e, w) in got.iter().zip(&run.estimates) {
                assert_eq!(e.seq, w.step);
                for a in 0..3 {
                    worst = worst.max((e.mean_m[a] - w.mean_m[a]).abs() / w.mean_m[a].abs().max(1.0));
                }
            }
            eprintln!("streamed vs offline on the same tick samples: worst relative difference {worst:.1e}");
            assert!(worst < 1e-9, "the daemon's stream is the offline filter's: {worst}");
        }
        let t = twin::run_once(&s, seed);
        iq.push([run.final_error_x_m / bound.x_m, run.final_error_y_m / bound.y_m]);
        tw.push([t.final_error_x_m / bound.x_m, t.final_error_y_m / bound.y_m]);
        eprintln!(
            "seed {seed} ({datatype}): recordings {:.3} / {:.3} m, twin {:.3} / {:.3} m (bound {:.3} / {:.3})",
            run.final_error_x_m, run.final_error_y_m, t.final_error_x_m, t.final_error_y_m, bound.x_m, bound.y_m
        );
    }
    let rms = |v: &[[f64; 2]]| (v.iter().map(|e| e[0] * e[0] + e[1] * e[1]).sum::<f64>() / (2 * v.len()) as f64).sqrt();
    let (a, b) = (rms(&iq), rms(&tw));
    eprintln!(
        "final error over the bound, RMS over 8 datasets: recordings {a:.3}, twin {b:.3}, ratio {:.2}",
        a / b
    );
    assert!(a < 1.5 * b, "recordings {a} vs twin {b} (bound units)");
}

/// What an emulated rtl_tcp server does after accepting.
#[derive(Clone, Copy, PartialEq)]
enum Serve {
    /// The RTL0 header, then the stream (cu8 bytes), then close.
    Stream,
    /// The header, then nothing.
    Stall,
    /// The header and a little IQ, then close.
    Close,
    /// Not rtl_tcp: an HTTP answer.
    Garbage,
}

/// A protocol-faithful rtl_tcp emulator on a free loopback port: each
/// connection gets the 12-byte header (RTL0, tuner 5 = R820T, 29 gains)
/// and, for `Serve::Stream`, `iq` (cu8 pairs); the 5-byte commands it
/// receives are collected. Returns the address, the commands and the
/// number of connections.
#[allow(clippy::type_complexity)]
fn rtl_tcp_emulator(
    serve: Serve,
    iq: std::sync::Arc<Vec<u8>>,
) -> (
    String,
    std::sync::Arc<std::sync::Mutex<Vec<emloc::service::rtl_tcp::Command>>>,
    std::sync::Arc<std::sync::atomic::AtomicUsize>,
) {
    use std::io::{Read, Write};
    let listener = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = listener.local_addr().unwrap().to_string();
    let commands = std::sync::Arc::new(std::sync::Mutex::new(Vec::new()));
    let connections = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let (cmds, conns) = (commands.clone(), connections.clone());
    std::thread::spawn(move || {
        for stream in listener.incoming() {
            let Ok(mut stream) = stream else { return };
            conns.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
            let (cmds, iq) = (cmds.clone(), iq.clone());
            std::thread::spawn(move || {
                let header = emloc::service::rtl_tcp::Header {
                    tuner_type: 5,
                    gain_count: 29,
                };
                if serve == Serve::Garbage {
                    let _ = stream.write_all(b"HTTP/1.1 200 OK\r\ncontent-length: 0\r\n\r\n");
                    return;
                }
                if stream.write_all(&header.bytes()).is_err() {
                    return;
                }
                let mut reader = stream.try_clone().unwrap();
                let (seen, before) = (cmds.clone(), cmds.lock().unwrap().len());
                std::thread::spawn(move || {
                    let mut c = [0u8; 5];
                    while reader.read_exact(&mut c).is_ok() {
                        if let Some(cmd) = emloc::service::rtl_tcp::Command::parse(c) {
                            cmds.lock().unwrap().push(cmd);
                        }
                    }
                });
                match serve {
                    Serve::Stream => {
                        for part in iq.chunks(1 << 16) {
                            if stream.write_all(part).is_err() {
                                return;
                            }
                        }
                        // a real server streams on; this one holds the
                        // connection until the client goes
                        std::thread::sleep(Duration::from_secs(30));
                    }
                    Serve::Stall => std::thread::sleep(Duration::from_secs(30)),
                    Serve::Close => {
                        // as a server that goes mid-stream: after the
                        // client's commands (at most 2 s), a little IQ
                        let t0 = std::time::Instant::now();
                        while seen.lock().unwrap().len() < before + 4 && t0.elapsed() < Duration::from_secs(2) {
                            std::thread::sleep(Duration::from_millis(5));
                        }
                        let _ = stream.write_all(&iq[..iq.len().min(4096)]);
                        // the command reader holds a clone of the socket:
                        // dropping this handle alone would not close it
                        let _ = stream.shutdown(std::net::Shutdown::Both);
                    }
                    Serve::Garbage => {}
                }
            });
        }
    });
    (addr, commands, connections)
}

/// The cu8 stream a receiver of `s` would record from t = 0 for `seconds`
/// at `fs`: the physical envelope with its nuisances and noise of r A
/// sqrt(N) per part (N samples a window of `t_int`), times `scale`.
fn cu8_flight(s: &Scenario, index: usize, seed: u64, fs: f64, seconds: f64, t_int: f64, scale: f64) -> Vec<u8> {
    let mut sim = emloc::model::simulate::EnvelopeSimulator::new(s, index, seed);
    let n = (seconds * fs) as usize;
    let block = (fs / 10.0) as usize;
    let t = DataType::parse("cu8").unwrap();
    let mut out = Vec::with_capacity(2 * n);
    let mut buf = Vec::new();
    let mut start = 0;
    while start < n {
        let len = block.min(n - start);
        let t0 = start as f64 / fs;
        let sigma = s.noise.relative_sigma * sim.amplitude_at(t0) * (t_int * fs).sqrt();
        buf.clear();
        sim.window(t0, fs, len, sigma, &mut buf);
        for v in buf.iter_mut() {
            *v *= scale;
        }
        t.encode(&buf, &mut out);
        start += len;
    }
    out
}

/// rtl_tcp: four emulated servers stream cu8 IQ of the simulated flight;
/// each `emloc-rx --rtl-tcp` sends the commands its scenario receiver
/// implies (its centre frequency, the rate, automatic gain, no
/// correction), and the daemon's estimates equal those of a SigMF run of
/// the same bytes; then servers that stall, close or answer garbage each
/// give one clear line and a reconnect, never a panic.
#[test]
fn rtl_tcp_streams_localise_like_their_recordings() {
    use emloc::service::rtl_tcp::Command as C;
    let mut s = iq_scenario();
    let steps = 12u32;
    s.steps = steps;
    let dir = tempfile::tempdir().unwrap();
    let s_file = dir.path().join("iq.toml");
    std::fs::write(&s_file, s.to_toml_string()).unwrap();
    let s_file = s_file.display().to_string();
    let (fs, t_int) = (240_000.0, 0.02);
    let scale = 0.04; // noise of about 28 counts per part in cu8
    let mut servers = Vec::new();
    for (i, r) in s.receivers.iter().enumerate() {
        let bytes = cu8_flight(&s, i, s.seed, fs, f64::from(steps) + 0.5, t_int, scale);
        // the same bytes as a SigMF recording: one capture from t = 0
        let mut w = emloc::service::sigmf::Writer::create(
            &dir.path().join(format!("{}.sigmf-meta", r.id)),
            DataType::parse("cu8").unwrap(),
            fs,
        )
        .unwrap();
        w.capture(emloc::service::sigmf::Capture {
            frequency: Some(r.center_frequency_hz),
            ..Default::default()
        });
        let mut decoded = Vec::new();
        DataType::parse("cu8").unwrap().decode(&bytes, &mut decoded);
        w.write(&decoded).unwrap();
        w.finish().unwrap();
        // its track, as CSV on the scenario clock
        let truth = s.truth();
        let mut csv = String::from("t_s,x_m,y_m,z_m\n");
        for j in 0..=(10 * (steps + 1)) {
            let t = f64::from(j) / 10.0;
            let p = truth.receivers[i].state_at(t).position_m;
            csv += &format!("{t},{},{},{}\n", p[0], p[1], p[2]);
        }
        std::fs::write(dir.path().join(format!("{}.csv", r.id)), csv).unwrap();
        servers.push(rtl_tcp_emulator(Serve::Stream, std::sync::Arc::new(bytes)));
    }
    let iq_scale = scale.to_string();
    let run = |live: bool| -> Vec<EstimateMsg> {
        let count = steps.to_string();
        let mut p = Pipeline::start(&["--config", &s_file], &["--config", &s_file, "--count", &count]);
        for (i, r) in s.receivers.iter().enumerate() {
            let track = dir.path().join(format!("{}.csv", r.id)).display().to_string();
            let meta = dir.path().join(format!("{}.sigmf-meta", r.id)).display().to_string();
            let mut args = vec![
                "--config",
                &s_file,
                "--receiver",
                &r.id,
                "--track",
                &track,
                "--rate",
                "50",
                // the bytes are the model's envelope times `scale`
                "--iq-scale",
                &iq_scale,
            ];
            if live {
                // a buffer of the whole stream: no overrun, whatever the load
                args.extend(["--rtl-tcp", &servers[i].0, "--rtl-buffer-s", "30"]);
            } else {
                args.extend(["--sigmf", &meta]);
            }
            p.receiver(&r.id, &args);
        }
        p.estimates(steps as usize)
    };
    let live = run(true);
    for (i, r) in s.receivers.iter().enumerate() {
        let got = servers[i].1.lock().unwrap().clone();
        assert_eq!(
            got,
            vec![
                C::SampleRate(240_000),
                C::Frequency(r.center_frequency_hz.round() as u32),
                C::FrequencyCorrection(0),
                C::GainMode(0)
            ],
            "{}: the commands the scenario implies",
            r.id
        );
    }
    let recorded = run(false);
    for (a, b) in live.iter().zip(&recorded) {
        assert_eq!(
            (a.seq, a.mean_m, a.cov_m2),
            (b.seq, b.mean_m, b.cov_m2),
            "live and recorded estimates differ"
        );
    }
    let last = live.last().unwrap();
    let err = [
        last.mean_m[0] - s.emitter.position_m[0],
        last.mean_m[1] - s.emitter.position_m[1],
    ];
    eprintln!(
        "rtl_tcp, {steps} ticks: final error {:.2} / {:.2} m, stage {:?}",
        err[0], err[1], last.stage
    );
    assert!(err[0].hypot(err[1]) < 2000.0, "localised: {err:?}");

    // servers that misbehave: one line each, a reconnect, no panic
    for (serve, says) in [
        (Serve::Garbage, "not an rtl_tcp server"),
        (Serve::Stall, "stalled"),
        (Serve::Close, "closed the connection"),
    ] {
        let (addr, _, connections) = rtl_tcp_emulator(serve, std::sync::Arc::new(vec![127u8; 8192]));
        let track = dir.path().join("drone1.csv").display().to_string();
        let out = Command::new(env!("CARGO_BIN_EXE_emloc-rx"))
            .args([
                "--config",
                &s_file,
                "--receiver",
                "drone1",
                "--track",
                &track,
                "--rtl-tcp",
                &addr,
                "--rtl-stall-s",
                "1",
                "--rtl-reconnects",
                "1",
                "--wait-s",
                "0",
                "--connect",
                &free_endpoint(),
            ])
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let text = String::from_utf8_lossy(&out.stderr);
        assert!(!text.contains("panicked"), "{text}");
        let lines: Vec<&str> = text
            .lines()
            .filter(|l| l.contains(says) && l.contains("WARN"))
            .collect();
        assert_eq!(
            lines.len(),
            2,
            "{says:?}: one line per connection (2: the first and the reconnect): {text}"
        );
        assert!(text.contains("reconnecting"), "{text}");
        assert_eq!(
            connections.load(std::sync::atomic::Ordering::SeqCst),
            2,
            "reconnected once"
        );
        assert_eq!(out.status.code(), Some(1), "{text}");
    }
}

/// Bad input to `emloc-rx --sigmf`: one line on stderr and exit 2, never a
/// panic, before any session opens.
#[test]
fn bad_recordings_and_tracks_get_one_line_and_exit_2() {
    let s = iq_scenario();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    sigmf_twin::write(&s, s.seed, d, &SigmfTwinConfig::default()).unwrap();
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/iq.toml");
    let good = std::fs::read_to_string(d.join("drone1.sigmf-meta")).unwrap();
    let data = std::fs::read(d.join("drone1.sigmf-data")).unwrap();
    let case = |name: &str, meta: &str, data: &[u8], extra: &[&str]| -> String {
        let m = d.join(format!("{name}.sigmf-meta"));
        std::fs::write(&m, meta).unwrap();
        std::fs::write(d.join(format!("{name}.sigmf-data")), data).unwrap();
        let mut args = vec![
            "--config",
            config,
            "--receiver",
            "drone1",
            "--sigmf",
            m.to_str().unwrap(),
        ];
        args.extend(extra);
        let out = Command::new(env!("CARGO_BIN_EXE_emloc-rx"))
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdin(Stdio::null())
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert_eq!(out.status.code(), Some(2), "{name}: {err}");
        assert_eq!(err.trim_end().lines().count(), 1, "{name}: one line: {err}");
        assert!(!err.contains("panicked"), "{name}: {err}");
        err
    };
    let no_type = case(
        "notype",
        &good.replace("\"core:datatype\": \"cf32_le\",", ""),
        &data,
        &[],
    );
    assert!(no_type.contains("no core:datatype"), "{no_type}");
    let unknown = case("unknown", &good.replace("cf32_le", "cf24_le"), &data, &[]);
    assert!(unknown.contains("\"cf24_le\" is not a SigMF datatype"), "{unknown}");
    let size = case("size", &good, &data[..data.len() - 3], &[]);
    assert!(
        size.contains("disagrees with the meta") && size.contains("whole number"),
        "{size}"
    );
    let truncated = case("truncated", &good, &data[..data.len() / 2], &[]);
    assert!(
        truncated.contains("capture") && truncated.contains("truncated"),
        "{truncated}"
    );
    let json = case("json", "{\"global\": [1, 2]", &data, &[]);
    assert!(json.contains("not SigMF metadata"), "{json}");
    let junk = d.join("junk.gpx");
    std::fs::write(
        &junk,
        "<gpx><trkpt lat=\"45\" lon=\"7\"><time>yesterday</time></trkpt></gpx>",
    )
    .unwrap();
    let gpx = case("gpx", &good, &data, &["--track", junk.to_str().unwrap()]);
    assert!(
        gpx.contains("junk.gpx") && gpx.contains("not an RFC 3339 time"),
        "{gpx}"
    );
    let epoch = case("epoch", &good, &data, &["--epoch", "soon"]);
    assert!(epoch.contains("--epoch"), "{epoch}");
}

/// The samples `emloc-rx --position SOURCE` (simulated drone1 of the iq
/// scenario, 10 steps at 5 Hz) publishes, received by an in-process
/// subscriber while `feeder` sends positions; the first samples may go
/// out before the first fix (they keep the simulated track's position),
/// so only the last 5 are returned, each of which must have one.
fn samples_with_position(
    position: &str,
    feeder: impl FnOnce() -> std::process::Child,
) -> Vec<emloc::service::wire::SampleMsg> {
    use emloc::service::transport::{self, Role, ZenohOptions};
    let endpoint = free_endpoint();
    let rt = tokio::runtime::Runtime::new().unwrap();
    let session = rt
        .block_on(transport::open(&ZenohOptions::loopback(&endpoint), Role::Listener))
        .unwrap();
    let topics = emloc::service::keys::Topics::new("iq").unwrap();
    let sub = rt
        .block_on(transport::subscribe(&session, topics.sample("drone1").unwrap()))
        .unwrap();
    let mut feeder = feeder();
    std::thread::sleep(Duration::from_millis(1500)); // the first fixes are in
    let config = concat!(env!("CARGO_MANIFEST_DIR"), "/config/scenarios/iq.toml");
    let mut rx = spawn(
        env!("CARGO_BIN_EXE_emloc-rx"),
        &[
            "--config",
            config,
            "--receiver",
            "drone1",
            "--rate",
            "5",
            "--steps",
            "10",
            "--position",
            position,
            "--connect",
            &endpoint,
        ],
        "warn",
        Stdio::null(),
        Stdio::inherit(),
    );
    let mut got = Vec::new();
    rt.block_on(async {
        while got.len() < 10 {
            let r = tokio::time::timeout(Duration::from_secs(30), sub.recv())
                .await
                .expect("a sample within 30 s");
            got.push(r.unwrap().decode::<emloc::service::wire::SampleMsg>().unwrap());
        }
    });
    let _ = rx.wait();
    let _ = feeder.kill();
    let _ = feeder.wait();
    rt.block_on(transport::close(session));
    got.split_off(5)
}

/// MAVLink from pymavlink: GPS_RAW_INT (v2, with alt_ellipsoid, h_acc and
/// v_acc) at 20 Hz from a still drone; every sample carries that position
/// through the scenario's frame and the accuracy sent.
#[test]
fn mavlink_positions_reach_the_samples() {
    if !common::python_imports("pymavlink", "pymavlink") {
        return;
    }
    let port = emloc::service::transport::free_loopback_port().unwrap();
    let (lat, lon, alt) = (45.0123456_f64, 7.0654321_f64, 12_001.234_f64);
    let py = format!(
        "import time\nfrom pymavlink import mavutil\nm = mavutil.mavlink_connection('udpout:127.0.0.1:{port}', source_system=1)\n\
         for i in range(400):\n    m.mav.gps_raw_int_send(i, 3, {}, {}, 11000000, 120, 200, 0, 0, 12, \
         alt_ellipsoid={}, h_acc=1500, v_acc=2500)\n    time.sleep(0.05)\n",
        (lat * 1e7).round() as i64,
        (lon * 1e7).round() as i64,
        (alt * 1e3).round() as i64
    );
    let got = samples_with_position(&format!("mavlink:udpin:127.0.0.1:{port}"), || {
        Command::new("python3")
            .args(["-c", &py])
            .env("MAVLINK20", "1") // MAVLink 2: GPS_RAW_INT's extensions (h_acc, v_acc)
            .stdin(Stdio::null())
            .spawn()
            .unwrap()
    });
    let s = iq_scenario();
    let want = s.geodetic_frame().unwrap().to_enu(emloc::model::geodetic::Geodetic {
        lat_deg: (lat * 1e7).round() * 1e-7,
        lon_deg: (lon * 1e7).round() * 1e-7,
        alt_m: (alt * 1e3).round() * 1e-3,
    });
    for m in &got {
        for a in 0..3 {
            assert!(
                (m.position_m[a] - want[a]).abs() < 1e-6,
                "seq {}: {:?} vs {want:?}",
                m.seq,
                m.position_m
            );
        }
        assert_eq!(m.position_sigma_m, Some([1.5, 2.5]), "seq {}", m.seq);
    }
}

/// gpsd from Debian's gpsfake replaying an NMEA log (GGA, RMC and GST
/// with its error ellipse): every sample carries the logged position and
/// the accuracy gpsd derived (epx, epy, epv when it sends them; gpsd 3.22
/// sends GST's sigmas in a GST report of their own).
#[test]
fn gpsd_positions_reach_the_samples() {
    let have = Command::new("gpsfake")
        .arg("-h")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok();
    if !have {
        assert!(
            std::env::var_os("CI").is_none(),
            "CI must install gpsd and gpsd-clients (.ci/run)"
        );
        eprintln!("skipped: no gpsfake (apt-get install gpsd gpsd-clients)");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    let log = dir.path().join("flight.nmea");
    let nmea = |body: &str| {
        let sum = body.bytes().fold(0u8, |a, b| a ^ b);
        format!("${body}*{sum:02X}\r\n")
    };
    let mut text = String::new();
    for i in 0..600 {
        let t = format!("12{:02}{:02}.00", (i / 60) % 60, i % 60);
        text += &nmea(&format!(
            "GPGGA,{t},4500.7407,N,00703.9259,E,1,12,0.8,11950.0,M,48.0,M,,"
        ));
        text += &nmea(&format!("GPRMC,{t},A,4500.7407,N,00703.9259,E,0.0,0.0,010326,,,A"));
        text += &nmea(&format!("GPGST,{t},1.2,2.0,1.5,0.0,1.5,2.0,3.5"));
    }
    std::fs::write(&log, text).unwrap();
    let port = emloc::service::transport::free_loopback_port().unwrap().to_string();
    // gpsfake starts a gpsd that outlives a killed gpsfake (and would hold
    // the test's output open): both run in a process group of their own,
    // killed whole when the test ends, whether it passes or not
    struct Group(std::cell::Cell<i32>);
    impl Drop for Group {
        fn drop(&mut self) {
            let pgid = self.0.get();
            if pgid > 0 {
                unsafe { libc::kill(-pgid, libc::SIGKILL) };
            }
        }
    }
    let group = Group(std::cell::Cell::new(0));
    let got = samples_with_position(&format!("gpsd:127.0.0.1:{port}"), || {
        use std::os::unix::process::CommandExt;
        let child = Command::new("gpsfake")
            .args(["-q", "-c", "0.1", "-P", &port, "-n", log.to_str().unwrap()])
            .process_group(0)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        group.0.set(child.id() as i32);
        child
    });
    drop(group);
    let s = iq_scenario();
    // 45 deg 00.7407 min N, 7 deg 03.9259 min E, 11950 m MSL + 48 m geoid
    let want = s.geodetic_frame().unwrap().to_enu(emloc::model::geodetic::Geodetic {
        lat_deg: 45.0 + 0.7407 / 60.0,
        lon_deg: 7.0 + 3.9259 / 60.0,
        alt_m: 11_998.0,
    });
    for m in &got {
        for a in 0..3 {
            assert!(
                (m.position_m[a] - want[a]).abs() < 0.05,
                "seq {}: {:?} vs {want:?}",
                m.seq,
                m.position_m
            );
        }
        // GST: lat sd 1.5 m, lon sd 2.0 m, alt sd 3.5 m; gpsd reports epx,
        // epy, epv at its own confidence (a factor of 1 to 2.5)
        let sig = m.position_sigma_m.expect("gpsd's accuracy");
        let h = ((1.5f64.powi(2) + 2.0f64.powi(2)) / 2.0).sqrt();
        assert!(
            sig[0] >= h * 0.9 && sig[0] <= h * 2.6,
            "horizontal {sig:?} vs GST's {h}"
        );
        assert!(
            sig[1] >= 3.5 * 0.9 && sig[1] <= 3.5 * 2.6,
            "vertical {sig:?} vs GST's 3.5"
        );
    }
}

/// Issue 24, wideband: one recording per receiver holds two CW emitters
/// (the iq scenario's at f_r + 12 kHz and a second, elsewhere, at f_r - 9
/// kHz); `emloc-rx --channel F1=a.toml --channel F2=b.toml` publishes each
/// channel's envelope to its own scenario and one `emloc-filterd` with
/// both scenarios localises both. Each final error is within 1.5 of its
/// own single-emitter recording's (the same noise, the other emitter off),
/// plus 5 cm for the ties at a few centimetres.
#[test]
fn a_wideband_recording_localises_two_emitters() {
    if !common::python_imports("sigmf, numpy", "sigmf numpy") {
        return;
    }
    let a = iq_scenario();
    let mut b = a.clone();
    b.name = "iq_b".into();
    b.emitter.position_m = [30_000.0, 140_000.0, 0.0];
    b.emitter.frequency_hz = 99.979e6;
    let dir = tempfile::tempdir().unwrap();
    let (fa, fb) = (dir.path().join("a.toml"), dir.path().join("b.toml"));
    std::fs::write(&fa, a.to_toml_string()).unwrap();
    std::fs::write(&fb, b.to_toml_string()).unwrap();
    let emitter = |s: &Scenario| {
        serde_json::json!({"position_m": s.emitter.position_m, "frequency_hz": s.emitter.frequency_hz,
                           "amplitude": s.emitter.amplitude})
    };
    let seed = 77u64;
    let gen = |sub: &str, emitters: Vec<serde_json::Value>| -> std::path::PathBuf {
        use std::io::Write;
        let mut g: serde_json::Value = serde_json::from_str(&geometry_json(&a)).unwrap();
        g["emitters"] = serde_json::Value::Array(emitters);
        g["noise_emitter"] = emitter(&a);
        let out = dir.path().join(sub);
        let script = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/python/sigmf_generate.py");
        let mut child = Command::new("python3")
            .args([script, "--out", out.to_str().unwrap(), "--seed", &seed.to_string()])
            .stdin(Stdio::piped())
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        child.stdin.take().unwrap().write_all(g.to_string().as_bytes()).unwrap();
        assert!(child.wait().unwrap().success());
        out
    };
    let both = gen("both", vec![emitter(&a), emitter(&b)]);
    let only_a = gen("a", vec![emitter(&a)]);
    let only_b = gen("b", vec![emitter(&b)]);
    let final_error = |s: &Scenario, rec: &Path| {
        let run = twin::run_on_data(s, s.seed, &read_generated(s, rec));
        run.final_error_x_m.hypot(run.final_error_y_m)
    };
    let single = [final_error(&a, &only_a), final_error(&b, &only_b)];

    // the real path: one daemon, two scenarios, four receivers with two channels each
    let (fa, fb) = (fa.display().to_string(), fb.display().to_string());
    let want = 2 * a.steps as usize;
    let count = want.to_string();
    let mut p = Pipeline::start(&["--config", &fa, "--config", &fb], &["--count", &count]);
    let (cha, chb) = (
        format!("{}={fa}", a.emitter.frequency_hz),
        format!("{}={fb}", b.emitter.frequency_hz),
    );
    for (i, r) in a.receivers.iter().enumerate() {
        let meta = both.join(format!("{}.sigmf-meta", r.id)).display().to_string();
        let gpx = both.join(format!("{}.gpx", r.id)).display().to_string();
        let mut args = vec![
            "--receiver",
            &r.id,
            "--sigmf",
            &meta,
            "--channel",
            &cha,
            "--channel",
            &chb,
            "--rate",
            "8",
        ];
        if i % 2 == 0 {
            args.extend(["--track", &gpx]);
        }
        p.receiver(&r.id, &args);
    }
    let mut last: std::collections::BTreeMap<String, EstimateMsg> = Default::default();
    for e in p.estimates(want) {
        last.insert(e.scenario.clone(), e);
    }
    for (k, s) in [&a, &b].into_iter().enumerate() {
        let e = &last[&s.name];
        assert_eq!(e.seq, u64::from(s.steps), "{}: the last tick", s.name);
        let err = (e.mean_m[0] - s.emitter.position_m[0]).hypot(e.mean_m[1] - s.emitter.position_m[1]);
        eprintln!(
            "{}: two-emitter recording {err:.3} m, single-emitter {:.3} m, stage {:?}",
            s.name, single[k], e.stage
        );
        assert!(
            err <= 1.5 * single[k] + 0.05,
            "{}: {err} m vs {} m alone",
            s.name,
            single[k]
        );
    }
}
