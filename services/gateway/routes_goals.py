"""Goals: POST /goals, GET /goals, GET /goals/{id}, DELETE /goals/{id} (forwarded to the controller)."""

from __future__ import annotations

import uuid

from fastapi import APIRouter, Depends, HTTPException

from services.gateway.deps import AUTH, ask, gateway_of, refused
from services.gateway.guards import check_goal_in_bounds
from services.gateway.models import GoalIn
from services.gateway.state import Gateway

router = APIRouter(tags=["goals"])


@router.post("/goals", status_code=201, dependencies=AUTH, summary="Set a goal (forwarded to the controller)")
async def post_goal(goal: GoalIn, gw: Gateway = Depends(gateway_of)) -> dict:
    await check_goal_in_bounds(gw, list(goal.position))  # 422 naming the map's bounds (plus a margin)
    gid = uuid.uuid4().hex[:12]
    gw.add_goal(gid, list(goal.position), goal.heading, goal.tolerance)
    request = {"op": "set", "id": gid, "position": list(goal.position), "heading": goal.heading,
               "tolerance": goal.tolerance}
    try:
        # the controller answers once the planner has a route (or knows there is none)
        reply = await ask(gw, gw.keys.ctrl_goal, "ctrl.goal", request, "controller", timeout=gw.config.goal_timeout_s)
    except HTTPException:
        gw.drop_goal(gid)
        raise
    if not reply.get("ok", False):
        gw.drop_goal(gid)
        raise refused(409, "controller refused the goal", reply)
    status = reply.get("status", "active")
    gw.goal_accepted(gid, status, reply.get("reason", ""))
    if status == "unreachable":  # known at submission: the robot was not sent anywhere
        raise HTTPException(422, [{"field": "position",  # the documented 422 body (services/gateway/openapi.py)
                                   "error": f"goal unreachable: {reply.get('reason') or 'no route'}"}])
    return {"id": gid, "status": (gw.goal(gid) or {}).get("status", status), "reason": reply.get("reason", ""),
            "plan_version": reply.get("plan_version", 0)}


@router.get("/goals", summary="Known goals, oldest first")
async def list_goals(gw: Gateway = Depends(gateway_of)) -> list[dict]:
    return gw.goals_list()


@router.get("/goals/{goal_id}",
            summary="Status of one goal: planning, active, reached, aborted, canceled or unreachable")
async def get_goal(goal_id: str, gw: Gateway = Depends(gateway_of)) -> dict:
    rec = gw.goal(goal_id)
    if rec is None:
        raise HTTPException(404, f"unknown goal {goal_id!r}")
    return rec


@router.get("/plan", summary="The newest route from the planner (every 4th sample), or 404 before the first")
async def get_plan(gw: Gateway = Depends(gateway_of)) -> dict:
    plan = gw.plan_body()
    if plan is None:
        raise HTTPException(404, "no plan yet")
    return plan


@router.delete("/goals/{goal_id}", dependencies=AUTH, summary="Cancel a goal")
async def cancel_goal(goal_id: str, gw: Gateway = Depends(gateway_of)) -> dict:
    if gw.goal(goal_id) is None:
        raise HTTPException(404, f"unknown goal {goal_id!r}")
    reply = await ask(gw, gw.keys.ctrl_goal, "ctrl.goal", {"op": "cancel", "id": goal_id}, "controller")
    if not reply.get("ok", False):
        raise refused(409, "controller refused to cancel", reply)
    gw.goal_canceled(goal_id)
    return gw.goal(goal_id) or {"id": goal_id, "status": "canceled"}
