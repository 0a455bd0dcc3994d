"""The FastAPI application: routers under /v1, bearer-token auth, request size limits,
and the supervisor's lifetime tied to the app's."""

from __future__ import annotations

import secrets
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from service.routers import datasets, health, jobs, teleop
from service.settings import Settings
from service.store import open_store
from service.supervisor import Supervisor

_bearer = HTTPBearer(auto_error=False)


def _auth(
    request: Request, cred: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]
) -> None:
    token = request.app.state.settings.api_token
    if token is None:
        return
    if cred is None or not secrets.compare_digest(cred.credentials, token.get_secret_value()):
        raise HTTPException(
            401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"}
        )


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        settings.data_dir.mkdir(parents=True, exist_ok=True)
        settings.jobs_dir.mkdir(parents=True, exist_ok=True)
        store = open_store(settings.db_url)
        sup = Supervisor(settings, store)
        sup.start()
        app.state.settings, app.state.store, app.state.supervisor = settings, store, sup
        try:
            yield
        finally:
            sup.stop()
            store.close()

    app = FastAPI(
        title="hilserve", version="0.1.0", lifespan=lifespan,
        description="Human-in-the-loop RL jobs: robot, actor, learner and recorder over zenoh.",
    )  # fmt: skip

    @app.middleware("http")
    async def limit_body(request: Request, call_next):
        size = request.headers.get("content-length")
        limit = settings.max_body_bytes
        if request.url.path == "/v1/datasets/upload":  # streamed to disk, counted there too
            limit = settings.max_upload_bytes
        if size is not None and size.isdigit() and int(size) > limit:
            return JSONResponse({"detail": f"request body over {limit} bytes"}, 413)
        return await call_next(request)

    for r in (jobs.router, datasets.router, health.router):
        app.include_router(r, dependencies=[Depends(_auth)])
    app.include_router(teleop.router)  # page + WebSocket: bearer header or ?token=
    return app
