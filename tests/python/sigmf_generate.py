#!/usr/bin/env python3
"""An independent generator of SigMF test recordings (issue 24): the test's
own, written with the `sigmf` package and numpy, not emloc's writer.

Reads a JSON description of the geometry on stdin (what the Rust test took
from its scenario file: origin, emitter, receivers, tick, noise) and writes,
per receiver, NAME.sigmf-meta / NAME.sigmf-data and NAME.gpx into --out:
the complex envelope an SDR tuned to f_r records of a CW emitter at f_e,

    x(t) = k |s| / d(t) exp(j 2 pi ((f_e - f_r) t - f_e d(t) / c + phi)) + noise,

phi a random phase offset per receiver, d(t) the range from the receiver's
straight track, one capture per tick (a window of --integration seconds
about t_k = k dt, capture 0 at t = 0), with core:datetime, core:frequency
and core:geolocation (GeoJSON point), and an annotation. Complex Gaussian
noise per part of r A(t_k) sqrt(N), N samples a window, so a receiver that
integrates the window sees relative noise r. Positions go to latitude and
longitude through WGS 84 (ECEF, exact), as a GPS would report them.
"""

import argparse
import datetime as dt
import json
import math
import os
import sys

import numpy as np
import sigmf
from sigmf import SigMFFile, keys

C = 299_792_458.0
WGS84_A = 6_378_137.0
WGS84_F = 1.0 / 298.257_223_563
E2 = WGS84_F * (2.0 - WGS84_F)


def ecef(lat, lon, h):
    lat, lon = math.radians(lat), math.radians(lon)
    n = WGS84_A / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
    return np.array([(n + h) * math.cos(lat) * math.cos(lon), (n + h) * math.cos(lat) * math.sin(lon),
                     (n * (1.0 - E2) + h) * math.sin(lat)])


def enu_to_geodetic(origin, enu):
    """East-north-up metres about origin (lat, lon, h) to (lat, lon, h)."""
    lat0, lon0 = math.radians(origin[0]), math.radians(origin[1])
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    east, north, up = np.array([-so, co, 0.0]), np.array([-sl * co, -sl * so, cl]), np.array([cl * co, cl * so, sl])
    p = ecef(*origin) + enu[0] * east + enu[1] * north + enu[2] * up
    x, y, z = p
    lon = math.atan2(y, x)
    r = math.hypot(x, y)
    lat = math.atan2(z, r * (1.0 - E2))
    for _ in range(10):
        n = WGS84_A / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
        h = r / math.cos(lat) - n
        lat = math.atan2(z, r * (1.0 - E2 * n / (n + h)))
    n = WGS84_A / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
    return math.degrees(lat), math.degrees(lon), r / math.cos(lat) - n


EPOCH = dt.datetime(2026, 3, 1, 12, 0, 0, tzinfo=dt.timezone.utc)


