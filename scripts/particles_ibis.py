#!/usr/bin/env python3
"""emloc's paper scenario, localised by IBIS from the Python library `particles`.

What it measures
----------------
The static problem of emloc's built-in paper scenario (config/paper.toml,
Tables 1-2 and Sect. 5.1 of the paper), modulus only:

  * emitter G = (-9960.3, 123686.0, 0) m, |s| = 200;
  * 4 receivers at z = 12000 m with the positions, velocities and LNA gains
    of config/paper.toml; receiver i at step k (k = 1..100, dt = 1 s) is at
    P0_i + v_i k dt;
  * predicted amplitude a_i(G) = k |s| / |P_i - G| with k = 10^(160/20) = 1e8
    (emloc's `gain_linear`, src/model/propagation.rs), d the 3-D distance;
  * log-likelihood of one sample, the naive Gaussian amplitude model (emloc's
    `amplitude_model = "gaussian"`, docs/MODEL.md):
      -(m - a)^2 / (2 (r a)^2) - ln(r a) - ln(2 pi) / 2,  r = 0.05;
  * prior: uniform on x in [-150000, 100000], y in [50000, 200000] (z = 0);
    the parameters are x and y only.

Data (numpy, one seed per run). By default (`--data rician`) the modulus of
the received complex signal with 5 % complex Gaussian noise, as emloc's twin
simulates it (docs/MODEL.md, "Noise": sigma = r a on the real and on the
imaginary part each, so m = a |1 + r (n1 + j n2)|). `--data gaussian` draws
m ~ N(a, (r a)^2) instead, the likelihood's own law.

The filter: particles.smc_samplers.IBIS, waste-free (the library's default:
MCMCSequenceWF, Gaussian random-walk Metropolis with 2.38 / sqrt(d) times
the weighted covariance, resampling when ESS < N / 2, systematic
resampling). One observation per step: the 4 receivers' samples of that
step. With waste-free SMC the cloud is M x P particles (M resampled, P =
len_chain); `--particles N` is the cloud size, as emloc's --particles, so
M = N / P (default P = 10, the library's default len_chain).

Reported per N: the mean wall time per step (each whole 100-step run,
including everything the library does -- model and SMC construction,
initial sampling, reweighting, resampling, MCMC moves, summaries -- divided
by 100, mean over runs; the data simulation is timed separately and not
included) and the RMS over runs of the final error in x and y (the weighted
mean of the cloud after step 100 minus the truth), next to the Cramer-Rao
bound of the Gaussian amplitude density after 100 steps. Before the timed
runs, `--warmup` untimed runs (default 1) let the library's numba kernels
compile: that one-off cost (~0.5 s per process) is reported, not averaged in.

Pin it to one core, e.g.
    OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1 \\
        taskset -c 1 python3 scripts/particles_ibis.py --particles 1000,10000 --runs 5
(the script sets the three thread variables to 1 itself when they are unset;
`--core C` pins the process with sched_setaffinity as well).
"""

import os

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import argparse  # noqa: E402
import json  # noqa: E402
import math  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

# --- the paper scenario (config/paper.toml) -------------------------------
EMITTER = np.array([-9960.3, 123686.0, 0.0])
AMPLITUDE = 200.0
RX_POS = np.array(
    [
        [-120341.0, 110974.0, 12000.0],
        [68625.0, 131345.0, 12000.0],
        [-50000.0, 130000.0, 12000.0],
        [50000.0, 111000.0, 12000.0],
    ]
)
RX_VEL = np.array([[69.0, 72.4, 0.0], [58.5, 81.1, 0.0], [60.0, 40.0, 0.0], [50.0, 35.0, 0.0]])
LNA_GAIN_DB = np.array([160.0, 160.0, 160.0, 160.0])
DT_S = 1.0
STEPS = 100
REL_SIGMA = 0.05
PRIOR_MIN = (-150000.0, 50000.0)
PRIOR_MAX = (100000.0, 200000.0)
LN_2PI = math.log(2.0 * math.pi)


def gain_linear(gain_db):
    """emloc's src/model/propagation.rs: k = 10^(gain_db / 20) (160 dB -> 1e8)."""
    return 10.0 ** (gain_db / 20.0)


def receiver_tracks(steps=STEPS, dt=DT_S):
    """(steps, n_rx, 3): receiver i at step k = 1..steps is at P0_i + v_i k dt."""
    k = np.arange(1, steps + 1, dtype=float)[:, None, None]
    return RX_POS[None, :, :] + RX_VEL[None, :, :] * k * dt


