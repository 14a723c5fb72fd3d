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
