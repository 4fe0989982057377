"""The command-line arguments of `conga certs` and `conga deploy` (kept apart from the modules so
that parsing any `conga` command imports no cryptography)."""

from __future__ import annotations

import argparse
from pathlib import Path

from conga.keys import DEFAULT_FLEET


def certs_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("dir", type=Path, help="where ca.pem, ca.key and <role>.pem/.key go")
    p.add_argument("--site", type=Path, required=True, help="the site file ([deploy], [[hosts]])")
    p.add_argument("--force", action="store_true", help="replace an existing CA")
    p.add_argument(
        "--reuse-ca",
        action="store_true",
        help="keep the existing CA, reissue the role certificates",
    )


def deploy_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("site", type=Path, help="the site file ([deploy], [[hosts]])")
    p.add_argument("--out", type=Path, required=True, help="where the deployment's files go")
    p.add_argument(
        "--certs", type=Path, required=True, help="the certificates' directory (`conga certs`)"
    )
    p.add_argument("--fleet", default=DEFAULT_FLEET, help="fleet id (key prefix)")