def simulate(seed, data_kind, tracks):
    """(steps, n_rx) observed moduli for one run."""
    rng = np.random.default_rng(seed)
    d = np.linalg.norm(tracks - EMITTER[None, None, :], axis=2)
    a = gain_linear(LNA_GAIN_DB)[None, :] * AMPLITUDE / d
    if data_kind == "rician":
        n = rng.standard_normal(a.shape + (2,))
        return a * np.hypot(1.0 + REL_SIGMA * n[..., 0], REL_SIGMA * n[..., 1])
    return a * (1.0 + REL_SIGMA * rng.standard_normal(a.shape))


def make_model(data, tracks):
    from particles import distributions as dists
    from particles.smc_samplers import StaticModel

    ka = gain_linear(LNA_GAIN_DB) * AMPLITUDE  # (n_rx,)
    inv_2r2 = 1.0 / (2.0 * REL_SIGMA**2)
    # per sample: -(m - a)^2 / (2 (r a)^2) - ln(r a) - ln(2 pi)/2
    #           = -(m d / ka - 1)^2 / (2 r^2) + ln d - ln(r ka) - ln(2 pi)/2
    const = float(np.sum(-np.log(REL_SIGMA * ka) - 0.5 * LN_2PI))

    class EmitterModulus(StaticModel):
        def logpyt(self, theta, t):
            p = tracks[t]  # (n_rx, 3)
            m_over_ka = self.data[t] / ka  # (n_rx,)
            dx = theta["x"][:, None] - p[None, :, 0]
            dy = theta["y"][:, None] - p[None, :, 1]
            d = np.sqrt(dx * dx + dy * dy + (p[None, :, 2] ** 2))  # z = 0
            u = d * m_over_ka - 1.0  # m / a - 1
            return const - inv_2r2 * np.sum(u * u, axis=1) + np.sum(np.log(d), axis=1)

    prior = dists.StructDist(
        {"x": dists.Uniform(PRIOR_MIN[0], PRIOR_MAX[0]), "y": dists.Uniform(PRIOR_MIN[1], PRIOR_MAX[1])}
    )
    return EmitterModulus(data=data, prior=prior)


def reference_loglik(data, tracks, x, y):
    """Direct form of the log-likelihood, for the self-check."""
    ka = gain_linear(LNA_GAIN_DB) * AMPLITUDE
    total = 0.0
    for t in range(data.shape[0]):
        for i in range(data.shape[1]):
            d = math.dist((x, y, 0.0), tracks[t, i])
            a = ka[i] / d
            s = REL_SIGMA * a
            total += -((data[t, i] - a) ** 2) / (2 * s * s) - math.log(s) - 0.5 * LN_2PI
    return total


def crlb(tracks):
    """Cramer-Rao bound on (x, y) after all steps for the Gaussian amplitude
    density N(a, (r a)^2): per sample the Fisher information in ln a is
    1 / r^2 + 2 (mean and variance both carry a), and d ln a / dG = -(G - P) / d^2."""
    g = tracks[..., :2] - EMITTER[None, None, :2]  # P - G in the plane
    d2 = np.sum((tracks - EMITTER[None, None, :]) ** 2, axis=2)
    grad = (g / d2[..., None]).reshape(-1, 2)
    fim = (1.0 / REL_SIGMA**2 + 2.0) * grad.T @ grad
    cov = np.linalg.inv(fim)
    return float(np.sqrt(cov[0, 0])), float(np.sqrt(cov[1, 1]))


