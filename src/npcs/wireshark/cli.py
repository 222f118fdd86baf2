"""``npcs wireshark``: where the dissector is, or install it for Wireshark."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Any

__all__ = ["register"]

PERSONAL_PLUGINS = Path("~/.local/lib/wireshark/plugins")
"""Wireshark's personal Lua plugins folder on Linux."""


def register(sub: Any) -> None:
    p = sub.add_parser("wireshark", help="the Wireshark dissector for npcs's packets")
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--path", action="store_true", help="print where the Lua dissector is")
    what.add_argument("--install", action="store_true", help=f"copy it into {PERSONAL_PLUGINS}/")
    p.set_defaults(func=cmd_wireshark)


def cmd_wireshark(args: argparse.Namespace) -> int:
    from ..clikit import ensure_out_dir
    from . import dissector_path

    src = dissector_path()
    if args.path:
        print(src)
        return 0
    folder = PERSONAL_PLUGINS.expanduser()
    ensure_out_dir(folder, option="--install")
    dst = folder / src.name
    shutil.copyfile(src, dst)
    print(f"installed {dst} (Wireshark and tshark load it at their next start)")
    return 0
