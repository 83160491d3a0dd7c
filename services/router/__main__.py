from __future__ import annotations

import argparse

from services.common import config_from_args, endpoints, run
from services.router.service import RouterConfig, main


def parse_args(argv: list[str] | None = None) -> RouterConfig:
    ap = argparse.ArgumentParser(prog="python -m services.router", description=__doc__)
    ap.add_argument("--listen", default="tcp/127.0.0.1:7447", help="comma-separated Zenoh endpoints")
    ap.add_argument("--robot", default="r0")
    ap.add_argument("--prefix", default="splatpilot")
    ap.add_argument("--zenoh-config", default=None, help="json5 router config (e.g. deploy/zenoh-router.json5)")
    ap.add_argument("--auth-dir", default=None,
                    help="credentials + ACL dir (shared.wire.acl.write_auth_dir): require usrpwd, enforce acl.json")
    a = ap.parse_args(argv)
    return config_from_args(RouterConfig, a, listen=endpoints(a.listen))


if __name__ == "__main__":
    run(main, parse_args)
