"""Parameters: GET /params, PATCH /params (all or nothing), GET /params/schema."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from services.gateway.deps import AUTH, error_response, gateway_of
from services.gateway.models import ParamsPatch
from services.gateway.state import Gateway
from shared.params import PARAM_SPECS

router = APIRouter(tags=["params"])


@router.get("/params", summary="The current parameter set and its version")
async def get_params(gw: Gateway = Depends(gateway_of)) -> dict:
    return gw.params_body()


@router.patch("/params", dependencies=AUTH, summary="Change some parameters (all or nothing)")
async def patch_params(patch: ParamsPatch, gw: Gateway = Depends(gateway_of)) -> Any:  # type: ignore[valid-type]
    changes = patch.model_dump(exclude_unset=True)  # type: ignore[attr-defined]
    try:
        return gw.apply_params(changes)
    except ValueError as e:
        name, _, message = str(e).partition(": ")
        return error_response(422, name if name in changes else "body", message or str(e))


@router.get("/params/schema", summary="Every parameter: default, range, choices, unit, meaning")
async def params_schema() -> list[dict]:
    return [{"name": s.name, "type": s.kind.__name__, "default": s.default, "min": s.lo, "max": s.hi,
             "choices": list(s.choices) if s.choices else None, "unit": s.unit, "doc": s.doc}
            for s in PARAM_SPECS]
