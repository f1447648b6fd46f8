"""``GET /v1/feeders`` and ``GET /v1/feeders/{feeder}``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends

from service.deps import EntryDep, RegistryDep, require_token
from service.routers.common import error_responses
from service.schemas import FeederDetail, FeederList

router = APIRouter(prefix="/v1/feeders", tags=["feeders"], dependencies=[Depends(require_token)])


@router.get("", response_model=FeederList, summary="The feeders served",
            responses=error_responses(401, 503))
async def list_feeders(registry: RegistryDep) -> dict[str, Any]:
    """Every feeder folder found, available or not (with the reason)."""
    return {"feeders": [e.status() for e in registry.entries.values()]}


@router.get("/{feeder}", response_model=FeederDetail, response_model_exclude_unset=True,
            summary="A feeder's buses, nodes, PMUs and measurement plan",
            responses=error_responses(401, 404, 422, 503))
async def get_feeder(entry: EntryDep) -> dict[str, Any]:
    """Describe what a snapshot for this feeder may hold.

    Every measurement of the model's plan, with its kind, bus, phase and default accuracy.
    """
    f, plan = entry.feeder, entry.plan
    assert f is not None and plan is not None
    return {
        **entry.status(),
        "buses": f.bus_names,
        "nodes": f.nodes,
        "source_bus": f.source_bus,
        "pmus": [{"bus": p.bus, "branches": list(p.branches)} for p in f.pmus],
        "model": entry.model.info if entry.model is not None else None,
        "scenario": plan.scenario.name,
        "measurement_plan": plan.describe(),
    }
