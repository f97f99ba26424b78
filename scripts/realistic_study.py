"""The consistency of emloc's reported covariance and status on scenario
files: per file, 6 seeds of `emloc twin --record`, exported with `emloc
export --format csv`, scored against the scenario's emitter position.

    python3 scripts/realistic_study.py config/scenarios/realistic/*.toml

Prints one Markdown row per file: the median over seeds of the final error
and the reported 1-sigma (x / y), of the NEES e' P^-1 e over (x, y) averaged
over the last 20 steps (2 for a consistent filter), of the share of the last
50 steps whose truth lies in the reported 2-sigma ellipse (Mahalanobis
distance 2: 86.5 % when consistent), the final statuses, and how many steps over all seeds said
`ok` with the truth beyond 5 reported sigma (NEES > 25). EMLOC names the
binary (default target/release/emloc). A stopgap until `emloc report`
regenerates this study (issue 21)."""
import csv, subprocess, sys, tomllib, os, statistics, tempfile
EMLOC = os.environ.get("EMLOC", "target/release/emloc")
def run(path, seed, d):
    rec, out = f"{d}/r{seed}.mcap", f"{d}/r{seed}.csv"
    subprocess.run([EMLOC, "twin", "--config", path, "--runs", "1", "--seed", str(seed), "--no-baselines", "--record", rec], check=True, capture_output=True)
    subprocess.run([EMLOC, "export", rec, "--format", "csv", "--out", out], check=True, capture_output=True)
    return list(csv.DictReader(open(out)))
def metrics(rows, truth):
    nees, inside, bad_ok = [], [], 0
    for i, r in enumerate(rows):
        ex, ey = float(r["x_m"]) - truth[0], float(r["y_m"]) - truth[1]
        a, b, c = float(r["cov_xx_m2"]), float(r["cov_xy_m2"]), float(r["cov_yy_m2"])
        det = a * c - b * b
        q = (c * ex * ex - 2 * b * ex * ey + a * ey * ey) / det if det > 0 else float("inf")
        if i >= len(rows) - 20: nees.append(q)
        if i >= len(rows) - 50: inside.append(q <= 4.0)  # inside the 2-sigma ellipse: 86.5 % when consistent
        if r["status"] == "ok" and q > 25.0: bad_ok += 1   # beyond 5 reported sigma
    last = rows[-1]
    return (abs(float(last["x_m"]) - truth[0]), abs(float(last["y_m"]) - truth[1]),
            float(last["cov_xx_m2"]) ** 0.5, float(last["cov_yy_m2"]) ** 0.5,
            statistics.mean(nees), sum(inside) / len(inside), last["status"], bad_ok)
for path in sys.argv[1:]:
    truth = tomllib.load(open(path, "rb"))["emitter"]["position_m"]
    with tempfile.TemporaryDirectory() as d:
        m = [metrics(run(path, s, d), truth) for s in range(1, 7)]
    med = lambda j: statistics.median(x[j] for x in m)
    statuses = ",".join(sorted(set(x[6] for x in m)))
    print(f"| {os.path.basename(path)} | {med(0):.3g} / {med(1):.3g} m | {med(2):.3g} / {med(3):.3g} m | {med(4):.3g} | {100*med(5):.0f} % | {statuses} | {sum(x[7] for x in m)} |")
