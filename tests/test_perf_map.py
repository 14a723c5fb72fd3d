"""tools/perf_map.py: perf's map of the JIT code names a kernel compiled in this process."""

import types

import numpy as np
from numba import njit

from metaball_mocap.tools import perf_map


def test_perf_map_names_a_compiled_kernel(tmp_path):
    @njit(cache=False)
    def scaled_sum(x):
        return 2.0 * x.sum()

    assert scaled_sum(np.ones(3)) == 6.0
    module = types.ModuleType("kernels")
    module.scaled_sum = scaled_sum
    path, n = perf_map.write(str(tmp_path / "perf-1.map"), [module])
    entry = scaled_sum.overloads[scaled_sum.signatures[0]]
    address = entry.library.get_pointer_to_function(entry.fndesc.mangled_name)
    rows = [line.split(" ", 2) for line in open(path, encoding="utf-8").read().splitlines()]
    assert n == len(rows) >= 1
    starts = {int(start, 16): (int(size, 16), name) for start, size, name in rows}
    assert address in starts
    size, name = starts[address]
    assert name == entry.fndesc.mangled_name and "scaled_sum" in name and size > 0
