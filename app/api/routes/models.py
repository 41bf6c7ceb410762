"""``/models``: bone models (the CT's segmented bone surface, model frame, mm), uploaded as files."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Request
from starlette.concurrency import run_in_threadpool

from app.api.deps import CanRead, CanRegister, ModelsDep
from app.api.schemas import BoneModelOut, MeshOut

router = APIRouter(prefix="/models", tags=["registration"])

UPLOAD = {
    "requestBody": {
        "required": True,
        "description": "the mesh file's bytes: STL (binary or ASCII), PLY or OBJ (by the filename's extension)",
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}


@router.post("", status_code=201, response_model=BoneModelOut, openapi_extra=UPLOAD)
async def upload_model(
    request: Request,
    models: ModelsDep,
    p: CanRegister,
    filename: Annotated[str, Query(min_length=1, max_length=255, description="e.g. femur.stl")],
) -> dict:
    """Store a bone model from a mesh file (the body); 422 with the reason if it cannot be read."""
    data = await request.body()
    return await run_in_threadpool(models.create, name=filename, data=data, actor=p.actor)


@router.get("", response_model=list[BoneModelOut])
def list_models(models: ModelsDep, _: CanRead) -> list[dict]:
    return models.list()


@router.get("/{model_id}", response_model=BoneModelOut)
def get_model(model_id: int, models: ModelsDep, _: CanRead) -> dict:
    return models.get(model_id)


@router.get("/{model_id}/mesh", response_model=MeshOut)
def get_mesh(model_id: int, models: ModelsDep, _: CanRead) -> dict:
    """The model's vertices (V×3, mm, model frame) and faces (F×3), as stored."""
    return models.mesh_json(model_id)
