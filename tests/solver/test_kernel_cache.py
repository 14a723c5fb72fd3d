"""numba's cache is kept per version of solver/'s sources (solver/kernel_cache.py): a
kernel whose callee changed in another file is compiled again, not loaded stale."""

import os
import subprocess
import sys

from metaball_mocap.solver import kernel_cache


def test_the_key_follows_every_module_of_the_folder(tmp_path):
    for name, text in (("a.py", "x = 1\n"), ("b.py", "y = 2\n"), ("notes.txt", "")):
        (tmp_path / name).write_text(text)
    key = kernel_cache.source_key(str(tmp_path))
    assert len(key) == kernel_cache.KEY_LENGTH and key == kernel_cache.source_key(str(tmp_path))
    (tmp_path / "notes.txt").write_text("not a module")
    assert kernel_cache.source_key(str(tmp_path)) == key
    (tmp_path / "b.py").write_text("y = 3\n")  # a callee's file, not the caller's
    assert kernel_cache.source_key(str(tmp_path)) != key


def test_kernels_are_cached_in_the_sources_folder_and_other_versions_pruned(tmp_path):
    """In a fresh process with NUMBA_CACHE_DIR=base, solver's kernels land in base/<key>
    (also when the variable already names that folder); prune keeps only that one."""
    key = kernel_cache.source_key()
    stale = tmp_path / ("0" * kernel_cache.KEY_LENGTH)
    stale.mkdir()
    mine = tmp_path / "user"
    mine.mkdir()
    code = ("import os, numpy as np; from metaball_mocap.solver import body, field; "
            "from metaball_mocap.solver.state import StateLayout; m = body.default_body('tracking'); "
            "field.field(m, StateLayout(m).default_state(), np.zeros((2, 3))); "
            "print(os.environ['NUMBA_CACHE_DIR'])")
    for base in (tmp_path, tmp_path / key):
        env = dict(os.environ, NUMBA_CACHE_DIR=str(base))
        out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True,
                             check=True)
        assert out.stdout.strip().splitlines()[-1] == str(tmp_path / key)
    cached = [f for _, _, files in os.walk(tmp_path / key) for f in files]
    assert any(f.endswith(".nbi") for f in cached) and not list((tmp_path / key / key).glob("*"))
    kernel_cache.prune(str(tmp_path))
    assert not stale.exists() and mine.exists() and (tmp_path / key).exists()
