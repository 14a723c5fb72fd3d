"""The headless entry point: ./mocap and the same commands inside Blender."""

import subprocess
from pathlib import Path

from metaball_mocap import cli

ROOT = Path(__file__).resolve().parent.parent


def test_mocap_help_lists_subcommands():
    done = subprocess.run([str(ROOT / "mocap"), "--help"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    for name in ("calibrate", "points", "track", "bench", "demo", "package", "test"):
        assert name in done.stdout


def test_blender_command_set_excludes_developer_tools(capsys):
    assert cli.blender_command(["--help"]) == 0
    out = capsys.readouterr().out
    assert "blender --command mocap" in out
    assert "track" in out and "calibrate" in out
    assert " package " not in out and " test " not in out


def test_usage_error_is_an_exit_code_not_an_exception():
    assert cli.blender_command(["no-such-command"]) == 2


def test_the_bpy42_tier_runs_again_only_after_a_crash(tmp_path, capsys):
    """tools/devtest: a tier killed by a signal (Blender's own segfault) runs once more, a
    crash that repeats and a failing test fail, and a failure is not run twice."""
    import os
    import sys

    from metaball_mocap.tools import devtest

    runs = tmp_path / "runs"

    def tier(script):  # counts its runs in `runs`, then does `script`
        return [sys.executable, "-c", f"open({str(runs)!r}, 'a').write('.')\n{script}"]

    segfault = "import ctypes; ctypes.string_at(0)"
    once = f"import os\nif os.path.getsize({str(runs)!r}) == 1: {segfault}"
    for script, rc, n in ((once, 0, 2), (segfault, -11, 2), ("raise SystemExit(1)", 1, 1), ("pass", 0, 1)):
        runs.write_text("")
        assert devtest.run_tier_once_more_if_it_crashes(tier(script), dict(os.environ)) == rc, script
        assert runs.read_text() == "." * n, script
    assert "died from signal 11" in capsys.readouterr().err
