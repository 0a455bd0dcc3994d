"""/v1/health and /v1/tasks."""

from __future__ import annotations

from fastapi import APIRouter, Request

from robot_io.tasks import TASKS
from service.store import JobState

router = APIRouter(prefix="/v1", tags=["health"])


@router.get("/health")
def health(request: Request) -> dict:
    st = request.app.state
    try:
        store_ok = st.store.ping()
    except Exception as e:
        store_ok = repr(e)
    sup = st.supervisor
    return {
        "ok": store_ok is True,
        "store": {"ok": store_ok is True, "url": st.store.url.split("@")[-1], "error": None if store_ok is True else store_ok},
        "routers": {jid: r.listen for jid, r in sup.runners.items()},
        "jobs": {"running": len(sup.threads), "queued": len(st.store.jobs_in({JobState.queued})),
                 "max_concurrent": st.settings.max_concurrent_jobs},
    }  # fmt: skip


@router.get("/tasks")
def tasks() -> dict:
    return {name: spec.to_dict() for name, spec in TASKS.items()}
