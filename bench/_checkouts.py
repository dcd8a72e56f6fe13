"""For benches that measure another checkout beside this one (``--against ROOT``): their
common arguments, a child process on a checkout's packages, and a checkout's label."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any


def side_by_side_parser(doc: str, default_map: Path) -> argparse.ArgumentParser:
    """A bench's parser with the side-by-side arguments: ``--against ROOT``, ``--map``
    (default ``default_map``) and ``--out FILE``; the bench adds its own."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("--against", type=Path, help="another checkout, measured beside this one")
    ap.add_argument("--map", type=Path, default=default_map)
    ap.add_argument("--out", type=Path, help="append the table to this markdown file")
    return ap


def map_missing(path: Path) -> bool:
    """True (and says so on stderr) when the bench's map is not there."""
    if path.exists():
        return False
    print(f"{path} not found (the Moving AI maps of ../shared)", file=sys.stderr)
    return True


def run_child(root: Path, code: str, *args: str, timeout: float | None = None) -> Any:
    """``python -c code args`` with ``root``'s packages first on ``PYTHONPATH`` (in
    ``root``); the JSON of its last line of output."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(str(root / d) for d in ("service", "schemas", "client"))
    out = subprocess.run([sys.executable, "-c", code, *args], env=env, cwd=root, capture_output=True, text=True,
                         check=True, timeout=timeout)
    return json.loads(out.stdout.strip().splitlines()[-1])


def git_head(root: Path) -> str:
    """``root``'s commit, ``+ changes`` when its tracked files differ from it; ``?``
    outside git."""
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + (" + changes" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "?"
