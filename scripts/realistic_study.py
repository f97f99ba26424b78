"""The consistency of emloc's reported covariance and status on scenario
files: per file, 6 seeds of `emloc twin --record`, exported with `emloc
export --format csv`, scored against the scenario's emitter position.

    python3 scripts/realistic_study.py config/scenarios/realistic/*.toml
    python3 scripts/realistic_study.py --levels config/scenarios/paper_phase.toml \
        config/scenarios/one_side.toml config/scenarios/moving.toml

Prints one Markdown row per file: the median over seeds of the final error
and the reported 1-sigma (x / y), of the NEES e' P^-1 e over (x, y) averaged
over the last 20 steps (2 for a consistent filter), of the share of the last
50 steps whose truth lies in the reported 2-sigma ellipse (Mahalanobis
distance 2: 86.5 % when consistent), the final statuses, and how many steps over all seeds said
`ok` with the truth beyond 5 reported sigma (NEES > 25). With --levels,
one row per geometry, error class and level (docs/SCENARIO.md, "Errors of
real radios": low, typical, high), with complex data and unknown phase
offsets, once with the filter told nothing and once told what it can
model of that class; LEVELS (e.g. "typical,high") picks the levels. EMLOC names the
binary (default target/release/emloc). A stopgap until `emloc report`
regenerates this study (issue 21)."""
import csv, subprocess, sys, tomllib, os, statistics, tempfile
EMLOC = os.environ.get("EMLOC", "target/release/emloc")
def run(path, seed, d):
    rec, out = f"{d}/r{seed}.mcap", f"{d}/r{seed}.csv"
    subprocess.run([EMLOC, "twin", "--config", path, "--runs", "1", "--seed", str(seed), "--no-baselines", "--record", rec], check=True, capture_output=True)
    subprocess.run([EMLOC, "export", rec, "--format", "csv", "--out", out], check=True, capture_output=True)
    return list(csv.DictReader(open(out)))
def metrics(rows, emitter):
    """Scored against the emitter's position at each estimate's time (a
    moving emitter keeps its velocity from t = 0)."""
    p0, v = emitter["position_m"], emitter.get("velocity_mps", [0.0, 0.0, 0.0])
    truth = p0
    nees, inside, bad_ok = [], [], 0
    for i, r in enumerate(rows):
        t = float(r["t_s"])
        truth = [p0[0] + v[0] * t, p0[1] + v[1] * t]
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
SEEDS = 6
def row(m):
    med = lambda j: statistics.median(x[j] for x in m)
    statuses = ",".join(sorted(set(x[6] for x in m)))
    return f"| {med(0):.3g} / {med(1):.3g} m | {med(2):.3g} / {med(3):.3g} m | {med(4):.3g} | {100*med(5):.0f} % | {statuses} | {sum(x[7] for x in m)} |"
# --- the levels study ---------------------------------------------------
# Each error class of docs/SCENARIO.md ("Errors of real radios") at its
# low, typical and high level, on each geometry given, with complex data
# and unknown phase offsets; "modelled": the filter is also told what it
# can model of that class (filter.shadowing_db, the phase wander).
import math
LEVELS = {
    "shadowing": [dict(shadowing_db=v, shadowing_correlation_s=c) for v, c in [(1.0, 10.0), (3.0, 10.0), (5.0, 60.0)]],
    "gain": [dict(gain_error_db=v) for v in [0.5, 1.0, 2.0]],
    "ground": [
        {"[noise.ground]": dict(emitter_height_m=5.0, reflection_coefficient=-0.3)},
        {"[noise.ground]": dict(emitter_height_m=5.0, permittivity=15.0, conductivity_s_per_m=1e-3, polarisation="vertical")},
        {"[noise.ground]": dict(emitter_height_m=5.0, permittivity=70.0, conductivity_s_per_m=5.0, polarisation="horizontal")},
    ],
    "oscillator": [
        dict(phase_noise_rad_per_sqrt_s=p, frequency_random_walk_hz_per_sqrt_s=w, frequency_drift_hz_per_s=d, frequency_offset_hz=o)
        for p, w, d, o in [(0.006, 2e-4, 1e-4, 0.001), (0.06, 0.02, 0.01, 10.0), (0.6, 0.2, 0.1, 100.0)]
    ],
    "gnss": [
        dict(receiver_position_sigma_m=s, receiver_position_correlation_s=c, receiver_position_white_m=w, frequency_offset_hz=10.0)
        for s, c, w in [(0.02, 60.0, 0.01), (2.0, 300.0, 0.1), (5.0, 600.0, 0.5)]
    ],
    "interference": [dict(interference_rate=r, interference_strength=s) for r, s in [(0.005, 1.0), (0.02, 2.0), (0.1, 5.0)]],
    "bursts": [{"[noise.bursts]": dict(duty_cycle=d, burst_ticks=b)} for d, b in [(0.8, [20, 60]), (0.3, [5, 20]), (0.1, [1, 5])]],
}
def modelled(cls, noise, wavelength_m):
    """What the filter can be told of `noise` (class `cls`): None if nothing."""
    if cls == "shadowing":
        return dict(shadowing_db=noise["shadowing_db"])
    if cls == "gain":
        return dict(shadowing_db=noise["gain_error_db"])
    if cls == "oscillator":
        return dict(phase_noise_rad_per_sqrt_s=noise["phase_noise_rad_per_sqrt_s"],
                    frequency_random_walk_hz_per_sqrt_s=noise["frequency_random_walk_hz_per_sqrt_s"])
    if cls == "gnss":
        s, c = noise["receiver_position_sigma_m"], noise["receiver_position_correlation_s"]
        return dict(phase_noise_rad_per_sqrt_s=2 * math.pi * s * math.sqrt(2 / c) / wavelength_m)
    return None
