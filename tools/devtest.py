"""`./mocap test`: ruff check, then the whole pytest suite, on the .venv."""

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_main(args):
    ruff = subprocess.run([sys.executable, "-m", "ruff", "check", str(ROOT)], cwd=ROOT)
    if ruff.returncode != 0:
        print("mocap test: ruff check failed", file=sys.stderr)
        return ruff.returncode
    extra = [a for a in (args.pytest_args or []) if a != "--"]
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".cache" / "numba"))
    return subprocess.run([sys.executable, "-m", "pytest", "-q", *extra],
                          cwd=ROOT, env=env).returncode
