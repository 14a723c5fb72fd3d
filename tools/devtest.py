"""`./mocap test`: ruff check, the whole pytest suite on bpy 5.0.1 (.venv), then the
Blender tier (tests/blender) again on bpy 4.2 LTS (.venv-bpy42, made on first use from
requirements-bpy42.txt), whose animation API differs.  MOCAP_SKIP_BPY42=1 skips that tier;
extra arguments go to the first pytest run (and replace its default of one worker per core,
pytest-xdist, at most MAX_WORKERS).

The whole suite on two cores with an empty numba cache: 9 min 22 s in one process, 5 min 11 s
on two workers.  The 4.2 tier stays in one process: on two workers it took as long (2 min
45 s; each worker compiles the kernels again)."""

import hashlib
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
VENV42 = ROOT / ".venv-bpy42"
REQUIREMENTS42 = ROOT / "requirements-bpy42.txt"
MAX_WORKERS = 4  # pytest-xdist workers of the main run (each holds a Blender and compiles the kernels)


def _env(cache):
    env = dict(os.environ)
    env.setdefault("NUMBA_CACHE_DIR", str(ROOT / ".cache" / cache))
    return env


def ensure_bpy42():
    """The bpy 4.2 venv, (re)installed when requirements-bpy42.txt changed; returns its python."""
    python = VENV42 / "bin" / "python"
    stamp = VENV42 / ".requirements.sha256"
    want = hashlib.sha256(REQUIREMENTS42.read_bytes()).hexdigest()
    if not python.exists() or not stamp.exists() or stamp.read_text().strip() != want:
        print(f"mocap test: setting up {VENV42} (Blender 4.2 LTS as a Python module) ...", file=sys.stderr)
        subprocess.run([sys.executable, "-m", "venv", str(VENV42)], check=True)
        subprocess.run([str(python), "-m", "pip", "install", "--quiet", "--no-cache-dir",
                        "--disable-pip-version-check", "-r", str(REQUIREMENTS42)], check=True)
        stamp.write_text(want)
    # the repo root is importable as `metaball_mocap`, as in .venv (./mocap links it)
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                          capture_output=True, text=True, check=True).stdout.strip()
    Path(site, "metaball_mocap_root.pth").write_text(str(ROOT / ".venv" / "pkgroot") + "\n")
    return python


def test_main(args):
    ruff = subprocess.run([sys.executable, "-m", "ruff", "check", str(ROOT)], cwd=ROOT)
    if ruff.returncode != 0:
        print("mocap test: ruff check failed", file=sys.stderr)
        return ruff.returncode
    extra = [a for a in (args.pytest_args or []) if a != "--"]
    workers = ["-n", str(max(1, min(MAX_WORKERS, os.cpu_count() or 1)))] if not extra else []
    main = subprocess.run([sys.executable, "-m", "pytest", "-q", *workers, *extra], cwd=ROOT,
                          env=_env("numba"))
    if main.returncode != 0 or os.environ.get("MOCAP_SKIP_BPY42") or extra:
        return main.returncode
    print("mocap test: the Blender tier on Blender 4.2 LTS (bpy 4.2)", file=sys.stderr)
    python = ensure_bpy42()
    # bpy 4.2 can crash while the interpreter shuts down, after every test has passed: leave
    # with os._exit once pytest has reported
    runner = ("import os, sys, pytest; rc = int(pytest.main(['-q', 'tests/blender'])); "
              "sys.stdout.flush(); sys.stderr.flush(); os._exit(rc)")
    return run_tier_once_more_if_it_crashes([str(python), "-c", runner], _env("numba-bpy42"))


def run_tier_once_more_if_it_crashes(command, env):
    """Run a pytest tier; if its process is killed by a signal inside Blender's C code (a test
    failure exits with 1..5), run it once more, so only a crash that repeats fails.  bpy 4.2
    segfaulted once on CI (stop 27) in the depsgraph update after `ed.undo` (test_addon_undo),
    never in 3 local runs of the tier and 45 of that module; pytest's faulthandler prints
    where it died."""
    rc = subprocess.run(command, cwd=ROOT, env=env).returncode
    if rc < 0:
        print(f"mocap test: the tier died from signal {-rc} (traceback above); running it once more",
              file=sys.stderr)
        rc = subprocess.run(command, cwd=ROOT, env=env).returncode
    return rc
