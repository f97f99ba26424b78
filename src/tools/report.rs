//! `emloc report`: regenerate docs/ACCURACY.md (every method on five
//! geometries against the Cramér-Rao bound and the baselines, the phase
//! stages, the receiver-position-error study) and its plots, keeping the
//! hand-written tail ([`HAND_WRITTEN`]).

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use crate::eval::report;

#[derive(Args)]
pub struct ReportArgs {
    /// Seeds per method on the other scenarios.
    #[arg(long, default_value_t = 20)]
    pub runs: usize,
    /// Seeds per method on the paper scenario.
    #[arg(long, default_value_t = 100)]
    pub paper_runs: usize,
    /// Where to write the report (plots go to a folder beside it).
    #[arg(long, default_value = "docs/ACCURACY.md")]
    pub out: PathBuf,
    /// Seeds per point of the receiver-position-error study.
    #[arg(long, default_value_t = 10)]
    pub position_runs: usize,
    /// Leave out the phase section (the phase stages on every case and the
    /// position-error study, most of the report's time).
    #[arg(long)]
    pub no_phase: bool,
    /// Redraw the plots from the data the last full run kept beside them
    /// (<out folder>/plots.json), without rerunning the experiments; the
    /// Markdown is left as it is.
    #[arg(long)]
    pub replot: bool,
}

/// `emloc report`.
///
/// # Errors
/// A bad flag, a scenario that does not load, a file that cannot be written.
pub fn command(a: ReportArgs) -> Result<()> {
    anyhow::ensure!(
        a.runs >= 2 && a.paper_runs >= 2,
        "--runs and --paper-runs must be at least 2"
    );
    let dir = a.out.with_extension("");
    if a.replot {
        let data = report::read_plots(&dir)?;
        for f in report::write_plots(&dir, &data)? {
            eprintln!("wrote {}", f.display());
        }
        return Ok(());
    }
    let cases = report::cases(std::path::Path::new("."), a.runs, a.paper_runs)
        .context("reading the report's scenarios (run from the repository root)")?;
    let results = report::run(&cases, &|line| eprintln!("{line}"))?;
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let mut plots = Vec::new();
    let mut data = report::PlotData {
        cases: Vec::new(),
        position: None,
    };
    for (ci, outs) in &results {
        let file = dir.join(format!("{}.svg", cases[*ci].label));
        data.cases.push(report::case_plot(cases[*ci].label, outs));
        let rel = file
            .strip_prefix(a.out.parent().unwrap_or(std::path::Path::new(".")))
            .unwrap_or(&file);
        plots.push(rel.display().to_string());
    }
    let mut command = "cargo run --release -- report".to_string();
    if a.runs != 20 || a.paper_runs != 100 {
        command.push_str(&format!(" --runs {} --paper-runs {}", a.runs, a.paper_runs));
    }
    if a.position_runs != 10 {
        command.push_str(&format!(" --position-runs {}", a.position_runs));
    }
    let mut md = report::markdown(&cases, &results, &plots, &command);
    if !a.no_phase {
        let rows = report::run_phase(&cases, a.runs, &|line| eprintln!("{line}"))?;
        let study = report::run_position_study(&cases[0].scenario, a.position_runs, &|line| eprintln!("{line}"))?;
        let file = dir.join("position_error.svg");
        data.position = Some(report::position_plot(&study));
        let rel = file
            .strip_prefix(a.out.parent().unwrap_or(std::path::Path::new(".")))
            .unwrap_or(&file);
        md.push_str(&report::phase_markdown(&rows, &study, &rel.display().to_string()));
    }
    report::write_plots(&dir, &data)?;
    if let Ok(old) = std::fs::read_to_string(&a.out) {
        keep_hand_written(&old, &mut md);
    }
    std::fs::write(&a.out, &md).with_context(|| format!("writing {}", a.out.display()))?;
    eprintln!("wrote {}", a.out.display());
    Ok(())
}

/// The line from which the report's file is written by hand (the realistic
/// errors study, from scripts/realistic_study.py): kept as it is when the
/// report regenerates the rest.
const HAND_WRITTEN: &str = "<!-- emloc report keeps what follows as it is -->";

/// Append to the regenerated `md` what `old` holds from [`HAND_WRITTEN`] on.
fn keep_hand_written(old: &str, md: &mut String) {
    if let Some(i) = old.find(HAND_WRITTEN) {
        if !md.ends_with("\n\n") {
            md.push('\n');
        }
        md.push_str(&old[i..]);
    }
}

#[cfg(test)]
mod tests {
    use super::{keep_hand_written, HAND_WRITTEN};

    /// Regenerating the report keeps the hand-written tail, once, and a
    /// file without the marker is replaced whole.
    #[test]
    fn the_report_keeps_the_hand_written_tail() {
        let old = format!("# old\n\nstale figures\n\n{HAND_WRITTEN}\n\n## Errors of real radios\n\nby hand\n");
        let mut md = String::from("# new\n\nfresh figures\n");
        keep_hand_written(&old, &mut md);
        assert_eq!(
            md,
            format!("# new\n\nfresh figures\n\n{HAND_WRITTEN}\n\n## Errors of real radios\n\nby hand\n")
        );
        let again = md.clone();
        let mut md2 = String::from("# new\n\nfresh figures\n");
        keep_hand_written(&again, &mut md2);
        assert_eq!(md2, md, "kept once, not twice");
        let mut plain = String::from("# new\n");
        keep_hand_written("# old, no marker\n", &mut plain);
        assert_eq!(plain, "# new\n");
    }
}
