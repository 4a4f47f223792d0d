"""Files written whole or not at all: a temporary file beside the target, fsync, rename.

:func:`write_atomic` is the one writer of every output file of ``sysid`` (``fit.json``,
``actuator.toml``, figures) and of ``drive``'s benches and step test (``drive`` may import
``sysid``; ``sysid`` imports nothing of ``drive``): a crash, a kill or a full disk while writing
leaves the previous file or none, never half of one.
"""

from __future__ import annotations

import errno
import os
import stat
import tempfile
from pathlib import Path

from sysid.errors import OutputError


def _set_mode(fd: int, target: Path) -> None:
    """The replaced file's mode if there is one, else 0666 less the umask; left as it is on a
    file system without modes (EPERM, ENOTSUP: vfat, some network mounts)."""
    try:
        mode = stat.S_IMODE(target.stat().st_mode)
    except OSError:
        mode = 0o666 & ~_umask()
    try:
        os.fchmod(fd, mode)
    except OSError as e:
        if e.errno not in (errno.EPERM, errno.ENOTSUP):
            raise


def _umask() -> int:
    """The process's umask, read without changing it where Linux shows it (``os.umask`` can
    only be read by setting it, which would race with other threads creating files)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except (OSError, ValueError, IndexError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike[str], content: bytes | str) -> Path:
    """Write ``content`` (``str`` as UTF-8) to ``path`` atomically; return the path.

    The folder must exist. The temporary file (``.<name>.*.tmp`` in the same folder, so the
    rename stays on one file system) is flushed to the disk before it replaces ``path``. A new
    file's mode is what ``open`` would give it, 0666 less the process's umask (0644 under the
    usual 022), so that a copy into ``/etc/amdrive/`` is readable by the service's user; a
    replaced file keeps its mode.

    Raises
    ------
    OutputError
        The file cannot be written; no partial file and no temporary file is left.
    """
    target = Path(path)
    data = content.encode("utf-8") if isinstance(content, str) else content
    fd, tmp = -1, ""
    try:
        fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
        _set_mode(fd, target)
        with os.fdopen(fd, "wb") as f:
            fd = -1
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
        tmp = ""
    except OSError as e:
        raise OutputError(f"{target}: cannot write: {e.strerror or e}") from e
    finally:
        if fd >= 0:
            os.close(fd)
        if tmp:
            Path(tmp).unlink(missing_ok=True)
    return target
