#!/usr/bin/env python3
"""An independent client of the laser daemon's authentication, in the Python standard
library only (socket, json, hmac, hashlib): what a lab's own script does.

    python3 scripts/laser_auth_check.py HOST PORT KEY_HEX

The MAC is HMAC-SHA256(key, "rats-laserd/2\\n" + nonce + "\\n" + request), the request
as compact JSON with sorted keys and without "auth"; the nonce is the last reply's.
Prints one JSON object: the daemon's reply to each step.
"""
import hashlib
import hmac
import json
import socket
import sys


def main():
    host, port, key = sys.argv[1], int(sys.argv[2]), bytes.fromhex(sys.argv[3].strip())
    s = socket.create_connection((host, port), timeout=2)

    def ask(raw: bytes):
        s.sendall(raw)
        return json.loads(s.recv(1024))

    def signed(req: dict, nonce: str) -> bytes:
        body = json.dumps(req, sort_keys=True, separators=(",", ":"))
        tag = hmac.new(key, f"rats-laserd/2\n{nonce}\n{body}".encode(), hashlib.sha256).hexdigest()
        return json.dumps(dict(req, auth=tag)).encode()

    out = {}
    st = ask(b'{"action":"status"}')
    out["status"] = st
    # The reference client's framing, no proof: refused.
    r = ask(json.dumps({"action": "start", "duty_cycle": 0}).encode())
    out["plain_start"] = r
    r = ask(signed({"action": "start", "duty_cycle": 0}, r["nonce"]))
    out["signed_start"] = r
    pwm = signed({"action": "set_pwm", "duty_cycle": 50, "frequency": 100, "max_on_s": 0.05}, r["nonce"])
    r = ask(pwm)
    out["signed_set_pwm"] = r
    out["replayed_set_pwm"] = ask(pwm)
    out["stop"] = ask(b'{"action":"stop"}')
    print(json.dumps(out))


if __name__ == "__main__":
    main()
