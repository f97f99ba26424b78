#!/usr/bin/env python3
"""A Python client of the emloc streaming service, with the official zenoh
package (`pip install eclipse-zenoh==1.10.2`).

    emloc_client.py watch   --connect tcp/127.0.0.1:7448 [--scenario paper] [--count N] [--timeout-s T] [--wait-s W]
    emloc_client.py publish --connect tcp/127.0.0.1:7448 --samples FILE.jsonl [--timeout-s T]

`watch` prints every estimate as one JSON object per line, decoding bincode
payloads by the rules of docs/WIRE.md (JSON payloads are parsed as they
are): the same shapes whatever the daemon's encoding (`cov_m2` and
`velocity_cov_m2ps2` as 3 rows of 3). It first waits (--wait-s, default 10)
for a zenoh peer and for a daemon to answer a health query, printing
"ready: ..." on stderr once one has; otherwise it says which endpoint it
tried and exits 2. With --count it exits 1 when fewer estimates came in
--timeout-s.

`publish` reads SampleMsg objects (JSON, one per line) and puts each on its
receiver's sample key with encoding application/json, as a receiver written
in another language would. It waits (--timeout-s) until the daemon's
subscriber matches every key, and exits 2 naming the keys and endpoint when
one does not (nothing would arrive); after publishing it waits until the
daemon's health counts the samples received, and exits 1 if they do not
all arrive in --timeout-s.
"""
import argparse
import json
import struct
import sys
import threading
import time

import zenoh

BINCODE = "application/octet-stream;emloc-v1-bincode"
STATUS = ["ok", "degraded", "lost", "collapsed", "degenerate", "no_data", "emitter_silent", "inconsistent"]
STAGES = ["amplitude", "phase_second_difference", "phase_first_difference"]


class Reader:
    """Little-endian fixed-width reader (bincode 2, fixint)."""

    def __init__(self, b):
        self.b, self.at = b, 0

    def take(self, fmt):
        v = struct.unpack_from("<" + fmt, self.b, self.at)
        self.at += struct.calcsize("<" + fmt)
        return v if len(v) > 1 else v[0]

    def string(self):
        n = self.take("Q")
        s = self.b[self.at:self.at + n].decode()
        self.at += n
        return s

    def option(self, read):
        return read() if self.take("B") == 1 else None


def rows(c):
    """A row-major [[f64; 3]; 3] as 3 rows of 3, the shape JSON gives."""
    return [list(c[0:3]), list(c[3:6]), list(c[6:9])]


def decode_estimate(b):
    r = Reader(b)
    e = {"version": r.take("H")}
    if e["version"] != 1:
        raise ValueError(f"wire version {e['version']}, this client reads 1")
    e["scenario"] = r.string()
    e["seq"], e["t_s"] = r.take("Q"), r.take("d")
    e["mean_m"] = list(r.take("3d"))
    e["cov_m2"] = rows(r.take("9d"))
    e["ess"], e["particles"], e["samples_tick"], e["samples_total"] = r.take("d"), r.take("Q"), r.take("I"), r.take("Q")
    e["receivers"] = [r.string() for _ in range(r.take("Q"))]
    e["status"] = STATUS[r.take("I")]
    e["resampled"] = r.take("B") == 1
    e["log_evidence"] = r.option(lambda: r.take("d"))
    e["velocity_mps"] = r.option(lambda: list(r.take("3d")))
    e["velocity_cov_m2ps2"] = r.option(lambda: rows(r.take("9d")))
    e["amplitude"] = r.option(lambda: dict(zip(("mean", "std"), r.take("2d"))))
    e["stage"] = r.option(lambda: STAGES[r.take("I")])
    e["stage_fell_back"] = r.take("B") == 1
    if r.at != len(b):
        raise ValueError("trailing bytes")
    return e


def open_session(connect):
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints", "[]")
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def fail(code, message):
    print(f"emloc_client: error: {message}", file=sys.stderr, flush=True)
    return code


def wait_for_peer(session, seconds):
    """True once the session has a zenoh peer or router, within `seconds`."""
    deadline = time.monotonic() + seconds
    while True:
        if list(session.info.peers_zid()) or list(session.info.routers_zid()):
            return True
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.02)


def health(session, scenario, seconds):
    """The daemons' health messages on emloc/v1/<scenario>/health (a query)."""
    out = []
    for reply in session.get(f"emloc/v1/{scenario}/health", timeout=seconds):
        if reply.ok is not None:
            try:
                out.append(json.loads(bytes(reply.ok.payload.to_bytes())))
            except ValueError:
                pass
    return out


def find_daemon(session, scenario, endpoints, seconds):
    """The daemons' health within `seconds`, or an error message."""
    if not wait_for_peer(session, seconds):
        return None, f"no zenoh peer at {endpoints} after {seconds:g} s: is emloc-filterd running and listening there?"
    deadline = time.monotonic() + seconds
    while True:
        h = health(session, scenario, min(2.0, max(0.1, deadline - time.monotonic())))
        if h:
            return h, None
        if time.monotonic() >= deadline:
            return None, (
                f"connected to {endpoints}, but no emloc daemon answered on emloc/v1/{scenario}/health "
                f"in {seconds:g} s"
            )


