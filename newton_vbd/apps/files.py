"""Result files of the applications: atomic writes and the grouping of study rows.

Every output is written through a temporary file in the same directory and a rename, so a
reader (or a run interrupted half-way) sees the old file or the complete new one, never a part.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path


def write_atomically(path, write, binary: bool = True) -> Path:
    """Call ``write(file)`` on a temporary file next to ``path``, then rename it into place.

    A reader sees the old file or the complete new one, never a partial one; on an error the
    temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".partial", dir=path.parent)
    try:
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes the file private; give it the usual mode
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def write_atomic(path, data: bytes | str) -> Path:
    """Write ``data`` (text is UTF-8 encoded) to ``path`` atomically."""
    return write_atomically(path, lambda f: f.write(data.encode() if isinstance(data, str) else data))


def series(rows: list[dict]) -> dict[tuple[str, str], list[dict]]:
    """Rows grouped by (solver, settings), each group sorted by iterations."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for row in rows:
        groups.setdefault((row["solver"], row["settings"]), []).append(row)
    return {key: sorted(group, key=lambda r: int(r["iterations"])) for key, group in groups.items()}
