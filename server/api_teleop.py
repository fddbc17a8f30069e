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
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, HTTPException

from server.api import bearer_auth


def create_teleop_router(remote: Any, token: str | None = None) -> APIRouter:
    """`remote`: a server.remote.RemoteLoop (arm(), unreachable(), release(), estop(),
    teleop_status())."""
    router = APIRouter(prefix="/api/teleop", tags=["teleop"])
    auth = Depends(bearer_auth(token))

    def queued(action: str) -> dict[str, Any]:
        return {"queued": action, "status": remote.teleop_status()}

    @router.post("/arm", status_code=202, dependencies=[auth])
    def arm() -> dict[str, Any]:
        refusal = remote.arm()
        if refusal is not None:
            raise HTTPException(503, refusal)
        return queued("arm")

    @router.post("/release", status_code=202, dependencies=[auth])
    def release() -> dict[str, Any]:
        remote.release()
        return queued("release")

    @router.post("/estop", status_code=202, dependencies=[auth])
    def estop() -> dict[str, Any]:
        # sent even when the bridge looks gone: a stale view must never swallow an e-stop
        remote.estop()
        return queued("estop")

    @router.get("/status")
    def status() -> dict[str, Any]:
        return remote.teleop_status()

    return router
