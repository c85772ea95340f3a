"""Uploaded pose recordings (Motive CSV) for replay trials."""
from __future__ import annotations

from fastapi import APIRouter, Depends, HTTPException, Path as PathParam, Query, Request

from ..limits import MAX_UPLOAD_NAME, UPLOAD_NAME_PATTERN
from ..server_openapi import answers
from .deps import auth, get_manager
from .uploads import MAX_UPLOAD_BYTES, check_recording_name, receive_file, recorded_bodies

router = APIRouter()


@router.post("/recordings", status_code=201, dependencies=[Depends(auth)], responses=answers(507),
             summary="upload a Motive CSV for replay (raw body, at most 64 MiB)")
async def upload(request: Request, name: str = Query(..., max_length=MAX_UPLOAD_NAME), manager=Depends(get_manager)):
    check_recording_name(name)
    bodies: list[str] = []

    def sniff(tmp):
        bodies.extend(recorded_bodies(tmp))
    size = await receive_file(request, manager.uploads_dir(), name, MAX_UPLOAD_BYTES, "upload", sniff)
    return {"name": name, "bytes": size, "rigid_bodies": bodies}


@router.get("/recordings", summary="uploaded pose recordings")
def recordings(manager=Depends(get_manager)):
    d = manager.uploads_dir()
    return sorted(p.name for p in d.glob("*.csv")) if d.is_dir() else []


@router.get("/recordings/{name}", summary="an uploaded recording's rigid bodies and how a replay maps them")
def recording_info(name: str = PathParam(..., max_length=MAX_UPLOAD_NAME, pattern=UPLOAD_NAME_PATTERN),
                   manager=Depends(get_manager)):
    check_recording_name(name)
    p = manager.uploads_dir() / name
    if not p.is_file():
        raise HTTPException(404, f"no uploaded recording {name}")
    bodies = recorded_bodies(p)
    # the replay's body map (TrialManager.create): "object" is the object, every other body a robot
    return {"name": name, "bytes": p.stat().st_size, "rigid_bodies": bodies,
            "body_map": {b: ("object" if b == "object" else "robot") for b in bodies}}
