"""A zenoh router from a zenoh config file, for sites without ``zenohd``.

PyPI's zenoh has no ``zenohd``; this runs the same router from the Python package::

    python deploy/zenoh/zenoh_router.py deploy/zenoh/router_acl.json5 --cfg 'connect/endpoints:[]'

Each ``--cfg KEY:VALUE`` sets one key of the file (a '/'-separated zenoh config path and a
JSON5 value), as ``zenohd --cfg`` does. The router prints one line once it listens and runs
until SIGINT or SIGTERM. A bad file, key or value is a one-line error (exit status 2).
"""

import argparse
import json
import re
import signal
import sys
import threading

import zenoh


def _cfg(text: str) -> tuple[str, str]:
    key, sep, value = text.partition(":")
    if not sep or not key or not value:
        raise argparse.ArgumentTypeError(f"expected KEY:VALUE (a JSON5 value), got {text!r}")
    return key, value


def main(argv: list[str] | None = None) -> int:
    """Run the router of ``CONFIG`` (with its ``--cfg`` changes) until a signal."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("config", help="a zenoh config file (.json5, .json or .yaml)")
    p.add_argument("--cfg", action="append", default=[], type=_cfg, metavar="KEY:VALUE")
    args = p.parse_args(argv)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        conf = zenoh.Config.from_file(args.config)
        for key, value in args.cfg:
            try:
                conf.insert_json5(key, value)
            except zenoh.ZError as exc:
                raise ValueError(f"--cfg {key}:{value}: {exc}") from None
        mode = conf.get_json("mode").strip('"')
        if mode != "router":
            raise ValueError(f'mode: expected "router", got {mode!r}')
        session = zenoh.open(conf)
    except (zenoh.ZError, ValueError) as exc:
        said = re.sub(r" at \S+\.rs:\d+\.?", "", str(exc).splitlines()[0])  # no Rust source
        print(f"zenoh_router: {args.config}: {said}", file=sys.stderr)
        return 2
    with session:
        where = ", ".join(json.loads(conf.get_json("listen/endpoints")))
        acl = "on" if json.loads(conf.get_json("access_control"))["enabled"] else "off"
        print(f"zenoh router listening on {where} (access control {acl})", flush=True)
        stop.wait()
    return 0


if __name__ == "__main__":
    sys.exit(main())
