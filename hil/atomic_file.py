"""Writing a file so that a crash leaves the old file or the new one, never
half of one: a temporary file in the same folder, flushed and fsynced,
renamed over the old file, the folder fsynced; optionally the old file kept
as ``PATH.bak`` first.  Used by the lab file (:func:`hil.lab_config.save_lab_config`)
and the server's copy of it (``DATA/lab_config.json``)."""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path


def write_text_atomic(path: str | Path, text: str, backup: bool = True) -> Path:
    """Write ``text`` to ``path`` atomically (its mode kept when it exists);
    with ``backup`` the file as it was before is kept as ``PATH.bak``."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        if p.exists():
            os.chmod(tmp, p.stat().st_mode & 0o777)
            if backup:
                keep_backup(p)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass
    return p


def keep_backup(p: Path) -> None:
    """``p`` copied to ``p.bak`` (atomically: a temporary copy renamed)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".bak.tmp", dir=p.parent)
    os.close(fd)
    try:
        shutil.copy2(p, tmp)
        os.replace(tmp, p.with_name(p.name + ".bak"))
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
