"""``labd serve``, ``labd token new`` and ``labd install-service``: running labd as a daemon."""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from importlib import resources
from pathlib import Path
from typing import Any

from labd.cli_common import add_config_args, config_from_args
from labd.core.errors import ConfigError

#: the systemd unit, shipped as package data (``labd/packaging/labd.service``)
UNIT_FILE = Path(str(resources.files("labd") / "packaging" / "labd.service"))


def register(sub: Any) -> None:
    serve = sub.add_parser("serve", help="run the lab daemon: REST API + the rig's control loop")
    add_config_args(serve)
    serve.add_argument("--host", help="address to bind (default: api.host, 127.0.0.1)")
    serve.add_argument("--port", type=int, help="TCP port (default: api.port, 8400)")
    serve.add_argument(
        "--foxglove",
        type=int,
        metavar="PORT",
        help="also stream live ticks to Foxglove on PORT (default: api.foxglove_port, 0 = off)",
    )
    serve.set_defaults(func=_serve)

    token = sub.add_parser("token", help="manage the API's bearer token")
    token_sub = token.add_subparsers(dest="token_command", metavar="ACTION", required=True)
    new = token_sub.add_parser("new", help="write a fresh token to api.token_file (mode 0600)")
    add_config_args(new)
    new.add_argument("--file", help="where to write it (default: api.token_file)")
    new.add_argument("--force", action="store_true", help="replace an existing token")
    new.add_argument("--print", action="store_true", dest="print_token", help="also print the token")
    new.set_defaults(func=_token_new)

    inst = sub.add_parser("install-service", help="install the systemd unit (packaging/labd.service)")
    inst.add_argument(
        "--unit-dir", default="/etc/systemd/system", help="where to put labd.service (default: %(default)s)"
    )
    inst.add_argument("--dry-run", action="store_true", help="print the unit instead of writing it")
    inst.set_defaults(func=_install_service)


def _serve(args: argparse.Namespace) -> int:
    from labd.service import serve

    config = config_from_args(args)
    if args.port is not None and not 1 <= args.port <= 65535:
        raise ConfigError(f"--port: {args.port} is not within 1..65535")
    if args.foxglove is not None and not 1 <= args.foxglove <= 65535:
        raise ConfigError(f"--foxglove: {args.foxglove} is not within 1..65535")
    return serve(config, host=args.host, port=args.port, foxglove_port=args.foxglove)


def _token_new(args: argparse.Namespace) -> int:
    from labd.api.auth import new_token, read_token

    config = config_from_args(args)
    path = new_token(args.file or config.api.token_file, force=args.force)
    print(f"wrote a new token to {path} (mode 600)")
    if args.print_token:
        print(read_token(path))
    return 0


def unit_text(executable: str | None = None) -> str:
    """The shipped unit with ExecStart pointing at this installation's ``labd``."""
    text = UNIT_FILE.read_text(encoding="utf-8")
    exe = executable or shutil.which("labd") or str(Path(sys.executable).with_name("labd"))
    return text.replace("/usr/local/bin/labd", exe)


def _install_service(args: argparse.Namespace) -> int:
    text = unit_text()
    if args.dry_run:
        print(text, end="")
        return 0
    target = Path(args.unit_dir) / "labd.service"
    try:
        target.write_text(text, encoding="utf-8")
    except PermissionError as err:
        raise ConfigError(f"cannot write {target}: {err.strerror} (run with sudo, or use --dry-run)") from err
    os.chmod(target, 0o644)
    print(f"installed {target}. Next steps:")
    print("  sudo useradd --system --home /var/lib/labd --shell /usr/sbin/nologin labd")
    print("  sudo install -d -o labd -g labd -m 700 /var/lib/labd")
    print("  sudo -u labd labd token new --file /var/lib/labd/token")
    print("  sudo systemctl daemon-reload && sudo systemctl enable --now labd")
    return 0
