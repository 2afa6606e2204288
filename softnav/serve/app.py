"""The FastAPI application of `softnav serve` (schema version 1, under `/v1`).

    GET    /v1/health                       no token; status, schema version, agent, sessions
    GET    /v1/run                          `ServerRun`: agent, seed, checkpoint digest, settings
    POST   /v1/sessions                     JSON `OpenSession` -> `Opened`
    POST   /v1/sessions/{id}/frames         binary frame (`schema.encode_frame`) -> `Reply`
    POST   /v1/sessions/{id}/arrival        JSON `ArrivalReport` -> `Reply`
    DELETE /v1/sessions/{id}                -> `Reply` with the episode's counters

Every other request needs `Authorization: Bearer <token>` (401 without it). Every error is one
line of JSON, `{"error": "...", "field": "..."}`, naming the field that was wrong. The token is
compared in constant time and never logged; the access log holds method, path and status only.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import logging
from collections.abc import AsyncIterator
from typing import Any

from fastapi import FastAPI, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException

from softnav.serve.schema import (
    SCHEMA_VERSION,
    ArrivalReport,
    Health,
    Opened,
    OpenSession,
    Reply,
    WireError,
    decode_frame,
    parse_model,
)
from softnav.serve.sessions import SessionManager, command_of

log = logging.getLogger("softnav.serve")


def error_body(field: str | None, message: str, status: int) -> JSONResponse:
    return JSONResponse({"error": " ".join(message.split()), "field": field}, status_code=status)


def create_app(manager: SessionManager, token: str) -> FastAPI:
    """The server over `manager`'s sessions; `token` is the bearer token every robot sends."""
    if not token:
        raise ValueError("the bearer token is empty; set one (softnav serve reads it from the environment)")
    expected = f"Bearer {token}".encode()
    limits = manager.limits

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async def sweeper() -> None:
            while True:
                await asyncio.sleep(max(0.05, limits.idle_expiry_s / 4))
                manager.sweep()

        task = asyncio.create_task(sweeper())
        try:
            yield
        finally:
            task.cancel()

    app = FastAPI(title="softnav serve", version=str(SCHEMA_VERSION), lifespan=lifespan, docs_url=None, redoc_url=None)

    @app.exception_handler(WireError)
    async def wire_error(request: Request, err: WireError) -> JSONResponse:
        return error_body(err.field, str(err), err.status)

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, err: RequestValidationError) -> JSONResponse:
        first = err.errors()[0] if err.errors() else {"loc": (), "msg": "invalid request"}
        field = ".".join(str(p) for p in first["loc"] if p != "body") or "body"
        return error_body(field, f"{field}: {first['msg']}", 422)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, err: HTTPException) -> JSONResponse:
        return error_body("path", f"{request.method} {request.url.path}: {err.detail}", err.status_code)

    @app.exception_handler(Exception)
    async def internal_error(request: Request, err: Exception) -> JSONResponse:
        log.exception("internal error on %s %s", request.method, request.url.path)
        return error_body(None, f"internal error ({type(err).__name__})", 500)

    def authorise(request: Request) -> None:
        given = request.headers.get("authorization", "").encode()
        if not hmac.compare_digest(given, expected):
            raise WireError("authorization", "authorization: missing or wrong bearer token", 401)

    async def body_of(request: Request) -> bytes:
        length = request.headers.get("content-length")
        if length is not None:
            if not length.isdigit():
                raise WireError("content-length", f"content-length {length!r}: expected a number of bytes", 400)
            if int(length) > limits.max_frame_bytes:
                raise WireError("body", f"body: {length} bytes exceeds the limit of {limits.max_frame_bytes}", 413)
        chunks, total = [], 0
        async for chunk in request.stream():
            total += len(chunk)
            if total > limits.max_frame_bytes:
                raise WireError("body", f"body: more than the limit of {limits.max_frame_bytes} bytes", 413)
            chunks.append(chunk)
        return b"".join(chunks)

    @app.get("/v1/health")
    async def health() -> dict[str, Any]:
        manager.sweep()
        return Health(
            status="ok", schema_version=SCHEMA_VERSION, agent=manager.agent_name, sessions=len(manager.sessions)
        ).model_dump()

    @app.get("/v1/run")
    async def run(request: Request) -> dict[str, Any]:
        authorise(request)
        return manager.run.model_dump()

    @app.post("/v1/sessions")
    async def open_session(request: Request) -> dict[str, Any]:
        authorise(request)
        body = await body_of(request)
        parsed = parse_model(OpenSession, body, "session")
        session = await run_in_threadpool(manager.open, parsed)
        return Opened(
            session_id=session.session_id, schema_version=SCHEMA_VERSION, agent=manager.agent_name,
            extra=manager.extra,
        ).model_dump()  # fmt: skip

    @app.post("/v1/sessions/{session_id}/frames")
    async def frame(session_id: str, request: Request) -> dict[str, Any]:
        authorise(request)
        session = manager.get(session_id)
        body = await body_of(request)
        header, rgb, depth, ids = decode_frame(body)
        command = await run_in_threadpool(manager.frame, session, header, rgb, depth, ids)
        return _reply(session, command)

    @app.post("/v1/sessions/{session_id}/arrival")
    async def arrival(session_id: str, request: Request) -> dict[str, Any]:
        authorise(request)
        session = manager.get(session_id)
        report = parse_model(ArrivalReport, await body_of(request), "arrival")
        command = await run_in_threadpool(manager.arrival, session, report.reached)  # type: ignore[attr-defined]
        return _reply(session, command)

    @app.delete("/v1/sessions/{session_id}")
    async def close(session_id: str, request: Request) -> dict[str, Any]:
        authorise(request)
        session = manager.close(session_id)
        return _reply(session, command_of(None) if session.done else command_of(session.pending))

    def _reply(session: Any, command: Any) -> dict[str, Any]:
        counters = session.counters if session.done else None
        return Reply(session_id=session.session_id, command=command, counters=counters).model_dump()

    return app