def watch(args):
    done = threading.Event()
    count = [0]

    def on_sample(s):
        enc = str(s.encoding)
        raw = bytes(s.payload.to_bytes())
        e = json.loads(raw) if enc.startswith("application/json") else decode_estimate(raw)
        print(json.dumps(e), flush=True)
        count[0] += 1
        if args.count and count[0] >= args.count:
            done.set()

    endpoints = ", ".join(args.connect)
    session = open_session(args.connect)
    try:
        sub = session.declare_subscriber(f"emloc/v1/{args.scenario}/estimate", on_sample)
        daemons, error = find_daemon(session, args.scenario, endpoints, args.wait_s)
        if error:
            return fail(2, error)
        names = ", ".join(sorted({h.get("scenario", "?") for h in daemons}))
        print(f"ready: connected to {endpoints}; daemon of {names} answered", file=sys.stderr, flush=True)
        done.wait(args.timeout_s)
        sub.undeclare()
    finally:
        session.close()
    if args.count and count[0] < args.count:
        return fail(1, f"timed out after {args.timeout_s:g} s with {count[0]} of {args.count} estimates")
    return 0


def received(session, scenarios, seconds):
    """Samples the daemons of `scenarios` have received, by scenario."""
    out = {}
    for scenario in scenarios:
        for h in health(session, scenario, seconds):
            out[scenario] = h.get("counters", {}).get("received", 0)
    return out


def publish(args):
    with open(args.samples) as f:
        samples = [json.loads(line) for line in f if line.strip()]
    endpoints = ", ".join(args.connect)
    session = open_session(args.connect)
    try:
        pubs = {}
        for m in samples:
            key = f"emloc/v1/{m['scenario']}/rx/{m['receiver']}/sample"
            if key not in pubs:
                pubs[key] = session.declare_publisher(
                    key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK
                )
        # wait until the daemon's subscriber matches every key: before that a put reaches nobody
        deadline = time.monotonic() + args.timeout_s
        while time.monotonic() < deadline and not all(p.matching_status.matching for p in pubs.values()):
            time.sleep(0.02)
        unmatched = sorted(k for k, p in pubs.items() if not p.matching_status.matching)
        if unmatched:
            peer = "connected" if (list(session.info.peers_zid()) or list(session.info.routers_zid())) else "no zenoh peer"
            return fail(
                2,
                f"no subscriber for {', '.join(unmatched)} after {args.timeout_s:g} s ({peer} at {endpoints}): "
                "is emloc-filterd running there? nothing was published",
            )
        scenarios = sorted({m["scenario"] for m in samples})
        before = received(session, scenarios, 2.0)
        for m in samples:
            key = f"emloc/v1/{m['scenario']}/rx/{m['receiver']}/sample"
            pubs[key].put(json.dumps(m))
            if args.interval_s > 0:
                time.sleep(args.interval_s)  # pacing, not synchronisation
        # the daemon's own count says when they have all arrived
        want = {s: before.get(s, 0) + sum(1 for m in samples if m["scenario"] == s) for s in before}
        deadline = time.monotonic() + args.timeout_s
        got = before
        while want and time.monotonic() < deadline:
            got = received(session, list(want), 2.0)
            if all(got.get(s, 0) >= n for s, n in want.items()):
                break
            time.sleep(0.05)
        missing = {s: n - got.get(s, 0) for s, n in want.items() if got.get(s, 0) < n}
        if missing:
            return fail(1, f"the daemon did not count every sample in {args.timeout_s:g} s: missing {missing}")
        how = "the daemon counted them all" if want else "no daemon health answered to count them"
        print(f"published {len(samples)} samples on {len(pubs)} keys; {how}", file=sys.stderr, flush=True)
    finally:
        session.close()
    return 0


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    w = sub.add_parser("watch", help="print live estimates as JSON lines")
    w.add_argument("--connect", action="append", default=[])
    w.add_argument("--scenario", default="*")
    w.add_argument("--count", type=int, default=0)
    w.add_argument("--timeout-s", type=float, default=60.0)
    w.add_argument("--wait-s", type=float, default=10.0, help="seconds to wait for a peer and a daemon")
    q = sub.add_parser("publish", help="publish SampleMsg JSON lines")
    q.add_argument("--connect", action="append", default=[])
    q.add_argument("--samples", required=True)
    q.add_argument("--interval-s", type=float, default=0.002)
    q.add_argument("--timeout-s", type=float, default=10.0)
    a = p.parse_args()
    if not a.connect:
        a.connect = ["tcp/127.0.0.1:7448"]
    sys.exit(watch(a) if a.cmd == "watch" else publish(a))


if __name__ == "__main__":
    main()
