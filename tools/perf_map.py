"""A perf map of the solver's numba kernels, so that Linux `perf` names the JIT code.

`perf record` attributes a numba kernel's samples to "[JIT] tid N" with bare addresses.  perf
reads symbols for such code from /tmp/perf-<pid>.map ("START SIZE name" per line, hex).  This
writes that file for every function in the libraries of the solver's compiled kernels (the
kernels and the helpers compiled into them), each entry running to the next one's address.

Only kernels compiled in this process have their code's symbols: run with an empty numba cache
(NUMBA_CACHE_DIR=/tmp/empty; the first call compiles), warm the kernels, call `write()`, then
record the process:

    perf record -F 1999 -p PID -- sleep 5
    perf report --sort sym --stdio

(session 33: the tracker's cheap stages, README "Results").
"""

import importlib
import os
import pkgutil


def solver_modules():
    """The solver package's modules (imported)."""
    from .. import solver

    return [importlib.import_module(f"{solver.__name__}.{info.name}")
            for info in pkgutil.iter_modules(solver.__path__)]


def kernel_symbols(modules=None):
    """{address: mangled name} of every defined function in the libraries of the compiled
    numba kernels of `modules` (default: solver's; none for kernels loaded from the cache)."""
    from numba.core.registry import CPUDispatcher

    symbols = {}
    for module in solver_modules() if modules is None else modules:
        for obj in vars(module).values():
            if not isinstance(obj, CPUDispatcher):
                continue
            for compiled in obj.overloads.values():
                library = compiled.library
                module_ir = getattr(library, "_final_module", None)
                if module_ir is None:
                    continue
                for fn in module_ir.functions:
                    if fn.is_declaration:
                        continue
                    address = library.get_pointer_to_function(fn.name)
                    if address:
                        symbols[address] = fn.name
    return symbols


def write(path=None, modules=None):
    """Write the perf map of `modules`' kernels (kernel_symbols) to `path` (default
    /tmp/perf-<this pid>.map, where perf looks); returns (path, number of entries)."""
    path = path or f"/tmp/perf-{os.getpid()}.map"
    symbols = kernel_symbols(modules)
    addresses = sorted(symbols)
    with open(path, "w", encoding="utf-8") as f:
        for start, end in zip(addresses, addresses[1:] + addresses[-1:], strict=True):
            size = end - start if end > start else 4096
            f.write(f"{start:x} {min(size, 1 << 20):x} {symbols[start]}\n")
    return path, len(addresses)
