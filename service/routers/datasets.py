"""/v1/datasets: import LeRobot v3.0 datasets (a path on the server, or an uploaded tar/zip
archive), validated against the task and stored under the data directory; list, show,
delete (refused while a queued or running job uses the dataset)."""

from __future__ import annotations

import json
import time
import uuid
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, File, Form, HTTPException, Request, UploadFile

from service.errors import COMMON, invalid, responses
from service.schemas import DatasetIn, DatasetOut, dataset_out
from service.store import ACTIVE, Dataset

router = APIRouter(prefix="/v1/datasets", tags=["datasets"], responses=responses(*COMMON))


def _refuse(task: str, problems: list[str], loc: str = "path") -> HTTPException:
    return invalid(["body", loc], f"the dataset does not fit task {task!r}", problems=problems)


def _import(request: Request, src: Path, task: str, name: str, mapping, move=False) -> DatasetOut:
    from demos.validate import DatasetInvalid, import_dataset
    from robot_io.tasks import TASKS

    if task not in TASKS:
        raise invalid(["body", "task"], f"unknown task {task!r}; registered: {sorted(TASKS)}")
    settings = request.app.state.settings
    ds_id = "ds-" + uuid.uuid4().hex[:8]
    dest = settings.datasets_dir / ds_id
    try:
        rep = import_dataset(src, dest, task, mapping, move=move)
    except DatasetInvalid as e:
        raise _refuse(task, e.problems) from None
    ds = Dataset(id=ds_id, name=name, task=task, path=str(dest.resolve()),
                 created_at=time.time(), stats=rep.stats)  # fmt: skip
    request.app.state.store.add_dataset(ds)
    return dataset_out(ds)


@router.post("", status_code=201, response_model=DatasetOut)
def register(body: DatasetIn, request: Request) -> DatasetOut:
    """Import a dataset from a path on the server: validated, then copied into the data
    directory (a mapping rewrites it with the task's own features)."""
    try:  # "~user" of no such user, a NUL byte, a loop of links: not a path here
        path = Path(body.path).expanduser().resolve()
        is_dir = path.is_dir()
    except (RuntimeError, ValueError, OSError) as e:
        raise HTTPException(404, f"path: {body.path!r} is not a directory here ({e})") from None
    if not is_dir:
        raise HTTPException(404, f"path: {path} is not a directory on the server")
    return _import(request, path, body.task, body.name or path.name, body.mapping)


@router.post("/upload", status_code=201, response_model=DatasetOut)
def upload(
    request: Request,
    file: Annotated[UploadFile, File(description="The dataset: tar (.tar, .tar.gz, ...) or zip.")],
    task: Annotated[str, Form(description="Registered task name.")],
    name: Annotated[str | None, Form()] = None,
    mapping: Annotated[str | None, Form(description="Feature mapping as JSON (see POST).")] = None,
) -> DatasetOut:
    """Import an uploaded archive: streamed to disk under ``max_upload_bytes``, every member
    checked (no absolute or ``..`` paths, no links) before extraction."""
    from service.uploads import BadArchive, TooLarge, extract, remove, save_stream

    settings = request.app.state.settings
    try:
        mapping_d = json.loads(mapping) if mapping else None
    except ValueError as e:
        raise invalid(["body", "mapping"], f"not JSON ({e})") from None
    work = settings.data_dir / "uploads" / uuid.uuid4().hex[:12]
    work.mkdir(parents=True)
    try:
        archive = work / "archive"
        try:
            save_stream(file.file, archive, settings.max_upload_bytes)
        except TooLarge as e:
            raise HTTPException(413, str(e)) from None
        try:
            root = extract(archive, work / "x", settings.max_upload_bytes)
        except (BadArchive, OSError, EOFError) as e:
            raise invalid(["body", "file"], str(e)) from None
        default = Path(file.filename or "upload").name.split(".")[0] or "upload"
        return _import(request, root, task, name or default, mapping_d, move=True)
    finally:
        remove(work)


@router.get("", response_model=list[DatasetOut])
def list_datasets(request: Request) -> list[DatasetOut]:
    return [dataset_out(d) for d in request.app.state.store.list_datasets()]


def _get(request: Request, ds_id: str):
    ds = request.app.state.store.get_dataset(ds_id)
    if ds is None:
        raise HTTPException(404, f"dataset {ds_id!r} not found")
    return ds


@router.get("/{ds_id}", response_model=DatasetOut)
def show(ds_id: str, request: Request) -> DatasetOut:
    return dataset_out(_get(request, ds_id))


@router.delete("/{ds_id}", status_code=204)
def delete(ds_id: str, request: Request) -> None:
    """Remove a dataset (and its files, when they are in the data directory)."""
    import shutil

    store, settings = request.app.state.store, request.app.state.settings
    ds = _get(request, ds_id)
    users = [j.id for j in store.jobs_in(ACTIVE) if ds_id in j.spec.get("datasets", [])]
    if users:
        raise HTTPException(409, f"dataset {ds_id!r} is used by active jobs {users}")
    store.delete_dataset(ds_id)
    path = Path(ds.path)
    if path.is_relative_to(settings.datasets_dir.resolve()):
        shutil.rmtree(path, ignore_errors=True)
