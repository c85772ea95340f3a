"""Uploads: a request body streamed to a file, the name rules, and what an
uploaded Motive CSV holds (written once for every route that needs them).
A storage failure is 507 naming the cause, never a bare 500; no upload error
carries a server path (the temp file is called by the upload's name)."""
from __future__ import annotations

import os
import re
import uuid
from pathlib import Path

from fastapi import HTTPException, Request

from ..calibration_jobs import IMAGE_NAME_PATTERN
from ..limits import UPLOAD_NAME_PATTERN, UPLOAD_NAME_RULE
from ..store import public_storage_error

MAX_BODY_BYTES = 1 << 20           # JSON bodies
MAX_UPLOAD_BYTES = 64 << 20        # pose recordings
MAX_IMAGE_BYTES = 32 << 20         # calibration images
UPLOADS_MAX_FILES = 1000           # per uploads folder (hil serve --uploads-max-files)
UPLOADS_MAX_BYTES = 4 << 30        # per uploads folder (hil serve --uploads-max-bytes)
_RECORDING = re.compile(UPLOAD_NAME_PATTERN)
_IMAGE = re.compile(IMAGE_NAME_PATTERN)


def check_recording_name(name: str) -> None:
    """422 unless ``name`` is an upload name (fullmatch: no "x.csv\\n")."""
    if not _RECORDING.fullmatch(name) or "\n" in name:
        raise HTTPException(422, f"name: {UPLOAD_NAME_RULE}")


def check_image_name(name: str) -> None:
    if not _IMAGE.fullmatch(name) or "\n" in name:
        raise HTTPException(422, "name: letters, digits, _ and - then .png/.jpg/.jpeg/.bmp/.tif/.tiff")


class UploadQuota:
    """At most ``max_files`` files and ``max_bytes`` bytes in an uploads folder (507 past either)."""

    def __init__(self, max_files: int = UPLOADS_MAX_FILES, max_bytes: int = UPLOADS_MAX_BYTES):
        self.max_files, self.max_bytes = int(max_files), int(max_bytes)

    def usage(self, d: Path, replacing: str) -> tuple[int, int]:
        """(files, bytes) in ``d``, without ``replacing`` (an upload of that name replaces it)."""
        n = total = 0
        try:
            with os.scandir(d) as it:
                for e in it:
                    if e.name == replacing or not e.is_file(follow_symlinks=False):
                        continue
                    try:
                        total += e.stat(follow_symlinks=False).st_size
                    except OSError:
                        continue
                    n += 1
        except FileNotFoundError:
            pass
        return n, total

    def refusal(self, what: str, files: int, used: int, size: int = 0) -> HTTPException:
        return HTTPException(507, f"{what}: uploads quota reached: {files} files, {used + size} bytes "
                                  f"(at most {self.max_files} files and {self.max_bytes} bytes): "
                                  "delete uploads or raise --uploads-max-files / --uploads-max-bytes")


def quota_of(request: Request) -> UploadQuota:
    settings = getattr(getattr(request.app.state, "ctx", None), "settings", None)
    return getattr(settings, "uploads_quota", None) or UploadQuota()


def _storage(what: str, e: OSError) -> HTTPException:
    """507 naming the cause (disk full, read-only, size limit), never a file name."""
    return HTTPException(507, f"{what}: storage error: {public_storage_error(e)}")


async def receive(request: Request, d: Path, name: str, max_bytes: int, what: str) -> tuple[Path, int]:
    """Stream a request body into a unique temp file in ``d`` (413 past ``max_bytes``,
    422 when empty, 507 on a storage failure or past the uploads quota
    (:class:`UploadQuota`); the temp file is removed on any error).
    Returns (temp path, size)."""
    quota = quota_of(request)
    files, used = quota.usage(d, name)       # temp files of uploads in flight count too
    if files >= quota.max_files or used >= quota.max_bytes:
        raise quota.refusal(what, files, used)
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
                    if used + size > quota.max_bytes:
                        raise quota.refusal(what, files, used, size)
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


async def receive_file(request: Request, d: Path, name: str, max_bytes: int, what: str,
                       check=None) -> int:
    """Receive the body as ``d / name`` (replaced atomically), after ``check(temp path)``
    accepts it; returns its size.  Nothing is left behind on any error."""
    tmp, size = await receive(request, d, name, max_bytes, what)
    try:
        if check is not None:
            try:
                check(tmp)
            except HTTPException as e:          # the check names the temp file: call it by the upload's name
                raise HTTPException(e.status_code, str(e.detail).replace(str(tmp), name)
                                    .replace(tmp.name, name)) from None
        try:
            os.replace(tmp, d / name)
        except OSError as e:
            raise _storage(what, e) from None
    finally:
        try:
            tmp.unlink()
        except OSError:
            pass
    return size


def recorded_bodies(path: Path) -> list[str]:
    """The rigid bodies of a Motive CSV (422 when it is not a readable one)."""
    try:
        from ..sources.motive_csv import MotiveCsvSource
        with MotiveCsvSource(str(path)) as src:
            return list(src.metadata.rigid_bodies)
    except Exception as e:                      # never a server path in the answer
        text = str(e).replace(str(path), path.name).replace(str(path.parent), "")
        raise HTTPException(422, f"not a readable Motive CSV: {type(e).__name__}: {text}")