def toml_value(v):
    if isinstance(v, str): return f'"{v}"'
    if isinstance(v, list): return "[" + ", ".join(str(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, float) else str(v)
def variant(base_text, noise, filt):
    """The base file with `noise` in [noise] (tables appended) and `filt` in [filter]."""
    out, tables = [], []
    lines = base_text.splitlines()
    keys = {k for k in noise if not k.startswith("[")} | set(filt)
    section = None
    for line in lines:
        st = line.strip()
        if st.startswith("["):
            section = st.split("]")[0] + "]"
        key = st.split("=")[0].strip() if "=" in st and not st.startswith("#") else None
        # drop the base's own values of the keys set here, and its amplitude-only likelihood
        if key in keys and section in ("[noise]", "[filter]"):
            continue
        if section == "[filter]" and key == "likelihood":
            line = 'likelihood = "complex"'
        if section == "[noise]" and key == "phase_offset":
            continue
        out.append(line)
        if st == "[noise]":
            out.append('phase_offset = "random"')
            out += [f"{k} = {toml_value(v)}" for k, v in noise.items() if not k.startswith("[")]
        if st == "[filter]":
            out += [f"{k} = {toml_value(v)}" for k, v in filt.items()]
    for k, v in noise.items():
        if k.startswith("["):
            tables.append(k)
            tables += [f"{a} = {toml_value(b)}" for a, b in v.items()]
    return "\n".join(out + [""] + tables) + "\n"
def levels(bases):
    print("| geometry | error | level | filter told | final error x / y (median) | reported 1-sigma x / y | NEES | 2-sigma | final status | `ok` beyond 5 sigma |")
    print("|---|---|---|---|---|---|---:|---:|---|---:|")
    for base in bases:
        text = open(base).read()
        sc = tomllib.loads(text)
        truth = sc["emitter"]
        wavelength = 299792458.0 / sc["emitter"].get("frequency_hz", 100e6)
        geo = os.path.basename(base).removesuffix(".toml")
        for cls, rows in LEVELS.items():
            for name, noise in zip(["low", "typical", "high"], rows):
                if name not in os.environ.get("LEVELS", "low,typical,high").split(","):
                    continue
                told = [None]
                m = modelled(cls, noise, wavelength)
                if m is not None:
                    told.append(m)
                for filt in told:
                    with tempfile.TemporaryDirectory() as d:
                        path = f"{d}/s.toml"
                        open(path, "w").write(variant(text, noise, filt or {}))
                        ms = [metrics(run(path, s, d), truth) for s in range(1, SEEDS + 1)]
                    label = "nothing" if filt is None else ", ".join(f"{k} {v:.3g}" for k, v in filt.items())
                    print(f"| {geo} | {cls} | {name} | {label} | " + row(ms)[1:], flush=True)

if __name__ == "__main__":
    args = sys.argv[1:]
    if args and args[0] == "--levels":
        levels(args[1:])
    else:
        for path in args:
            truth = tomllib.load(open(path, "rb"))["emitter"]
            with tempfile.TemporaryDirectory() as d:
                m = [metrics(run(path, s, d), truth) for s in range(1, SEEDS + 1)]
            print(f"| {os.path.basename(path)} " + row(m))
