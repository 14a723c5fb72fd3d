"""The extension as users get it: manifest, built zip, install + enable in a fresh Blender."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from metaball_mocap.tools import package

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.blender


def run_blender_ext(*args):
    done = subprocess.run([sys.executable, str(package.blender_ext_path()), *args],
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout


def test_manifest_validates_on_the_repo():
    out = run_blender_ext("validate", str(ROOT))
    assert "Success" in out


def test_manifest_wheels_cover_every_platform_without_numpy():
    manifest = package.manifest()
    by_platform = {p: set() for p in manifest["platforms"]}
    for wheel in manifest["wheels"]:
        name = Path(wheel).name
        assert not name.startswith("numpy"), "Blender ships numpy; never bundle it"
        for platform in package.wheel_platforms(name):
            by_platform[platform].add(name.split("-")[0])
    for platform, names in by_platform.items():
        assert names == {"numba", "llvmlite", "scipy", "opencv_python_headless", "PyMCubes"}, platform
    # The same pins as the development/test environment.
    pins = dict(line.split("==") for line in (ROOT / "requirements.txt").read_text().split()
                if "==" in line)
    for wheel in manifest["wheels"]:
        name, version = Path(wheel).name.split("-")[:2]
        assert pins[name.replace("_", "-")] == version


@pytest.fixture(scope="module")
def linux_zip(tmp_path_factory):
    zips = package.build(tmp_path_factory.mktemp("dist"), ["linux-x64"])
    return zips["linux-x64"]


def test_built_zip_validates_and_excludes_development_files(linux_zip):
    import zipfile

    assert "Success" in run_blender_ext("validate", str(linux_zip))
    names = zipfile.ZipFile(linux_zip).namelist()
    assert "blender_manifest.toml" in names and "__init__.py" in names
    assert any(n.startswith("solver/") for n in names)
    for excluded in ("tests/", "bench/", "tools/", ".venv/", ".git/", ".ci/", "mocap"):
        assert not any(n == excluded or n.startswith(excluded) for n in names), excluded
    wheels = sorted(n for n in names if n.endswith(".whl"))
    assert len(wheels) == 5 and all("x86_64" in w for w in wheels)


def test_zip_installs_enables_and_disables_twice_leaving_nothing(linux_zip, tmp_path):
    env = {k: v for k, v in os.environ.items() if not k.startswith("NUMBA_CACHE_DIR")}
    env["BLENDER_USER_RESOURCES"] = str(tmp_path / "blender_user")
    done = subprocess.run([sys.executable, str(Path(__file__).with_name("extension_install_check.py")),
                           str(linux_zip)], capture_output=True, text=True, env=env, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    report = json.loads(done.stdout.split("REPORT", 1)[1])
    assert report["user_resources"].startswith(str(tmp_path))
    assert report["install"] == ["FINISHED"]
    for cycle in report["cycles"]:
        on, off = cycle["enabled"], cycle["disabled"]
        assert on["is_enabled"] and on["scene_property"]
        assert {"MOCAP_OT_check_dependencies", "MOCAP_PT_main"} <= set(on["classes"])
        # every class of every module's `classes` tuple: operators, panels, property groups
        assert len(on["registered"]) == on["known_classes"] > 0
        assert "MOCAP_PG_settings" in on["registered"]
        assert "check_dependencies" in on["operators"]
        assert on["check_dependencies"] == ["FINISHED"]
        assert on["numba_cache_dir"].startswith(str(tmp_path / "blender_user" / "extensions" / ".user"))
        assert not off["is_enabled"]
        assert off["registered"] == [] and off["classes"] == [] and off["handlers"] == []
        assert not off["scene_property"]
    bundled = " ".join(report["bundled_site_packages"])
    for name in ("numba", "llvmlite", "scipy", "cv2", "mcubes"):
        assert name in bundled
    assert "numpy" not in report["bundled_site_packages"]
    for module, path in report["imported_from"].items():
        assert path.startswith(str(tmp_path)), (module, path)


def test_register_unregister_in_process_leaves_nothing(blender):
    import metaball_mocap

    bpy = blender
    assert hasattr(bpy.types.Scene, "mocap")
    metaball_mocap.unregister()
    try:
        assert not [n for n in dir(bpy.types) if n.startswith("MOCAP_")]
        assert not hasattr(bpy.types.Scene, "mocap")
    finally:
        metaball_mocap.register()
