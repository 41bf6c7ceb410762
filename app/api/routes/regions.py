"""``/regions``: the forbidden regions of the surgical plan (mm; camera frame, or the bone model's placed by
the registration in force)."""

from __future__ import annotations

from fastapi import APIRouter, Response

from app.api.deps import CanEditRegions, CanRead, RegionsDep
from app.api.schemas import RegionIn, RegionOut

router = APIRouter(prefix="/regions", tags=["regions"])


@router.get("", response_model=list[RegionOut], response_model_exclude_unset=True)
def list_regions(regions: RegionsDep, _: CanRead) -> list[dict]:
    return regions.list()


@router.post("", status_code=201, response_model=RegionOut, response_model_exclude_unset=True)
def create_region(body: RegionIn, regions: RegionsDep, p: CanEditRegions) -> dict:
    return regions.create(
        name=body.name,
        kind=body.kind,
        params=body.params.model_dump(exclude_none=True),
        actor=p.actor,
        frame=body.frame,
    )


@router.get("/{rid}", response_model=RegionOut, response_model_exclude_unset=True)
def get_region(rid: int, regions: RegionsDep, _: CanRead) -> dict:
    return regions.get(rid)


@router.delete("/{rid}", status_code=204)
def delete_region(rid: int, regions: RegionsDep, _: CanEditRegions) -> Response:
    regions.delete(rid)
    return Response(status_code=204)
