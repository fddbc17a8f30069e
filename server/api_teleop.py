"""Remote-only operator endpoints (`wheelie serve --remote ID`): the lease and the e-stop.

A local SimLoop has no lease and no e-stop; a remote bridge does (docs/protocol.md). These
endpoints ask the app's RemoteLoop to send `cmd/arm`, `cmd/release`, `cmd/estop` over Zenoh and
show the operator's view of the link. Like every mutating call of server.api they answer 202:
the bridge decides (it may refuse: lease held by someone else, no liveliness, fallen), and
`GET /api/teleop/status` shows what it decided within one status period (50 ms).

    POST /api/teleop/arm       take the lease / re-arm after a stop (drive starts from a hold)
    POST /api/teleop/release   give the lease back (balanced stop if armed)
    POST /api/teleop/estop     balanced stop, latched until arm
    GET  /api/teleop/status    bridge_alive, connected, bridge_restarts, boot_id, mode, ...

Access as in server.api (the same AccessPolicy): Host, and Origin on the POSTs, checked by the
router itself too (it may be mounted on an app without server.api's middleware), the token on
the POSTs and, where the policy says so, on the status GET.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException, Request

from server.api import (
    GUARD_RESPONSES,
    MUTATING_METHODS,
    problem,
    read_guard,
    resolve_policy,
    write_guard,
)
from server.guard import AccessPolicy, GuardError


def create_teleop_router(
    remote: Any, token: str | None = None, policy: AccessPolicy | None = None
) -> APIRouter:
    """`remote`: a server.remote.RemoteLoop (arm(), unreachable(), release(), estop(),
    teleop_status()). `policy`: as for server.api.create_app (default: loopback, `token`)."""
    policy = resolve_policy(policy, token)
    router = APIRouter(
        prefix="/api/teleop",
        tags=["teleop"],
        dependencies=[Depends(_access_check(policy))],
        responses=GUARD_RESPONSES,
    )
    write, read = write_guard(policy), read_guard(policy)

    def queued(action: str) -> dict[str, Any]:
        return {"queued": action, "status": remote.teleop_status()}

    def post(path: str, **kwargs: Any):
        responses = {**kwargs.pop("responses", {}), **write.responses}
        return router.post(
            path, status_code=202, dependencies=write.dependencies, responses=responses, **kwargs
        )

    @post("/arm", responses={503: problem("the bridge is not reachable")})
    def arm() -> dict[str, Any]:
        refusal = remote.arm()
        if refusal is not None:
            raise HTTPException(503, refusal)
        return queued("arm")

    @post("/release")
    def release() -> dict[str, Any]:
        remote.release()
        return queued("release")

    @post("/estop")
    def estop() -> dict[str, Any]:
        # sent even when the bridge looks gone: a stale view must never swallow an e-stop
        remote.estop()
        return queued("estop")

    @router.get("/status", dependencies=read.dependencies, responses=read.responses)
    def status() -> dict[str, Any]:
        return remote.teleop_status()

    return router


def _access_check(policy: AccessPolicy):
    """Router dependency: Host, and Origin on mutating calls (server.api's middleware does the
    same for an app made by create_app; this keeps the router safe on any app)."""

    def check(request: Request) -> None:
        host = request.headers.get("host")
        try:
            policy.check_host(host)
            if request.method in MUTATING_METHODS:
                policy.check_origin(request.headers.get("origin"), host)
        except GuardError as exc:
            raise HTTPException(exc.status, str(exc)) from exc

    return check
