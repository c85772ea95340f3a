"""Uploads into the data folder (pose recordings, calibration images): the
body streamed into a unique temp file, then renamed into place.

Errors are for the client: a storage failure (full disk, read-only folder,
file size limit) is 507 naming the cause (``upload: storage error: disk
full (No space left on device)``), never a bare 500, and no error text
carries a server path (the temp file's or the folder's): file names are
replaced by the upload's own name."""
from __future__ import annotations

import os
import uuid
from pathlib import Path

from fastapi import HTTPException

from .store import public_storage_error

__all__ = ["receive_upload", "publish_upload", "scrub_paths"]


def _storage(what: str, e: OSError) -> HTTPException:
    return HTTPException(507, f"{what}: storage error: {public_storage_error(e)}")


def scrub_paths(text: str, name: str, *paths) -> str:
    """``text`` with every server path in ``paths`` (and its folder) replaced by ``name``."""
    for p in sorted({str(p) for p in paths} | {str(Path(p).parent) for p in paths}, key=len, reverse=True):
        text = text.replace(p, name)
    return text


async def receive_upload(request, d: Path, name: str, max_bytes: int, what: str) -> tuple[Path, int]:
    """Stream a request body into a unique temp file in ``d`` (413 past
    ``max_bytes``, 422 when empty, 507 on a storage failure; the temp file is
    removed on any error).  Returns (temp path, size)."""
    tmp = d / f".{name}.{uuid.uuid4().hex}.part"
    size = 0
    try:
        try:
            d.mkdir(parents=True, exist_ok=True)
            with open(tmp, "wb") as f:
                async for chunk in request.stream():
                    size += len(chunk)
                    if size > max_bytes:
                        raise HTTPException(413, f"{what} over {max_bytes} bytes")
                    f.write(chunk)
        except OSError as e:
            raise _storage(what, e) from None
        if size == 0:
            raise HTTPException(422, "empty upload")
    except BaseException:
        try:
            tmp.unlink()
        except OSError:
            pass
        raise
    return tmp, size


def publish_upload(tmp: Path, dest: Path, what: str) -> None:
    """Rename the received temp file into place (507 on a storage failure);
    the temp file never stays behind."""
    try:
        os.replace(tmp, dest)
    except OSError as e:
        raise _storage(what, e) from None
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