def iso(t_s):
    """RFC 3339 of EPOCH + t_s, to the microsecond (the windows start on whole microseconds)."""
    us = round(t_s * 1e6)
    assert abs(us - t_s * 1e6) < 1e-3, "window starts must be whole microseconds"
    return (EPOCH + dt.timedelta(microseconds=us)).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, required=True)
    ap.add_argument("--rate", type=float, default=48_000.0)
    ap.add_argument("--integration", type=float, default=0.02)
    ap.add_argument("--datatype", default="cf32_le", choices=["cf32_le", "ci16_le"])
    a = ap.parse_args()
    g = json.load(sys.stdin)
    fs, T, dt_s, steps = a.rate, a.integration, g["dt_s"], g["steps"]
    n = int(round(T * fs))
    origin = (g["origin_lat_deg"], g["origin_lon_deg"], g.get("origin_alt_m", 0.0))
    # the emitters in the band (a wideband recording may hold several) and
    # the one whose amplitude sets the noise (default: the first): the same
    # seed gives the same noise whichever emitters are on
    emitters = g["emitters"] if "emitters" in g else [g["emitter"]]
    noise_ref = g.get("noise_emitter", emitters[0])
    r = g["relative_sigma"]
    os.makedirs(a.out, exist_ok=True)
    offsets = {}
    for ri, rx in enumerate(g["receivers"]):
        rid, p0, v = rx["id"], np.array(rx["position_m"], float), np.array(rx["velocity_mps"], float)
        k_gain, f_r = 10.0 ** (rx["lna_gain_db"] / 20.0), rx["center_frequency_hz"]
        phi = np.random.default_rng([a.seed, 1, ri]).uniform(0.0, 1.0)  # the receiver's phase offset, turns
        rng = np.random.default_rng([a.seed, 2, ri])  # its noise
        offsets[rid] = phi
        chunks, captures, gpx = [], [], []
        start = 0
        for k in range(steps + 1):
            t_k = k * dt_s
            t0 = 0.0 if k == 0 else t_k - T / 2.0
            t = t0 + np.arange(n) / fs
            pos = p0[None, :] + v[None, :] * t[:, None]
            env = np.zeros(n, dtype=complex)
            for e in emitters:
                em, f_e, amp = np.array(e["position_m"], float), e["frequency_hz"], e["amplitude"]
                d = np.linalg.norm(em[None, :] - pos, axis=1)
                turns = np.mod((f_e - f_r) * t, 1.0) - np.mod(f_e / C * d, 1.0) + phi
                env += k_gain * amp / d * np.exp(2j * np.pi * np.mod(turns, 1.0))
            a_k = k_gain * noise_ref["amplitude"] / np.linalg.norm(np.array(noise_ref["position_m"], float) - (p0 + v * t_k))
            sigma = r * a_k * math.sqrt(n)
            x = env + sigma * (rng.standard_normal(n) + 1j * rng.standard_normal(n))
            chunks.append(x)
            lat, lon, h = enu_to_geodetic(origin, p0 + v * t0)
            captures.append((start, {keys.FREQUENCY_KEY: f_r, keys.DATETIME_KEY: iso(t0),
                                     keys.GEOLOCATION_KEY: {"type": "Point", "coordinates": [lon, lat, h]}}))
            gpx.append((lat, lon, h, iso(t0)))
            start += n
        iq = np.concatenate(chunks)
        data = os.path.join(a.out, rid + ".sigmf-data")
        if a.datatype == "cf32_le":
            iq.astype(np.complex64).tofile(data)
        else:
            parts = np.empty(2 * len(iq), dtype=np.float64)
            parts[0::2], parts[1::2] = iq.real, iq.imag
            assert np.abs(parts).max() < 32767, "ci16 would clip"
            np.round(parts).astype("<i2").tofile(data)
        meta = SigMFFile(data_file=data, global_info={
            keys.DATATYPE_KEY: a.datatype,
            keys.SAMPLE_RATE_KEY: fs,
            keys.VERSION_KEY: sigmf.__specification__,
            keys.DESCRIPTION_KEY: f"independent test recording, receiver {rid}, seed {a.seed}",
            keys.AUTHOR_KEY: "tests/python/sigmf_generate.py",
            keys.HW_KEY: "numpy",
        })
        for s, c in captures:
            meta.add_capture(s, metadata=c)
        for e in emitters:
            meta.add_annotation(n, n, metadata={keys.LABEL_KEY: "emitter", keys.FREQ_LOWER_EDGE_KEY: e["frequency_hz"] - 100.0,
                                                keys.FREQ_UPPER_EDGE_KEY: e["frequency_hz"] + 100.0,
                                                keys.GENERATOR_KEY: "sigmf_generate.py"})
        meta.tofile(os.path.join(a.out, rid + ".sigmf-meta"))
        with open(os.path.join(a.out, rid + ".gpx"), "w") as f:
            f.write('<?xml version="1.0" encoding="UTF-8"?>\n<gpx version="1.1" creator="sigmf_generate.py" '
                    'xmlns="http://www.topografix.com/GPX/1/1">\n<trk><name>%s</name><trkseg>\n' % rid)
            for lat, lon, h, t in gpx:
                f.write('<trkpt lat="%.12f" lon="%.12f"><ele>%.6f</ele><time>%s</time></trkpt>\n' % (lat, lon, h, t))
            f.write("</trkseg></trk></gpx>\n")
    json.dump({"epoch": EPOCH.strftime("%Y-%m-%dT%H:%M:%SZ"), "phase_offsets_turns": offsets}, sys.stdout)


if __name__ == "__main__":
    main()
