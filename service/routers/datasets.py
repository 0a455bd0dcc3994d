"""/v1/datasets: register a LeRobot dataset on the server's disk, list them."""

from __future__ import annotations

import time
import uuid
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Request

from service.schemas import DatasetIn, DatasetOut, dataset_out
from service.store import Dataset

router = APIRouter(prefix="/v1/datasets", tags=["datasets"])


@router.post("", status_code=201, response_model=DatasetOut)
def register(body: DatasetIn, request: Request) -> DatasetOut:
    from demos.dataset import DatasetMismatchError, load_transitions

    path = Path(body.path).expanduser().resolve()
    if not (path / "meta" / "info.json").exists():
        raise HTTPException(422, f"path: {path} is not a LeRobot dataset (no meta/info.json)")
    try:
        tr = load_transitions(path, body.task)
    except DatasetMismatchError as e:
        raise HTTPException(422, f"dataset does not match task {body.task!r}: {e}") from None
    except Exception as e:  # unreadable parquet, broken metadata: refuse with the reason
        raise HTTPException(422, f"dataset at {path} cannot be read: {e}") from None
    ends = np.asarray(tr.done) > 0
    stats = {
        "transitions": len(tr),
        "episodes_ending_in_success": int(ends.sum()),
        "reward_sum": float(np.sum(tr.reward)),
    }
    ds = Dataset(id="ds-" + uuid.uuid4().hex[:8], name=body.name or path.name, task=body.task,
                 path=str(path), created_at=time.time(), stats=stats)  # fmt: skip
    request.app.state.store.add_dataset(ds)
    return dataset_out(ds)


@router.get("", response_model=list[DatasetOut])
def list_datasets(request: Request) -> list[DatasetOut]:
    return [dataset_out(d) for d in request.app.state.store.list_datasets()]


@router.get("/{ds_id}", response_model=DatasetOut)
def show(ds_id: str, request: Request) -> DatasetOut:
    ds = request.app.state.store.get_dataset(ds_id)
    if ds is None:
        raise HTTPException(404, f"dataset {ds_id!r} not found")
    return dataset_out(ds)
