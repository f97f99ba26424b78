#!/usr/bin/env python3
"""A Python client of the emloc streaming service, with the official zenoh
package (`pip install eclipse-zenoh==1.10.2`).

    emloc_client.py watch   --connect tcp/127.0.0.1:7448 [--scenario paper] [--count N] [--timeout-s T]
    emloc_client.py publish --connect tcp/127.0.0.1:7448 --samples FILE.jsonl

`watch` prints every estimate as one JSON object per line, decoding bincode
payloads by the rules of docs/WIRE.md (JSON payloads are parsed as they are).
`publish` reads SampleMsg objects (JSON, one per line) and puts each on its
receiver's sample key with encoding application/json, as a receiver written
in another language would.
"""
import argparse
import json
import struct
import sys
import threading
import time

import zenoh

BINCODE = "application/octet-stream;emloc-v1-bincode"
STATUS = ["ok", "degraded", "lost", "collapsed", "degenerate", "no_data"]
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


def decode_estimate(b):
    r = Reader(b)
    e = {"version": r.take("H")}
    if e["version"] != 1:
        raise ValueError(f"wire version {e['version']}, this client reads 1")
    e["scenario"] = r.string()
    e["seq"], e["t_s"] = r.take("Q"), r.take("d")
    e["mean_m"] = list(r.take("3d"))
    c = r.take("9d")
    e["cov_m2"] = [list(c[0:3]), list(c[3:6]), list(c[6:9])]
    e["ess"], e["particles"], e["samples_tick"], e["samples_total"] = r.take("d"), r.take("Q"), r.take("I"), r.take("Q")
    e["receivers"] = [r.string() for _ in range(r.take("Q"))]
    e["status"] = STATUS[r.take("I")]
    e["resampled"] = r.take("B") == 1
    e["log_evidence"] = r.option(lambda: r.take("d"))
    e["velocity_mps"] = r.option(lambda: list(r.take("3d")))
    e["velocity_cov_m2ps2"] = r.option(lambda: list(r.take("9d")))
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

    session = open_session(args.connect)
    sub = session.declare_subscriber(f"emloc/v1/{args.scenario}/estimate", on_sample)
    print("ready", file=sys.stderr, flush=True)
    done.wait(args.timeout_s)
    sub.undeclare()
    session.close()
    return 0 if (not args.count or count[0] >= args.count) else 1


def publish(args):
    session = open_session(args.connect)
    pubs = {}
    with open(args.samples) as f:
        samples = [json.loads(line) for line in f if line.strip()]
    for m in samples:
        key = f"emloc/v1/{m['scenario']}/rx/{m['receiver']}/sample"
        if key not in pubs:
            pubs[key] = session.declare_publisher(
                key, encoding=zenoh.Encoding.APPLICATION_JSON, congestion_control=zenoh.CongestionControl.BLOCK
            )
    # wait until the daemon's subscriber matches, or the first samples are lost
    deadline = time.time() + args.timeout_s
    while time.time() < deadline and not all(p.matching_status.matching for p in pubs.values()):
        time.sleep(0.05)
    for m in samples:
        key = f"emloc/v1/{m['scenario']}/rx/{m['receiver']}/sample"
        pubs[key].put(json.dumps(m))
        time.sleep(args.interval_s)
    time.sleep(0.5)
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