def run_one(n, len_chain, seed, data_kind, tracks):
    import particles
    from particles.smc_samplers import IBIS

    t0 = time.perf_counter()
    data = simulate(seed, data_kind, tracks)
    sim_s = time.perf_counter() - t0
    if n % len_chain:
        raise SystemExit(f"--particles {n} is not a multiple of --len-chain {len_chain}")
    np.random.seed(seed)  # the library draws from numpy's global generator
    t0 = time.perf_counter()
    model = make_model(data, tracks)
    fk = IBIS(model=model, wastefree=True, len_chain=len_chain)
    alg = particles.SMC(fk=fk, N=n // len_chain)
    alg.run()
    run_s = time.perf_counter() - t0
    if alg.X.N != n:
        raise RuntimeError(f"cloud has {alg.X.N} particles, expected {n}")
    w = alg.W
    ex = float(np.sum(w * alg.X.theta["x"])) - EMITTER[0]
    ey = float(np.sum(w * alg.X.theta["y"])) - EMITTER[1]
    rs = alg.summaries.rs_flags
    acc = alg.X.shared.get("acc_rates", [])
    return {
        "seed": seed,
        "seconds": run_s,
        "simulate_seconds": sim_s,
        "ms_per_step": run_s * 1e3 / STEPS,
        "final_error_x_m": ex,
        "final_error_y_m": ey,
        "resampling_steps": int(np.sum(rs)),
        "mean_acceptance": float(np.mean([np.mean(a) for a in acc])) if acc else None,
        "final_ess": float(alg.wgts.ESS),
    }


def main(argv=None):
    ap = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0],
        epilog=__doc__[__doc__.index("What it measures"):],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--particles", default="1000,10000", help="cloud sizes N, comma-separated (default 1000,10000)")
    ap.add_argument("--runs", type=int, default=5, help="runs (seeds) per N (default 5)")
    ap.add_argument("--seed", type=int, default=1, help="run r uses seed + r (default 1, as emloc's twin)")
    ap.add_argument("--len-chain", type=int, default=10, help="waste-free chain length P (library default 10)")
    ap.add_argument("--data", choices=["rician", "gaussian"], default="rician",
                    help="rician: |a + complex noise| as emloc's twin (default); gaussian: N(a, (r a)^2)")
    ap.add_argument("--warmup", type=int, default=1,
                    help="untimed runs (seed 0, first N) before the timed ones: the library's numba "
                    "resampling kernels compile on their first call, ~0.5 s once per process (default 1)")
    ap.add_argument("--core", type=int, default=None, help="pin this process to one core (sched_setaffinity)")
    ap.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    args = ap.parse_args(argv)
    if args.core is not None:
        os.sched_setaffinity(0, {args.core})

    import particles

    tracks = receiver_tracks()
    # self-check: the vectorised logpyt against the direct form
    chk = simulate(0, args.data, tracks)
    model = make_model(chk, tracks)
    th = np.zeros(2, dtype=[("x", float), ("y", float)])
    th["x"], th["y"] = [EMITTER[0], 20000.0], [EMITTER[1], 90000.0]
    vec = model.loglik(th)
    for j in range(2):
        ref = reference_loglik(chk, tracks, th["x"][j], th["y"][j])
        if not math.isclose(vec[j], ref, rel_tol=1e-9, abs_tol=1e-6):
            raise RuntimeError(f"logpyt self-check failed: {vec[j]} vs {ref}")

    sizes = [int(s) for s in args.particles.split(",") if s]
    warm = [run_one(sizes[0], args.len_chain, 0, args.data, tracks)["seconds"] for _ in range(args.warmup)]
    bx, by = crlb(tracks)
    out = {
        "library": "particles",
        "library_version": _dist_version("particles"),
        "module_version": getattr(particles, "__version__", None),
        "numpy": np.__version__,
        "python": platform.python_version(),
        "affinity": sorted(os.sched_getaffinity(0)),
        "threads_env": {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")},
        "settings": {
            "algorithm": "IBIS",
            "wastefree": True,
            "len_chain": args.len_chain,
            "move": "MCMCSequenceWF(ArrayRandomWalk)",
            "resampling": "systematic",
            "ESSrmin": 0.5,
            "data": args.data,
            "steps": STEPS,
        },
        "warmup_seconds": warm,
        "crlb_x_m": bx,
        "crlb_y_m": by,
        "results": [],
    }
    for n in sizes:
        runs = [run_one(n, args.len_chain, args.seed + r, args.data, tracks) for r in range(args.runs)]
        res = {
            "particles": n,
            "resampled_per_step": n // args.len_chain,
            "runs": args.runs,
            "ms_per_step": float(np.mean([r["ms_per_step"] for r in runs])),
            "final_error_x_m": float(np.sqrt(np.mean([r["final_error_x_m"] ** 2 for r in runs]))),
            "final_error_y_m": float(np.sqrt(np.mean([r["final_error_y_m"] ** 2 for r in runs]))),
            "per_run": runs,
        }
        out["results"].append(res)
        if not args.json:
            print(
                f"N {n:>6}: {res['ms_per_step']:9.3f} ms/step   final RMS error x {res['final_error_x_m']:8.1f} m"
                f"  y {res['final_error_y_m']:8.1f} m   ({args.runs} runs, resampling on "
                f"{np.mean([r['resampling_steps'] for r in runs]):.1f} of {STEPS} steps)",
                flush=True,
            )
    if not args.json:
        print(f"Cramer-Rao bound after {STEPS} steps: x {bx:.1f} m, y {by:.1f} m; warm-up runs (untimed): "
              + ", ".join(f"{w:.2f} s" for w in warm))
    if args.json:
        json.dump(out, sys.stdout)
        print()


def _dist_version(name):
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:
        return None


if __name__ == "__main__":
    main()
