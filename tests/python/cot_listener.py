"""Receive Cursor-on-Target events over UDP and print each one, as the
`takproto` package (PyPI) parses it, as a JSON line on stdout.

    python3 cot_listener.py COUNT TIMEOUT_S

Prints `ready PORT` once bound to 127.0.0.1 (an ephemeral port), then one
JSON object per datagram; exits 0 after COUNT events, 3 when no datagram
came for TIMEOUT_S. Each event is parsed twice: from the XML as received
(`takproto.parse_proto`) and from the TAK protocol buffer that
`takproto.xml2proto` makes of it (mesh format), and both must agree.
"""

import json
import socket
import sys
import xml.etree.ElementTree as ET

import takproto


def main():
    count, timeout = int(sys.argv[1]), float(sys.argv[2])
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(timeout)
    print("ready", sock.getsockname()[1], flush=True)
    for _ in range(count):
        try:
            data = sock.recv(65536)
        except socket.timeout:
            print("timeout", flush=True)
            sys.exit(3)
        msg = takproto.parse_proto(bytearray(data))
        if msg is None:
            print(json.dumps({"error": "takproto did not parse it", "head": data[:60].decode(errors="replace")}), flush=True)
            continue
        ev = msg.cotEvent
        again = takproto.parse_proto(takproto.xml2proto(data)).cotEvent
        detail = ET.fromstring("<detail>" + ev.detail.xmlDetail + "</detail>")
        ellipse = detail.find("shape/ellipse")
        emloc = detail.find("__emloc")
        print(
            json.dumps(
                {
                    "uid": ev.uid,
                    "type": ev.type,
                    "how": ev.how,
                    "lat": ev.lat,
                    "lon": ev.lon,
                    "hae": ev.hae,
                    "ce": ev.ce,
                    "le": ev.le,
                    "send_ms": ev.sendTime,
                    "start_ms": ev.startTime,
                    "stale_ms": ev.staleTime,
                    "callsign": ev.detail.contact.callsign,
                    "ellipse": None if ellipse is None else dict(ellipse.attrib),
                    "emloc": None if emloc is None else dict(emloc.attrib),
                    "proto_agrees": again == ev,
                }
            ),
            flush=True,
        )


if __name__ == "__main__":
    main()
