"""Low-level file writing shared by the computing modules and :mod:`jcco_jax.answers`.

Nothing here imports the rest of the package.
"""

from __future__ import annotations

import os
import tempfile

__all__ = ["write_atomic"]


def _umask() -> int:
    """The process's umask, read without changing it where Linux reports it (os.umask can only
    be read by setting it, which another thread writing a file at that moment would see)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path, data) -> None:
    """Write ``data`` (str or bytes) to ``path`` whole or not at all (temporary file in the
    same folder, then rename), with the permissions a plain ``open(path, "w")`` would give
    (0666 less the umask), not the temporary file's 0600."""
    path = os.fspath(path)
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(prefix=".jcco-", dir=d)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
