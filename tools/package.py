"""`./mocap package`: download the bundled wheels and build the per-platform extension zips.

The wheels listed in `blender_manifest.toml` are downloaded with pip into `./wheels`
(ignored by git, reused when present), then Blender's own `blender_ext.py build
--split-platforms` (shipped inside the bpy wheel) builds one zip per platform from a staged
copy of the package, and `blender_ext.py validate` checks each zip.
"""

import importlib.util
import re
import shutil
import subprocess
import sys
import tempfile
import tomllib
from pathlib import Path

from ..errors import InputError

ROOT = Path(__file__).resolve().parent.parent
WHEELS = ROOT / "wheels"
STAGE_IGNORE = shutil.ignore_patterns(".git", ".venv", ".venv-bpy42", ".cache", "dist", "out", "wheels",
                                      "__pycache__", "*.pyc", ".pytest_cache", ".ruff_cache")


def blender_ext_path():
    """`blender_ext.py` inside the installed bpy wheel (found without importing bpy)."""
    for entry in sys.path:
        found = sorted(Path(entry).glob("bpy/*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            return found[-1]
    raise InputError("blender_ext.py not found: is the bpy wheel installed in this Python?")


def _blender_ext_module():
    spec = importlib.util.spec_from_file_location("blender_ext", blender_ext_path())
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def wheel_platforms(filename):
    """Blender platforms (e.g. ['linux-x64']) a wheel file name is built for."""
    ext = _blender_ext_module()
    platform_tags = filename[:-len(".whl")].split("-")[-1].split(".")
    result = []
    for tag in platform_tags:
        for p in ext.blender_platforms_from_wheel_platform(tag):
            if p not in result:
                result.append(p)
    return result


def manifest():
    return tomllib.loads((ROOT / "blender_manifest.toml").read_text())


def download_wheels(filenames):
    """Make sure every wheel in `filenames` is in ./wheels (pip download, no deps)."""
    WHEELS.mkdir(exist_ok=True)
    for filename in filenames:
        if (WHEELS / filename).is_file():
            continue
        name, version, *_rest, python_tag, abi_tag, platform_tag = filename[:-4].split("-")
        cmd = [sys.executable, "-m", "pip", "download", "--quiet", "--disable-pip-version-check",
               "--no-deps", "--only-binary=:all:", "--python-version", "3.11",
               "--implementation", "cp", "--abi", abi_tag, "-d", str(WHEELS)]
        for tag in platform_tag.split("."):
            cmd += ["--platform", tag]
        cmd.append(f"{name.replace('_', '-')}=={version}")
        print(f"package: downloading {filename}", file=sys.stderr)
        subprocess.run(cmd, check=True)
        if not (WHEELS / filename).is_file():
            raise InputError(f"pip did not produce {filename}; check the pins in blender_manifest.toml",
                             path=str(WHEELS / filename))


def _filtered_manifest_text(platforms, keep_wheels):
    text = (ROOT / "blender_manifest.toml").read_text()
    lines = []
    for line in text.splitlines():
        match = re.search(r'"\./wheels/([^"]+\.whl)"', line)
        if match and match.group(1) not in keep_wheels:
            continue
        if line.startswith("platforms = "):
            line = "platforms = [" + ", ".join(f'"{p}"' for p in platforms) + "]"
        lines.append(line)
    return "\n".join(lines) + "\n"


def _run_blender_ext(ext, *args):
    done = subprocess.run([sys.executable, str(ext), *args], capture_output=True, text=True)
    if done.returncode != 0:
        raise InputError(f"blender_ext.py {args[0]} failed:\n{done.stdout}{done.stderr}")
    return done.stdout


def build(out_dir, platforms=None):
    """Build one zip per platform into `out_dir`; returns {platform: zip path}."""
    data = manifest()
    all_platforms = data["platforms"]
    platforms = list(platforms or all_platforms)
    unknown = [p for p in platforms if p not in all_platforms]
    if unknown:
        raise InputError(f"unknown platform(s) {unknown}; the manifest lists {all_platforms}")
    wheels = [Path(w).name for w in data["wheels"]
              if set(wheel_platforms(Path(w).name)) & set(platforms)]
    download_wheels(wheels)
    out_dir = Path(out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    ext = blender_ext_path()
    with tempfile.TemporaryDirectory() as tmp:
        stage = Path(tmp) / data["id"]
        shutil.copytree(ROOT, stage, ignore=STAGE_IGNORE, symlinks=False)
        (stage / "wheels").mkdir()
        for w in wheels:
            shutil.copy2(WHEELS / w, stage / "wheels" / w)
        (stage / "blender_manifest.toml").write_text(_filtered_manifest_text(platforms, set(wheels)))
        _run_blender_ext(ext, "build", "--source-dir", str(stage), "--output-dir", str(out_dir),
                         "--split-platforms")
    zips = {}
    for p in platforms:
        path = out_dir / f"{data['id']}-{data['version']}-{p.replace('-', '_')}.zip"
        if not path.is_file():
            raise InputError(f"blender_ext build did not write {path}", path=str(path))
        _run_blender_ext(ext, "validate", str(path))
        zips[p] = path
    return zips


def package_main(args):
    platforms = [p for p in args.platforms.split(",") if p] or None
    for platform, path in build(args.out, platforms).items():
        print(f"{platform}: {path} ({path.stat().st_size / 1e6:.1f} MB)")
    return 0
