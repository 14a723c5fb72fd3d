"""Where numba keeps the compiled kernels: a folder per version of solver/'s sources.

numba checks a cached function against its own source file only, not against the kernels
it calls and compiles in: after an update that changed field.py but not residuals.py,
residuals.points_pass would keep running the old segmentation from the cache.  So the
kernels are cached in a subfolder of NUMBA_CACHE_DIR named by a hash of every module here
(`configure`, run by solver/__init__.py before any kernel is defined), and the extension
removes the folders of other versions from its own cache (`prune`).  Without
NUMBA_CACHE_DIR numba caches beside the sources, as it does by default.
"""

import hashlib
import os
import shutil
import sys

KEY_LENGTH = 16


def source_key(folder=None):
    """Hash of the contents of every module of `folder` (default solver/, where all the
    kernels live)."""
    here = folder or os.path.dirname(os.path.abspath(__file__))
    digest = hashlib.sha1()
    for name in sorted(os.listdir(here)):
        if name.endswith(".py"):
            digest.update(name.encode())
            with open(os.path.join(here, name), "rb") as f:
                digest.update(f.read())
    return digest.hexdigest()[:KEY_LENGTH]


def configure():
    """Point numba's cache at NUMBA_CACHE_DIR/<source_key> (idempotent; subprocesses inherit
    the keyed folder)."""
    base = os.environ.get("NUMBA_CACHE_DIR")
    if not base:
        return None
    key = source_key()
    path = base if os.path.basename(os.path.normpath(base)) == key else os.path.join(base, key)
    os.environ["NUMBA_CACHE_DIR"] = path
    if "numba" in sys.modules:  # read at import: numba's own copy, before any kernel is defined
        sys.modules["numba"].config.CACHE_DIR = path
    return path


def prune(base):
    """Remove the kernel folders of other source versions from `base` (the extension's own
    cache folder, where only one version is installed)."""
    key = source_key()
    if not os.path.isdir(base):
        return
    for name in os.listdir(base):
        path = os.path.join(base, name)
        is_key = len(name) == KEY_LENGTH and all(c in "0123456789abcdef" for c in name)
        if is_key and name != key and os.path.isdir(path):
            shutil.rmtree(path, ignore_errors=True)
