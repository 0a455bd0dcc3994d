"""The FastAPI application: routers under /v1, bearer-token auth, the HTTP guards (body
size on the stream, Host, Origin: :mod:`service.guards`), and the supervisor's lifetime tied
to the app's."""

from __future__ import annotations

import secrets
from contextlib import asynccontextmanager
from typing import Annotated

from fastapi import Depends, FastAPI, HTTPException, Request
from fastapi.responses import JSONResponse
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.errors import responses
from service.guards import Guards
from service.routers import datasets, health, jobs, teleop
from service.settings import Settings
from service.store import open_store
from service.supervisor import Supervisor

_bearer = HTTPBearer(auto_error=False)
UPLOAD = "/v1/datasets/upload"
"""The one route whose body is a dataset archive (``max_upload_bytes``), not JSON."""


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

    def limit_for(path: str) -> int:
        return settings.max_upload_bytes if path == UPLOAD else settings.max_body_bytes

    origins = set(settings.trusted_origins) if settings.trusted_origins is not None else None
    app.add_middleware(Guards, limit_for=limit_for, hosts=settings.hosts(), origins=origins)

    # the bearer scheme is declared (and required) only where a token is set: a tokenless
    # service describes itself truly as open (to loopback and the guards' hosts)
    guarded = settings.api_token is not None
    for r in (jobs.router, datasets.router, health.router):
        app.include_router(
            r, dependencies=[Depends(_auth)] if guarded else [],
            responses=responses(401) if guarded else None,
        )  # fmt: skip
    app.include_router(teleop.router)  # page + WebSocket: bearer header or the job's ?token=

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow: every method of every route at this path
            methods = set()
            for route in app.routes:
                if (
                    getattr(route, "methods", None)
                    and route.matches(request.scope)[0] != Match.NONE
                ):
                    methods |= route.methods
            headers["Allow"] = ", ".join(sorted(methods - {"HEAD"}))
        return JSONResponse({"detail": exc.detail}, exc.status_code, headers=headers)

    return app
