"""A Zenoh client process the two-site tests run inside a network namespace (``python -m tests.site_probe``).

The test process cannot hold Zenoh sessions in several namespaces (Zenoh's runtime threads are
per process), so each site gets a probe: it connects like a service would (client, user/password,
optional TLS file), then speaks JSON lines. Out (stdout): ``{"ev": "connected"}`` or
``{"ev": "refused", "error": ...}`` (exit 3), then ``{"ev": "sample", "k": key, "t": recv_ns,
"p": base64}`` for every sample on the ``--sub`` keys and ``{"ev": "reply", "id": n, ...}`` for
queries. In (stdin): ``{"op": "put", "k": key, "p": base64}``, ``{"op": "get", "id": n, "k": key,
"p": base64, "timeout": s}``, ``{"op": "quit"}``. Receive times are ``time.time_ns()`` taken in
the Zenoh callback: every namespace shares the host's clock, so they compare across sites.
"""
from __future__ import annotations

import argparse
import base64
import json
import sys
import threading
import time

import zenoh

from t2h.services.runtime.config import ZenohConfig
from t2h.services.runtime.service import zenoh_config

_out_lock = threading.Lock()


def emit(obj: dict) -> None:
    line = json.dumps(obj, separators=(",", ":"))
    with _out_lock:
        sys.stdout.write(line + "\n")
        sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="site_probe")
    p.add_argument("--connect", required=True)
    p.add_argument("--user")
    p.add_argument("--password-file")
    p.add_argument("--config-file")
    p.add_argument("--timeout-s", type=float, default=0.0, help="fail after this long without a router; 0 = wait")
    p.add_argument("--sub", action="append", default=[], help="key expression to subscribe to (repeatable)")
    args = p.parse_args(argv)
    opts = {}
    if args.timeout_s:
        opts = {"connect/timeout_ms": str(int(args.timeout_s * 1000)), "connect/exit_on_failure": "true"}
    zc = ZenohConfig(connect=[args.connect], user=args.user, password_file=args.password_file,
                     config_file=args.config_file, options=opts)
    try:
        session = zenoh.open(zenoh_config(zc))
    except Exception as exc:  # zenoh's ZError: no router would have us
        emit({"ev": "refused", "error": str(exc)[:300]})
        return 3
    subs = []

    def on_sample(sample: zenoh.Sample) -> None:
        emit({"ev": "sample", "k": str(sample.key_expr), "t": time.time_ns(),
              "p": base64.b64encode(sample.payload.to_bytes()).decode()})

    for key in args.sub:
        subs.append(session.declare_subscriber(key, on_sample))
    emit({"ev": "connected", "zid": str(session.zid())})

    def ask(req: dict) -> None:
        out = {"ev": "reply", "id": req.get("id"), "k": req["k"], "ok": [], "err": []}
        try:
            for r in session.get(req["k"], payload=base64.b64decode(req.get("p", "")),
                                 timeout=float(req.get("timeout", 1.0))):
                if r.ok is not None:
                    out["ok"].append(base64.b64encode(r.ok.payload.to_bytes()).decode())
                else:
                    out["err"].append(r.err.payload.to_string()[:200])
        except Exception as exc:
            out["err"].append(str(exc)[:200])
        emit(out)

    try:
        for line in sys.stdin:
            req = json.loads(line)
            if req["op"] == "put":
                session.put(req["k"], base64.b64decode(req["p"]))
            elif req["op"] == "get":
                threading.Thread(target=ask, args=(req,), daemon=True).start()
            elif req["op"] == "quit":
                break
    finally:
        for s in subs:
            s.undeclare()
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
