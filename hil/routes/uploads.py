"""Uploads: a request body streamed to a file, the name rules, and what an
uploaded Motive CSV holds (written once for every route that needs them)."""
from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

from fastapi import HTTPException, Request

from ..calibration_jobs import IMAGE_NAME_PATTERN
from ..limits import UPLOAD_NAME_PATTERN, UPLOAD_NAME_RULE

MAX_BODY_BYTES = 1 << 20           # JSON bodies
MAX_UPLOAD_BYTES = 64 << 20        # pose recordings
MAX_IMAGE_BYTES = 32 << 20         # calibration images
_RECORDING = re.compile(UPLOAD_NAME_PATTERN)
_IMAGE = re.compile(IMAGE_NAME_PATTERN)


def check_recording_name(name: str) -> None:
    """422 unless ``name`` is an upload name (fullmatch: no "x.csv\\n")."""
    if not _RECORDING.fullmatch(name) or "\n" in name:
        raise HTTPException(422, f"name: {UPLOAD_NAME_RULE}")


def check_image_name(name: str) -> None:
    if not _IMAGE.fullmatch(name) or "\n" in name:
        raise HTTPException(422, "name: letters, digits, _ and - then .png/.jpg/.jpeg/.bmp/.tif/.tiff")


async def receive(request: Request, d: Path, name: str, max_bytes: int, what: str) -> tuple[Path, int]:
    """Stream a request body into a unique temp file in ``d`` (413 past ``max_bytes``,
    422 when empty; the temp file is removed on any error).  Returns (temp path, size)."""
    d.mkdir(parents=True, exist_ok=True)
    tmp = d / f".{name}.{uuid.uuid4().hex}.part"
    size = 0
    try:
        with open(tmp, "wb") as f:
            async for chunk in request.stream():
                size += len(chunk)
                if size > max_bytes:
                    raise HTTPException(413, f"{what} over {max_bytes} bytes")
                f.write(chunk)
        if size == 0:
            raise HTTPException(422, "empty upload")
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise
    return tmp, size


async def receive_file(request: Request, d: Path, name: str, max_bytes: int, what: str,
                       check=None) -> int:
    """Receive the body as ``d / name`` (replaced atomically), after ``check(temp path)``
    accepts it; returns its size.  Nothing is left behind on any error."""
    tmp, size = await receive(request, d, name, max_bytes, what)
    try:
        if check is not None:
            check(tmp)
        os.replace(tmp, d / name)
    finally:
        if tmp.exists():
            tmp.unlink()
    return size


def recorded_bodies(path: Path) -> list[str]:
    """The rigid bodies of a Motive CSV (422 when it is not a readable one)."""
    try:
        from ..sources.motive_csv import MotiveCsvSource
        with MotiveCsvSource(str(path)) as src:
            return list(src.metadata.rigid_bodies)
    except Exception as e:
        raise HTTPException(422, f"not a readable Motive CSV: {type(e).__name__}: {e}")
