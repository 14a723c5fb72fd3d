"""Writing files atomically: a temporary file renamed into place, so no reader (and no cache
lookup) ever sees a partial file, even when the writer is interrupted."""

import io
import os


def write_atomic(path, data):
    """Write `data` (bytes, str, or a function taking the open binary file) to `path`."""
    path = os.fspath(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    try:
        with io.open(tmp, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
