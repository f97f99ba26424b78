//! The paper's figures (`emloc twin --plot DIR`): the six files exist,
//! decode and carry their labels; the observer that captures the clouds
//! does not change the run; bad flags get one-line errors.

use std::path::Path;
use std::process::Command;

use emloc::eval::{figures, twin};
use emloc::model::scenario::{MethodKind, Scenario};

/// The paper scenario, shorter and lighter.
fn small(method: Option<MethodKind>) -> Scenario {
    let mut s = Scenario::paper();
    s.steps = 12;
    s.filter.particles = 400;
    if method != Some(MethodKind::Paper) {
        s.filter.method = method;
        s.filter.motion = None;
    }
    Scenario::from_toml_str(&s.to_toml_string(), "test").unwrap()
}

/// Width and height from a PNG's IHDR chunk, after checking the signature.
fn png_size(path: &Path) -> (u32, u32) {
    let b = std::fs::read(path).unwrap();
    assert!(b.len() > 1000, "{} is {} bytes", path.display(), b.len());
    assert_eq!(&b[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
    assert_eq!(&b[12..16], b"IHDR");
    let be = |o: usize| u32::from_be_bytes([b[o], b[o + 1], b[o + 2], b[o + 3]]);
    (be(16), be(20))
}

#[test]
fn twin_plot_writes_the_three_figures() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("small.toml");
    std::fs::write(&cfg, small(Some(MethodKind::Paper)).to_toml_string()).unwrap();
    let out_dir = dir.path().join("figs");
    let out = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["twin", "--no-baselines", "--plot-step", "3", "--config"])
        .arg(&cfg)
        .arg("--plot")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stderr = String::from_utf8_lossy(&out.stderr);
    for (stem, size, labels) in [
        (
            "fig2_initial",
            (1000, 820),
            &[
                "Fig. 2",
                "x, east (km)",
                "y, north (km)",
                "true emitter",
                "prior box",
                "drone1",
            ][..],
        ),
        (
            "fig3_resampling",
            (1400, 760),
            &[
                "Fig. 3",
                "step 3",
                "(a) before resampling",
                "after resampling (multinomial)",
                "x, east (km)",
                "weight /",
                "10⁻⁴",
            ][..],
        ),
        (
            "fig4_estimate",
            (1400, 900),
            &[
                "Fig. 4",
                "time (s)",
                "x (km)",
                "y (km)",
                "truth",
                "± 2σ",
                "estimate (mean of the cloud)",
            ][..],
        ),
    ] {
        let png = out_dir.join(format!("{stem}.png"));
        let svg = out_dir.join(format!("{stem}.svg"));
        assert!(stderr.contains(&png.display().to_string()), "{stderr}");
        assert_eq!(png_size(&png), size, "{stem}.png");
        let text = std::fs::read_to_string(&svg).unwrap();
        assert!(text.starts_with("<svg"), "{stem}.svg");
        assert!(text.contains(&format!("width=\"{}\"", size.0)), "{stem}.svg width");
        for l in labels {
            assert!(text.contains(l), "{stem}.svg lacks {l:?}");
        }
    }
}

#[test]
fn bad_plot_step_is_a_one_line_error() {
    for (k, want) in [("0", "--plot-step 0"), ("13", "--plot-step 13")] {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("small.toml");
        std::fs::write(&cfg, small(Some(MethodKind::Paper)).to_toml_string()).unwrap();
        let out = Command::new(env!("CARGO_BIN_EXE_emloc"))
            .args(["twin", "--no-baselines", "--plot-step", k, "--config"])
            .arg(&cfg)
            .arg("--plot")
            .arg(dir.path().join("figs"))
            .output()
            .unwrap();
        assert!(!out.status.success());
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(err.contains(want) && err.contains("1..=12"), "{err}");
        assert_eq!(err.trim().lines().count(), 1, "{err}");
        assert!(!dir.path().join("figs").exists());
    }
    // --plot-step without --plot is refused by the parser
    let out = Command::new(env!("CARGO_BIN_EXE_emloc"))
        .args(["twin", "--plot-step", "3"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

/// Capturing the clouds reads the filter between calls: the estimates are
/// those of a plain run, for a moving cloud (Algorithm 1's random walk) and
/// for the default method.
#[test]
fn capture_does_not_change_the_run() {
    for m in [Some(MethodKind::Paper), None] {
        let s = small(m);
        let plain = twin::run_once(&s, s.seed);
        let c = figures::capture(&s, s.seed, 4).unwrap();
        assert_eq!(c.estimates, plain.estimates, "method {m:?}");
        // Fig. 2: the prior's cloud, equal weights, inside the prior box
        assert_eq!(c.initial.len(), 400);
        assert!(c.initial.equal_weights());
        let [lo, hi] = [s.filter.prior_min_m, s.filter.prior_max_m];
        assert!(c.initial.x_m.iter().all(|x| *x >= lo[0] && *x <= hi[0]));
        assert!(c.initial.y_m.iter().all(|y| *y >= lo[1] && *y <= hi[1]));
        // Fig. 3: weighted before, normalised
        let sum: f64 = c.before.w.iter().sum();
        assert!((sum - 1.0).abs() < 1e-9, "{sum}");
        assert!(!c.before.equal_weights(), "the step's data must weigh the cloud");
        assert!(c.before.ess() < 400.0);
    }
    // Algorithm 1 resamples every step: equal weights after
    let c = figures::capture(&small(Some(MethodKind::Paper)), 1, 4).unwrap();
    assert!(c.resampled && c.after.equal_weights());
    assert!(figures::capture(&small(None), 1, 13).is_err());
}

#[test]
fn default_plot_step_is_the_papers() {
    assert_eq!(figures::default_plot_step(&Scenario::paper()), 6);
    let mut s = Scenario::paper();
    s.steps = 3;
    assert_eq!(figures::default_plot_step(&s), 3);
}
